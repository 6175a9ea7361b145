"""``fite scan info`` and ``fite scan fit``: read a user's scan (OBJ, PLY, STL, glTF/GLB),
report it in body space, fit the body (pose and shape) to it under its clothing."""

from __future__ import annotations

import argparse
from pathlib import Path

from fite_core.cli.output import print_info


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("scan", help="scans from users: inspect them, fit the body to them")
    ssub = parser.add_subparsers(dest="scan_command", metavar="SUBCOMMAND")
    ssub.required = True
    info = ssub.add_parser(
        "info", help="what a scan file holds, in body space (metres, Y-up)",
        description="Read an OBJ, PLY, STL, glTF or GLB scan (a triangle mesh, or a point "
                    "cloud with or without normals), decide its unit and up axis, and print "
                    "its size in body space: vertices, faces, unit, up axis, height, "
                    "bounding box, connected parts, watertightness, normals and colours.")
    info.add_argument("scan", type=Path, help="the scan file")
    info.add_argument("--unit", choices=("auto", "m", "cm", "mm"), default="auto",
                      help="the file's unit (default auto: from the height, 0.5-2.5 m)")
    info.add_argument("--up", choices=("auto", "y", "z"), default="auto",
                      help="the file's up axis (default auto: the longer of Y and Z)")
    info.add_argument("--json", action="store_true", help="one JSON object on stdout")
    info.set_defaults(func=cmd_info)
    register_fit(ssub)
    register_avatar(ssub)


def cmd_info(args: argparse.Namespace) -> int:
    from fite_core.data.scans import load_scan

    print_info(load_scan(args.scan, unit=args.unit, up=args.up).summary(), args.json)
    return 0


def register_fit(ssub: argparse._SubParsersAction) -> None:
    from fite_core.cli.body import SHAPE_HELP

    fit = ssub.add_parser(
        "fit", help="fit the body's pose (per scan) and shape (shared) to clothed scans",
        description="Estimate, for every scan, the body's 72 pose values and translation, "
                    "and one shape (and, outside the shape space's heights, a scale) for "
                    "all of them, keeping the body inside the clothing. Writes a subject "
                    "folder (subject.toml, train/*.npz), fitted/NAME.ply in each scan's own "
                    "units and axes, fit.npz and fit.toml; prints one JSON line with --json.")
    fit.add_argument("scans", nargs="+", type=Path, help="scan files (OBJ, PLY, STL, glTF)")
    fit.add_argument("--out", type=Path, required=True, help="the subject folder to write")
    fit.add_argument("--body", default="open", help="'open' or a body file (.npz/.pkl)")
    fit.add_argument("--unit", choices=("auto", "m", "cm", "mm"), default="auto",
                     help="the files' unit (default auto: from the height)")
    fit.add_argument("--up", choices=("auto", "y", "z"), default="auto",
                     help="the files' up axis (default auto: the longer of Y and Z)")
    fit.add_argument("--init", type=Path, default=None,
                     help="start from this fit.npz (or fit folder) instead of aligning anew")
    fit.add_argument("--shape", default=None,
                     help="with --init: replace its shape by this one. " + SHAPE_HELP)
    fit.add_argument("--config", type=Path, default=None,
                     help="a TOML of ScanFitConfig values (e.g. the [config] of a fit.toml)")
    fit.add_argument("--json", action="store_true", help="one JSON line on stdout")
    fit.add_argument("--quiet", action="store_true", help="no progress bar")
    fit.set_defaults(func=cmd_fit)


