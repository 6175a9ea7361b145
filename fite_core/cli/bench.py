"""``fite bench``: the speed suite in one place, one JSON line per case.

Each case comes from the module that owns the work, and every figure sits beside a reference
measured in the same run (DESIGN.md section 10):

- ``skinning``: ``fite_core.skinning.bench_skinning`` (diffused-field solve, size, accuracy,
  query rate beside plain ``F.grid_sample`` on the same grid and points);
- ``template``: ``fite_core.implicit_train.bench_template`` (Broyden correspondence
  throughput, stage-one iterations with cached vs per-iteration search beside the plain MLP,
  farthest-point sampling);
- ``avatar``: ``fite_core.avatar.bench_avatar`` (posmap gather vs rasterising, U-Nets and
  decoder per frame, decoder FLOP/s against the dense matmul rate);
- ``animate``: end-to-end ``Avatar.pose`` per frame on a procedural motion, beside posing the
  same points by LBS alone and the dense matmul rate (measured here).
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import numpy as np
import torch

from fite_core.cli.common import print_json

SUITES: tuple[str, ...] = ("skinning", "template", "avatar", "animate")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="the speed suite: skinning, stage one, stage two, "
                                     "animation (JSON lines with same-run references)")
    p.add_argument("--only", default=",".join(SUITES),
                   help=f"comma list of suites to run (default all: {','.join(SUITES)})")
    p.add_argument("--skinning-res", default="32,64",
                   help="diffused-field resolutions to solve (ascending)")
    p.add_argument("--skinning-queries", type=int, default=200_000)
    p.add_argument("--template-steps", type=int, default=4,
                   help="stage-one iterations timed per mode")
    p.add_argument("--avatar-profiles", default="cpu", help="stage-two profiles (cpu,paper)")
    p.add_argument("--avatar-points", default="10000", help="point counts, comma-separated")
    p.add_argument("--animate-points", type=int, default=10000)
    p.add_argument("--animate-frames", type=int, default=8)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave as is)")
    p.add_argument("--json", action="store_true", help="JSON lines only")
    p.set_defaults(func=_bench)


def matmul_gflops(n: int = 1024, reps: int = 5) -> float:
    """Dense float32 matmul rate (GFLOP/s) on the default device: the machine's reference."""
    from fite_core.cli.common import default_device

    dev = default_device()
    a, b = torch.randn(n, n, device=dev), torch.randn(n, n, device=dev)
    a @ b
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return 2.0 * n ** 3 * reps / (time.perf_counter() - t) / 1e9


def _emit(args: argparse.Namespace, rec: dict[str, Any]) -> None:
    if args.json:
        print_json(rec)
    else:
        head = rec.get("bench", "")
        body = ", ".join(f"{k}={v}" for k, v in rec.items() if k != "bench")
        print(f"[{head}] {body}", flush=True)


def bench_animate(points: int = 10000, frames: int = 8, profile: str = "cpu"
                  ) -> dict[str, Any]:
    """Per-frame ``Avatar.pose`` (frame by frame, as Blender's frame handler calls it) on
    ``frames`` of the built-in walk, beside LBS of the same template points and the matmul
    rate. The avatar has the ``profile``'s networks with untrained weights (speed only)."""
    from fite_core.avatar import (
        Avatar,
        SubjectState,
        bench_template,
        make_nets,
        profile_config,
    )
    from fite_core.avatar_nets import GEOM_CHANNELS
    from fite_core.cli.common import default_device
    from fite_core.evaluate import lbs_pose_points
    from fite_core.motion import procedural_motion
    from fite_core.posmap import PosmapConfig

    dev = default_device()
    cfg = profile_config(profile)
    template = bench_template(points)
    torch.manual_seed(0)
    nets = make_nets(cfg).to(dev)
    t0 = time.perf_counter()
    state = SubjectState("bench", template, np.arange(template.num_points),
                         PosmapConfig(resolution=cfg.resolution), dev)
    setup_s = time.perf_counter() - t0
    feats = torch.randn(state.num_points, GEOM_CHANNELS, device=dev) * 0.01
    avatar = Avatar(None, cfg, nets, [state], [feats], 0, dev)  # type: ignore[arg-type]
    seq = procedural_motion("walk", frames + 1)
    avatar.pose(seq.poses[:1], seq.transl[:1])  # warm-up
    t = time.perf_counter()
    for i in range(1, frames + 1):
        avatar.pose(seq.poses[i:i + 1], seq.transl[i:i + 1])
    pose_s = (time.perf_counter() - t) / frames
    idx = np.arange(template.num_points)
    lbs_pose_points(template, idx, seq.poses[:1], seq.transl[:1])
    t = time.perf_counter()
    for i in range(1, frames + 1):
        lbs_pose_points(template, idx, seq.poses[i:i + 1], seq.transl[i:i + 1])
    lbs_s = (time.perf_counter() - t) / frames
    return {"bench": "animate", "profile": profile, "device": dev.type,
            "points": int(template.num_points), "frames": frames,
            "resolution": cfg.resolution, "pose_frame_s": round(pose_s, 5),
            "fps": round(1.0 / pose_s, 2), "ref_lbs_frame_s": round(lbs_s, 6),
            "ratio_to_lbs": round(pose_s / max(lbs_s, 1e-9), 1),
            "setup_s": round(setup_s, 3)}


def _bench(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = [s for s in only if s not in SUITES]
    if unknown:
        from fite_core.errors import FiteError

        raise FiteError("unknown bench suite", field="--only", expected=f"some of {SUITES}",
                        found=str(unknown))
    t_all = time.perf_counter()
    _emit(args, {"bench": "reference", "matmul_gflops": round(matmul_gflops(), 1),
                 "threads": torch.get_num_threads(), "cpus": os.cpu_count(),
                 "load": round(os.getloadavg()[0], 2),
                 "cuda": torch.cuda.is_available()})
    missing: list[str] = []
    if "skinning" in only:
        try:
            from fite_core.skinning import bench_skinning
        except ImportError:
            missing.append("skinning: fite_core.skinning.bench_skinning")
        else:
            res = [int(r) for r in args.skinning_res.split(",") if r.strip()]
            for row in bench_skinning(res, n_query=args.skinning_queries):
                _emit(args, {"bench": "skinning", **row})
    if "template" in only:
        from fite_core.implicit_train import bench_template

        rows = bench_template(steps=args.template_steps,
                              threads=args.threads or max(1, torch.get_num_threads()))
        for row in rows:
            _emit(args, {"bench": "template", **row})
    if "avatar" in only:
        try:
            from fite_core.avatar import bench_avatar
        except ImportError:
            missing.append("avatar: fite_core.avatar.bench_avatar")
        else:
            profiles = tuple(p for p in args.avatar_profiles.split(",") if p)
            counts = tuple(int(p) for p in args.avatar_points.split(",") if p)
            for row in bench_avatar(profiles, counts, frames=2):
                _emit(args, {**row, "bench": "avatar"})
    if "animate" in only:
        _emit(args, bench_animate(args.animate_points, args.animate_frames))
    _emit(args, {"bench": "suite", "total_s": round(time.perf_counter() - t_all, 1),
                 "suites": only, "missing": missing})
    return 0
