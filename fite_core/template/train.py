"""Training the implicit template (stage one) on one subject, with resumable run folders.

Run folder (interface 7): ``config.toml`` (this :class:`TemplateTrainConfig`),
``checkpoint.pt`` (latest, atomic, ``torch.load(weights_only=True)``), ``log.jsonl`` (one JSON
object per logged step, then ``{"event": "done", ...}``), ``field.npz`` (the diffused field
when it was built here), ``cache/`` (occupancy samples and their canonical correspondences).

Every random draw of step ``s`` comes from a generator seeded by ``(seed, s)`` and the samples
are a function of the config, so a resumed run repeats the uninterrupted run's losses exactly.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from fite_core.body.lbs import body_in_canonical_pose
from fite_core.body.model import BodyModel
from fite_core.data.subject import filter_motions, select_frames
from fite_core.errors import FiteError
from fite_core.fileio import (
    atomic_path,
    config_from_dict,
    read_toml,
    save_config,
    write_text_atomic,
)
from fite_core.runs import CHECKPOINT_FILE, CONFIG_FILE, LOG_FILE, read_log_upto
from fite_core.skinning.deformer import WeightField, check_field_body
from fite_core.template.correspondences import (
    TRAIN_INIT_BONES,
    SearchConfig,
    aggregate_occupancy,
    candidate_logits,
    search_correspondences,
)
from fite_core.template.network import NetworkConfig, OccupancyNetwork
from fite_core.template.samples import (
    CACHE_VERSION,
    FramePool,
    build_frame_pool,
    eval_pools,
)

FIELD_FILE = "field.npz"



@dataclasses.dataclass
class TemplateTrainConfig:
    """Everything that decides a stage-one run (saved as ``RUN/config.toml``).

    Network: ``width``, ``depth``, ``skip_layer``, ``cond_dim``, ``weight_norm``,
    ``init_radius``, ``softplus_beta``; ``grid_res > 0`` adds the learned feature grid
    (``grid_levels`` cubes of ``grid_channels``, learning ``grid_lr_mult`` times faster,
    ``grid_smooth`` x neighbour-difference penalty) - see ``NetworkConfig`` and the ``cpu``
    profile's measurements. Data: ``train_motions`` keeps only frames of those motions
    (name prefixes; empty = all), ``field`` the skinning field (``diffused``, ``nearest``,
    ``learned`` or a path, :data:`FIELD_CHOICES`).
    Schedule: ``steps`` iterations of ``batch_frames`` frames x ``points_per_frame`` samples,
    Adam ``lr``, decayed linearly to ``lr * lr_final`` over the last ``1 - lr_decay_start``
    of the run. Samples (``fite_core.scans.occupancy_samples``): ``pool_draws`` draws of
    ``n_surface`` surface+noise points (sigma), ``uniform_fraction`` of them uniform in the box,
    ``n_focus`` around the posed hands; drawn and searched ONCE per frame (the pool).
    Search: Broyden from ``init_bones``; ``cache_correspondences`` False re-searches every
    iteration (for learned-skinning ablations). ``eval_frames``/``eval_points``: the test-frame
    near-surface IoU logged every ``eval_every`` steps.
    """

    profile: str = "cpu"
    width: int = 128
    depth: int = 6
    skip_layer: int = 3
    cond_dim: int = 8
    weight_norm: bool = False
    logit_scale: float = 10.0
    init_radius: float = 0.5
    softplus_beta: float = 100.0
    grid_res: int = 0
    grid_channels: int = 8
    grid_levels: int = 2
    grid_lr_mult: float = 10.0
    grid_smooth: float = 0.0
    steps: int = 3000
    batch_frames: int = 4
    points_per_frame: int = 1500
    lr: float = 1e-3
    lr_decay_start: float = 0.7
    lr_final: float = 0.1
    n_surface: int = 3000
    sigma: float = 0.025
    uniform_fraction: float = 0.125
    box: float = 1.8
    n_focus: int = 300
    focus_sigma: float = 0.01
    pool_draws: int = 2
    max_train_frames: int = 0
    train_motions: tuple = ()
    field: str = "diffused"
    soft_blend: float = 5.0
    init_bones: tuple = TRAIN_INIT_BONES
    max_search_steps: int = 50
    cvg_thresh: float = 1e-5
    dvg_thresh: float = 1.0
    cache_correspondences: bool = True
    checkpoint_every: int = 200
    log_every: int = 10
    eval_every: int = 500
    eval_frames: int = 8
    eval_points: int = 2000
    seed: int = 0
    threads: int = 0
    # extraction defaults
    coarse_res: int = 32
    low_res: int = 128
    high_res: int = 256
    n_points: int = 50000
    cond_mode: str = "mean"

    def network(self) -> NetworkConfig:
        return NetworkConfig(width=self.width, depth=self.depth, skip_layer=self.skip_layer,
                             cond_dim=self.cond_dim, weight_norm=self.weight_norm,
                             logit_scale=self.logit_scale, init_radius=self.init_radius,
                             softplus_beta=self.softplus_beta, grid_res=self.grid_res,
                             grid_channels=self.grid_channels, grid_levels=self.grid_levels,
                             grid_lr_mult=self.grid_lr_mult)

    def search(self) -> SearchConfig:
        return SearchConfig(max_steps=self.max_search_steps, cvg_thresh=self.cvg_thresh,
                            dvg_thresh=self.dvg_thresh)

    def samples(self) -> Any:
        from fite_core.data.occupancy import OccupancySampleConfig

        return OccupancySampleConfig(n_surface=self.n_surface, sigma=self.sigma,
                                     uniform_fraction=self.uniform_fraction, box=self.box,
                                     n_focus=self.n_focus, focus_sigma=self.focus_sigma)

    def data_key(self) -> str:
        """Hash of what the cached samples and correspondences depend on."""
        keys = ("n_surface", "sigma", "uniform_fraction", "box", "n_focus", "focus_sigma",
                "pool_draws", "init_bones", "max_search_steps", "cvg_thresh", "dvg_thresh",
                "seed")
        text = json.dumps({k: _plain(getattr(self, k)) for k in keys}, sort_keys=True)
        return hashlib.sha1(f"v{CACHE_VERSION}:{text}".encode()).hexdigest()[:12]



PROFILES: dict[str, dict[str, Any]] = {
    # the published sizes and schedule (for a GPU): SNARF's network, 8000 iterations of 8
    # frames x one full draw (5000 surface + 625 uniform + hand samples), Adam 1e-3
    "paper": dict(width=256, depth=8, skip_layer=4, weight_norm=True, steps=8000,
                  batch_frames=8, points_per_frame=6125, n_surface=5000, n_focus=500,
                  pool_draws=4, lr_decay_start=1.0, checkpoint_every=500, log_every=20,
                  eval_every=1000, eval_frames=16, eval_points=5000, coarse_res=64,
                  low_res=256, high_res=512),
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
    "cpu": dict(width=64, depth=4, skip_layer=2, grid_res=32, grid_levels=2, grid_channels=8,
                lr=3e-3, lr_decay_start=0.4, lr_final=0.05, max_train_frames=96, pool_draws=4,
                points_per_frame=2000, steps=4000, checkpoint_every=250, eval_every=1000,
                eval_points=1000, threads=1, cond_mode="canonical", grid_smooth=1.0),
    # tests: a few seconds
    "tiny": dict(width=32, depth=4, skip_layer=2, steps=8, batch_frames=2,
                 points_per_frame=128, n_surface=200, n_focus=20, pool_draws=1,
                 checkpoint_every=4, log_every=1, eval_every=4, eval_frames=2, eval_points=100,
                 max_search_steps=30, coarse_res=16, low_res=32, high_res=64, n_points=500),
}



def profile_config(name: str, **overrides: Any) -> TemplateTrainConfig:
    """The config of profile ``name`` (``paper``, ``cpu``, ``tiny``) with ``overrides``."""
    if name not in PROFILES:
        raise FiteError("unknown profile", field="profile", expected=f"one of {list(PROFILES)}",
                        found=repr(name))
    return TemplateTrainConfig(profile=name, **{**PROFILES[name], **overrides})



def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v



def load_run_config(run_dir: str | Path) -> TemplateTrainConfig:
    path = Path(run_dir) / CONFIG_FILE
    cfg = config_from_dict(TemplateTrainConfig, read_toml(path), path)
    cfg.init_bones = tuple(int(b) for b in cfg.init_bones)
    cfg.train_motions = tuple(str(m) for m in cfg.train_motions)
    return cfg



# ----------------------------------------------------------------------------- field


FIELD_CHOICES: tuple[str, ...] = ("diffused", "nearest", "learned")
"""Named skinning fields of a run (``TemplateTrainConfig.field``); any other value is the path
of a field ``.npz``: ``diffused`` = ``RUN/field.npz`` (built the first time), ``nearest`` =
FITE-NS (``fite_core.skinning.NearestPointField``), ``learned`` = FITE-LS (trained jointly by
``fite_core.learned_skinning.train_template_ls``, saved in the run)."""



def run_field_spec(run_dir: str | Path, field_path: str | Path | None = None) -> str:
    """The field a run uses: ``field_path`` if given, else the run's saved ``field``, else
    ``diffused``."""
    if field_path is not None:
        return str(field_path)
    cfg_path = Path(run_dir) / CONFIG_FILE
    if cfg_path.exists():
        return str(read_toml(cfg_path).get("field", "diffused"))
    return "diffused"



def resolve_field(body: BodyModel, run_dir: str | Path, spec: str, progress: bool = True
                  ) -> tuple[Any, Path | None]:
    """The skinning field named by ``spec`` (see :data:`FIELD_CHOICES`) for ``run_dir``.

    Returns ``(field, path or None)``; refuses another body's field.
    """
    from fite_core.skinning.diffused import (
        DiffusedFieldConfig,
        SkinningField,
        build_diffused_field,
    )
    from fite_core.skinning.nearest import NearestPointField

    run = Path(run_dir)
    if spec == "nearest":
        return NearestPointField(body), None
    if spec == "learned":
        from fite_core.skinning.learned import SKINNING_FIELD_FILE, load_learned_field

        path = run / SKINNING_FIELD_FILE
        if not path.exists():
            raise FiteError("the learned skinning field of the run is missing (train first)",
                            path=path)
        field = load_learned_field(run, body=body)
        check_field_body(field, body, path)
        return field, path
    if spec == "diffused":
        path = run / FIELD_FILE
        if path.exists():
            field = SkinningField.load(path, body=body)
        else:
            field = build_diffused_field(body, DiffusedFieldConfig(), progress=progress)
            field.save(path)
    else:
        path = Path(spec)
        if not path.exists():
            raise FiteError("skinning field not found", path=path,
                            expected=f"one of {list(FIELD_CHOICES)} or a field .npz",
                            found=spec)
        field = SkinningField.load(path, body=body)
    check_field_body(field, body, path)
    return field, path



def load_or_build_field(body: BodyModel, run_dir: Path, field_path: str | Path | None,
                        progress: bool = True) -> tuple[Any, Path | None]:
    """The skinning field of a run: ``field_path`` (a name of :data:`FIELD_CHOICES` or a
    path) if given, else the one the run was trained with (``RUN/config.toml``'s ``field``;
    ``diffused`` = ``RUN/field.npz``, built the first time). Refuses another body's field."""
    return resolve_field(body, run_dir, run_field_spec(run_dir, field_path), progress)



