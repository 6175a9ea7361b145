"""Stage-one speed cases (``fite template bench``)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.bench.reference import matmul_gflops
from fite_core.body.lbs import body_in_canonical_pose, canonical_to_posed_transforms, pose_body
from fite_core.body.model import BodyModel
from fite_core.fileio import updated_config
from fite_core.template.correspondences import (
    ALL_BONES,
    TRAIN_INIT_BONES,
    search_correspondences,
)
from fite_core.template.network import pose_condition
from fite_core.template.samples import FramePool
from fite_core.template.train import TemplateTrainConfig, build_network, train_step
from fite_core.template.train import profile_config as template_profile

# ----------------------------------------------------------------------------- benchmark





def bench_template(field_path: str | Path | None = None, steps: int = 6, threads: int = 1,
                   body: BodyModel | None = None, frames: int = 4, points: int = 3000,
                   fps_sizes: tuple[int, ...] = (5000, 50000)) -> list[dict[str, Any]]:
    """Stage-one speed cases, one dict per case (``fite template bench``, ``fite bench``).

    Cases: ``reference`` (dense matmul GFLOP/s, same run), ``broyden_train_bones`` /
    ``broyden_all_bones`` (correspondence search throughput), ``train_iterations`` (the ``cpu``
    profile's iterations/s with cached correspondences vs a search every iteration, beside the
    plain-MLP network of the same width without the feature grid), ``fps`` (blocked vs exact
    farthest-point sampling and their uniformity). ``field_path``: a diffused field .npz;
    default a smooth analytic stand-in (``JointGaussianField``), so nothing is built.
    Samples are ``frames`` random poses of ``body`` (default the open body), ``points`` each.
    """
    from fite_core.body.files import load_body
    from fite_core.eval.metrics import uniformity_cv
    from fite_core.geometry.mesh import sample_mesh_surface, winding_numbers
    from fite_core.geometry.sampling import blocked_fps, farthest_point_sampling
    from fite_core.skinning.gaussian import JointGaussianField

    if threads:
        torch.set_num_threads(threads)
    body = body or load_body("open")
    if field_path:
        from fite_core.skinning.diffused import SkinningField

        field: Any = SkinningField.load(field_path, body=body)
        fname = "diffused"
    else:
        field, fname = JointGaussianField(body, 0.12), "joint-gaussian stand-in"
    rows: list[dict[str, Any]] = [{"case": "reference", "matmul_gflops":
                                   round(matmul_gflops(device=torch.device("cpu")), 1),
                                   "threads": torch.get_num_threads(), "field": fname}]
    cfg = template_profile("cpu")
    rng = np.random.default_rng(0)
    pools = []
    for f in range(frames):
        pose = np.zeros(72, np.float32)
        pose[3:] = rng.normal(0, 0.15, 69)
        posed = pose_body(body, pose[None]).vertices[0].numpy()
        pts, _, _ = sample_mesh_surface(posed, body.faces, points, seed=f)
        pts = pts + rng.normal(0, cfg.samples.sigma, pts.shape).astype(np.float32)
        occ = (winding_numbers(posed, body.faces, pts) > 0.5).astype(np.float32)
        tfs = canonical_to_posed_transforms(body, pose)[0]
        pools.append(FramePool(f"b{f}", torch.as_tensor(pts), torch.as_tensor(occ),
                               pose_condition(pose), tfs, torch.zeros(3)))
    for name, bones in (("train_bones", TRAIN_INIT_BONES), ("all_bones", ALL_BONES)):
        p = pools[0]
        t = time.perf_counter()
        c = search_correspondences(field, p.points, p.tfs, p.transl, bones, cfg.search)
        dt = time.perf_counter() - t
        rows.append({"case": f"broyden_{name}", "points": int(len(p.points)),
                     "candidates": len(bones), "seconds": round(dt, 3),
                     "points_per_s": round(len(p.points) / dt, 1),
                     "solves_per_s": round(len(p.points) * len(bones) / dt, 1),
                     "valid_fraction": round(float(c.valid.any(1).float().mean()), 4),
                     "roots_per_point": round(float(c.valid.sum(1).float().mean()), 3),
                     "steps": c.steps})
    cached = []
    for p in pools:
        c = search_correspondences(field, p.points, p.tfs, p.transl, TRAIN_INIT_BONES,
                                   cfg.search)
        cached.append(dataclasses.replace(p, xc=c.xc, valid=c.valid))
    dev = torch.device("cpu")

    def rate(run_cfg: TemplateTrainConfig, pl: list[FramePool], n: int) -> float:
        net = build_network(run_cfg, body)
        opt = torch.optim.Adam(net.param_groups(run_cfg.lr), lr=run_cfg.lr)
        train_step(net, opt, pl, run_cfg, 0, field, TRAIN_INIT_BONES, dev)
        t = time.perf_counter()
        for s in range(1, n + 1):
            train_step(net, opt, pl, run_cfg, s, field, TRAIN_INIT_BONES, dev)
        return n / (time.perf_counter() - t)

    mlp_cfg = updated_config(cfg, {"network": {"grid_res": 0, "width": 128, "depth": 6,
                                              "skip_layer": 3}})
    rates = {"cached": rate(cfg, cached, steps),
             "per_iteration": rate(cfg, pools, max(1, steps // 2)),
             "mlp_cached": rate(mlp_cfg, cached, steps)}
    rows.append({"case": "train_iterations", "profile": "cpu", "batch_frames": cfg.batch_frames,
                 "points_per_frame": cfg.points_per_frame, "width": cfg.network.width,
                 "depth": cfg.network.depth, "grid_res": cfg.network.grid_res,
                 "its_per_s_cached": round(rates["cached"], 3),
                 "its_per_s_per_iteration_search": round(rates["per_iteration"], 3),
                 "speedup": round(rates["cached"] / rates["per_iteration"], 2),
                 "ref_its_per_s_mlp_128x6_cached": round(rates["mlp_cached"], 3)})
    canon_np = body_in_canonical_pose(body)
    for n in fps_sizes:
        cand, _, _ = sample_mesh_surface(canon_np, body.faces, 4 * n, seed=1)
        ct = torch.as_tensor(cand)
        t = time.perf_counter()
        sel = blocked_fps(ct, n, blocks=max(1, min(256, n // 200)))
        tb = time.perf_counter() - t
        rec: dict[str, Any] = {"case": "fps", "n": n, "candidates": 4 * n,
                               "blocked_s": round(tb, 3),
                               "blocked_cv": round(uniformity_cv(cand[sel.numpy()]), 4),
                               "random_cv": round(uniformity_cv(cand[:n]), 4)}
        if n <= 10000:
            t = time.perf_counter()
            sel = farthest_point_sampling(ct, n)
            rec["exact_s"] = round(time.perf_counter() - t, 3)
            rec["exact_cv"] = round(uniformity_cv(cand[sel.numpy()]), 4)
        rows.append(rec)
    return rows
