"""The artist path in one picture: a scan, the body fitted under it, the template stage one
learned from it, and the scan avatar in three poses of a motion it never saw (matplotlib).

    .venv/bin/python tools/figure_scan_avatar.py --fit runs/scan_eval/fit_1 \
        --avatar runs/scan_eval/scans_1_prior --motion kick --frames 30,60,90 \
        --out docs/images/scan_avatar.png

Top row: the scan (the fit's first frame), the fitted body over it, the canonical template;
then FITE's points at each frame of ``--motion`` (a built-in name or a motion file, put on
the avatar's body as ``fite animate`` does). Bottom row, under the poses: the mesh output.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from figure_avatar import draw_panel, save_figure  # noqa: E402


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fite_core.avatar.model import Avatar
    from fite_core.data.subject import open_subject
    from fite_core.geometry.ply import read_ply
    from fite_core.motion.files import load_motion

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--fit", required=True, type=Path, help="a fite scan fit folder")
    ap.add_argument("--avatar", required=True, type=Path, help="its fite scan avatar run")
    ap.add_argument("--motion", default="kick")
    ap.add_argument("--frames", default="30,60,90")
    ap.add_argument("--points", type=int, default=20000,
                    help="points drawn per pose (more than trained: sampled on the template)")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    frames = [int(f) for f in args.frames.split(",")]
    subject = open_subject(args.fit)
    path = subject.frame_paths("train")[0]
    scan = subject.load_frame(path)
    fitted = read_ply(args.fit / "fitted" / f"{path.stem}.ply")
    fv, ff = np.asarray(fitted.vertices, np.float64), np.asarray(fitted.faces, np.int64)
    av = Avatar.load(args.avatar)
    tpl = av.template
    seq = load_motion(args.motion, frames=max(frames) + 1)
    seq = seq.retarget(np.asarray(tpl.body_joints[0]))
    poses, transl = seq.poses[frames].astype(np.float32), seq.transl[frames].astype(np.float32)
    pts, nrm = av.pose(poses, transl, points=args.points)
    meshes = av.pose_mesh(poses, transl)
    cols = 3 + len(frames)
    fig = plt.figure(figsize=(2.4 * cols, 9.6))
    c0 = scan.scan_pc.mean(0)
    draw_panel(fig, 2, cols, 1, "1. the scan", c0, scan.scan_pc, scan.scan_n)
    draw_panel(fig, 2, cols, 2, "2. body fitted under it", c0, scan.scan_pc, scan.scan_n,
               mesh=(fv, ff), colour="Blues")
    tv = np.asarray(tpl.mesh_vertices, np.float64)
    draw_panel(fig, 2, cols, 3, "3. template (stage one)", tv.mean(0),
               mesh=(tv, np.asarray(tpl.mesh_faces)))
    for i, f in enumerate(frames):
        centre = pts[i].mean(0)
        draw_panel(fig, 2, cols, 4 + i, f"4. {args.motion} frame {f}: {args.points} points",
                   centre, pts[i], nrm[i])
        draw_panel(fig, 2, cols, cols + 4 + i, f"{args.motion} frame {f}: mesh", centre,
                   mesh=(meshes[i], av.mesh_faces))
    save_figure(fig, args.out, dpi=100, hspace=0.05)


if __name__ == "__main__":
    main()
