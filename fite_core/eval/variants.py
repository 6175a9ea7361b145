"""The paper's comparisons (Tables S1/S3/S5; docs/design.md §10): variants, training, tables.

Variants, each made by the same stage-one and stage-two trainers with one switch:

- ``FITE``: stage one with the diffused skinning field, stage two on its template.
- ``FITE-NS``: the nearest-body-point field
  (:class:`~fite_core.skinning.nearest.NearestPointField`) in stage one and for the
  template's weights.
- ``FITE-LS``: stage one with a skinning network learned jointly, as SNARF
  (:mod:`fite_core.skinning.learned`, :mod:`fite_core.template.train_ls`); the template's
  weights come from that network.
- ``POP+PPE``: stage two on the minimal body as the template
  (:func:`fite_core.template.package.template_from_body`): FITE minus the learned template.
- ``LBS``: FITE's template posed by linear blend skinning alone (no stage two).

A report folder holds ``runs/<subject>/<variant-dir>/`` (``template_run/``, ``template.npz``,
``avatar_run/``; LBS reuses FITE's template), ``fields/`` (diffused fields, one per body and
resolution), ``results.md``, ``results.json`` and ``plots/``. Runs found there are reused
(resumed when unfinished).

Metrics per test frame: :func:`fite_core.eval.metrics.point_metrics` of the model's points and
normals against the frame's ``scan_pc``/``scan_n`` (distances over the scan's bounding-box
diagonal), and ``uniformity_cv`` of the model's points; averaged per (variant, outfit, split
kind).
The test split holds interpolation and extrapolation frames: ``splits.toml`` of the subject
(written by the synthetic generator) says which.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.avatar.config import PROFILES, stage_one_profile
from fite_core.data.splits import SPLIT_KINDS, frame_kinds
from fite_core.errors import FiteError
from fite_core.eval.report import write_report
from fite_core.fileio import check_field_types, check_fields, read_toml, save_config
from fite_core.runs import RunFolder

VARIANTS: tuple[str, ...] = ("POP+PPE", "FITE-LS", "FITE-NS", "FITE", "LBS")
"""Table S5's rows (POP with UV encoding is not reproduced) plus the LBS baseline."""

VARIANT_DIRS: dict[str, str] = {"POP+PPE": "pop_ppe", "FITE-LS": "fite_ls",
                                "FITE-NS": "fite_ns", "FITE": "fite", "LBS": "lbs"}

D_CHAM_SCALE = 1e5

PROTOCOLS: tuple[str, ...] = ("point", "paper")
"""Error protocols of ``fite eval --protocol``."""




@dataclasses.dataclass
class EvalConfig:
    """How ``fite eval`` trains and evaluates (saved as ``REPORT_DIR/eval.toml``).

    ``profile`` picks every trainer's profile (``tiny``, ``draft``, ``cpu``, ``paper``;
    ``draft`` trains stage one and the learned skinning as ``cpu``); ``split`` the
    subjects' folder evaluated (``test`` holds interpolation and extrapolation frames);
    ``max_frames`` caps the frames per (outfit, split kind), 0 = all; ``field_resolution``
    0 = the stage-one profile's ``field_resolution``. ``seeds``: every variant is trained
    with seeds ``seed .. seed + seeds - 1`` (both stages) and each cell is the mean over them,
    with its standard deviation beside it. ``protocols``: ``point`` (the model's points
    against the scan's, always) and ``paper`` (both first made screened Poisson surfaces:
    :func:`fite_core.eval.metrics.paper_metrics`).
    """

    profile: str = "cpu"
    split: str = "test"
    variants: tuple = VARIANTS
    max_frames: int = 0
    field_resolution: int = 0
    seed: int = 0
    seeds: int = 1
    protocols: tuple = ("point",)

    def __post_init__(self) -> None:
        check_field_types(self)
        self.protocols = tuple(dict.fromkeys(("point", *self.protocols)))
        unknown = sorted(set(self.protocols) - set(PROTOCOLS))
        check_fields("bad eval config value", [
            ("profile", self.profile in PROFILES, f"one of {list(PROFILES)}", self.profile),
            ("split", self.split in ("test", "train"), "test or train", self.split),
            ("protocols", not unknown, f"some of {list(PROTOCOLS)}", unknown),
            ("max_frames", self.max_frames >= 0, ">= 0", self.max_frames),
            ("field_resolution", self.field_resolution >= 0, ">= 0", self.field_resolution),
            ("seed", self.seed >= 0, ">= 0", self.seed),
            ("seeds", self.seeds >= 1, "at least one seed", self.seeds),
        ])

    def seed_list(self) -> list[int]:
        return [int(self.seed) + i for i in range(int(self.seeds))]



