"""Leave one outfit out: how well ``fite scan avatar`` animates a person from 1, 3 or 10 scans.

The prior is trained without the held-out outfit (``fite prior train --exclude skirt --out
PRIOR``), on other body shapes. From the held-out subject (a synthetic subject of its own
shape, ``runs/prior/skirt``) this script takes K training frames (evenly spaced over the
training list, the first frame for K = 1) and, for each K:

1. writes each frame's scan as a user would have it: the outer surface of the simulated body
   and garment (the body hidden under the cloth dropped), a PLY in metres, Y up;
2. fits the body to them with ``fite scan fit`` (pose per scan, one shape);
3. makes the avatar with ``fite scan avatar FIT --prior PRIOR`` (and, for K = 1, again with
   ``--init random``: the ablation, on the same stage-one template; with ``--seeds N`` both
   K = 1 avatars again at seeds 1..N-1 on that same template, so the spread of the feature
   fit alone is measured beside the difference between the two initialisations; with
   ``--stage-one-seeds N`` the pair again at seeds 1..N-1 of the whole path, each on its own
   stage one trained at that seed, so the spread of stage one is measured too; with
   ``--true-body`` the pair again on the subject's own body and pose under the same scan,
   :func:`write_true_fit`, so the body fit's share of the error is measured);

then scores every avatar on the subject's test frames, interpolation and extrapolation
(ground-truth poses and translations retargeted to the avatar's own fitted body as ``fite
animate`` drives it: its pelvis on the subject's pelvis path,
:func:`fite_core.eval.avatar.frames_for_avatar`), against the LBS-posed
template of the same run and against a stage-two model trained from scratch on all the
subject's training frames with its own stage-one template (the upper reference,
``fite avatar train``), and beside the floor of a model of as many points (as many points
evenly spaced on each test scan's own surface, :func:`score_floor`). d_cham x1e5 and S_cos
as in ``docs/design.md`` §9.

Every step is a command whose output is reused when present, so the script resumes. Results:
``WORK/scan_avatar.json``; ``--write-results`` puts the table into ``docs/results.md``
between its scan-avatar markers.

Usage::

    python tools/scan_avatar_eval.py --subject runs/prior/skirt --template
        runs/prior/skirt.template.npz --prior runs/prior_no_skirt --work runs/scan_eval
        [--scans 1,3,10] [--seeds 1] [--stage-one-seeds 1] [--true-body]
        [--fit-config FIT_TOML] [--stage fit|avatars|reference|score|all] [--write-results]

``--fit-config`` is passed to ``fite scan fit --config`` (an older fitter's schedule, say; use
its own ``--work`` folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fite_core.data.occupancy import outer_faces  # noqa: E402
from fite_core.data.splits import frame_kinds  # noqa: E402
from fite_core.data.subject import (  # noqa: E402
    SubjectInfo,
    open_subject,
    read_frame,
    read_subject_info,
    write_frame,
    write_subject_info,
)
from fite_core.fileio import load_npz, write_text_atomic  # noqa: E402
from fite_core.geometry.mesh import drop_unused_vertices  # noqa: E402
from fite_core.geometry.ply import write_ply  # noqa: E402

FITE = [sys.executable, "-m", "fite_core.cli"]
BEGIN, END = "<!-- scan-avatar:begin -->", "<!-- scan-avatar:end -->"


def run(cmd: list[str], log: Path) -> float:
    """Run a ``fite`` command (output to ``log``); returns its seconds."""
    print("+ fite " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    with open(log, "w", encoding="utf-8") as fh:
        rc = subprocess.call(FITE + cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    if rc:
        sys.exit(f"failed ({rc}): see {log}")
    return time.perf_counter() - t0


def pick_frames(subject: Path, k: int) -> list[Path]:
    paths = open_subject(subject).frame_paths("train")
    idx = [0] if k == 1 else np.linspace(0, len(paths) - 1, k).round().astype(int).tolist()
    return [paths[i] for i in idx]


def write_scans(subject: Path, k: int, folder: Path) -> list[Path]:
    """The K scans as PLY files (outer surface, metres, Y up)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for path in pick_frames(subject, k):
        frame = load_npz(path)
        v, f = frame["scan_v"].astype(np.float64), frame["scan_f"].astype(np.int64)
        v, f = drop_unused_vertices(v, f[outer_faces(v, f)])
        ply = folder / f"{path.stem}.ply"
        if not ply.exists():
            write_ply(ply, v.astype(np.float32), f)
        out.append(ply)
    return out


