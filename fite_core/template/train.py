"""Training the implicit template (stage one) on one subject into a run folder.

The run folder (:mod:`fite_core.runs`): ``config.toml`` (:class:`TemplateTrainConfig`),
``checkpoint.pt``, ``log.jsonl``, plus ``subject.txt`` (the subject folder), ``field.npz``
(the diffused field when it was built here) and ``cache/`` (occupancy samples and their
canonical correspondences).

Every random draw of step ``s`` comes from a generator seeded by ``(seed, s)`` and the samples
are a function of the config, so a resumed run repeats the uninterrupted run's losses exactly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from fite_core.body.lbs import body_in_canonical_pose
from fite_core.body.model import BodyModel
from fite_core.data.subject import filter_motions, open_subject, select_frames
from fite_core.device import default_device, torch_threads
from fite_core.errors import FiteError
from fite_core.fileio import config_to_dict, save_config, write_text_atomic
from fite_core.progress import progress as progress_bar
from fite_core.runs import RunFolder, load_checkpoint_file, run_loop
from fite_core.skinning.deformer import WeightField, check_field_body
from fite_core.template.config import TemplateTrainConfig, load_run_config, profile_config
from fite_core.template.correspondences import (
    aggregate_occupancy,
    candidate_logits,
    search_correspondences,
)
from fite_core.template.fields import field_spec_text, resolve_field
from fite_core.template.network import OccupancyNetwork
from fite_core.template.samples import FramePool, build_frame_pool, eval_pools

RUN_FORMAT = "fite-template-run-1"
LS_RUN_FORMAT = "fite-template-ls-run-1"
SUBJECT_FILE = "subject.txt"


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


def build_network(cfg: TemplateTrainConfig, body: BodyModel,
                  pools: list[FramePool] | None = None) -> OccupancyNetwork:
    """A freshly initialised network (seeded by ``cfg.seed``) normalised to the canonical
    body's box; with the training ``pools``, its pose condition is kept to their subspace."""
    canon = body_in_canonical_pose(body)
    lo, hi = canon.min(0), canon.max(0)
    center = (lo + hi) / 2.0
    scale = float((hi - lo).max() / 2.0)
    torch.manual_seed(cfg.seed)
    net = OccupancyNetwork(cfg.network, center=center.tolist(), scale=scale)
    if pools:
        net.set_condition_subspace(torch.stack([p.cond for p in pools]))
    return net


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
                                       init_bones, cfg.search)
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



def checkpoint_state(net: OccupancyNetwork, opt: torch.optim.Optimizer, step: int,
                     elapsed: float, cfg: TemplateTrainConfig, **extra: Any) -> dict[str, Any]:
    """Everything a resumed run needs: model, optimiser, step, RNG state, elapsed, config
    (and ``extra`` entries; FITE-LS adds its skinning network)."""
    return {"format": RUN_FORMAT, "model": net.state_dict(), "optimizer": opt.state_dict(),
            "step": step, "rng": torch.get_rng_state(), "elapsed": elapsed,
            "config": config_to_dict(cfg), **extra}


def prepare_run(run: RunFolder, subject_dir: str | Path, config: TemplateTrainConfig | None,
                formats: tuple[str, ...], extra_config: Mapping[str, Any] | None = None,
                ) -> tuple[TemplateTrainConfig, dict[str, Any] | None]:
    """The config a run trains with (``config``, else the run's saved one, else the ``cpu``
    profile) and its checkpoint (None for a new run), checked against each other (and
    ``extra_config`` against the checkpoint's entries of the same names); writes
    ``config.toml`` and ``subject.txt``."""
    if config is None:
        config = load_run_config(run.path) if run.config_path.exists() else \
            profile_config("cpu")
    ckpt = run.load_checkpoint(formats)
    if ckpt is not None:
        run.check_resume(ckpt.get("config", {}), config_to_dict(config), config.RESUME_FREE)
        for key, value in (extra_config or {}).items():
            run.check_resume({key: ckpt.get(key, {})}, {key: value})
    save_config(config, run.config_path)
    write_text_atomic(run.path / SUBJECT_FILE, str(Path(subject_dir).resolve()) + "\n")
    return config, ckpt


def training_frames(subject: Any, cfg: TemplateTrainConfig) -> list[Path]:
    """The subject's training frame files that the config keeps."""
    paths = select_frames(filter_motions(subject.frame_paths("train"), cfg.train_motions),
                          cfg.max_train_frames)
    if not paths:
        raise FiteError("the subject has no training frames", path=subject.root / "train",
                        expected="one or more *.npz frames", found="none")
    return paths


