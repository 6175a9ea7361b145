"""Render a trained avatar's points and template-topology mesh at a few poses (matplotlib).

    .venv/bin/python tools/figure_avatar.py --avatar runs/demo/avatar_run \
        --subject runs/demo/dress --split test --frames 30,40 --out docs/images/avatar_mesh.png

Each frame of the subject's split takes three columns: the simulated scan, FITE's points and
the mesh output (faces the mesh mask keeps), seen from the front. Several avatars
(``--avatar A,B --labels before,after``) give one row each.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

LIGHT = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])


def draw_panel(fig, rows: int, cols: int, index: int, title: str, centre: np.ndarray,
               points: np.ndarray | None = None, normals: np.ndarray | None = None,
               mesh: tuple[np.ndarray, np.ndarray] | None = None, colour: str = "gray",
               half: float = 0.9, azim: float = -90.0) -> None:
    """One view (body Y up; ``azim`` -90 the front, 0 the body's left side): shaded points
    ``[N, 3]`` with ``normals`` or a shaded mesh ``(vertices, faces)``, around ``centre``, in
    subplot ``index`` of ``rows x cols``."""
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from fite_core.geometry.mesh import face_normals

    ax = fig.add_subplot(rows, cols, index, projection="3d")
    cmap = plt.get_cmap(colour)
    if points is not None:
        shade = 0.35 + 0.65 * np.clip(normals @ LIGHT, 0, 1)
        ax.scatter(points[:, 0], -points[:, 2], points[:, 1], s=0.6, c=shade, cmap=cmap,
                   vmin=0, vmax=1, linewidths=0)
    if mesh is not None:
        mv, faces = mesh
        tri = mv[faces][:, :, [0, 2, 1]] * np.array([1, -1, 1])
        shade = 0.35 + 0.65 * np.clip(face_normals(mv, faces) @ LIGHT, 0, 1)
        ax.add_collection3d(Poly3DCollection(tri, facecolors=cmap(shade), linewidths=0))
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(-centre[2] - half, -centre[2] + half)
    ax.set_zlim(centre[1] - half, centre[1] + half)
    ax.view_init(elev=5, azim=azim)
    ax.set_box_aspect((1, 1, 1), zoom=1.9)
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)


def save_figure(fig, out: Path, dpi: int = 110, hspace: float | None = None) -> None:
    """Close the gaps between panels, write ``fig`` to ``out`` (its folder made) and print
    the path."""
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95, wspace=0, hspace=hspace)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    print(out)


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fite_core.avatar.model import Avatar
    from fite_core.data.subject import load_subject_frames
    from fite_core.eval.avatar import frames_for_avatar, subject_pelvis

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--avatar", required=True,
                    help="avatar run folder(s), comma-separated: one row each")
    ap.add_argument("--labels", default="", help="row labels, comma-separated")
    ap.add_argument("--subject", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--frames", default="30,40")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    runs = [Path(p) for p in args.avatar.split(",") if p]
    labels = [t for t in args.labels.split(",") if t] or [str(r) for r in runs]
    data = load_subject_frames(args.subject, args.split)
    frames = [int(f) for f in args.frames.split(",")]
    rows, cols = len(runs), 3 * len(frames)
    fig = plt.figure(figsize=(2.4 * cols, 4.8 * rows))
    for r, (run, label) in enumerate(zip(runs, labels, strict=True)):
        av = Avatar.load(run)
        poses, transls = frames_for_avatar(av, data.poses, data.transl,
                                           subject_pelvis(args.subject))
        for c, i in enumerate(frames):
            pose, transl = poses[i:i + 1], transls[i:i + 1]
            pts, nrm = av.pose(pose, transl)
            mv = av.pose_mesh(pose, transl)[0]
            centre = data.points[i].mean(0)
            base = r * cols + 3 * c
            draw_panel(fig, rows, cols, base + 1, f"scan, frame {i}", centre, data.points[i],
                       data.normals[i])
            draw_panel(fig, rows, cols, base + 2, f"{label}: {pts.shape[1]} points", centre,
                       pts[0], nrm[0])
            draw_panel(fig, rows, cols, base + 3, f"{label}: mesh", centre,
                       mesh=(mv, av.mesh_faces))
    save_figure(fig, args.out)


if __name__ == "__main__":
    main()
