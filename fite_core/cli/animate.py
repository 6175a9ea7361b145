"""``fite animate``: pose a trained avatar along a motion and write point/mesh sequences."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fite_core.cli.output import print_json
from fite_core.device import PRECISIONS, precision_name
from fite_core.errors import FiteError
from fite_core.progress import progress

FORMATS = ("ply", "npz", "pc2")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "animate", help="animate a trained avatar with a motion (PLY / NPZ / PC2 output)",
        description="Pose the avatar of RUN along a motion (AMASS .npz, FITE frame folder or "
                    "built-in name such as walk or walk:60) and write per-frame PLY files, "
                    "one NPZ and/or PC2 point caches (body space, Y-up). --mesh adds the "
                    "template-topology mesh (same vertices and faces every frame).")
    p.add_argument("--avatar", required=True, type=Path, help="run folder")
    p.add_argument("--motion", required=True, help="motion file, folder or built-in name")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--format", default="ply,npz", help="comma-separated: ply,npz,pc2")
    p.add_argument("--mesh", action="store_true", help="also write the template-topology mesh")
    p.add_argument("--points", type=int, default=None,
                   help="points per frame: fewer than the model's = a fixed subset; more "
                        "(up to 200000) = new points sampled on the template, features "
                        "carried over from the model's by kNN (paper A.6)")
    p.add_argument("--frames", type=int, default=None, help="frames of a built-in motion")
    p.add_argument("--subject", default="0", help="subject of the run (index or name)")
    p.add_argument("--batch", type=int, default=4, help="frames per inference batch")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="the networks' precision: bf16 where the CPU (AMX, AVX-512 BF16) or "
                        "the GPU has it natively (auto), or fp32")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_animate)


def animate(run: Path, motion: str, out: Path, formats: tuple[str, ...], mesh: bool = False,
            points: int | None = None, frames: int | None = None, subject: int | str = 0,
            batch: int = 4, quiet: bool = False, precision: str = "auto") -> dict:
    """Run ``fite animate``; returns a summary dict (files written, counts)."""
    from fite_core.avatar.model import Avatar
    from fite_core.fileio import save_npz_atomic
    from fite_core.geometry.mesh import vertex_normals
    from fite_core.geometry.ply import write_ply
    from fite_core.geometry.pointcache import write_pc2
    from fite_core.motion.files import load_motion

    bad = sorted(set(formats) - set(FORMATS))
    if bad or not formats:
        raise FiteError("unknown output format", field="--format", expected=f"some of {FORMATS}",
                        found=",".join(bad) or "none")
    av = Avatar.load(run, subject=subject, precision=precision)
    seq = load_motion(motion, frames=frames)
    seq = seq.retarget(np.asarray(av.template.body_joints[0]))
    out.mkdir(parents=True, exist_ok=True)
    pts_all, nrm_all, mesh_all = [], [], []
    for i in progress(range(0, seq.num_frames, batch), "animate",
                      total=-(-seq.num_frames // batch), quiet=quiet):
        p, n = av.pose(seq.poses[i:i + batch], seq.transl[i:i + batch], points=points,
                       frame_batch=batch)
        pts_all.append(p)
        nrm_all.append(n)
        if mesh:
            mesh_all.append(av.pose_mesh(seq.poses[i:i + batch], seq.transl[i:i + batch],
                                         frame_batch=batch))
    pts, nrm = np.concatenate(pts_all), np.concatenate(nrm_all)
    written: list[str] = []
    faces = av.mesh_faces
    mverts = np.concatenate(mesh_all) if mesh else None
    if "ply" in formats:
        for t in range(len(pts)):
            path = out / f"points_{t:05d}.ply"
            write_ply(path, pts[t], normals=nrm[t])
            written.append(str(path))
            if mverts is not None:
                path = out / f"mesh_{t:05d}.ply"
                write_ply(path, mverts[t], faces=faces, normals=vertex_normals(mverts[t], faces))
                written.append(str(path))
    if "npz" in formats:
        arrays = {"points": pts, "normals": nrm, "poses": seq.poses, "transl": seq.transl,
                  "fps": np.float32(seq.fps)}
        if mverts is not None:
            arrays.update(mesh_vertices=mverts, mesh_faces=faces)
        save_npz_atomic(out / "animation.npz", **arrays)
        written.append(str(out / "animation.npz"))
    if "pc2" in formats:
        write_pc2(out / "points.pc2", pts, start=0.0, sample_rate=1.0)
        write_ply(out / "rest_points.ply", pts[0], normals=nrm[0])
        written += [str(out / "points.pc2"), str(out / "rest_points.ply")]
        if mverts is not None:
            write_pc2(out / "mesh.pc2", mverts, start=0.0, sample_rate=1.0)
            write_ply(out / "rest_mesh.ply", mverts[0], faces=faces,
                      normals=vertex_normals(mverts[0], faces))
            written += [str(out / "mesh.pc2"), str(out / "rest_mesh.ply")]
    return {"run": str(run), "motion": seq.source, "frames": int(len(pts)),
            "points": int(pts.shape[1]), "fps": float(seq.fps),
            "precision": precision_name(av.dtype),
            "mesh_vertices": int(mverts.shape[1]) if mverts is not None else 0,
            "files": len(written), "out": str(out)}


def cmd_animate(args: argparse.Namespace) -> int:
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip())
    which: int | str = int(args.subject) if args.subject.isdigit() else args.subject
    rep = animate(args.avatar, args.motion, args.out, formats, args.mesh, args.points,
                  args.frames, which, args.batch, args.quiet, args.precision)
    if args.json:
        print_json(rep)
    else:
        print(f"wrote {rep['files']} files for {rep['frames']} frames to {rep['out']}")
    return 0
