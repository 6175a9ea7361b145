"""Render a trained avatar's points and template-topology mesh at a few poses (matplotlib).

    .venv/bin/python tools/figure_avatar.py --avatar runs/demo/avatar_run \
        --subject runs/demo/dress --split test --frames 30,40 --out docs/images/avatar_mesh.png

Each column is one frame of the subject's split: the simulated scan, FITE's points and the
mesh output (faces the mesh mask keeps), seen from the front.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from fite_core.avatar.model import Avatar
    from fite_core.data.subject import load_subject_frames
    from fite_core.geometry.mesh import face_normals

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--avatar", required=True, type=Path)
    ap.add_argument("--subject", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--frames", default="30,40")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    av = Avatar.load(args.avatar)
    data = load_subject_frames(args.subject, args.split)
    frames = [int(f) for f in args.frames.split(",")]
    fig = plt.figure(figsize=(2.4 * len(frames) * 3, 4.8))
    light = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])
    for c, i in enumerate(frames):
        pose, transl = data.poses[i:i + 1], data.transl[i:i + 1]
        pts, nrm = av.pose(pose, transl)
        mv = av.pose_mesh(pose, transl)[0]
        faces = av.mesh_faces
        centre = data.points[i].mean(0)
        panels = [("scan", data.points[i], data.normals[i]), ("FITE points", pts[0], nrm[0]),
                  ("mesh output", None, None)]
        for r, (title, p, n) in enumerate(panels):
            ax = fig.add_subplot(1, 3 * len(frames), 3 * c + r + 1, projection="3d")
            if p is not None:
                shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
                ax.scatter(p[:, 0], -p[:, 2], p[:, 1], s=0.6, c=shade, cmap="gray", vmin=0,
                           vmax=1, linewidths=0)
            else:
                tri = mv[faces][:, :, [0, 2, 1]] * np.array([1, -1, 1])
                shade = 0.35 + 0.65 * np.clip(face_normals(mv, faces) @ light, 0, 1)
                ax.add_collection3d(Poly3DCollection(tri, facecolors=plt.cm.gray(shade),
                                                     linewidths=0))
            ax.set_xlim(centre[0] - 0.9, centre[0] + 0.9)
            ax.set_ylim(-centre[2] - 0.9, -centre[2] + 0.9)
            ax.set_zlim(centre[1] - 0.9, centre[1] + 0.9)
            ax.view_init(elev=5, azim=-90)
            ax.set_box_aspect((1, 1, 1), zoom=1.9)
            ax.set_axis_off()
            ax.set_title(f"{title}, frame {i}", fontsize=9)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95, wspace=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110, bbox_inches="tight")
    print(args.out)


if __name__ == "__main__":
    main()