def _field_spec_text(spec: str | Path) -> str:
    """A field spec as stored in the config: names as they are, paths made absolute."""
    text = str(spec)
    return text if text in FIELD_CHOICES else str(Path(text).resolve())



# ----------------------------------------------------------------------------- training


@dataclasses.dataclass
class TrainResult:
    """What :func:`train_template` did: final ``step``, last logged ``loss``, test ``iou``,
    timings (``prep_s`` samples + search, ``train_s``), the run folder."""

    run_dir: Path
    step: int
    loss: float
    iou: float | None
    prep_s: float
    train_s: float
    stats: dict[str, float]



def lr_at(cfg: TemplateTrainConfig, step: int) -> float:
    """Learning rate of (0-based) ``step``: constant, then linear decay to ``lr * lr_final``."""
    start = cfg.lr_decay_start * cfg.steps
    if step < start or cfg.steps <= start:
        return cfg.lr
    frac = min(1.0, (step - start) / max(1.0, cfg.steps - start))
    return cfg.lr * (1.0 + (cfg.lr_final - 1.0) * frac)



def _config_dict(cfg: TemplateTrainConfig) -> dict[str, Any]:
    return {k: _plain(v) for k, v in dataclasses.asdict(cfg).items()}



def _same_run(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Config keys that differ between two runs (``steps`` and bookkeeping may change)."""
    free = {"steps", "checkpoint_every", "log_every", "threads", "eval_every", "coarse_res",
            "low_res", "high_res", "n_points", "cond_mode"}
    defaults = _config_dict(TemplateTrainConfig())
    return sorted(k for k in set(a) | set(b)
                  if k not in free and a.get(k, defaults.get(k)) != b.get(k, defaults.get(k)))



def build_network(cfg: TemplateTrainConfig, body: BodyModel) -> OccupancyNetwork:
    canon = body_in_canonical_pose(body)
    lo, hi = canon.min(0), canon.max(0)
    center = (lo + hi) / 2.0
    scale = float((hi - lo).max() / 2.0)
    torch.manual_seed(cfg.seed)
    return OccupancyNetwork(cfg.network(), center=center.tolist(), scale=scale)



def save_checkpoint(path: Path, net: OccupancyNetwork, opt: torch.optim.Optimizer, step: int,
                    elapsed: float, cfg: TemplateTrainConfig) -> None:
    """Atomic checkpoint: model, optimiser, step, RNG state, elapsed time, config."""
    state = {"model": net.state_dict(), "optimizer": opt.state_dict(), "step": step,
             "rng": torch.get_rng_state(), "elapsed": elapsed, "config": _config_dict(cfg),
             "format": "fite-template-run-1"}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)



def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is a user error
        raise FiteError("unreadable checkpoint", path=path, expected="a torch checkpoint",
                        found=f"{type(exc).__name__}: {exc}") from exc



def _batch(pools: list[FramePool], cfg: TemplateTrainConfig, step: int, net: OccupancyNetwork,
           field: WeightField, init_bones: tuple, device: torch.device
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(xc [BP, K, 3], valid [BP, K], occ [BP], frame_of_point [BP])`` for ``step``."""
    g = torch.Generator().manual_seed(cfg.seed * 7_919 + step)
    fidx = torch.randint(len(pools), (cfg.batch_frames,), generator=g)
    xs, vs, os_, fs = [], [], [], []
    for slot, fi in enumerate(fidx.tolist()):
        pool = pools[fi]
        m = pool.points.shape[0]
        pidx = torch.randint(m, (cfg.points_per_frame,), generator=g)
        if pool.xc is not None and pool.valid is not None:
            xc, valid = pool.xc[pidx], pool.valid[pidx]
        else:
            c = search_correspondences(field, pool.points[pidx].to(device), pool.tfs, pool.transl,
                                       init_bones, cfg.search())
            xc, valid = c.xc, c.valid
        xs.append(xc)
        vs.append(valid)
        os_.append(pool.occ[pidx])
        fs.append(torch.full((len(pidx),), slot, dtype=torch.long))
    return (torch.cat(xs).to(device), torch.cat(vs).to(device), torch.cat(os_).to(device),
            torch.cat(fs).to(device)), fidx



def train_step(net: OccupancyNetwork, opt: torch.optim.Optimizer, pools: list[FramePool],
               cfg: TemplateTrainConfig, step: int, field: WeightField, init_bones: tuple,
               device: torch.device) -> tuple[float, float]:
    """One optimisation step; returns ``(loss, batch_iou)``."""
    (xc, valid, occ, slot), fidx = _batch(pools, cfg, step, net, field, init_bones, device)
    for group in opt.param_groups:
        group["lr"] = lr_at(cfg, step) * group.get("lr_mult", 1.0)
    conds = torch.stack([pools[i].cond for i in fidx.tolist()]).to(device)
    emb = net.embed(conds)[slot]
    logits = candidate_logits(net, xc, valid, emb)
    prob = aggregate_occupancy(logits, valid, "softmax", cfg.soft_blend)
    loss = F.binary_cross_entropy(prob.clamp(1e-6, 1 - 1e-6), occ)
    if cfg.grid_smooth > 0 and len(net.grids):
        loss = loss + cfg.grid_smooth * net.grid_smoothness()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    with torch.no_grad():
        pred = prob > 0.5
        gt = occ > 0.5
        union = (pred | gt).sum().item()
        iou = (pred & gt).sum().item() / union if union else 1.0
    return float(loss.item()), float(iou)



def occupancy_iou(net: OccupancyNetwork, pools: list[FramePool], device: torch.device) -> float:
    """IoU of ``max``-aggregated occupancy > 0.5 against the labels, over all ``pools``
    (each with cached all-bone correspondences, invalid points kept)."""
    inter = union = 0
    with torch.no_grad():
        for p in pools:
            assert p.xc is not None and p.valid is not None
            emb = net.embed(p.cond.to(device))
            lg = candidate_logits(net, p.xc.to(device), p.valid.to(device), emb)
            pred = aggregate_occupancy(lg, p.valid.to(device), "max") > 0.5
            gt = p.occ.to(device) > 0.5
            inter += int((pred & gt).sum())
            union += int((pred | gt).sum())
    return inter / union if union else 1.0



def train_template(
    subject_dir: str | Path,
    run_dir: str | Path,
    config: TemplateTrainConfig | None = None,
    field_path: str | Path | None = None,
    field: WeightField | None = None,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
) -> TrainResult:
    """Train (or resume) the implicit template of one subject into ``run_dir``.

    Args:
        subject_dir: a subject folder (``fite_core.scans``) with ``train/`` frames.
        run_dir: the run folder; when it holds a checkpoint of the same config, training
            continues from it (``config.steps`` may be raised to train longer).
        config: defaults to the run's saved config, else the ``cpu`` profile.
        field_path: a skinning field ``.npz``; default ``RUN/field.npz``, built when missing.
        field: an already-loaded field object (overrides ``field_path``; tests, benchmarks).
        callback: called after every step with ``(step, loss)`` (may raise to interrupt).

    Returns: :class:`TrainResult`.
    """
    from fite_core.data.subject import open_subject
    from fite_core.device import default_device
    from fite_core.progress import progress as bar

    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    if config is None:
        config = load_run_config(run) if (run / CONFIG_FILE).exists() else profile_config("cpu")
    cfg = config
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = default_device()
    subject = open_subject(subject_dir)
    body = subject.load_body()
    paths = select_frames(filter_motions(subject.frame_paths("train"), cfg.train_motions),
                           cfg.max_train_frames)
    if not paths:
        raise FiteError("the subject has no training frames", path=subject.root / "train",
                        expected="one or more *.npz frames", found="none")
    if field_path is not None:
        cfg = dataclasses.replace(cfg, field=_field_spec_text(field_path))
    elif field is not None and getattr(field, "kind", "") == "nearest":
        cfg = dataclasses.replace(cfg, field="nearest")
    if cfg.field == "learned":
        raise FiteError("a learned skinning field trains with "
                        "fite_core.learned_skinning.train_template_ls", field="field",
                        expected="diffused, nearest or a path", found="learned")
    if field is None:
        field, _ = resolve_field(body, run, cfg.field, progress)
    check_field_body(field, body, subject.root / "subject.toml")
    ckpt_path = run / CHECKPOINT_FILE
    ckpt = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    if ckpt is not None:
        diff = _same_run(ckpt.get("config", {}), _config_dict(cfg))
        if diff:
            raise FiteError("the run folder holds a checkpoint of another configuration",
                            path=ckpt_path, field=diff[0],
                            expected=str(ckpt["config"].get(diff[0])),
                            found=str(_config_dict(cfg).get(diff[0])))
    save_config(cfg, run / CONFIG_FILE)
    write_text_atomic(run / "subject.txt", str(Path(subject_dir).resolve()) + "\n")
    cache = run / "cache"
    init_bones = tuple(int(b) for b in cfg.init_bones)

    t0 = time.perf_counter()
    stats: dict[str, float] = {"search_s": 0.0, "searched": 0.0, "no_candidate": 0.0,
                               "no_candidate_inside": 0.0, "frames": float(len(paths))}
    pools = []
    for i, p in enumerate(bar(paths, "template: samples + correspondences", quiet=not progress)):
        pool, st = build_frame_pool(subject, p, i, body, field, cfg, cache, init_bones,
                                    cfg.pool_draws, cfg.samples(),
                                    search=cfg.cache_correspondences)
        for k, v in st.items():
            stats[k] = stats.get(k, 0.0) + v
        pools.append(pool)
    evals = eval_pools(subject, body, field, cfg, cache, cfg.eval_frames, cfg.eval_points) \
        if cfg.eval_frames else []
    prep_s = time.perf_counter() - t0
    stats["pool_points"] = float(sum(p.points.shape[0] for p in pools))

    net = build_network(cfg, body).to(device)
    opt = torch.optim.Adam(net.param_groups(cfg.lr), lr=cfg.lr)
    step, elapsed = 0, 0.0
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step, elapsed = int(ckpt["step"]), float(ckpt["elapsed"])
        torch.set_rng_state(ckpt["rng"])
    log_path = run / LOG_FILE
    lines = read_log_upto(log_path, step)
    write_text_atomic(log_path, "".join(line + "\n" for line in lines))
    if step == 0:
        _append(log_path, {"event": "start", "step": 0, "total": cfg.steps, "loss": math.nan,
                           "time": 0.0, "prep_s": prep_s, "frames": len(pools),
                           "pool_points": int(stats["pool_points"])})

    last_loss, iou = math.nan, None
    acc_loss, acc_iou, acc_n = 0.0, 0.0, 0
    t_start = time.perf_counter() - elapsed
    it = bar(range(step, cfg.steps), "template: training", total=cfg.steps - step,
             quiet=not progress)
    for s in it:
        net.train()
        loss, biou = train_step(net, opt, pools, cfg, s, field, init_bones, device)
        step = s + 1
        acc_loss, acc_iou, acc_n = acc_loss + loss, acc_iou + biou, acc_n + 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            last_loss = acc_loss / acc_n
            rec: dict[str, Any] = {"step": step, "total": cfg.steps, "loss": last_loss,
                                   "time": time.perf_counter() - t_start,
                                   "lr": lr_at(cfg, s), "train_iou": acc_iou / acc_n}
            if evals and (step % cfg.eval_every == 0 or step == cfg.steps):
                net.eval()
                iou = occupancy_iou(net, evals, device)
                rec["iou"] = iou
            _append(log_path, rec)
            acc_loss, acc_iou, acc_n = 0.0, 0.0, 0
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            save_checkpoint(ckpt_path, net, opt, step, time.perf_counter() - t_start, cfg)
        if callback is not None:
            callback(step, loss)
    train_s = time.perf_counter() - t_start
    if evals and iou is None:
        net.eval()
        iou = occupancy_iou(net, evals, device)
    _append(log_path, {"event": "done", "step": step, "total": cfg.steps, "loss": last_loss,
                       "time": train_s, "iou": iou, "prep_s": prep_s})
    return TrainResult(run, step, last_loss, iou, prep_s, train_s, stats)



def _append(path: Path, rec: dict[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as fh:
        fh.write(json.dumps(rec) + "\n")
        fh.flush()



def load_trained_network(run_dir: str | Path) -> tuple[OccupancyNetwork, TemplateTrainConfig,
                                                       dict[str, Any]]:
    """The network of a run's latest checkpoint, its config and the checkpoint dict."""
    run = Path(run_dir)
    ckpt_path = run / CHECKPOINT_FILE
    if not ckpt_path.exists():
        raise FiteError("no checkpoint in the run folder (train first)", path=ckpt_path)
    ckpt = load_checkpoint(ckpt_path)
    cfg = load_run_config(run)
    net = OccupancyNetwork(cfg.network())
    try:
        net.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError) as exc:
        raise FiteError("checkpoint does not match the run's network config", path=ckpt_path,
                        field="model", found=str(exc)[:200]) from exc
    net.eval()
    return net, cfg, ckpt
