"""``fite bench``: the speed suite in one place, one JSON line per case.

Each case comes from the module that owns the work, and every figure sits beside a reference
measured in the same run (docs/design.md §11):

- ``skinning``: ``fite_core.skinning.bench_skinning`` (diffused-field solve, size, accuracy,
  query rate beside plain ``F.grid_sample`` on the same grid and points);
- ``template``: ``fite_core.bench.template.bench_template`` (Broyden correspondence
  throughput, stage-one iterations with cached vs per-iteration search beside the plain MLP,
  farthest-point sampling);
- ``avatar``: ``fite_core.bench.avatar.bench_avatar`` (posmap gather vs rasterising, U-Nets and
  decoder per frame, decoder FLOP/s against the dense matmul rate);
- ``animate``: end-to-end ``Avatar.pose`` per frame on a procedural motion, beside posing the
  same points by LBS alone and the dense matmul rate (measured here);
- ``fit``: ``fite_core.bench.fitting.bench_fit`` (one whole body fit of a synthetic scan, its
  seconds per stage and errors, beside the dense matmul and k-d tree query rates). Not in
  the default set: it takes about two minutes.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import torch

from fite_core.bench.avatar import bench_animate
from fite_core.bench.reference import matmul_gflops
from fite_core.cli.output import print_json

SUITES: tuple[str, ...] = ("skinning", "template", "avatar", "animate", "fit")
#: what ``--only`` runs when not given
DEFAULT_SUITES: tuple[str, ...] = ("skinning", "template", "avatar", "animate")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="the speed suite: skinning, stage one, stage two, "
                                     "animation (JSON lines with same-run references)")
    p.add_argument("--only", default=",".join(DEFAULT_SUITES),
                   help=f"comma list of suites to run, of {','.join(SUITES)} (default "
                        f"{','.join(DEFAULT_SUITES)})")
    p.add_argument("--skinning-res", default="32,64",
                   help="diffused-field resolutions to solve (ascending)")
    p.add_argument("--skinning-queries", type=int, default=200_000)
    p.add_argument("--template-steps", type=int, default=4,
                   help="stage-one iterations timed per mode")
    p.add_argument("--avatar-profiles", default="cpu", help="stage-two profiles (cpu,paper)")
    p.add_argument("--avatar-points", default="10000", help="point counts, comma-separated")
    p.add_argument("--animate-points", type=int, default=10000)
    p.add_argument("--animate-frames", type=int, default=8)
    p.add_argument("--fit-config", type=Path, default=None,
                   help="the fit suite's schedule: a TOML of ScanFitConfig values, as "
                        "`fite scan fit --config` takes (default the default)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave as is)")
    p.add_argument("--json", action="store_true", help="JSON lines only")
    p.set_defaults(func=_bench)




def _emit(args: argparse.Namespace, rec: dict[str, Any]) -> None:
    if args.json:
        print_json(rec)
    else:
        head = rec.get("bench", "")
        body = ", ".join(f"{k}={v}" for k, v in rec.items() if k != "bench")
        print(f"[{head}] {body}", flush=True)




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
            from fite_core.bench.skinning import bench_skinning
        except ImportError:
            missing.append("skinning: fite_core.skinning.bench_skinning")
        else:
            res = [int(r) for r in args.skinning_res.split(",") if r.strip()]
            for row in bench_skinning(res, n_query=args.skinning_queries):
                _emit(args, {"bench": "skinning", **row})
    if "template" in only:
        from fite_core.bench.template import bench_template

        rows = bench_template(steps=args.template_steps,
                              threads=args.threads or max(1, torch.get_num_threads()))
        for row in rows:
            _emit(args, {"bench": "template", **row})
    if "avatar" in only:
        try:
            from fite_core.bench.avatar import bench_avatar
        except ImportError:
            missing.append("avatar: fite_core.bench.avatar.bench_avatar")
        else:
            profiles = tuple(p for p in args.avatar_profiles.split(",") if p)
            counts = tuple(int(p) for p in args.avatar_points.split(",") if p)
            for row in bench_avatar(profiles, counts, frames=2):
                _emit(args, {**row, "bench": "avatar"})
    if "animate" in only:
        _emit(args, bench_animate(args.animate_points, args.animate_frames))
    if "fit" in only:
        from fite_core.bench.fitting import bench_fit
        from fite_core.fitting.fit import read_fit_config

        cfg = None if args.fit_config is None else read_fit_config(args.fit_config)
        for row in bench_fit(cfg):
            _emit(args, {"bench": "fit", **row})
    _emit(args, {"bench": "suite", "total_s": round(time.perf_counter() - t_all, 1),
                 "suites": only, "missing": missing})
    return 0
