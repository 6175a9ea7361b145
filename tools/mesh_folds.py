"""How much of an avatar's mesh output folds over on motions: the share of the mesh's area
turned over against the same mesh posed by plain LBS (``flipped_area_fraction``), with and
at each smoothing length of the mesh output's displacements (``--lengths``, metres; 0 =
the decoder's own), for each avatar and motion; one JSON line each.

    .venv/bin/python tools/mesh_folds.py --avatar fite_core/assets/demo_avatar \
        --motions twist,lunge,kick,arm_raise --frames 60 --lengths 0,0.03

Where the avatar folder holds ``holdout.npz`` (the shipped demo avatar), the held-out
motion's point d_cham and S_cos come along.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np


def main() -> None:
    from fite_core.avatar.model import Avatar
    from fite_core.eval.metrics import flipped_area_fraction
    from fite_core.motion.files import load_motion

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--avatar", required=True, help="run folders, comma-separated")
    ap.add_argument("--motions", default="twist,lunge,kick,arm_raise",
                    help="motion files or built-in names, comma-separated")
    ap.add_argument("--frames", type=int, default=60, help="frames per built-in motion")
    ap.add_argument("--lengths", default="0,0.03",
                    help="smoothing lengths in metres, comma-separated")
    args = ap.parse_args()
    lengths = [float(x) for x in args.lengths.split(",")]
    for run in args.avatar.split(","):
        av = Avatar.load(run)
        av.config = dataclasses.replace(av.config, mesh_smooth_length=0.0)  # the raw decoder
        faces = av.mesh_faces
        for spec in args.motions.split(","):
            motion = load_motion(spec, frames=args.frames).retarget(
                np.asarray(av.template.body_joints[0]))
            poses, transl = motion.poses, motion.transl
            row = {"avatar": run, "motion": spec, "frames": len(poses)}
            raw, lbs = av.pose_mesh_and_lbs(poses, transl)  # decoded once, smoothed below
            for length in lengths:
                mesh = av.smooth_mesh(raw, lbs, length)
                share = np.mean([flipped_area_fraction(m, r, faces)
                                 for m, r in zip(mesh, lbs, strict=True)])
                row[f"flipped_pct_{length:g}_m"] = round(100 * float(share), 3)
            print(json.dumps(row), flush=True)
        holdout = Path(run) / "holdout.npz"
        if holdout.exists():
            from fite_blender.headless.demo import Holdout, score

            s = score(av, Holdout.load(holdout))
            print(json.dumps({"avatar": run, "motion": s["motion"], "frames": s["frames"],
                              "d_cham_x1e5": round(s["fite"]["d_cham_x1e5"], 3),
                              "s_cos": round(s["fite"]["s_cos"], 4)}), flush=True)


if __name__ == "__main__":
    main()
