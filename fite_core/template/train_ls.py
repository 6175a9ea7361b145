"""FITE-LS: a learned skinning field trained jointly with the implicit template (SNARF-style).

The ablation of paper B.2 ("Diffused skinning"): instead of the fixed diffused field, stage one
learns its skinning network together with the occupancy network, as SNARF does. The skinning
network maps a canonical point to 24 weights, ``w(x_c) = softmax(scale * MLP(x_c))``; it starts
from (is pretrained on) the minimal body's own weights.

Because the field now has parameters ``theta``, a canonical correspondence ``x_c`` of a posed
point ``x_d`` (the root of ``f(x_c, theta) = LBS(x_c; w_theta(x_c)) - x_d = 0``) depends on
``theta``. The root finder runs without gradients; the gradient comes from the implicit
function theorem at the root::

    d x_c / d theta = -J^{-1} d LBS / d theta,      d x_c / d x_d = J^{-1},
    J = d LBS / d x_c = sum_j w_j R_j + sum_j (T_j x_c) (grad w_j)^T       [3, 3]

implemented by :class:`ImplicitCorrespondence` (a ``torch.autograd.Function`` whose backward
is exactly the two products above). :func:`train_template_ls` is stage one with this field:
it writes the same run folder as ``fite_core.implicit_train.train_template`` (so
``fite_core.extract.extract_run(run, out, field=load_learned_field(run))`` extracts it) plus
``skinning.toml`` (:class:`LearnedSkinningConfig`) and ``skinning_field.npz``.

Shapes: ``N`` points, ``K`` candidates, 24 joints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fite_core.data.subject import select_frames
from fite_core.errors import FiteError
from fite_core.fileio import atomic_path, load_config, save_config, write_text_atomic
from fite_core.skinning.learned import (
    LS_PROFILES,
    SKINNING_CONFIG_FILE,
    SKINNING_FIELD_FILE,
    BodyWeightTargets,
    LearnedSkinningConfig,
    LearnedSkinningField,
    body_weight_loss,
    learned_field_for_body,
    ls_profile_config,
    pretrain_on_body,
)
from fite_core.template.correspondences import implicit_correspondences

RUN_FORMAT = "fite-template-ls-run-1"

_SAMPLES_ONLY = SimpleNamespace(field_id="learned-skinning")
"""What :func:`train_template_ls` hands stage one's sample builder in place of a field (no
search: only the ``field_id`` of the cache key is read, and it must not change as the field
trains)."""



def _append(path: Path, rec: dict[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as fh:
        fh.write(json.dumps(rec) + "\n")



def _save_checkpoint(path: Path, net: nn.Module, field: LearnedSkinningField,
                     opt: torch.optim.Optimizer, step: int, elapsed: float,
                     cfg: Any, ls_cfg: LearnedSkinningConfig) -> None:
    state = {"model": net.state_dict(), "skinning": field.state_dict(),
             "optimizer": opt.state_dict(), "step": step, "rng": torch.get_rng_state(),
             "elapsed": elapsed,
             "config": {k: list(v) if isinstance(v, tuple) else v
                        for k, v in dataclasses.asdict(cfg).items()},
             "skinning_config": dataclasses.asdict(ls_cfg), "format": RUN_FORMAT}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)



def ls_train_step(net: Any, field: LearnedSkinningField, opt: torch.optim.Optimizer,
                  pools: list[Any], cfg: Any, ls_cfg: LearnedSkinningConfig, step: int,
                  targets: BodyWeightTargets, device: torch.device) -> dict[str, float]:
    """One joint step: re-search the batch's correspondences under the current field, attach
    implicit gradients, aggregate occupancy, BCE (+ the early body-weight term). Returns
    ``{"loss", "bce", "body", "valid"}``."""
    from fite_core.template.correspondences import aggregate_occupancy, search_correspondences
    from fite_core.template.train import lr_at

    g = torch.Generator().manual_seed(cfg.seed * 7_919 + step)
    fidx = torch.randint(len(pools), (cfg.batch_frames,), generator=g).tolist()
    bones = tuple(int(b) for b in cfg.init_bones)
    probs, occs, valid_frac = [], [], []
    for fi in fidx:
        pool = pools[fi]
        pidx = torch.randint(pool.points.shape[0], (cfg.points_per_frame,), generator=g)
        xd = pool.points[pidx].to(device)
        tfs, transl = pool.tfs.to(device), pool.transl.to(device)
        c = search_correspondences(field, xd, tfs, transl, bones, cfg.search())
        valid = c.valid
        k = valid.shape[1]
        logits = torch.zeros(valid.shape, device=device)
        if bool(valid.any()):
            xd_rep = xd[:, None].expand(-1, k, -1)[valid]
            xc = implicit_correspondences(field, c.xc[valid], xd_rep, tfs, transl)
            emb = net.embed(pool.cond.to(device))
            vals = net(xc, cond_emb=emb.expand(xc.shape[0], -1))
            logits = logits.masked_scatter(valid, vals)
        probs.append(aggregate_occupancy(logits, valid, "softmax", cfg.soft_blend))
        occs.append(pool.occ[pidx].to(device))
        valid_frac.append(float(valid.any(1).float().mean()))
    prob, occ = torch.cat(probs), torch.cat(occs)
    bce = F.binary_cross_entropy(prob.clamp(1e-6, 1 - 1e-6), occ)
    loss = bce
    body_term = torch.zeros((), device=device)
    if ls_cfg.lambda_body > 0 and step < ls_cfg.body_weight_fraction * cfg.steps:
        pts, tgt = targets.sample(ls_cfg.body_points, g)
        body_term = body_weight_loss(field, pts, tgt)
        loss = loss + ls_cfg.lambda_body * body_term
    lr = lr_at(cfg, step)
    for group in opt.param_groups:  # the occupancy network's groups, then the skinning field
        group["lr"] = lr * group.get("lr_mult", 1.0)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return {"loss": float(loss.item()), "bce": float(bce.item()),
            "body": float(body_term.item()), "valid": float(np.mean(valid_frac))}



def train_template_ls(subject_dir: str | Path, run_dir: str | Path, config: Any = None,
                      ls_config: LearnedSkinningConfig | None = None, progress: bool = True
                      ) -> dict[str, Any]:
    """Stage one with a jointly learned skinning field (FITE-LS), into ``run_dir``.

    ``config`` is stage one's ``TemplateTrainConfig`` (default: the run's saved one, else the
    ``cpu`` profile); correspondences are re-searched every step under the current field
    (nothing is cached but the occupancy samples). Resumes from ``RUN/checkpoint.pt``.
    Writes ``config.toml``, ``skinning.toml``, ``checkpoint.pt``, ``log.jsonl``,
    ``subject.txt`` and, at the end, ``skinning_field.npz``.

    Returns ``{"run_dir", "step", "loss", "prep_s", "train_s", "pretrain_loss"}``.
    """
    from fite_core.data.subject import filter_motions, open_subject
    from fite_core.device import default_device
    from fite_core.progress import progress as bar
    from fite_core.runs import CHECKPOINT_FILE, CONFIG_FILE, LOG_FILE
    from fite_core.template.samples import build_frame_pool
    from fite_core.template.train import (
        build_network,
        load_checkpoint,
        load_run_config,
        profile_config,
    )

    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    if config is None:
        config = load_run_config(run) if (run / CONFIG_FILE).exists() else profile_config("cpu")
    cfg = dataclasses.replace(config, cache_correspondences=False)
    if ls_config is None and (run / SKINNING_CONFIG_FILE).exists():
        ls_config = load_config(LearnedSkinningConfig, run / SKINNING_CONFIG_FILE)
    if ls_config is not None:
        over = {k: int(getattr(ls_config, k)) for k in ("steps", "points_per_frame")
                if getattr(ls_config, k) > 0}
        cfg = dataclasses.replace(cfg, **over)
    if ls_config is None:
        ls_path = run / SKINNING_CONFIG_FILE
        ls_config = load_config(LearnedSkinningConfig, ls_path) if ls_path.exists() \
            else ls_profile_config(cfg.profile if cfg.profile in LS_PROFILES else "cpu")
    device = default_device()
    subject = open_subject(subject_dir)
    body = subject.load_body()
    paths = select_frames(filter_motions(subject.frame_paths("train"), cfg.train_motions),
                          cfg.max_train_frames)
    if not paths:
        raise FiteError("the subject has no training frames", path=subject.root / "train",
                        expected="one or more *.npz frames", found="none")
    save_config(cfg, run / CONFIG_FILE)
    save_config(ls_config, run / SKINNING_CONFIG_FILE)
    write_text_atomic(run / "subject.txt", str(Path(subject_dir).resolve()) + "\n")

    t0 = time.perf_counter()
    field = learned_field_for_body(body, ls_config).to(device)
    ckpt_path = run / CHECKPOINT_FILE
    ckpt = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    if ckpt is not None and ckpt.get("format") != RUN_FORMAT:
        raise FiteError("the run folder holds a checkpoint of another kind of run",
                        path=ckpt_path, field="format", expected=RUN_FORMAT,
                        found=str(ckpt.get("format")))
    pre_losses: list[float] = []
    if ckpt is None:
        pre_losses = pretrain_on_body(field, body, progress=progress)
    # samples only (no cached correspondences: the field changes every step)
    pools = []
    for i, p in enumerate(bar(paths, "template-LS: samples", quiet=not progress)):
        pool, _ = build_frame_pool(subject, p, i, body, _SAMPLES_ONLY, cfg, run / "cache",
                                   tuple(int(b) for b in cfg.init_bones), cfg.pool_draws,
                                   cfg.samples(), search=False)
        pools.append(pool)
    prep_s = time.perf_counter() - t0

    net = build_network(cfg, body).to(device)
    opt = torch.optim.Adam(net.param_groups(cfg.lr) + [
        {"params": list(field.parameters()), "lr": ls_config.lr,
         "lr_mult": ls_config.lr / cfg.lr}])
    step, elapsed = 0, 0.0
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
        field.load_state_dict(ckpt["skinning"])
        opt.load_state_dict(ckpt["optimizer"])
        step, elapsed = int(ckpt["step"]), float(ckpt["elapsed"])
    log_path = run / LOG_FILE
    if step == 0:
        write_text_atomic(log_path, "")
        _append(log_path, {"event": "start", "step": 0, "total": cfg.steps, "loss": math.nan,
                           "time": 0.0, "prep_s": prep_s, "frames": len(pools),
                           "pretrain_loss": pre_losses[-1] if pre_losses else None})
    targets = BodyWeightTargets(body, ls_config.pretrain_noise)
    t_start = time.perf_counter() - elapsed
    last: dict[str, float] = {"loss": math.nan}
    acc: dict[str, float] = {}
    n_acc = 0
    for s in bar(range(step, cfg.steps), "template-LS: training", total=cfg.steps - step,
                 quiet=not progress):
        net.train()
        out = ls_train_step(net, field, opt, pools, cfg, ls_config, s, targets, device)
        for k, v in out.items():
            acc[k] = acc.get(k, 0.0) + v
        n_acc += 1
        step = s + 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            last = {k: v / n_acc for k, v in acc.items()}
            _append(log_path, {"step": step, "total": cfg.steps, "time":
                               time.perf_counter() - t_start, **last})
            acc, n_acc = {}, 0
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            _save_checkpoint(ckpt_path, net, field, opt, step, time.perf_counter() - t_start,
                             cfg, ls_config)
    train_s = time.perf_counter() - t_start
    field.cpu().save(run / SKINNING_FIELD_FILE)
    _append(log_path, {"event": "done", "step": step, "total": cfg.steps,
                       "loss": last.get("loss", math.nan), "time": train_s, "prep_s": prep_s})
    return {"run_dir": run, "step": step, "loss": last.get("loss", math.nan),
            "prep_s": prep_s, "train_s": train_s,
            "pretrain_loss": pre_losses[-1] if pre_losses else None}