def timed(work: Path, key: str, cmd: list[str]) -> None:
    """Run ``cmd`` (log ``work/KEY.log``) unless ``work/times.json`` has ``key``; record its
    seconds there."""
    path = work / "times.json"
    times = json.loads(path.read_text()) if path.exists() else {}
    if key in times:
        return
    seconds = run(cmd, work / f"{key}.log")
    times = json.loads(path.read_text()) if path.exists() else {}  # another stage's, since
    times[key] = round(seconds, 1)
    write_text_atomic(path, json.dumps(times, indent=1))


def write_true_fit(subject: Path, fit: Path, out: Path) -> None:
    """``out``: the fit folder ``fit`` with the subject's own body under the same scans: its
    true shape in ``subject.toml`` and each frame's true pose and translation (the frame of
    ``subject``'s training split of the same name). The scan points are the fit's."""
    if out.exists():
        return
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(fit, tmp)
    true, info = read_subject_info(subject), read_subject_info(tmp)
    write_subject_info(tmp, SubjectInfo(**{**dataclasses.asdict(info), "shape": true.shape,
                                           "scale": true.scale,
                                           "notes": f"{info.notes}; true body of {subject}"}))
    for path in sorted((tmp / "train").glob("*.npz")):
        own = read_frame(subject / "train" / path.name)
        write_frame(path, dataclasses.replace(read_frame(path), pose=own.pose,
                                              transl=own.transl))
    tmp.rename(out)


def stage_fit(args: argparse.Namespace) -> None:
    config = ["--config", str(args.fit_config)] if args.fit_config else []
    for k in args.scans:
        scans = write_scans(args.subject, k, args.work / f"scans_{k}")
        out = args.work / f"fit_{k}"
        timed(args.work, f"fit_{k}", ["scan", "fit", *map(str, scans), "--unit", "m", "--up",
                                      "y", "--out", str(out), "--json", "--quiet", *config])
    if args.true_body and 1 in args.scans:
        write_true_fit(args.subject, args.work / "fit_1", args.work / "true_1")


@dataclasses.dataclass(frozen=True)
class AvatarRun:
    """One scan avatar of the evaluation: its folder ``name`` under the work folder, from
    ``scans`` scans, features from ``init``, fit at ``seed``; ``stage_one`` is the seed of its
    stage one, whose template it shares with the run ``template_of`` (itself where empty);
    ``body`` is ``fitted`` (the fit folder ``fit_K``) or ``true`` (``true_1``)."""

    name: str
    scans: int
    init: str
    seed: int
    stage_one: int = 0
    template_of: str = ""
    body: str = "fitted"

    @property
    def fit(self) -> str:
        return f"fit_{self.scans}" if self.body == "fitted" else f"true_{self.scans}"


def avatar_runs(args: argparse.Namespace) -> list[AvatarRun]:
    """Every scan avatar: the prior one for every K; for K = 1 also the random ablation on
    the same template, both initialisations at the further ``--seeds`` on that template, and
    both again on the templates of the further ``--stage-one-seeds`` (each seed of the whole
    path: stage one and the feature fit); with ``--true-body`` both on the true body."""
    out = [AvatarRun(f"scans_{k}_prior", k, "prior", 0) for k in args.scans]
    if 1 in args.scans:
        first = "scans_1_prior"
        extra = [AvatarRun("scans_1_random", 1, "random", 0, 0, first)]
        for seed in range(1, args.seeds):
            extra += [AvatarRun(f"scans_1_{init}_seed{seed}", 1, init, seed, 0, first)
                      for init in ("prior", "random")]
        for seed in range(1, args.stage_one_seeds):
            own = f"scans_1_prior_s{seed}"
            extra += [AvatarRun(own, 1, "prior", seed, seed),
                      AvatarRun(f"scans_1_random_s{seed}", 1, "random", seed, seed, own)]
        if args.true_body:
            own = "scans_1_true_prior"
            extra += [AvatarRun(own, 1, "prior", 0, body="true"),
                      AvatarRun("scans_1_true_random", 1, "random", 0, 0, own, body="true")]
        out[1:1] = extra
    return out


