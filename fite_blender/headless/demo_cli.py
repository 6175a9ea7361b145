"""``fite demo``: the default avatar, posed with a held-out motion in headless Blender.

    fite demo                      # -> demo_out/fite_demo.blend, preview.png, metrics.json
    fite demo --retrain            # rebuild the shipped avatar from scratch first
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="pose the shipped avatar in Blender (the main job)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder")
    p.add_argument("--avatar", type=Path, default=None,
                   help="avatar folder (default: the shipped one)")
    p.add_argument("--retrain", action="store_true",
                   help="rebuild the default avatar with the project's own commands first")
    p.add_argument("--work", type=Path, default=Path("runs/demo"),
                   help="work folder for --retrain (steps already done are reused)")
    p.add_argument("--frames", type=int, default=4, help="frames in the preview strip")
    p.add_argument("--samples", type=int, default=8, help="Cycles samples per pixel")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from fite_blender.headless.demo import default_avatar_dir, retrain, run_demo
    from fite_core.cli.output import print_json

    t0 = time.perf_counter()
    avatar_dir = args.avatar or default_avatar_dir()
    if args.retrain:
        timings = retrain(args.work, avatar_dir)
        print_json({"retrain_seconds": timings})
        print(f"retrained the default avatar in {timings['total'] / 60:.1f} min -> {avatar_dir}")
    result = run_demo(avatar_dir, args.out, strip_frames=args.frames, samples=args.samples)
    s = result["scores"]
    print(f"fite demo: {result['frames']} frames x {result['points']} points in "
          f"{time.perf_counter() - t0:.0f} s | blend {result['blend']} | preview "
          f"{result['preview']} | metrics {result['metrics']} (d_cham x1e5 "
          f"{s['fite']['d_cham_x1e5']:.2f} vs LBS template {s['lbs_template']['d_cham_x1e5']:.2f},"
          f" S_cos {s['fite']['s_cos']:.3f})")
    return 0