def train_template(
    subject_dir: str | Path,
    run_dir: str | Path,
    config: TemplateTrainConfig | None = None,
    field_path: str | Path | None = None,
    field: WeightField | None = None,
    progress: bool = True,
    callback: Callable[[int, Mapping[str, float]], None] | None = None,
) -> TrainResult:
    """Train (or resume) the implicit template of one subject into ``run_dir``.

    Args:
        subject_dir: a subject folder (:mod:`fite_core.data.subject`) with ``train/`` frames.
        run_dir: the run folder; when it holds a checkpoint of the same config, training
            continues from it (``config.steps`` may be raised to train longer).
        config: defaults to the run's saved config, else the ``cpu`` profile.
        field_path: a skinning field ``.npz`` or name (:mod:`fite_core.template.fields`);
            default the config's ``field``.
        field: an already-loaded field object (overrides ``field_path``; tests, benchmarks).
        callback: called after every step with ``(step, metrics)`` (may raise to interrupt).

    Returns: :class:`TrainResult`.
    """
    run = RunFolder(run_dir)
    with run.lock(), contextlib.ExitStack() as stack:
        if config is None and run.config_path.exists():
            config = load_run_config(run.path)
        config = config or profile_config("cpu")
        if field_path is not None:
            config = dataclasses.replace(config, field=field_spec_text(field_path))
        elif field is not None and getattr(field, "kind", "") == "nearest":
            config = dataclasses.replace(config, field="nearest")
        if config.field == "learned":
            raise FiteError("a learned skinning field trains with "
                            "fite_core.template.train_ls.train_template_ls", field="field",
                            expected="diffused, nearest or a path", found="learned")
        subject = open_subject(subject_dir)
        body = subject.load_body()
        cfg, ckpt = prepare_run(run, subject_dir, config, (RUN_FORMAT,))
        stack.enter_context(torch_threads(cfg.threads))
        device = default_device()
        paths = training_frames(subject, cfg)
        if field is None:
            field, _ = resolve_field(body, run.path, cfg.field, progress,
                                     cfg.field_resolution)
        check_field_body(field, body, subject.root / "subject.toml")
        cache = run.path / "cache"
        init_bones = cfg.init_bones

        t0 = time.perf_counter()
        stats: dict[str, float] = {"search_s": 0.0, "searched": 0.0, "no_candidate": 0.0,
                                   "no_candidate_inside": 0.0, "frames": float(len(paths))}
        pools = []
        for i, p in enumerate(progress_bar(paths, "template: samples + correspondences",
                                           quiet=not progress)):
            pool, st = build_frame_pool(subject, p, i, body, field, cfg.search, cfg.seed,
                                        cache, init_bones, cfg.pool_draws, cfg.samples,
                                        search=cfg.cache_correspondences)
            for k, v in st.items():
                stats[k] = stats.get(k, 0.0) + v
            pools.append(pool)
        evals = eval_pools(subject, body, field, cfg.search, cfg.samples, cfg.seed, cache,
                           cfg.eval_frames, cfg.eval_points) if cfg.eval_frames else []
        prep_s = time.perf_counter() - t0
        stats["pool_points"] = float(sum(p.points.shape[0] for p in pools))

        net = build_network(cfg, body, pools).to(device)
        opt = torch.optim.Adam(net.param_groups(cfg.lr), lr=cfg.lr)
        step, elapsed = 0, 0.0
        if ckpt is not None:
            net.load_state_dict(ckpt["model"])
            opt.load_state_dict(ckpt["optimizer"])
            step, elapsed = int(ckpt["step"]), float(ckpt["elapsed"])
            torch.set_rng_state(ckpt["rng"])
        stats["cond_directions"] = float(
            torch.linalg.matrix_rank(net.cond_projector, hermitian=True))

        def step_fn(s: int) -> dict[str, float]:
            net.train()
            loss, biou = train_step(net, opt, pools, cfg, s, field, init_bones, device)
            return {"loss": loss, "train_iou": biou}

        def log_extra(done: int) -> dict[str, Any]:
            extra: dict[str, Any] = {"lr": lr_at(cfg, done - 1)}
            if evals and (done % cfg.eval_every == 0 or done == cfg.steps):
                net.eval()
                extra["iou"] = occupancy_iou(net, evals, device)
            return extra

        result = run_loop(
            run, start=step, total=cfg.steps, step_fn=step_fn,
            state_fn=lambda n, t: checkpoint_state(net, opt, n, t, cfg),
            log_every=cfg.log_every, checkpoint_every=cfg.checkpoint_every,
            desc="template: training", elapsed=elapsed,
            start_info={"prep_s": prep_s, "frames": len(pools),
                        "pool_points": int(stats["pool_points"])},
            log_extra=log_extra, done_extra=lambda: {"prep_s": prep_s},
            callback=callback, progress=progress)
    rec = result.record
    loss = rec.get("loss")
    return TrainResult(run.path, result.step, float("nan") if loss is None else float(loss),
                       rec.get("iou"), prep_s, result.elapsed, stats)


def load_trained_network(run_dir: str | Path) -> tuple[OccupancyNetwork, TemplateTrainConfig,
                                                       dict[str, Any]]:
    """The network of a run's latest checkpoint (stage one or FITE-LS), its config and the
    checkpoint dict."""
    run = RunFolder(run_dir)
    if not run.path.is_dir():
        raise FiteError("run folder not found", path=run.path)
    if not run.checkpoint_path.exists():
        raise FiteError("no checkpoint in the run folder (train first)",
                        path=run.checkpoint_path)
    ckpt = load_checkpoint_file(run.checkpoint_path, (RUN_FORMAT, LS_RUN_FORMAT))
    cfg = load_run_config(run.path)
    net = OccupancyNetwork(cfg.network)
    try:
        net.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError) as exc:
        raise FiteError("checkpoint does not match the run's network config",
                        path=run.checkpoint_path, field="model", found=str(exc)[:200]) from exc
    net.eval()
    return net, cfg, ckpt
