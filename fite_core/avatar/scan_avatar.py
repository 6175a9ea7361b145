"""From fitted scans to an animatable avatar with a pretrained prior (paper A.6).

``make_scan_avatar(subject, out, config)`` runs, into the folder ``out``, resuming whatever an
earlier call finished::

    out/scan_avatar.toml    ScanAvatarConfig (the prior resolved to a path)
    out/stages.json         seconds per stage, as each finishes
    out/stage_one/          stage one on the scans (a template run: the clothed template)
    out/template.npz        the extracted template (``points`` points)
    out/config.toml, checkpoint.pt, log.jsonl, templates/, mesh_mask.npz
                            a normal stage-two run (``fite animate``, ``fite avatar eval``
                            and the Blender loader take ``out`` as it is)

Stage two starts from the prior's networks, frozen. The new template's features start from
the prior's (kNN k=16 inverse distance from every prior subject's points, averaged over the
subjects: :func:`fite_core.avatar.features.features_from_subjects`), or at random with
``init = "random"`` (the ablation). Only the features are optimised for ``steps`` steps;
``finetune_steps`` more steps then train the networks as well.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.avatar.config import (
    PROFILES,
    AvatarConfig,
    load_avatar_config,
    profile_config,
    stage_one_profile,
)
from fite_core.avatar.features import features_from_subjects
from fite_core.avatar.mesh_mask import MESH_MASK_FILE
from fite_core.avatar.model import (
    CHECKPOINT_FORMAT,
    build_from_checkpoint,
    load_checkpoint,
    shipped_prior_dir,
)
from fite_core.avatar.train import finish_run, open_run, run_training
from fite_core.data.subject import load_subject_frames, open_subject
from fite_core.device import PRECISIONS, resolve_device
from fite_core.errors import FiteError
from fite_core.fileio import (
    check_field_types,
    check_fields,
    load_config,
    save_config,
    write_text_atomic,
)
from fite_core.runs import CHECKPOINT_FILE, CONFIG_FILE, RunFolder

CONFIG_NAME = "scan_avatar.toml"
STAGES_FILE = "stages.json"
STAGE_ONE_DIR = "stage_one"
TEMPLATE_FILE = "template.npz"
INIT_CHOICES: tuple[str, ...] = ("prior", "random")

SCHEDULE_KEYS: tuple[str, ...] = ("steps", "epochs", "lr_feat", "lr_net", "lr_decay",
                                  "normal_start", "scan_points", "batch_size",
                                  "checkpoint_every", "log_every")
"""Stage-two keys a scan avatar takes from its ``profile``; the architecture (posmap size,
U-Nets, decoder) is the prior's."""


@dataclasses.dataclass
class ScanAvatarConfig:
    """How ``fite scan avatar`` makes an avatar (saved as ``scan_avatar.toml``).

    ``prior``: ``default`` (the model shipped in ``fite_core/assets/prior``) or a stage-two
    run folder trained on other subjects. ``profile``: stage two's schedule (``draft``,
    ``cpu``, ``paper`` or ``tiny``; the architecture is the prior's) and stage one's profile
    (:func:`~fite_core.avatar.config.stage_one_profile`: ``cpu`` for ``draft``).
    ``points``: template points the avatar uses (0 = as many as the prior's subjects).
    ``steps``: feature-only steps (0 = the profile's). ``finetune_steps``: steps after those
    that also train the networks. ``init``: ``prior`` (paper A.6) or ``random``.
    ``precision``: stage two's (``fp32``, ``bf16``, ``auto``).
    """

    prior: str = "default"
    profile: str = "draft"
    points: int = 0
    steps: int = 0
    finetune_steps: int = 0
    init: str = "prior"
    precision: str = "auto"
    seed: int = 0

    def __post_init__(self) -> None:
        check_field_types(self)
        check_fields("bad scan-avatar config value", [
            ("init", self.init in INIT_CHOICES, f"one of {list(INIT_CHOICES)}", self.init),
            ("profile", self.profile in PROFILES, f"one of {list(PROFILES)}", self.profile),
            *((k, getattr(self, k) >= 0, ">= 0", getattr(self, k))
              for k in ("points", "steps", "finetune_steps")),
            ("precision", self.precision in PRECISIONS, f"one of {list(PRECISIONS)}",
             self.precision),
        ])


def resolve_prior(spec: str | Path) -> Path:
    """The prior's run folder: ``default`` is the shipped one."""
    path = shipped_prior_dir() if str(spec) == "default" else Path(spec)
    if not (path / CHECKPOINT_FILE).exists():
        hint = ("the shipped prior is missing from this installation; rebuild it with "
                "`fite prior train`" if str(spec) == "default" else
                "a stage-two run folder (config.toml, checkpoint.pt) trained on other subjects")
        raise FiteError("no prior model", path=path / CHECKPOINT_FILE, expected=hint)
    return path.resolve()


def check_scan_subject(subject_dir: str | Path) -> int:
    """Refuse a folder that is not a subject of fitted scans with surfaces (what
    ``fite scan fit`` writes); returns the number of training frames."""
    root = Path(subject_dir)
    subject = open_subject(root)
    paths = subject.frame_paths("train")
    if not paths:
        raise FiteError("no fitted scans in the subject folder (`fite scan fit SCANS --out "
                        "DIR` writes them)", path=root / "train",
                        expected="train/*.npz frames", found="none")
    frame = subject.load_frame(paths[0])
    if frame.scan_f.size == 0:
        raise FiteError("the scan has no surface: stage one needs a triangle mesh, not a "
                        "point cloud", path=paths[0], field="scan_f", expected="[F, 3] faces",
                        found="none")
    subject.load_body()
    return len(paths)