def parse_variants(text: str | Sequence[str]) -> list[str]:
    """``"all"`` or a comma list of variant names (case-insensitive; directory names such as
    ``fite_ns`` work too) -> names in :data:`VARIANTS` order."""
    items = [t.strip() for t in (text.split(",") if isinstance(text, str) else text)]
    items = [t for t in items if t]
    if not items or any(t.lower() == "all" for t in items):
        return list(VARIANTS)
    lookup = {v.lower(): v for v in VARIANTS}
    lookup.update({d: v for v, d in VARIANT_DIRS.items()})
    chosen = set()
    for t in items:
        key = t.lower()
        if key not in lookup:
            raise FiteError("unknown variant", field="--variants",
                            expected=f"'all' or some of {list(VARIANTS)}", found=repr(t))
        chosen.add(lookup[key])
    return [v for v in VARIANTS if v in chosen]



# ----------------------------------------------------------------------------- runs


@dataclasses.dataclass
class VariantRun:
    """Where a variant's artefacts for one subject live.

    ``root``: ``runs/<subject>/[seed<k>/]<variant-dir>``; ``template``: the clothed template
    ``.npz`` (LBS: FITE's); ``template_run``: stage one's run (None for POP+PPE);
    ``avatar_run``: stage two's run (None for LBS).
    """

    variant: str
    subject: str
    root: Path
    template: Path
    template_run: Path | None
    avatar_run: Path | None



def variant_run(report_dir: str | Path, subject_name: str, variant: str, seed: int = 0
                ) -> VariantRun:
    """The paths of ``variant`` for ``subject_name`` in a report folder: seed 0 under
    ``runs/<subject>/``, another seed under ``runs/<subject>/seed<k>/``."""
    if variant not in VARIANT_DIRS:
        raise FiteError("unknown variant", field="variant", expected=str(list(VARIANTS)),
                        found=repr(variant))
    base = Path(report_dir) / "runs" / subject_name
    if seed:
        base = base / f"seed{seed}"
    root = base / VARIANT_DIRS[variant]
    if variant == "LBS":
        fite = base / VARIANT_DIRS["FITE"]
        return VariantRun(variant, subject_name, root, fite / "template.npz",
                          fite / "template_run", None)
    return VariantRun(variant, subject_name, root, root / "template.npz",
                      None if variant == "POP+PPE" else root / "template_run",
                      root / "avatar_run")



def run_finished(run_dir: Path | None) -> bool:
    """A run folder with a checkpoint whose log ends with ``done`` at its total."""
    return run_dir is not None and RunFolder(run_dir).finished()



