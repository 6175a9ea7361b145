"""Body-fitting speed (``fite bench --only fit``): one whole :func:`fit_scans` on a synthetic
scan, its seconds per stage beside references measured in the same run.

The scan is the open body itself, shaped and posed (the last frame of a built-in motion,
turned about the up axis), as a mesh in body space: what ``fite scan fit`` gets from a
bare-body PLY. A fit's cost hardly depends on what the scan shows, since its sample and
vertex counts are fixed by :class:`~fite_core.fitting.fit.ScanFitConfig`; most of it is
nearest-neighbour searches in k-d trees (docs/design.md §12.2). So the references are the
dense matmul rate and the k-d tree query rate of one alignment row's search (a tree of
``body_points`` body vertices queried by ``coarse_points`` scan samples, 8 neighbours each),
both measured now: a fit that takes longer on a slower day does so beside slower references.
The fit's errors against the true body come with it (:func:`fite_core.eval.fitting.fit_errors`),
so a faster fit that fits worse shows in the same row.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import torch

from fite_core.bench.reference import matmul_gflops
from fite_core.body.lbs import pose_body, turned_about_up
from fite_core.body.model import BodyModel
from fite_core.data.scans import Scan, mesh_vertex_normals
from fite_core.eval.fitting import fit_errors
from fite_core.fitting.fit import NEIGHBOURS, ScanFitConfig, fit_scans, scan_targets
from fite_core.motion.builtin import procedural_motion

#: the bench's scan: a tall and thin body kicking, turned 35 degrees (one of the fitting
#: table's bare scans, docs/results.md "Body fitting on synthetic scans")
SHAPE = "height=0.7,weight=0.2,muscle=0.4"
MOTION = "kick"
YAW_DEG = 35.0
#: frames of the motion; the scan is its last
FRAMES = 60


def kdtree_queries_per_s(tree_points: int, queries: int, k: int = NEIGHBOURS, reps: int = 20,
                         seed: int = 0) -> float:
    """k-nearest-neighbour queries per second (scipy's ``cKDTree``, one thread): a tree of
    ``tree_points`` points on a body-sized blob queried by ``queries`` points around it."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    scale = np.array([0.25, 0.85, 0.15])
    tree = cKDTree(rng.normal(size=(tree_points, 3)) * scale)
    q = rng.normal(size=(queries, 3)) * scale
    tree.query(q, k=k)
    t = time.perf_counter()
    for _ in range(reps):
        tree.query(q, k=k)
    return queries * reps / (time.perf_counter() - t)


def bench_scan(body: BodyModel, shape: str = SHAPE, motion: str = MOTION,
               yaw_deg: float = YAW_DEG) -> tuple[Scan, BodyModel, np.ndarray, np.ndarray]:
    """The bench's scan: ``(scan, true body, true pose [72], true transl [3])``."""
    assert body.shape_space is not None
    true = body.shaped(body.shape_space.parse(shape))
    seq = procedural_motion(motion, FRAMES)
    pose, transl, _ = turned_about_up(true, seq.poses[-1], seq.transl[-1], yaw_deg)
    verts = pose_body(true, pose[None], transl[None]).vertices[0].numpy().astype(np.float32)
    faces = true.faces.astype(np.int64)
    scan = Scan(path=f"<bench: {motion}, {shape}, yaw {yaw_deg:g}>", format="ply",
                vertices=verts, faces=faces, normals=mesh_vertex_normals(verts, faces),
                colors=None, unit="m", up="y", scale=1.0)
    return scan, true, pose, transl


def bench_fit(cfg: ScanFitConfig | None = None, body: BodyModel | None = None
              ) -> list[dict[str, Any]]:
    """Rows ``reference`` (matmul GFLOP/s, k-d tree queries/s of one alignment row's search,
    threads, load) and ``fit`` (seconds of the whole fit and per stage, with its errors
    against the true body in cm). ``cfg``: the fit's schedule (default the default)."""
    from fite_core.body.files import load_body

    cfg = cfg or ScanFitConfig()
    body = body or load_body("open")
    ref = {"case": "reference", "matmul_gflops": round(matmul_gflops(), 1),
           "kdtree_queries_per_s": round(kdtree_queries_per_s(cfg.body_points,
                                                              cfg.coarse_points)),
           "threads": torch.get_num_threads(), "load": round(os.getloadavg()[0], 2)}
    scan, true, pose, transl = bench_scan(body)
    t0 = time.perf_counter()
    targets = scan_targets([scan], cfg, ["bench"])
    targets_s = time.perf_counter() - t0
    stages: dict[str, float] = {}  # the seconds up to each step go to that step's stage

    def progress(stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        stages[stage] = stages.get(stage, 0.0) + now - last[0]
        last[0] = now

    last = [time.perf_counter()]
    result = fit_scans(targets, body, cfg, progress=progress)
    err = fit_errors(result.body, result.poses[0], result.transls[0], true, pose, transl)
    fit = {"case": "fit", "scan": scan.path, "fit_s": result.fit_s,
           "targets_s": round(targets_s, 2),
           "stage_s": {k: round(v, 2) for k, v in stages.items()},
           "surface_cm": round(100 * err["surface_m"], 3),
           "joints_cm": round(100 * err["joint_m"], 3),
           "height_cm": round(100 * err["height_m"], 3)}
    return [ref, fit]
