"""``fite avatar``: train the stage-two point avatar, evaluate it, fit novel scans, bench."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from fite_core.cli.output import print_json
from fite_core.errors import FiteError


def _paths(text: str) -> list[Path]:
    return [Path(p) for p in text.split(",") if p]


def register(sub: argparse._SubParsersAction) -> None:
    from fite_core.avatar.config import PROFILES

    parser = sub.add_parser("avatar", help="stage two: the point avatar (train, eval, "
                                           "bench)")
    asub = parser.add_subparsers(dest="avatar_command", metavar="SUBCOMMAND")
    asub.required = True

    tr = asub.add_parser(
        "train", help="train a (multi-subject) point avatar into a run folder",
        description="Train FITE's stage two on subject folders (DIR/train/*.npz) with their "
                    "clothed templates. Resumes when --out already holds a checkpoint of the "
                    "same configuration. Writes config.toml, checkpoint.pt, log.jsonl.")
    tr.add_argument("--subjects", required=True, help="subject folder(s), comma-separated")
    tr.add_argument("--template", required=True,
                    help="template .npz per subject (comma-separated) or one for all")
    tr.add_argument("--profile", default="cpu", choices=tuple(PROFILES),
                    help="paper (a GPU), cpu (about half an hour on 2 cores), draft "
                         "(minutes), tiny (tests)")
    tr.add_argument("--out", required=True, type=Path, help="run folder")
    tr.add_argument("--steps", type=int, default=None, help="total optimisation steps")
    tr.add_argument("--points", type=int, default=None,
                    help="template points per subject (0 = all; default from the profile)")
    tr.add_argument("--seed", type=int, default=None)
    tr.add_argument("--batch-size", type=int, default=None,
                    help="frames per step (the global batch under torchrun, split across "
                         "the ranks; default from the profile)")
    tr.add_argument("--precision", default=None, choices=("fp32", "bf16", "auto"),
                    help="the networks' precision in training (default: the profile's, fp32)")
    tr.add_argument("--fresh", action="store_true", help="do not resume; start over")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.add_argument("--json", action="store_true", help="print the final log record as JSON")
    tr.set_defaults(func=cmd_train)

    ev = asub.add_parser(
        "eval", help="point metrics of the avatar vs the LBS-posed template on a split",
        description="d_cham (normalised by the scan's bbox diagonal; also x1e5) and S_cos of "
                    "FITE's points and of the LBS-posed template points alone, averaged over "
                    "the split's frames.")
    ev.add_argument("run", type=Path)
    ev.add_argument("--subject", required=True, type=Path, help="subject folder")
    ev.add_argument("--split", default="test", choices=("train", "test"))
    ev.add_argument("--which", default="0", help="subject of the run (index or name)")
    ev.add_argument("--max-frames", type=int, default=None)
    ev.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "auto"),
                    help="the networks' precision at inference")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_eval)

    from fite_core.avatar.mesh_mask import MeshMaskConfig

    mask_defaults = MeshMaskConfig()
    mm = asub.add_parser(
        "mesh-mask", help="(re)fit which template faces the avatar's mesh keeps",
        description="Pose the whole template mesh into training frames and keep a face only "
                    "where, in the median frame, it keeps its area, stays on the scan and "
                    "does not fold against plain LBS (drops the closed template's cap across "
                    "a dress's hem). Writes RUN/mesh_mask.npz and mesh_mask.toml; training "
                    "does this itself.")
    mm.add_argument("run", type=Path, help="trained run folder")
    mm.add_argument("--subjects", required=True,
                    help="the run's subject folder(s), comma-separated, in the run's order")
    mm.add_argument("--max-stretch", type=float, default=None,
                    help="largest median area ratio posed/canonical (default "
                         f"{mask_defaults.max_stretch:g})")
    mm.add_argument("--max-distance", type=float, default=None,
                    help="largest median distance to the scan, metres (default "
                         f"{mask_defaults.max_distance:g})")
    mm.add_argument("--json", action="store_true")
    mm.set_defaults(func=cmd_mesh_mask)

    pm = asub.add_parser(
        "posmap", help="write one frame's four posmaps as a PNG (for inspection)",
        description="Rasterise the template's four views once and write the posmaps of one "
                    "frame of a motion (root rotation removed) side by side as a PNG.")
    pm.add_argument("--template", required=True, type=Path, help="template .npz")
    pm.add_argument("--motion", default="walk", help="motion file, folder or built-in name")
    pm.add_argument("--frame", type=int, default=0)
    pm.add_argument("--resolution", type=int, default=256)
    pm.add_argument("--out", required=True, type=Path, help="PNG path")
    pm.set_defaults(func=cmd_posmap)

    be = asub.add_parser(
        "bench", help="inference speed per frame, decoder efficiency, posmap gather speed-up",
        description="One JSON line per profile and point count: per-frame inference time, "
                    "decoder FLOP/s and its fraction of the dense float32 matmul rate "
                    "measured in the same run, posmap by gather vs rasterising again, peak "
                    "memory.")
    be.add_argument("--profiles", default="cpu,paper")
    be.add_argument("--points", default="50000,10000")
    be.add_argument("--frames", type=int, default=2)
    be.add_argument("--precision", default="fp32,bf16",
                    help="comma-separated precisions to time (fp32, bf16, auto); each row "
                         "beside the same-run matmul rate of its own precision")
    be.add_argument("--train", action="store_true",
                    help="also time training steps per precision (the first profile, the "
                         "largest point count)")
    be.add_argument("--json", action="store_true")
    be.set_defaults(func=cmd_bench)


def cmd_train(args: argparse.Namespace) -> int:
    from fite_core.avatar.config import profile_config
    from fite_core.avatar.train import train_avatar
    from fite_core.distributed import is_rank_zero

    over = {}
    if args.steps is not None:
        if args.steps < 1:
            raise FiteError("steps must be positive", field="--steps", expected=">= 1",
                            found=str(args.steps))
        over["steps"] = args.steps
    if args.points is not None:
        over["num_points"] = args.points
    if args.seed is not None:
        over["seed"] = args.seed
    if args.batch_size is not None:
        if args.batch_size < 1:
            raise FiteError("batch size must be positive", field="--batch-size",
                            expected=">= 1", found=str(args.batch_size))
        over["batch_size"] = args.batch_size
    if args.precision is not None:
        over["precision"] = args.precision
    cfg = profile_config(args.profile, **over)
    rec = train_avatar(_paths(args.subjects), _paths(args.template), args.out, cfg,
                       resume=not args.fresh, progress=not args.quiet)
    if not is_rank_zero():  # under torchrun, rank 0 reports
        return 0
    if args.json:
        print_json({"run": str(args.out), "config": dataclasses.asdict(cfg), **rec})
    else:
        print(f"avatar run {args.out}: step {rec.get('step')}/{rec.get('total')}, "
              f"loss {rec.get('loss')}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from fite_core.eval.avatar import evaluate_avatar

    which: int | str = int(args.which) if args.which.isdigit() else args.which
    rep = evaluate_avatar(args.run, args.subject, args.split, subject=which,
                          max_frames=args.max_frames, precision=args.precision)
    if args.json:
        print_json(rep)
    else:
        f, b = rep["fite"], rep["lbs_template"]
        print(f"{rep['subject']} {rep['split']} ({rep['frames']} frames): FITE d_cham x1e5 "
              f"{f['d_cham_x1e5']:.3f} S_cos {f['s_cos']:.4f}; LBS template d_cham x1e5 "
              f"{b['d_cham_x1e5']:.3f} S_cos {b['s_cos']:.4f}; reduction "
              f"{100 * rep['d_cham_reduction']:.1f}%")
    return 0


def cmd_mesh_mask(args: argparse.Namespace) -> int:
    from fite_core.avatar.mesh_mask import MeshMaskConfig
    from fite_core.avatar.train import fit_mesh_masks
    from fite_core.data.subject import load_subject_frames

    over = {k: v for k, v in (("max_stretch", args.max_stretch),
                              ("max_distance", args.max_distance)) if v is not None}
    cfg = dataclasses.replace(MeshMaskConfig(), **over)
    masks = fit_mesh_masks(args.run, [load_subject_frames(d, "train")
                                      for d in _paths(args.subjects)], cfg)
    rep = {"run": str(args.run), "config": dataclasses.asdict(cfg),
           "subjects": [{"faces": int(len(m)), "kept": int(m.sum())} for m in masks]}
    if args.json:
        print_json(rep)
    else:
        for i, m in enumerate(masks):
            print(f"subject {i}: keeps {int(m.sum())} of {len(m)} template faces")
    return 0


def cmd_posmap(args: argparse.Namespace) -> int:
    from fite_core.avatar.posmap import PosmapConfig, PosmapRenderer, save_posmap_png
    from fite_core.motion.files import load_motion
    from fite_core.template.package import ClothedTemplate

    tpl = ClothedTemplate.load(args.template)
    seq = load_motion(args.motion)
    if not 0 <= args.frame < seq.num_frames:
        raise FiteError("frame out of range", field="--frame",
                        expected=f"0..{seq.num_frames - 1}", found=str(args.frame))
    renderer = PosmapRenderer(tpl, PosmapConfig(resolution=args.resolution))
    pm = renderer.posmaps(seq.poses[args.frame])[0]
    save_posmap_png(args.out, pm, mask=renderer.tri_id >= 0)
    print_json({"out": str(args.out), "resolution": args.resolution,
                "coverage": round(renderer.coverage(), 4), "frame": args.frame})
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from fite_core.bench.avatar import bench_avatar

    profiles = tuple(p for p in args.profiles.split(",") if p)
    counts = tuple(int(p) for p in args.points.split(",") if p)
    precisions = tuple(p for p in args.precision.split(",") if p)
    for row in bench_avatar(profiles, counts, frames=args.frames, precisions=precisions):
        print_json(row)
    if args.train:
        from fite_core.bench.avatar import bench_avatar_training

        for row in bench_avatar_training(profiles[0], max(counts), precisions=precisions):
            print_json(row)
    return 0
