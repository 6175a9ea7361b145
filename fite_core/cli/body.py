"""``fite body info`` and ``fite pose``: inspect a body model, pose it through a motion."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fite_core.cli.output import print_info, print_json
from fite_core.progress import progress

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel


def register(sub: argparse._SubParsersAction) -> None:
    body = sub.add_parser("body", help="inspect body models")
    body_sub = body.add_subparsers(dest="body_command", metavar="SUBCOMMAND")
    body_sub.required = True
    info = body_sub.add_parser("info", help="joints, vertices, faces, height, weight sanity")
    info.add_argument("--body", default="open", help="'open' or a body .npz / SMPL .pkl")
    info.add_argument("--shape", default=None, help=SHAPE_HELP)
    info.add_argument("--json", action="store_true", help="one JSON object on stdout")
    info.set_defaults(func=body_info)

    pose = sub.add_parser("pose", help="pose a body through a motion, one PLY per frame")
    pose.add_argument("--body", default="open", help="'open' or a body .npz / SMPL .pkl")
    pose.add_argument("--shape", default=None, help=SHAPE_HELP)
    pose.add_argument("--motion", required=True,
                      help="AMASS .npz, folder of frame .npz, or a built-in name")
    pose.add_argument("--frames", type=int, default=None,
                      help="built-in: length (default 120); file: keep the first N frames")
    pose.add_argument("--fps", type=float, default=None,
                      help="resample to this rate (built-ins are generated at it)")
    pose.add_argument("--seed", type=int, default=0, help="seed of the 'random' motion")
    pose.add_argument("--out", required=True, help="output folder for frame_XXXX.ply")
    pose.add_argument("--batch", type=int, default=16, help="frames posed per batch")
    pose.add_argument("--json", action="store_true", help="print a JSON summary")
    pose.add_argument("--quiet", action="store_true", help="no progress bar")
    pose.set_defaults(func=pose_cmd)


SHAPE_HELP = ("the body's shape: every value in order ('0.5,0.5,...') or some by name "
              "('height=0.7,weight=0.6'); `fite body info` lists the names and ranges")


def shaped_body(body: BodyModel, shape: str | dict | None, field: str = "--shape"
                ) -> BodyModel:
    """``body`` with ``shape`` (``--shape`` text or ``{name: value}``) applied; unchanged
    when ``shape`` is None."""
    from fite_core.errors import FiteError

    if shape is None:
        return body
    if body.shape_space is None:
        raise FiteError("this body has no shape parameters", path=body.name, field=field)
    if isinstance(shape, dict):
        return body.shaped(shape, field)
    return body.shaped(body.shape_space.parse(shape, field), field)


def body_summary(body: object) -> dict:
    """The facts ``fite body info`` prints for a :class:`~fite_core.body.model.BodyModel`."""
    b = body  # typed loosely to keep the import lazy
    return {
        "name": b.name, "joints": int(b.joints.shape[0]), "vertices": b.num_vertices,
        "faces": int(b.faces.shape[0]), "height": round(b.height(), 6),
        "max_weight_row_error": b.weight_row_error(), "fingerprint": b.fingerprint(),
        "shape_blend_shapes": 0, "shape_names": [], "shape_default": [], "shape_range": [],
        **({} if b.shape_space is None else b.shape_space.describe()),
        "shape": b.shape_dict(), "pose_correctives": b.posedirs is not None,
    }


def body_info(args: argparse.Namespace) -> int:
    from fite_core.body.files import load_body

    print_info(body_summary(shaped_body(load_body(args.body), args.shape)), args.json)
    return 0


def pose_cmd(args: argparse.Namespace) -> int:
    import torch

    from fite_core.body.files import load_body
    from fite_core.body.lbs import pose_body
    from fite_core.errors import FiteError
    from fite_core.geometry.ply import write_ply
    from fite_core.motion.files import load_motion

    if args.frames is not None and args.frames < 1:
        raise FiteError("bad frame count", field="--frames", expected=">= 1",
                        found=str(args.frames))
    if args.batch < 1:
        raise FiteError("bad batch size", field="--batch", expected=">= 1",
                        found=str(args.batch))
    body = shaped_body(load_body(args.body), args.shape)
    seq = load_motion(args.motion, fps=args.fps, frames=args.frames, seed=args.seed)
    body = body.with_smpl_betas(seq.betas)
    seq = seq.retarget(body.joints[0])
    if args.fps is not None and abs(seq.fps - args.fps) > 1e-9:
        seq = seq.resample(args.fps)
    if args.frames is not None and seq.num_frames > args.frames:
        seq = seq.slice(0, args.frames)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    with torch.no_grad():
        verts = np.zeros((0, body.num_vertices, 3), np.float32)
        for k in progress(range(seq.num_frames), desc="posing", total=seq.num_frames,
                          quiet=args.quiet):
            if k % args.batch == 0:
                stop = min(k + args.batch, seq.num_frames)
                verts = pose_body(body, seq.poses[k:stop], seq.transl[k:stop]).vertices.numpy()
            path = out / f"frame_{k:04d}.ply"
            write_ply(path, verts[k % args.batch], body.faces)
            files.append(path)
    summary = {"frames": seq.num_frames, "fps": seq.fps, "body": body.name,
               "shape": body.shape_dict(), "height": round(body.height(), 4),
               "vertices": body.num_vertices, "out": str(out),
               "first": str(files[0]), "last": str(files[-1]),
               "transl_range": np.round(seq.transl.max(0) - seq.transl.min(0), 4).tolist()}
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {len(files)} PLY frames to {out}")
    return 0
