"""``fite motion info`` and ``fite motion save``: inspect and convert pose sequences."""

from __future__ import annotations

import argparse

import numpy as np

from fite_core.cli.output import print_info, print_json


def register(sub: argparse._SubParsersAction) -> None:
    motion = sub.add_parser("motion", help="inspect and convert motions")
    motion_sub = motion.add_subparsers(dest="motion_command", metavar="SUBCOMMAND")
    motion_sub.required = True
    info = motion_sub.add_parser("info", help="frames, fps, source format, up axis")
    info.add_argument("path", help="AMASS .npz, folder of frame .npz, or a built-in name")
    info.add_argument("--fps", type=float, default=None,
                      help="frame rate of a frame folder (default subject.toml or 30)")
    info.add_argument("--json", action="store_true", help="one JSON object on stdout")
    info.set_defaults(func=motion_info)

    save = motion_sub.add_parser("save", help="write a motion as an AMASS .npz (Z-up)")
    save.add_argument("path", help="AMASS .npz, folder of frame .npz, or a built-in name")
    save.add_argument("--out", required=True, help="output .npz")
    save.add_argument("--body", default="open",
                      help="body whose pelvis the Y-up -> Z-up conversion turns about")
    save.add_argument("--frames", type=int, default=None, help="built-in length")
    save.add_argument("--fps", type=float, default=None, help="resample to this rate")
    save.add_argument("--seed", type=int, default=0, help="seed of the 'random' motion")
    save.add_argument("--layout", choices=("smplh", "smplx", "smpl"), default="smplh")
    save.add_argument("--json", action="store_true", help="print a JSON summary")
    save.set_defaults(func=motion_save)


def sequence_summary(seq: object) -> dict:
    """The facts ``fite motion info`` prints for a
    :class:`~fite_core.motion.sequence.PoseSequence`."""
    s = seq
    return {
        "source": s.source, "source_format": s.source_format, "frames": s.num_frames,
        "fps": s.fps, "duration": round(s.duration, 6), "up_axis": s.up_axis,
        "gender": s.gender, "betas": 0 if s.betas is None else int(s.betas.shape[0]),
        "max_joint_angle": round(float(np.linalg.norm(
            s.poses[:, 3:].reshape(s.num_frames, 23, 3), axis=-1).max()), 6),
        "transl_range": np.round(s.transl.max(0) - s.transl.min(0), 6).tolist(),
    }


def motion_info(args: argparse.Namespace) -> int:
    from fite_core.motion.files import load_motion

    print_info(sequence_summary(load_motion(args.path, fps=args.fps)), args.json)
    return 0


def motion_save(args: argparse.Namespace) -> int:
    from fite_core.body.files import load_body
    from fite_core.motion.files import load_motion, save_amass_npz

    seq = load_motion(args.path, fps=args.fps, frames=args.frames, seed=args.seed)
    if args.fps is not None and abs(seq.fps - args.fps) > 1e-9:
        seq = seq.resample(args.fps)
    root = load_body(args.body).joints[0] if seq.up_axis == "y" else None
    save_amass_npz(args.out, seq, root_joint=root, layout=args.layout)
    info = {"out": args.out, "frames": seq.num_frames, "fps": seq.fps, "layout": args.layout}
    if args.json:
        print_json(info)
    else:
        print(f"wrote {seq.num_frames} frames to {args.out}")
    return 0