def scan_avatar_config(prior_config: AvatarConfig, cfg: ScanAvatarConfig) -> AvatarConfig:
    """The stage-two config of a scan avatar: the prior's architecture, the profile's
    schedule, every point of the new template, ``steps + finetune_steps`` steps."""
    schedule = dataclasses.asdict(profile_config(cfg.profile))
    over = {k: schedule[k] for k in SCHEDULE_KEYS}
    steps = int(cfg.steps or over["steps"] or 0)
    if steps <= 0:  # an epoch-based profile (paper): its epochs over one batch per step
        steps = int(over["epochs"])
    over.update(steps=steps + int(cfg.finetune_steps), epochs=0)
    return dataclasses.replace(prior_config, **over, profile=cfg.profile, num_points=0,
                               precision=cfg.precision, seed=cfg.seed)


class _Stages:
    """``stages.json``: the seconds each finished stage took (kept across resumes)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.times: dict[str, float] = json.loads(path.read_text("utf-8")) \
            if path.exists() else {}

    def run(self, name: str, fn: Callable[[], Any], report: Callable[[str], None]) -> None:
        report(name)
        t0 = time.perf_counter()
        fn()
        self.times[name] = round(self.times.get(name, 0.0) + time.perf_counter() - t0, 2)
        write_text_atomic(self.path, json.dumps(self.times, indent=1) + "\n")


def make_scan_avatar(subject_dir: str | Path, out: str | Path,
                     config: ScanAvatarConfig | None = None,
                     device: str | torch.device | None = None, progress: bool = True,
                     report: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Make (or finish) the scan avatar of ``subject_dir`` in ``out``.

    Returns ``{"run": out, "stages": {stage: seconds}, "total_s", "frames", "points",
    "init", "prior", "step"}``. ``report(stage)`` is called as each stage starts
    (``stage_one``, ``extract``, ``features``, ``finetune``, ``mesh_mask``).
    """
    from fite_core.template.config import profile_config as template_profile
    from fite_core.template.extract import extract_run
    from fite_core.template.train import train_template

    out = Path(out)
    config = config or ScanAvatarConfig()
    frames = check_scan_subject(subject_dir)
    prior = resolve_prior(config.prior)
    config = dataclasses.replace(config, prior=str(prior))
    out.mkdir(parents=True, exist_ok=True)
    saved = out / CONFIG_NAME
    if saved.exists():
        old = dataclasses.asdict(load_config(ScanAvatarConfig, saved))
        if old != dataclasses.asdict(config):
            diff = {k: (old[k], v) for k, v in dataclasses.asdict(config).items()
                    if old.get(k) != v}
            raise FiteError("the folder holds a scan avatar made with other settings (pick "
                            "another --out, or remove it)", path=saved,
                            field=", ".join(diff), expected=str({k: v[0] for k, v in
                                                                 diff.items()}),
                            found=str({k: v[1] for k, v in diff.items()}))
    save_config(config, saved)
    report = report or (lambda stage: None)
    stages = _Stages(out / STAGES_FILE)
    dev = resolve_device(device)
    prior_config = load_avatar_config(prior / CONFIG_FILE)
    prior_ck = load_checkpoint(prior / CHECKPOINT_FILE)
    prior_points = int(max(len(i) for i in prior_ck["point_index"]))
    points = int(config.points or prior_points)

    stage_one = out / STAGE_ONE_DIR
    template_path = out / TEMPLATE_FILE
    if not template_path.exists():
        if not RunFolder(stage_one).finished():
            stages.run("stage_one", lambda: train_template(
                subject_dir, stage_one, template_profile(stage_one_profile(config.profile),
                                                    seed=config.seed),
                progress=progress), report)
        stages.run("extract", lambda: extract_run(stage_one, template_path, n_points=points),
                   report)

    av_config = scan_avatar_config(prior_config, config)
    feature_steps = av_config.steps - config.finetune_steps
    run = RunFolder(out)
    with run.lock():
        data = [load_subject_frames(subject_dir, "train")]
        subjects = [{"name": data[0].name, "root": str(Path(subject_dir).resolve())}]
        ck = run.load_checkpoint(CHECKPOINT_FORMAT)
        trains_nets = bool(ck.get("train_networks", False)) if ck is not None else False
        trainer, resumed = open_run(run, av_config, subjects, [template_path], dev,
                                    trains_nets, True)
        if resumed is None:
            nets, states, feats = build_from_checkpoint(prior, prior_config, prior_ck, dev)
            trainer.nets.load_state_dict(nets.state_dict())
            if config.init == "prior":
                sources = [(st.points_np, f.cpu().numpy(),
                            np.asarray(st.template.body_vertices)) for st, f in
                           zip(states, feats, strict=True)]
                dst = trainer.states[0]
                init = features_from_subjects(sources, dst.points_np,
                                              np.asarray(dst.template.body_vertices))
                with torch.no_grad():
                    trainer.features[0].copy_(torch.as_tensor(init, device=dev))
            trainer.make_optimizer()
        if trainer.step < feature_steps:
            stages.run("features", lambda: run_training(run, trainer, data, feature_steps,
                                                        progress), report)
        if config.finetune_steps and trainer.step < av_config.steps:
            if not trainer.train_networks:
                trainer.train_networks = True
                trainer.make_optimizer()
            stages.run("finetune", lambda: run_training(run, trainer, data, None, progress),
                       report)
        result = run_training(run, trainer, data, None, False)  # the done record
        if not (out / MESH_MASK_FILE).exists():
            stages.run("mesh_mask", lambda: finish_run(run, result, data, device), report)
    return {"run": str(out), "prior": str(prior), "init": config.init, "frames": frames,
            "points": points, "step": int(result.record.get("step", trainer.step)),
            "stages": dict(stages.times), "total_s": round(sum(stages.times.values()), 2)}
