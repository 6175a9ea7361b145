"""``fite eval``: train the paper's variants where missing, evaluate, write the report."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from fite_core.cli.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval", help="compare FITE with its ablations (Tables S1/S3/S5): train, evaluate, report")
    p.add_argument("--subjects", required=True,
                   help="subject folders, comma-separated (one outfit each)")
    p.add_argument("--variants", default="all",
                   help="'all' or a comma list of POP+PPE, FITE-LS, FITE-NS, FITE, LBS")
    p.add_argument("--split", default="test", choices=("test", "train"),
                   help="frames evaluated (test holds interpolation and extrapolation)")
    p.add_argument("--out", required=True, help="report folder (runs/ inside are reused)")
    p.add_argument("--profile", default="cpu", choices=("cpu", "draft", "paper", "tiny"),
                   help="training sizes of every stage (draft: stage one's cpu profile, "
                        "stage two's draft)")
    p.add_argument("--max-frames", type=int, default=0,
                   help="at most N frames per outfit and split kind (0 = all)")
    p.add_argument("--field-resolution", type=int, default=0,
                   help="diffused-field grid (0 = the profile's)")
    p.add_argument("--seeds", type=int, default=1,
                   help="train every variant with this many seeds (0, 1, ...); cells become "
                        "the mean and its standard deviation")
    p.add_argument("--protocol", default="point",
                   help="'point' (points against the scan's, always measured) and/or "
                        "'paper' (both as screened Poisson surfaces first, 200 000 samples "
                        "each; needs pymeshlab), comma-separated")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print the result rows as JSON lines")
    p.set_defaults(func=_eval)


def reproduce_command(args: argparse.Namespace) -> str:
    """The ``fite eval`` command line that makes this report."""
    parts = ["fite", "eval", "--subjects", args.subjects, "--variants", args.variants,
             "--split", args.split, "--out", args.out, "--profile", args.profile]
    if args.max_frames:
        parts += ["--max-frames", str(args.max_frames)]
    if args.field_resolution:
        parts += ["--field-resolution", str(args.field_resolution)]
    if args.seeds != 1:
        parts += ["--seeds", str(args.seeds)]
    if args.protocol != "point":
        parts += ["--protocol", args.protocol]
    return shlex.join(parts)


def _eval(args: argparse.Namespace) -> int:
    from fite_core.eval.variants import EvalConfig, parse_variants, run_evaluation

    subjects = [Path(s) for s in args.subjects.split(",") if s.strip()]
    cfg = EvalConfig(profile=args.profile, split=args.split,
                     variants=tuple(parse_variants(args.variants)),
                     max_frames=args.max_frames, field_resolution=args.field_resolution,
                     seeds=args.seeds, protocols=tuple(
                         p.strip() for p in args.protocol.split(",") if p.strip()))
    res = run_evaluation(subjects, args.out, cfg, command=reproduce_command(args),
                         progress=not args.quiet)
    if args.json:
        for row in res["rows"]:
            print_json(row)
    else:
        print(f"wrote {res['paths']['md']} and {res['paths']['json']}")
    return 0