def diffused_field_path(report_dir: str | Path, body: Any, resolution: int,
                        progress: bool = True) -> Path:
    """``REPORT_DIR/fields/<body>-<R>.npz``, built on first use (shared by the subjects of a
    body)."""
    from fite_core.skinning.diffused import DiffusedFieldConfig, build_diffused_field

    path = Path(report_dir) / "fields" / f"{body.fingerprint()}-{resolution}.npz"
    if not path.exists():
        coarsest = min(16, max(4, resolution // 2))
        field = build_diffused_field(body, DiffusedFieldConfig(resolution=resolution,
                                                               coarsest=coarsest),
                                     progress=progress)
        field.save(path)
    return path



def _template_config(profile: str, seed: int = 0) -> Any:
    from fite_core.template.train import profile_config

    return profile_config(stage_one_profile(profile), seed=seed)



def _avatar_config(profile: str, seed: int = 0) -> Any:
    from fite_core.avatar.config import profile_config

    return profile_config(profile, seed=seed)



def prepare_template(subject_dir: str | Path, variant: str, report_dir: str | Path,
                     config: EvalConfig, progress: bool = True, seed: int | None = None
                     ) -> Path:
    """Train stage one of ``variant`` with ``seed`` (default ``config.seed``; or build
    POP+PPE's body template) unless done, and extract its template. Returns the template
    path."""
    from fite_core.data.subject import open_subject
    from fite_core.template.extract import extract_run

    seed = config.seed if seed is None else int(seed)
    subject = open_subject(subject_dir)
    vr = variant_run(report_dir, subject.info.name, variant, seed)
    if variant == "LBS":
        return prepare_template(subject_dir, "FITE", report_dir, config, progress, seed)
    if vr.template.exists():
        return vr.template
    body = subject.load_body()
    vr.root.mkdir(parents=True, exist_ok=True)
    tcfg = _template_config(config.profile, seed)
    if variant == "POP+PPE":
        from fite_core.template.package import template_from_body

        tpl = template_from_body(body, tcfg.extract.n_points, seed=seed)
        tpl.meta.update({"variant": variant})
        tpl.save(vr.template)
        return vr.template
    assert vr.template_run is not None
    if variant == "FITE-LS":
        from fite_core.skinning.learned import load_learned_field, ls_profile_config
        from fite_core.template.train_ls import train_template_ls

        if not run_finished(vr.template_run):
            train_template_ls(subject.root, vr.template_run, tcfg,
                              ls_profile_config(stage_one_profile(config.profile)),
                              progress=progress)
        field: Any = load_learned_field(vr.template_run, body=body)
    else:
        from fite_core.template.train import train_template

        if variant == "FITE-NS":
            from fite_core.skinning.nearest import NearestPointField

            field = NearestPointField(body)
            if not run_finished(vr.template_run):
                train_template(subject.root, vr.template_run, tcfg, field=field,
                               progress=progress)
        else:
            from fite_core.skinning.diffused import SkinningField

            res = config.field_resolution or tcfg.field_resolution
            fpath = diffused_field_path(report_dir, body, res, progress)
            if not run_finished(vr.template_run):
                train_template(subject.root, vr.template_run, tcfg, field_path=fpath,
                               progress=progress)
            field = SkinningField.load(fpath, body=body)
    tpl, _ = extract_run(vr.template_run, vr.template, field=field)
    return vr.template



def prepare_avatar(subject_dir: str | Path, variant: str, report_dir: str | Path,
                   config: EvalConfig, progress: bool = True, seed: int | None = None
                   ) -> Path | None:
    """Train stage two of ``variant`` with ``seed`` (default ``config.seed``) on its template
    unless done (None for LBS)."""
    from fite_core.avatar.train import train_avatar
    from fite_core.data.subject import open_subject

    seed = config.seed if seed is None else int(seed)
    template = prepare_template(subject_dir, variant, report_dir, config, progress, seed)
    if variant == "LBS":
        return None
    subject = open_subject(subject_dir)
    vr = variant_run(report_dir, subject.info.name, variant, seed)
    assert vr.avatar_run is not None
    if not run_finished(vr.avatar_run):
        train_avatar([subject.root], [template], vr.avatar_run,
                     _avatar_config(config.profile, seed), progress=progress)
    return vr.avatar_run



# ----------------------------------------------------------------------------- evaluation


def lbs_pose_points(template: Any, index: np.ndarray, poses: np.ndarray, transl: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The template's points ``index [N]`` posed by LBS with their own weights.

    ``poses [T, 72]``, ``transl [T, 3]`` -> ``(points [T, N, 3], normals [T, N, 3])``.
    """
    from fite_core.body.lbs import pose_points, relative_transforms

    def rows(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a, np.float32)[index])

    t = relative_transforms(torch.as_tensor(poses, dtype=torch.float32),
                            torch.as_tensor(np.asarray(template.canonical_pose, np.float32)),
                            torch.as_tensor(np.asarray(template.body_joints, np.float32)),
                            np.asarray(template.parents))
    out, n = pose_points(rows(template.points), rows(template.point_weights), t,
                         torch.as_tensor(transl, dtype=torch.float32), rows(template.normals))
    assert n is not None
    return out.numpy(), n.numpy()



class VariantModel:
    """Something that poses a subject for evaluation: ``pose(pose [72], transl [3]) ->
    (points [N, 3], normals [N, 3])``. Built by :func:`load_variant_model`."""

    def __init__(self, variant: str, avatar: Any = None, template: Any = None,
                 index: np.ndarray | None = None) -> None:
        self.variant = variant
        self.avatar = avatar
        self.template = template
        self.index = index

    def pose(self, pose: np.ndarray, transl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(pose, np.float32).reshape(1, 72)
        t = np.asarray(transl, np.float32).reshape(1, 3)
        if self.avatar is not None:
            pts, nrm = self.avatar.pose(p, t)
        else:
            pts, nrm = lbs_pose_points(self.template, self.index, p, t)
        return pts[0], nrm[0]



def load_variant_model(report_dir: str | Path, subject_name: str, variant: str,
                       config: EvalConfig, seed: int | None = None) -> VariantModel:
    """The trained model of ``variant`` and ``seed`` (LBS: FITE's template with as many points
    as FITE's avatar uses, so point density is the same)."""
    from fite_core.avatar.features import model_point_index
    from fite_core.avatar.model import Avatar
    from fite_core.template.package import ClothedTemplate

    seed = config.seed if seed is None else int(seed)
    vr = variant_run(report_dir, subject_name, variant, seed)
    if variant != "LBS":
        assert vr.avatar_run is not None
        return VariantModel(variant, avatar=Avatar.load(vr.avatar_run))
    tpl = ClothedTemplate.load(vr.template)
    acfg = _avatar_config(config.profile, seed)
    fite_avatar = variant_run(report_dir, subject_name, "FITE", seed).avatar_run
    if fite_avatar is not None and (fite_avatar / "config.toml").exists():
        from fite_core.avatar.train import config_from_run

        acfg = config_from_run(fite_avatar)
    return VariantModel(variant, template=tpl,
                        index=model_point_index(tpl, acfg.num_points, acfg.seed))



def evaluate_model(model: VariantModel, subject: Any, kinds: dict[str, str],
                   max_frames: int = 0, progress: bool = True, split: str = "test",
                   paper: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
                   ) -> list[dict[str, Any]]:
    """Per-frame metrics of one model on a subject's frames of ``split``.

    Returns one dict per frame: ``frame``, ``split`` (kind), ``d_cham`` (x 1e5), ``s_cos``,
    ``uniformity_cv``; with ``paper`` (a cache ``{frame: scan's Poisson samples}``, filled
    here) also ``d_cham_paper`` (x 1e5) and ``s_cos_paper``. ``max_frames`` (per kind,
    evenly spaced) 0 = all.
    """
    from fite_core.eval.metrics import paper_metrics, point_metrics, poisson_samples, uniformity_cv
    from fite_core.progress import progress as bar

    paths = subject.frame_paths(split)
    chosen: list[Path] = []
    for kind in sorted(set(kinds.values())):
        ps = [p for p in paths if kinds.get(p.stem) == kind]
        if max_frames and len(ps) > max_frames:
            keep = np.linspace(0, len(ps) - 1, max_frames).round().astype(int)
            ps = [ps[i] for i in sorted(set(keep.tolist()))]
        chosen.extend(ps)
    out = []
    for p in bar(sorted(chosen), f"eval {model.variant} {subject.info.name}",
                 quiet=not progress):
        frame = subject.load_frame(p)
        pts, nrm = model.pose(frame.pose, frame.transl)
        m = point_metrics(pts, nrm, frame.scan_pc, frame.scan_n)
        row = {"frame": p.stem, "split": kinds[p.stem], "d_cham": m["d_cham"] * D_CHAM_SCALE,
               "s_cos": m["s_cos"], "uniformity_cv": uniformity_cv(pts)}
        if paper is not None:
            if p.stem not in paper:
                paper[p.stem] = poisson_samples(frame.scan_pc, frame.scan_n)
            pm = paper_metrics(pts, nrm, frame.scan_pc, frame.scan_n, gt_samples=paper[p.stem])
            row.update(d_cham_paper=pm["d_cham"] * D_CHAM_SCALE, s_cos_paper=pm["s_cos"])
        out.append(row)
    return out



MEAN_KEYS: tuple[str, ...] = ("d_cham", "s_cos", "uniformity_cv", "d_cham_paper",
                               "s_cos_paper")
"""Per-frame metrics averaged into a row (the ``_paper`` ones when measured)."""


def aggregate_rows(variant: str, outfit: str,
                   per_seed: dict[int, Iterable[dict[str, Any]]] | Iterable[dict[str, Any]]
                   ) -> list[dict[str, Any]]:
    """Rows per split kind: ``{variant, outfit, split, d_cham, s_cos, uniformity_cv,
    frames}`` (``d_cham`` already x 1e5 in the frame dicts), plus ``d_cham_paper`` and
    ``s_cos_paper`` when measured. Given ``{seed: frames}``, each value is the mean over the
    seeds of the per-seed frame means, with ``<key>_std`` (the standard deviation over the
    seeds, ddof 1; 0 for one seed) and ``seeds`` beside it."""
    if not isinstance(per_seed, dict):
        per_seed = {0: per_seed}
    means: dict[str, dict[int, dict[str, float]]] = {}
    frames: dict[str, int] = {}
    for seed, rows_in in per_seed.items():
        by_kind: dict[str, list[dict[str, Any]]] = {}
        for r in rows_in:
            by_kind.setdefault(r["split"], []).append(r)
        for kind, rs in by_kind.items():
            means.setdefault(kind, {})[seed] = {
                k: float(np.mean([r[k] for r in rs])) for k in MEAN_KEYS if k in rs[0]}
            frames[kind] = len(rs)
    rows = []
    for kind in sorted(means, key=lambda k: (SPLIT_KINDS + (k,)).index(k)):
        seeds = sorted(means[kind])
        row: dict[str, Any] = {"variant": variant, "outfit": outfit, "split": kind}
        for key in MEAN_KEYS:
            vals = [means[kind][s][key] for s in seeds if key in means[kind][s]]
            if not vals:
                continue
            row[key] = float(np.mean(vals))
            row[f"{key}_std"] = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
        row["frames"] = frames[kind]
        row["seeds"] = seeds
        rows.append(row)
    return rows



# ----------------------------------------------------------------------------- driver


def outfit_labels(subjects: Sequence[Any]) -> list[str]:
    """Column labels: each subject's outfit, or its name when outfits repeat or are empty."""
    outs = [s.info.outfit or s.info.name for s in subjects]
    if len(set(outs)) != len(outs):
        outs = [s.info.name for s in subjects]
    return outs



def check_report_config(out_dir: Path, config: EvalConfig) -> None:
    """Refuse to reuse a report folder whose runs were trained with other settings (its
    ``eval.toml`` names another profile, field resolution or seed)."""
    path = out_dir / "eval.toml"
    if not path.exists():
        return
    old = read_toml(path)
    for key in ("profile", "field_resolution", "seed"):
        if key in old and old[key] != getattr(config, key):
            raise FiteError("the report folder holds runs made with other settings (use "
                            "another --out)", path=path, field=key, expected=repr(old[key]),
                            found=repr(getattr(config, key)))



def run_evaluation(subject_dirs: Sequence[str | Path], out_dir: str | Path, config: EvalConfig,
                   command: str = "", progress: bool = True) -> dict[str, Any]:
    """Train what is missing, evaluate every (subject, variant) and write the report.

    Returns ``{"rows", "paths", "timings", "splits"}``.
    """
    from fite_core.data.subject import open_subject
    from fite_core.progress import progress as bar

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    subjects = [open_subject(d) for d in subject_dirs]
    names = [s.info.name for s in subjects]
    if len(set(names)) != len(names):
        raise FiteError("two subjects share a name", field="--subjects",
                        expected="distinct subject.toml names", found=str(names))
    variants = list(config.variants)
    check_report_config(out, config)
    save_config(config, out / "eval.toml")
    labels = outfit_labels(subjects)
    timings: dict[str, float] = {}
    split_sources: dict[str, str] = {}
    seeds = config.seed_list()

    def key(subj: Any, variant: str, seed: int) -> str:
        return f"{subj.info.name}/{variant}" + (f"/seed{seed}" if seed else "")

    jobs = [(s, v, k) for k in seeds for s in subjects for v in variants]
    for subj, variant, seed in bar(jobs, "eval: training", quiet=not progress):
        t0 = time.perf_counter()
        prepare_avatar(subj.root, variant, out, config, progress, seed)
        timings[key(subj, variant, seed) + "/train_s"] = round(time.perf_counter() - t0, 2)
    rows: list[dict[str, Any]] = []
    per_frame: dict[str, list[dict[str, Any]]] = {}
    for subj, label in zip(subjects, labels, strict=True):
        kinds, source = frame_kinds(subj, config.split)
        split_sources[subj.info.name] = source
        if not kinds:
            raise FiteError("no frames to evaluate", path=subj.root / config.split,
                            expected="*.npz frames", found="none")
        scan_samples: dict[str, Any] | None = {} if "paper" in config.protocols else None
        for variant in variants:
            by_seed = {}
            for seed in seeds:
                t0 = time.perf_counter()
                model = load_variant_model(out, subj.info.name, variant, config, seed)
                frames = evaluate_model(model, subj, kinds, config.max_frames, progress,
                                        config.split, scan_samples)
                timings[key(subj, variant, seed) + "/eval_s"] = round(
                    time.perf_counter() - t0, 2)
                per_frame[key(subj, variant, seed)] = frames
                by_seed[seed] = frames
            rows.extend(aggregate_rows(variant, label, by_seed))
    curves: dict[str, dict[str, Path]] = {"Stage one (implicit template)": {},
                                          "Stage two (point avatar)": {}}
    for subj, label in zip(subjects, labels, strict=True):
        for variant in variants:
            if variant == "LBS":
                continue
            vr = variant_run(out, subj.info.name, variant)
            if vr.template_run is not None:
                curves["Stage one (implicit template)"][f"{label} {variant}"] = \
                    vr.template_run / "log.jsonl"
            if vr.avatar_run is not None:
                curves["Stage two (point avatar)"][f"{label} {variant}"] = \
                    vr.avatar_run / "log.jsonl"
    notes = [f"profile `{config.profile}`, split `{config.split}`; frames per cell in "
             "results.json"]
    if len(seeds) > 1:
        notes.append(f"every cell: the mean ± standard deviation over {len(seeds)} training "
                     f"seeds ({', '.join(map(str, seeds))}) of both stages; call a difference "
                     "only where it exceeds the spread")
    if "paper" in config.protocols:
        from fite_core.eval.metrics import PAPER_POISSON_DEPTH, PAPER_SAMPLES

        notes.append(f"paper protocol: prediction and scan each turned into a screened "
                     f"Poisson surface (depth {PAPER_POISSON_DEPTH}, pymeshlab), "
                     f"{PAPER_SAMPLES} samples on each, then the same d_cham and S_cos")
    notes += [f"{n}: split kinds from {src}" for n, src in split_sources.items()]
    if "FITE-LS" in variants:
        from fite_core.skinning.learned import ls_profile_config

        ls = ls_profile_config(stage_one_profile(config.profile))
        tcfg = _template_config(config.profile)
        notes.append(f"FITE-LS: stage one for {ls.steps or tcfg.steps} steps of "
                     f"{ls.points_per_frame or tcfg.points_per_frame} points per frame, "
                     "re-searching correspondences under the learned field every step; "
                     f"FITE and FITE-NS: {tcfg.steps} steps of {tcfg.points_per_frame} points "
                     "with correspondences searched once (training times: each run's log.jsonl)")
    if "LBS" in variants:
        notes.append("LBS: FITE's template points (as many as FITE's avatar uses) posed by "
                     "their skinning weights, no stage two")
    extra = {"profile": config.profile, "split_sources": split_sources, "timings": timings,
             "notes": notes, "per_frame": per_frame}
    paths = write_report(out, rows, command, curves, extra, order=VARIANTS)
    return {"rows": rows, "paths": paths, "timings": timings, "splits": split_sources}
