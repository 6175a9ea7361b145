"""Stage two's settings and profiles."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from fite_core.device import PRECISIONS
from fite_core.errors import FiteError
from fite_core.fileio import check_field_types, check_fields, config_from_dict, read_toml

CORRECTION_SCALE = 0.005

OFFSET_SCALE = 0.01

MESH_SMOOTH_LENGTH = 0.03
"""Default smoothing length (metres) of the mesh output's displacements (docs/design.md
§9.7): about three trained-point spacings of the ``cpu`` profile, which takes the decoder's
crumple off a loose skirt's hem."""

LEGACY_KEYS = ("mesh_smooth",)
"""Keys that older run folders' ``config.toml`` may hold and that are now ignored
(``mesh_smooth``, a smoothing pass count, became ``mesh_smooth_length``)."""



@dataclasses.dataclass
class AvatarConfig:
    """Stage-two settings (saved as ``config.toml`` in the run folder).

    ``steps = 0`` means ``epochs`` x batches per epoch. ``num_points = 0``: every template
    point; ``scan_points = 0``: every scan point per frame (else a fresh random subset each
    step). ``normal_start``: fraction of training before which ``lambda_n`` is
    ``lambda_n_early`` (250 of 400 epochs in the paper). ``lr_decay``: the final fraction of
    training over which both learning rates fall (half cosine) to 5 % (0 = constant, the
    paper's). ``mesh_knn``: neighbours whose features a mesh vertex takes;
    ``mesh_smooth_length``: metres over which the mesh output's displacements from plain
    LBS are smoothed (:class:`fite_core.geometry.mesh.MeshSmoother`; 0 = the decoder's own).
    ``lambda_smooth``: weight of the offset smoothness term (not the paper's; 0 there).
    ``precision``: ``fp32``, ``bf16`` or ``auto`` (bf16 where the CPU or GPU has it
    natively): the U-Nets and the decoder train in it under autocast; posing, the losses
    and the optimiser stay float32 (:func:`fite_core.device.resolve_precision`).
    """

    profile: str = "paper"
    resolution: int = 256
    unet_depth: int = 7
    unet_width: int = 16
    decoder_width: int = 256
    num_points: int = 0
    scan_points: int = 0
    batch_size: int = 4
    epochs: int = 400
    steps: int = 0
    lr_net: float = 3e-4
    lr_feat: float = 5e-4
    lr_decay: float = 0.0
    lambda_p: float = 1e4
    lambda_n: float = 1.0
    lambda_n_early: float = 1e-6
    normal_start: float = 0.625
    lambda_c_reg: float = 4e2
    lambda_r_reg: float = 2e3
    lambda_g_reg: float = 1.0
    lambda_smooth: float = 0.0
    feature_init_std: float = 0.01
    checkpoint_every: int = 200
    log_every: int = 10
    mesh_knn: int = 8
    mesh_smooth_length: float = MESH_SMOOTH_LENGTH
    precision: str = "fp32"
    seed: int = 0

    def __post_init__(self) -> None:
        """Refuse a value the training or the mesh output would misread (a negative
        smoothing length used to turn the smoothing off without a word)."""
        check_field_types(self)
        cells = 2 ** self.unet_depth if 1 <= self.unet_depth <= 12 else 0
        non_negative = ("num_points", "scan_points", "epochs", "steps", "lambda_p", "lambda_n",
                        "lambda_n_early", "lambda_c_reg", "lambda_r_reg", "lambda_g_reg",
                        "lambda_smooth", "feature_init_std", "mesh_smooth_length", "lr_feat")
        positive = ("unet_width", "decoder_width", "batch_size", "lr_net", "checkpoint_every",
                    "log_every", "mesh_knn")
        check_fields("bad stage-two config value", [
            ("unet_depth", cells > 0, "1..12", self.unet_depth),
            ("resolution", cells > 0 and self.resolution >= cells
             and self.resolution % cells == 0, f"a positive multiple of 2**unet_depth = {cells}",
             self.resolution),
            *((k, getattr(self, k) >= 0, ">= 0", getattr(self, k)) for k in non_negative),
            *((k, getattr(self, k) > 0, "> 0", getattr(self, k)) for k in positive),
            ("steps", self.steps > 0 or self.epochs > 0, "> 0 where epochs = 0", self.steps),
            ("lr_decay", 0.0 <= self.lr_decay <= 1.0, "0..1", self.lr_decay),
            ("normal_start", 0.0 <= self.normal_start <= 1.0, "0..1", self.normal_start),
            ("precision", self.precision in PRECISIONS, f"one of {list(PRECISIONS)}",
             self.precision),
        ])



PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    # the best one-subject avatar in about half an hour on 2 CPU cores: 8 000 points, posmaps
    # 128x128 with 7 downsamplings, 600 steps, larger learning rates, an earlier normal-loss
    # switch and a cosine learning-rate tail for the short schedule (2.1 s per step in
    # float32 on 2 cores without bf16: 21 minutes; bf16 where the CPU has AMX)
    "cpu": {"profile": "cpu", "resolution": 128, "unet_depth": 7, "num_points": 8000,
            "scan_points": 10000, "epochs": 0, "steps": 600, "lr_net": 1e-3, "lr_feat": 1e-3,
            "lr_decay": 0.5, "normal_start": 0.3, "checkpoint_every": 20, "log_every": 5},
    # minutes: 2 000 points, 64x64 posmaps with 6 downsamplings, 300 steps (about 5 minutes
    # on 2 cores); the shipped prior and the scan avatars' feature fits use it
    "draft": {"profile": "draft", "resolution": 64, "unet_depth": 6, "num_points": 2000,
              "scan_points": 3000, "epochs": 0, "steps": 300, "lr_net": 1e-3, "lr_feat": 1e-3,
              "lr_decay": 0.5, "normal_start": 0.3, "checkpoint_every": 20, "log_every": 5},
    # seconds, for tests and smoke runs
    "tiny": {"profile": "tiny", "resolution": 32, "unet_depth": 5, "unet_width": 4,
             "decoder_width": 32, "num_points": 300, "scan_points": 400, "batch_size": 2,
             "epochs": 0, "steps": 6, "checkpoint_every": 3, "log_every": 1},
}

STAGE_ONE_PROFILES: dict[str, str] = {"draft": "cpu"}
"""Where a command trains both stages under one profile name (``fite eval``, ``fite scan
avatar``): the stage-one profile a stage-two profile goes with, where the names differ."""


def stage_one_profile(name: str) -> str:
    """The stage-one (and learned-skinning) profile that goes with stage-two profile
    ``name``: ``draft`` -> ``cpu``, the others their own name."""
    return STAGE_ONE_PROFILES.get(name, name)



def load_avatar_config(path: str | Path) -> AvatarConfig:
    """The :class:`AvatarConfig` saved at ``path`` (a run's ``config.toml``); the
    :data:`LEGACY_KEYS` of older runs are dropped, so their defaults apply."""
    data = {k: v for k, v in read_toml(path).items() if k not in LEGACY_KEYS}
    return config_from_dict(AvatarConfig, data, path)



def profile_config(name: str, **overrides: Any) -> AvatarConfig:
    """The :class:`AvatarConfig` of profile ``paper``, ``cpu``, ``draft`` or ``tiny`` (plus
    overrides)."""
    if name not in PROFILES:
        raise FiteError("unknown profile", field="profile", expected=f"one of {list(PROFILES)}",
                        found=repr(name))
    cfg = dataclasses.replace(AvatarConfig(), **PROFILES[name])
    return dataclasses.replace(cfg, **overrides)
