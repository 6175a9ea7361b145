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
it writes the same run folder as :func:`fite_core.template.train.train_template` (so
:func:`fite_core.template.extract.extract_run` extracts it with the learned field) plus
``skinning.toml`` (:class:`~fite_core.skinning.learned.LearnedSkinningConfig`) and
``skinning_field.npz``.

Shapes: ``N`` points, ``K`` candidates, 24 joints.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from fite_core.data.subject import open_subject
from fite_core.device import default_device
from fite_core.fileio import load_config, save_config
from fite_core.progress import progress as progress_bar
from fite_core.runs import RunFolder, run_loop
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
from fite_core.template.config import TemplateTrainConfig, load_run_config, profile_config
from fite_core.template.correspondences import (
    aggregate_occupancy,
    implicit_correspondences,
    search_correspondences,
)
from fite_core.template.samples import build_frame_pool
from fite_core.template.train import (
    LS_RUN_FORMAT,
    build_network,
    checkpoint_state,
    lr_at,
    prepare_run,
    training_frames,
)

_SAMPLES_ONLY = SimpleNamespace(field_id="learned-skinning")


def ls_train_step(net: Any, field: LearnedSkinningField, opt: torch.optim.Optimizer,
                  pools: list[Any], cfg: TemplateTrainConfig, ls_cfg: LearnedSkinningConfig,
                  step: int, targets: BodyWeightTargets, device: torch.device) -> dict[str, float]:
    """One joint step: re-search the batch's correspondences under the current field, attach
    implicit gradients, aggregate occupancy, BCE (+ the early body-weight term). Returns
    ``{"loss", "bce", "body", "valid"}``."""
    g = torch.Generator().manual_seed(cfg.seed * 7_919 + step)
    fidx = torch.randint(len(pools), (cfg.batch_frames,), generator=g).tolist()
    bones = tuple(int(b) for b in cfg.init_bones)
    probs, occs, valid_frac = [], [], []
    for fi in fidx:
        pool = pools[fi]
        pidx = torch.randint(pool.points.shape[0], (cfg.points_per_frame,), generator=g)
        xd = pool.points[pidx].to(device)
        tfs, transl = pool.tfs.to(device), pool.transl.to(device)
        c = search_correspondences(field, xd, tfs, transl, bones, cfg.search)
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




def train_template_ls(subject_dir: str | Path, run_dir: str | Path,
                      config: TemplateTrainConfig | None = None,
                      ls_config: LearnedSkinningConfig | None = None, progress: bool = True,
                      callback: Callable[[int, Mapping[str, float]], None] | None = None,
                      ) -> dict[str, Any]:
    """Stage one with a jointly learned skinning field (FITE-LS), into ``run_dir``.

    ``config`` is stage one's :class:`TemplateTrainConfig` (default: the run's saved one,
    else the ``cpu`` profile); ``ls_config`` the skinning network's (default: the run's
    ``skinning.toml``, else the profile's), whose ``steps`` and ``points_per_frame`` (when
    > 0) replace stage one's. Correspondences are searched again every step under the
    current field (only the occupancy samples are cached). Resumes from the run's checkpoint
    when both configs match it. Writes ``config.toml``, ``skinning.toml``, ``checkpoint.pt``,
    ``log.jsonl``, ``subject.txt`` and, at the end, ``skinning_field.npz``. ``callback`` is
    called after every step with ``(step, metrics)`` (may raise to interrupt).

    Returns ``{"run_dir", "step", "loss", "prep_s", "train_s", "pretrain_loss"}``.
    """
    run = RunFolder(run_dir)
    with run.lock():
        if config is None:
            config = load_run_config(run.path) if run.config_path.exists() else \
                profile_config("cpu")
        if ls_config is None:
            ls_path = run.path / SKINNING_CONFIG_FILE
            ls_config = load_config(LearnedSkinningConfig, ls_path) if ls_path.exists() \
                else ls_profile_config(config.profile if config.profile in LS_PROFILES
                                       else "cpu")
        over = {k: int(getattr(ls_config, k)) for k in ("steps", "points_per_frame")
                if getattr(ls_config, k) > 0}
        config = dataclasses.replace(config, cache_correspondences=False, field="learned",
                                     **over)
        subject = open_subject(subject_dir)
        body = subject.load_body()
        cfg, ckpt = prepare_run(run, subject_dir, config, (LS_RUN_FORMAT,),
                                {"skinning_config": dataclasses.asdict(ls_config)})
        save_config(ls_config, run.path / SKINNING_CONFIG_FILE)
        device = default_device()
        paths = training_frames(subject, cfg)

        t0 = time.perf_counter()
        field = learned_field_for_body(body, ls_config).to(device)
        pre_losses: list[float] = []
        if ckpt is None:
            pre_losses = pretrain_on_body(field, body, progress=progress)
        # samples only (no cached correspondences: the field changes every step)
        pools = []
        for i, p in enumerate(progress_bar(paths, "template-LS: samples", quiet=not progress)):
            pool, _ = build_frame_pool(subject, p, i, body, _SAMPLES_ONLY, cfg.search, cfg.seed,
                                       run.path / "cache", cfg.init_bones, cfg.pool_draws,
                                       cfg.samples, search=False)
            pools.append(pool)
        prep_s = time.perf_counter() - t0

        net = build_network(cfg, body, pools).to(device)
        opt = torch.optim.Adam(net.param_groups(cfg.lr) + [
            {"params": list(field.parameters()), "lr": ls_config.lr,
             "lr_mult": ls_config.lr / cfg.lr}])
        step, elapsed = 0, 0.0
        if ckpt is not None:
            net.load_state_dict(ckpt["model"])
            field.load_state_dict(ckpt["skinning"])
            opt.load_state_dict(ckpt["optimizer"])
            step, elapsed = int(ckpt["step"]), float(ckpt["elapsed"])
        targets = BodyWeightTargets(body, ls_config.pretrain_noise)
        ls_cfg = ls_config

        def step_fn(s: int) -> dict[str, float]:
            net.train()
            return ls_train_step(net, field, opt, pools, cfg, ls_cfg, s, targets, device)

        def state_fn(n: int, t: float) -> dict[str, Any]:
            return checkpoint_state(net, opt, n, t, cfg, format=LS_RUN_FORMAT,
                                    skinning=field.state_dict(),
                                    skinning_config=dataclasses.asdict(ls_cfg))

        result = run_loop(
            run, start=step, total=cfg.steps, step_fn=step_fn, state_fn=state_fn,
            log_every=cfg.log_every, checkpoint_every=cfg.checkpoint_every,
            desc="template-LS: training", elapsed=elapsed,
            start_info={"prep_s": prep_s, "frames": len(pools),
                        "pretrain_loss": pre_losses[-1] if pre_losses else None},
            done_extra=lambda: {"prep_s": prep_s}, callback=callback, progress=progress)
        if result.done:
            field.cpu().save(run.path / SKINNING_FIELD_FILE)
    loss = result.record.get("loss")
    return {"run_dir": run.path, "step": result.step,
            "loss": float("nan") if loss is None else float(loss), "prep_s": prep_s,
            "train_s": result.elapsed, "pretrain_loss": pre_losses[-1] if pre_losses else None}