def share_template(src: Path, dst: Path) -> None:
    """The random-initialisation ablation and the further seeds reuse the seed-0 prior run's
    stage one (the same scans and profile): its template and stage-one folder, and their
    seconds. Only the feature initialisation and the feature fit's batches differ."""
    if not (src / "template.npz").exists() or (dst / "template.npz").exists():
        return
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src / "stage_one", dst / "stage_one")
    for name in ("template.npz", "template.toml"):
        shutil.copy2(src / name, dst / name)
    stages = json.loads((src / "stages.json").read_text())
    kept = {k: v for k, v in stages.items() if k in ("stage_one", "extract")}
    (dst / "stages.json").write_text(json.dumps(kept, indent=1) + "\n")


def stage_avatars(args: argparse.Namespace) -> None:
    for r in avatar_runs(args):
        out = args.work / r.name
        if r.template_of:
            share_template(args.work / r.template_of, out)
        timed(args.work, r.name, ["scan", "avatar", str(args.work / r.fit),
                                  "--prior", str(args.prior), "--out", str(out), "--init",
                                  r.init, "--profile", args.profile, "--seed", str(r.seed),
                                  "--json", "--quiet"])


def stage_reference(args: argparse.Namespace) -> None:
    out = args.work / "from_scratch"
    timed(args.work, "from_scratch", ["avatar", "train", "--subjects", str(args.subject),
                                      "--template", str(args.template), "--profile",
                                      args.profile, "--precision", "auto", "--out", str(out),
                                      "--quiet", "--json"])


def score_test_frames(subject: Path, predict: Callable[[Any], dict[str, tuple]]) -> dict:
    """Point metrics per kind of test frame: ``predict(frame)`` gives ``{key: (points [N,3],
    normals [N,3])}``; returns ``{kind: {key: {"d_cham_x1e5", "s_cos", "frames"}}}``, the
    means over the kind's frames."""
    from fite_core.eval.metrics import point_metrics

    subj = open_subject(subject)
    kinds, _ = frame_kinds(subj, "test")
    rows: dict[str, dict[str, list]] = {}
    for path in subj.frame_paths("test"):
        f = subj.load_frame(path)
        for key, (p, n) in predict(f).items():
            m = point_metrics(p, n, f.scan_pc, f.scan_n)
            rows.setdefault(kinds[path.stem], {}).setdefault(key, []).append(m)
    return {kind: {key: {"d_cham_x1e5": float(np.mean([m["d_cham"] for m in ms]) * 1e5),
                         "s_cos": float(np.mean([m["s_cos"] for m in ms])),
                         "frames": len(ms)} for key, ms in by.items()}
            for kind, by in rows.items()}


def score_run(run_dir: Path, subject: Path) -> dict:
    """Point metrics per kind of test frame for FITE and the run's LBS-posed template."""
    import torch

    from fite_core.avatar.model import Avatar
    from fite_core.eval.avatar import frames_for_avatar, subject_pelvis

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    av = Avatar.load(run_dir)
    pelvis = subject_pelvis(subject)

    def predict(f: Any) -> dict[str, tuple]:
        pose, transl = frames_for_avatar(av, f.pose[None], f.transl[None], pelvis)
        pts, nrm = av.pose(pose, transl)
        bp, bn = av.pose_template(pose, transl)
        return {"fite": (pts[0], nrm[0]), "lbs": (bp[0], bn[0])}

    return score_test_frames(subject, predict)


def score_floor(subject: Path, points: int) -> dict:
    """The sampling floor of a ``points``-point model: that many points evenly spaced
    (trimesh's Poisson-disk sampling, seed 0) on each test scan's own outer surface, scored
    against the scan's points like a model's (d_cham x1e5 and S_cos per kind of test frame).
    A model of that many points, however good, lands near it."""
    import trimesh

    def predict(f: Any) -> dict[str, tuple]:
        v, faces = np.asarray(f.scan_v), np.asarray(f.scan_f)
        mesh = trimesh.Trimesh(v, faces[outer_faces(v, faces)], process=False)
        pts, face = trimesh.sample.sample_surface_even(mesh, points, seed=0)
        return {"floor": (pts, mesh.face_normals[face])}

    return {kind: {**by["floor"], "points": points}
            for kind, by in score_test_frames(subject, predict).items()}


