"""Stage one's configuration: training, its parts (network, samples, search) and extraction.

A :class:`TemplateTrainConfig` is saved as ``RUN/config.toml``; its parts are TOML tables
(``[network]``, ``[samples]``, ``[search]``, ``[extract]``). Profiles (``paper``, ``cpu``,
``tiny``) are overrides of the defaults, nested the same way (docs/design.md §8).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar

from fite_core.data.occupancy import OccupancySampleConfig
from fite_core.errors import FiteError
from fite_core.fileio import load_config, updated_config
from fite_core.runs import CONFIG_FILE
from fite_core.template.correspondences import TRAIN_INIT_BONES, SearchConfig
from fite_core.template.network import NetworkConfig

COND_MODES: tuple[str, ...] = ("mean", "canonical", "zero")
"""The pose condition at extraction: the mean of the training poses' conditions, the
canonical pose's own, or all zeros (the rest pose); see
:func:`fite_core.template.extract.extraction_condition`."""


@dataclasses.dataclass
class ExtractConfig:
    """How a trained occupancy network becomes the template package.

    ``coarse_res`` cells per axis on the first grid, ``low_res`` (the template mesh) and
    ``high_res`` (where the points are sampled) final resolutions, each ``coarse_res`` times a
    power of two; ``margin`` metres of box around the canonical body; ``n_points`` points
    farthest-point sampled (``fps_method`` ``blocked`` or ``exact``) from ``oversample`` x as
    many random surface candidates; ``cond_mode`` one of :data:`COND_MODES`. ``body_ends``:
    the template encloses the canonical body's hands and feet (the occupancy's union with
    the body's there), which a small network on a coarse grid erodes.
    """

    coarse_res: int = 32
    low_res: int = 128
    high_res: int = 256
    margin: float = 0.3
    n_points: int = 50000
    oversample: int = 4
    cond_mode: str = "mean"
    fps_method: str = "blocked"
    body_ends: bool = True


def _default_network() -> NetworkConfig:
    return NetworkConfig(width=128, depth=6, skip_layer=3, weight_norm=False)


def _default_samples() -> OccupancySampleConfig:
    return OccupancySampleConfig(n_surface=3000, n_focus=300)


@dataclasses.dataclass
class TemplateTrainConfig:
    """Everything that decides a stage-one run (saved as ``RUN/config.toml``).

    Parts: ``network`` (:class:`~fite_core.template.network.NetworkConfig`; ``grid_res > 0``
    adds the learned feature grid, penalised by ``grid_smooth`` x the neighbour difference),
    ``samples`` (:class:`~fite_core.data.occupancy.OccupancySampleConfig`, drawn ``pool_draws``
    times per frame, once), ``search`` (:class:`~fite_core.template.correspondences.
    SearchConfig`, Broyden from ``init_bones``), ``extract`` (:class:`ExtractConfig`).

    Data: ``train_motions`` keeps only frames of those motions (name prefixes; empty = all),
    at most ``max_train_frames`` of them (0 = all); ``field`` is the skinning field
    (``diffused``, ``nearest``, ``learned`` or a path; :mod:`fite_core.template.fields`); a
    diffused field the run builds for itself has ``field_resolution`` nodes per axis.
    Schedule: ``steps`` iterations of ``batch_frames`` frames x ``points_per_frame`` samples,
    Adam ``lr``, decayed linearly to ``lr * lr_final`` over the last ``1 - lr_decay_start`` of
    the run; occupancy of the candidates aggregated by a soft max (``soft_blend``).
    ``cache_correspondences`` False searches again every iteration. ``eval_frames`` x
    ``eval_points``: the test-frame near-surface IoU logged every ``eval_every`` steps.
    ``threads``: torch CPU threads (0 = leave as is).
    """

    profile: str = "cpu"
    network: NetworkConfig = dataclasses.field(default_factory=_default_network)
    samples: OccupancySampleConfig = dataclasses.field(default_factory=_default_samples)
    search: SearchConfig = dataclasses.field(default_factory=SearchConfig)
    extract: ExtractConfig = dataclasses.field(default_factory=ExtractConfig)
    grid_smooth: float = 0.0
    steps: int = 3000
    batch_frames: int = 4
    points_per_frame: int = 1500
    lr: float = 1e-3
    lr_decay_start: float = 0.7
    lr_final: float = 0.1
    pool_draws: int = 2
    max_train_frames: int = 0
    train_motions: tuple = ()
    field: str = "diffused"
    field_resolution: int = 96
    soft_blend: float = 5.0
    init_bones: tuple = TRAIN_INIT_BONES
    cache_correspondences: bool = True
    checkpoint_every: int = 200
    log_every: int = 10
    eval_every: int = 500
    eval_frames: int = 8
    eval_points: int = 2000
    seed: int = 0
    threads: int = 0

    RESUME_FREE: ClassVar[tuple[str, ...]] = ("steps", "checkpoint_every", "log_every", "threads",
                                    "eval_every", "extract")
    """Keys a resumed run may change (bookkeeping; ``steps`` to train longer)."""

    def __post_init__(self) -> None:
        self.init_bones = tuple(int(b) for b in self.init_bones)
        self.train_motions = tuple(str(m) for m in self.train_motions)


PROFILES: dict[str, dict[str, Any]] = {
    # the published sizes and schedule (for a GPU): SNARF's network, 8000 iterations of 8
    # frames x one full draw (5000 surface + 625 uniform + hand samples), Adam 1e-3
    "paper": dict(network=dict(width=256, depth=8, skip_layer=4, weight_norm=True),
                  field_resolution=256,
                  samples=dict(n_surface=5000, n_focus=500), steps=8000, batch_frames=8,
                  points_per_frame=6125, pool_draws=4, lr_decay_start=1.0,
                  checkpoint_every=500, log_every=20, eval_every=1000, eval_frames=16,
                  eval_points=5000, extract=dict(coarse_res=64, low_res=256, high_res=512)),
    # the best template this 2-core machine gives in about 20 minutes, preparation included.
    # Measured on data/dress (2 loaded cores, 1 thread; test near-surface IoU; d_cham ratio =
    # posed template / posed body): the plain 128x6 MLP reached IoU 0.53 after 150 its (28 s)
    # where a 48^3 feature grid + 64x4 MLP reached 0.72 (11 s). Finer grids fit the samples
    # better (64/32/16: 0.78) but memorise the ambiguous skirt region into hundreds of
    # floaters (ratio 2.9-3.7); a 32^3 + 16^3 grid (zero-initialised) gives a clean dress
    # (ratio 0.48 after 600 its, 24 s) at the same IoU. The fixed sample pool limits the IoU
    # (batch IoU 0.94 vs test 0.79), so every frame gets 4 draws (Broyden: ~0.3 s per draw).
    # Full run, 96 frames x 4 draws (prep 111 s), 4000 its: IoU 0.828, d_cham ratio 0.51 (48
    # test frames); with grid_smooth 1.0 (5.3 min): IoU 0.834, ratio 0.37, no hem floaters,
    # but the hands come out ~10 cm short. Extraction condition: canonical 0.51, zero 0.60.
    # The body's hands and feet joined at extraction (body_ends) and a 256^3 template mesh
    # bring the hands from 6-11 cm short to 3 mm (docs/results.md, "Stage one").
    "cpu": dict(network=dict(width=64, depth=4, skip_layer=2, grid_res=32, grid_levels=2,
                             grid_channels=8),
                lr=3e-3, lr_decay_start=0.4, lr_final=0.05, max_train_frames=96, pool_draws=4,
                points_per_frame=2000, steps=4000, checkpoint_every=250, eval_every=1000,
                eval_points=1000, threads=1, extract=dict(cond_mode="canonical", low_res=256),
                grid_smooth=1.0),
    # tests: a few seconds
    "tiny": dict(network=dict(width=32, depth=4, skip_layer=2), samples=dict(n_surface=200,
                                                                            n_focus=20),
                 search=dict(max_steps=30), field_resolution=16, steps=8, batch_frames=2,
                 points_per_frame=128,
                 pool_draws=1, checkpoint_every=4, log_every=1, eval_every=4, eval_frames=2,
                 eval_points=100, extract=dict(coarse_res=16, low_res=32, high_res=64,
                                               n_points=500)),
}


def profile_config(name: str, **overrides: Any) -> TemplateTrainConfig:
    """The config of profile ``name`` (``paper``, ``cpu``, ``tiny``) with ``overrides``
    (top-level fields, or dicts for the nested parts: ``network={"width": 64}``)."""
    if name not in PROFILES:
        raise FiteError("unknown profile", field="profile", expected=f"one of {list(PROFILES)}",
                        found=repr(name))
    cfg = updated_config(TemplateTrainConfig(profile=name), PROFILES[name])
    return updated_config(cfg, overrides)


def load_run_config(run_dir: str | Path) -> TemplateTrainConfig:
    """The configuration saved in a stage-one run folder."""
    return load_config(TemplateTrainConfig, Path(run_dir) / CONFIG_FILE)