def cmd_fit(args: argparse.Namespace) -> int:
    import dataclasses
    import sys
    import time

    from fite_core.body.files import load_body
    from fite_core.cli.body import shaped_body
    from fite_core.cli.output import print_json
    from fite_core.data.scans import load_scan
    from fite_core.errors import FiteError
    from fite_core.fitting.export import (
        check_output_folder,
        fit_summary,
        read_start,
        write_fit,
    )
    from fite_core.fitting.fit import (
        ScanFitConfig,
        fit_scans,
        read_fit_config,
        scan_targets,
        unique_names,
    )
    from fite_core.progress import progress_counter

    t0 = time.perf_counter()
    check_output_folder(args.out)
    body = load_body(args.body)
    cfg = ScanFitConfig() if args.config is None else read_fit_config(args.config)
    names = unique_names([str(p) for p in args.scans])
    start = None
    if args.init is not None:
        start = read_start(args.init, names)
        if args.shape is not None:
            start = dataclasses.replace(start, shape=shaped_body(body, args.shape).shape_values)
    elif args.shape is not None:
        raise FiteError("--shape needs --init (the automatic alignment sets its own start)",
                        field="--shape")
    scans = [load_scan(p, unit=args.unit, up=args.up) for p in args.scans]
    with progress_counter("reading scans", len(scans), quiet=args.quiet) as tick:
        targets = []
        for i, (scan, name) in enumerate(zip(scans, names, strict=True)):
            targets.extend(scan_targets([scan], cfg, [name]))
            tick(i + 1)
    with progress_counter("fitting", 1, quiet=args.quiet) as tick:
        def report(stage: str, done: int, total: int) -> None:
            tick(done, total=total, stage=stage)

        result = fit_scans(targets, body, cfg, start=start, progress=report)
    out = write_fit(result, scans, targets, args.out, str(args.body))
    summary = {**fit_summary(result), "optimise_s": result.fit_s,
               "fit_s": round(time.perf_counter() - t0, 3), "out": str(out)}
    if args.json:
        print_json(summary)
    else:
        print(f"fitted {len(scans)} scan(s) in {summary['fit_s']} s: height "
              f"{summary['height_m']} m, mean scan-to-body "
              + ", ".join(f"{s['mean_scan_to_body_m'] * 100:.2f} cm"
                          for s in summary["per_scan"]) + f" -> {out}", file=sys.stderr)
    return 0


def register_avatar(ssub: argparse._SubParsersAction) -> None:
    from fite_core.avatar.config import PROFILES
    from fite_core.avatar.scan_avatar import INIT_CHOICES, ScanAvatarConfig

    d = ScanAvatarConfig()
    av = ssub.add_parser(
        "avatar", help="an animatable avatar from fitted scans and the shipped prior (A.6)",
        description="From a subject folder of fitted scans (what `fite scan fit` writes; one "
                    "scan is enough): train stage one on the scans, extract the clothed "
                    "template, start its points' features from a pretrained model (kNN k=16 "
                    "inverse distance, averaged over the model's subjects; paper A.6) and "
                    "fit only the features, the networks frozen. OUT becomes a normal "
                    "stage-two run (fite animate, fite avatar eval, the Blender loader). "
                    "Resumes when OUT holds an unfinished one; prints one JSON line with "
                    "the seconds per stage.")
    av.add_argument("subject", type=Path, help="subject folder of fitted scans")
    av.add_argument("--prior", default=d.prior,
                    help="'default' (the shipped prior) or a stage-two run folder")
    av.add_argument("--out", type=Path, required=True, help="the avatar's run folder")
    av.add_argument("--profile", default=d.profile, choices=tuple(PROFILES),
                    help="stage two's schedule, and stage one's profile (cpu for draft; "
                         "default draft)")
    av.add_argument("--points", type=int, default=d.points,
                    help="template points the avatar trains (default: the prior's)")
    av.add_argument("--steps", type=int, default=d.steps,
                    help="feature-only steps (default: the profile's)")
    av.add_argument("--finetune-steps", type=int, default=d.finetune_steps,
                    help="then this many steps that also train the networks (default 0)")
    av.add_argument("--init", default=d.init, choices=INIT_CHOICES,
                    help="features from the prior (paper A.6) or random (the ablation)")
    av.add_argument("--precision", default=d.precision, choices=("fp32", "bf16", "auto"),
                    help="stage two's precision in training (default auto)")
    av.add_argument("--seed", type=int, default=d.seed)
    av.add_argument("--json", action="store_true", help="one JSON line on stdout")
    av.add_argument("--quiet", action="store_true", help="no progress bars")
    av.set_defaults(func=cmd_avatar)


def cmd_avatar(args: argparse.Namespace) -> int:
    import sys

    from fite_core.avatar.scan_avatar import ScanAvatarConfig, make_scan_avatar
    from fite_core.cli.output import print_json

    cfg = ScanAvatarConfig(prior=args.prior, profile=args.profile, points=args.points,
                           steps=args.steps, finetune_steps=args.finetune_steps,
                           init=args.init, precision=args.precision, seed=args.seed)

    def report(stage: str) -> None:
        if not args.quiet:
            print(f"scan avatar: {stage}", file=sys.stderr, flush=True)

    info = make_scan_avatar(args.subject, args.out, cfg, progress=not args.quiet,
                            report=report)
    if args.json:
        print_json(info)
    else:
        print(f"scan avatar {info['run']}: {info['points']} points from {info['frames']} "
              f"scan(s), {info['init']} features, {info['total_s']:.0f} s "
              + ", ".join(f"{k} {v:.0f} s" for k, v in info["stages"].items()),
              file=sys.stderr)
    return 0