def stage_score(args: argparse.Namespace) -> dict:
    times = json.loads((args.work / "times.json").read_text())
    result: dict = {"subject": str(args.subject), "prior": str(args.prior),
                    "profile": args.profile, "runs": {}, "times_s": times}
    for r in avatar_runs(args):
        stages = json.loads((args.work / r.name / "stages.json").read_text())
        result["runs"][r.name] = {"scans": r.scans, "init": r.init, "seed": r.seed,
                                  "stage_one_seed": r.stage_one, "body": r.body,
                                  "scores": score_run(
                                      args.work / r.name, args.subject), "stages_s": stages,
                                  "fit_s": times.get(r.fit) if r.body == "fitted" else None,
                                  "avatar_s": times.get(r.name)}
    if (args.work / "from_scratch" / "checkpoint.pt").exists():
        result["runs"]["from_scratch"] = {"scans": len(open_subject(args.subject).frame_paths(
            "train")), "init": "trained", "scores": score_run(args.work / "from_scratch",
                                                              args.subject),
            "avatar_s": times.get("from_scratch")}
    first = args.work / avatar_runs(args)[0].name
    points = len(load_npz(first / "template.npz")["points"])
    result["floor"] = score_floor(args.subject, points)
    write_text_atomic(args.work / "scan_avatar.json", json.dumps(result, indent=1) + "\n")
    return result


def _pair(d_cham: float, s_cos: float) -> str:
    return f"{d_cham:.2f} / {s_cos:.3f}"


def _cell(scores: list[dict], kind: str, key: str = "fite") -> str:
    """``d_cham / S_cos`` of one kind of test frame for ``key`` (``fite`` or ``lbs``);
    ``mean ± std`` over several seeds."""
    d = [sc[kind][key]["d_cham_x1e5"] for sc in scores]
    c = [sc[kind][key]["s_cos"] for sc in scores]
    if len(scores) == 1:
        return _pair(d[0], c[0])
    return (f"{np.mean(d):.2f} ± {np.std(d, ddof=1):.2f} / "
            f"{np.mean(c):.3f} ± {np.std(c, ddof=1):.3f}")


KINDS = ("interpolation", "extrapolation")
LABELS = {"prior": "scan avatar, features from the prior",
          "random": "scan avatar, random features",
          "trained": "from scratch on every training frame (upper reference)"}
TRUE_BODY = "the subject's true body and poses under the scan"


def table(result: dict) -> str:
    """The markdown table of the runs on the seed-0 stage one: one row per (scans, init),
    feature-fit seeds pooled (the seconds are seed 0's), the true-body runs in rows of their
    own; then, where there are further stage-one seeds, :func:`stage_one_table`."""
    head = ("| | scans | seeds | " + " | ".join(f"{k} d_cham x1e5 / S_cos" for k in KINDS)
            + " | seconds: fit + stage one + features |\n|---|---:|---:|" + "---:|" * len(KINDS)
            + "---:|\n")
    first = next(iter(result["runs"].values()))["scores"]
    lbs = " | ".join(_cell([first], k, "lbs") for k in KINDS)
    lines = [f"| LBS-posed template of the one-scan avatar | 1 | | {lbs} | |"]
    if "floor" in result:
        floor = result["floor"]
        n = f"{next(iter(floor.values()))['points']:,}".replace(",", " ")
        cells = " | ".join(_pair(floor[k]["d_cham_x1e5"], floor[k]["s_cos"]) for k in KINDS)
        lines.append(f"| {n} points evenly on each test scan (the floor of a model of as many "
                     f"points) | | | {cells} | |")
    true = [r for r in result["runs"].values() if r.get("body") == "true"]
    if true:
        lbs = " | ".join(_cell([true[0]["scores"]], k, "lbs") for k in KINDS)
        lines.append(f"| LBS-posed template, {TRUE_BODY} | 1 | | {lbs} | |")
    groups: dict[tuple[int, str, str], list[dict]] = {}
    for r in result["runs"].values():
        if not r.get("stage_one_seed"):
            groups.setdefault((r["scans"], r["init"], r.get("body", "fitted")), []).append(r)
    for (scans, init, body), runs in groups.items():
        r = runs[0]
        label = LABELS[init] + (f", {TRUE_BODY}" if body == "true" else "")
        cells = " | ".join(_cell([x["scores"] for x in runs], k) for k in KINDS)
        if "stages_s" in r:  # the random ablation's stage one is the prior run's, counted
            secs = f"{(r.get('fit_s') or 0) + sum(r['stages_s'].values()):.0f}"
        else:
            secs = f"stage two {r.get('avatar_s') or 0:.0f}"
        lines.append(f"| {label} | {scans} | {len(runs)} | {cells} | {secs} |")
    out = head + "\n".join(lines) + "\n"
    if any(r.get("stage_one_seed") for r in result["runs"].values()):
        out += "\n" + stage_one_table(result)
    return out


def stage_one_table(result: dict) -> str:
    """The one-scan avatars over the seeds of the whole path (each its own stage one and
    feature fit at that seed): the LBS-posed template, both initialisations, and how far
    below its own template's d_cham each avatar lands (per seed, then mean ± std)."""
    by: dict[str, dict[int, dict]] = {}
    for r in result["runs"].values():
        if r["scans"] == 1 and r["init"] in ("prior", "random") and \
                r["seed"] == r.get("stage_one_seed", 0) and r.get("body", "fitted") == "fitted":
            by.setdefault(r["init"], {})[r.get("stage_one_seed", 0)] = r["scores"]
    seeds = sorted(by["prior"])
    head = ("| one scan, whole path | stage-one seeds | " + " | ".join(
        f"{k} d_cham x1e5 / S_cos | {k} d_cham below the template" for k in KINDS)
        + " |\n|---|---:|" + "---:|---:|" * len(KINDS) + "\n")

    def below(scores: list[dict], kind: str) -> str:
        pct = [100 * (1 - sc[kind]["fite"]["d_cham_x1e5"] / sc[kind]["lbs"]["d_cham_x1e5"])
               for sc in scores]
        return (f"{pct[0]:.0f} %" if len(pct) == 1 else
                f"{np.mean(pct):.0f} ± {np.std(pct, ddof=1):.0f} %")

    prior = [by["prior"][s] for s in seeds]
    lines = ["| LBS-posed template | " + f"{len(seeds)} | " + " | ".join(
        f"{_cell(prior, k, 'lbs')} | " for k in KINDS) + " |"]
    for init, runs in by.items():
        scores = [runs[s] for s in sorted(runs)]
        lines.append(f"| {LABELS[init]} | {len(scores)} | " + " | ".join(
            f"{_cell(scores, k)} | {below(scores, k)}" for k in KINDS) + " |")
    return head + "\n".join(lines) + "\n"


def write_results(text: str) -> None:
    path = REPO / "docs" / "results.md"
    doc = path.read_text("utf-8")
    if BEGIN in doc:
        a, b = doc.index(BEGIN), doc.index(END) + len(END)
        doc = doc[:a] + BEGIN + "\n" + text + END + doc[b:]
    else:
        doc += "\n" + BEGIN + "\n" + text + END + "\n"
    write_text_atomic(path, doc)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    p.add_argument("--subject", type=Path, required=True)
    p.add_argument("--template", type=Path, required=True,
                   help="the subject's own stage-one template (for the upper reference)")
    p.add_argument("--prior", type=Path, required=True)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--scans", default="1,3,10")
    p.add_argument("--seeds", type=int, default=1,
                   help="seeds of the one-scan prior / random pair (on one stage-one template)")
    p.add_argument("--stage-one-seeds", type=int, default=1,
                   help="seeds of the whole one-scan path (stage one and the feature fit), "
                        "each pair on its own stage-one template")
    p.add_argument("--true-body", action="store_true",
                   help="also the one-scan pair on the subject's true body and poses")
    p.add_argument("--fit-config", type=Path, default=None,
                   help="a ScanFitConfig TOML for `fite scan fit --config`")
    p.add_argument("--profile", default="draft",
                   help="stage two of the avatars and the reference; stage one: cpu")
    p.add_argument("--stage", default="all",
                   choices=("fit", "avatars", "reference", "score", "all"))
    p.add_argument("--write-results", action="store_true")
    args = p.parse_args()
    args.scans = [int(s) for s in args.scans.split(",")]
    for flag in ("seeds", "stage_one_seeds"):
        if getattr(args, flag) < 1:
            p.error(f"--{flag.replace('_', '-')} must be at least 1, got {getattr(args, flag)}")
    if args.true_body and 1 not in args.scans:
        p.error("--true-body makes the one-scan pair: --scans must include 1")
    args.work.mkdir(parents=True, exist_ok=True)
    if args.stage in ("fit", "all"):
        stage_fit(args)
    if args.stage in ("avatars", "all"):
        stage_avatars(args)
    if args.stage in ("reference", "all"):
        stage_reference(args)
    if args.stage in ("score", "all"):
        result = stage_score(args)
        text = table(result)
        print(text)
        if args.write_results:
            write_results(text)


if __name__ == "__main__":
    main()
