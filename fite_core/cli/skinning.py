"""``fite skinning``: build, check and benchmark diffused skinning fields (paper A.2)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fite_core.cli.body import SHAPE_HELP
from fite_core.cli.output import print_json
from fite_core.errors import FiteError


def register(sub: argparse._SubParsersAction) -> None:
    from fite_core.skinning.diffused import DEFAULT_RESOLUTION

    parser = sub.add_parser("skinning", help="diffused skinning fields: build, check, bench")
    ssub = parser.add_subparsers(dest="skinning_command", metavar="SUBCOMMAND")
    ssub.required = True

    build = ssub.add_parser(
        "build", help="solve the diffused skinning field of a body (canonical pose)",
        description="Solve Eq. (4) of FITE's supplementary (lambda_p 1e3, lambda_g 5e-2, "
                    "lambda_reg 1) on a regular grid around the canonical body and write "
                    "FIELD.npz plus FIELD.toml (how it was made).")
    build.add_argument("--body", default="open", help="'open' or a body file (.npz/.pkl)")
    build.add_argument("--shape", default=None, help=SHAPE_HELP)
    build.add_argument("--res", type=int, default=DEFAULT_RESOLUTION,
                       help=f"grid nodes per axis (default {DEFAULT_RESOLUTION})")
    build.add_argument("--float16", action="store_true", help="store the grid as float16")
    build.add_argument("--max-iter", type=int, default=None, help="CG iterations at most")
    build.add_argument("--out", type=Path, required=True, help="output FIELD.npz")
    build.add_argument("--quiet", action="store_true", help="no progress bar")
    build.add_argument("--json", action="store_true", help="print a JSON summary line")
    build.set_defaults(func=_build)

    check = ssub.add_parser(
        "check", help="measure a field against its body",
        description="Surface L1 error at the body vertices, the largest 1 mm jump of any "
                    "channel along probe lines through loose-clothing space (5-15 cm off "
                    "the skin) for this field and for the nearest-point field, value and "
                    "channel-sum ranges.")
    check.add_argument("field", type=Path, help="FIELD.npz")
    check.add_argument("--body", default=None,
                       help="the body (default: the one recorded in the field)")
    check.add_argument("--shape", default=None,
                       help="the body's shape (default: the one recorded in the field)")
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.set_defaults(func=_check)

    bench = ssub.add_parser(
        "bench", help="time builds and queries at several resolutions",
        description="One JSON line per resolution: solve time, peak memory, surface L1, "
                    "file sizes, query throughput beside F.grid_sample on the same grid.")
    bench.add_argument("--res", default="64,128", help="comma-separated resolutions")
    bench.add_argument("--body", default="open", help="'open' or a body file")
    bench.add_argument("--points", type=int, default=1_000_000, help="query points")
    bench.add_argument("--json", action="store_true", help="JSON lines (the default output)")
    bench.set_defaults(func=_bench)


def _build(args: argparse.Namespace) -> int:
    from fite_core.body.files import load_body
    from fite_core.cli.body import shaped_body
    from fite_core.skinning.diffused import DiffusedFieldConfig, build_diffused_field

    body = shaped_body(load_body(args.body), args.shape)
    cfg = DiffusedFieldConfig(resolution=args.res,
                              storage="float16" if args.float16 else "float32")
    if args.max_iter is not None:
        cfg.max_iter = args.max_iter
    field = build_diffused_field(body, cfg, progress=not args.quiet, body_spec=str(args.body))
    field.save(args.out)
    summary = {"out": str(args.out), "field_id": field.field_id, "body_id": field.body_id,
               "resolution": field.resolution, "solve_s": field.meta["solve_seconds"],
               "solve_cpu_s": field.meta["solve_cpu_seconds"],
               "load_average": field.meta["load_average"],
               "iterations": field.meta["iterations"], "residual": field.meta["residual"],
               "file_mb": round(args.out.stat().st_size / 2**20, 2)}
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {args.out} ({summary['file_mb']} MB, {field.resolution}^3, "
              f"{summary['solve_s']} s)", file=sys.stderr)
    return 0


def _check(args: argparse.Namespace) -> int:
    from fite_core.body.files import load_body
    from fite_core.cli.body import shaped_body
    from fite_core.skinning.deformer import refuse_other_body
    from fite_core.skinning.diffused import SkinningField, check_field

    field = SkinningField.load(args.field)
    spec = args.body or field.meta.get("body_spec") or ""
    if not spec:
        raise FiteError("the field does not record its body; pass --body", path=args.field,
                        field="body_spec")
    body = load_body(spec)
    shape = args.shape if args.shape is not None else field.meta.get("body_shape") or None
    body = shaped_body(body, shape)
    refuse_other_body(body, field.body_id, field.meta.get("body_shape", {}), args.field)
    result = check_field(field, body)
    if args.json:
        print_json(result)
    else:
        for k, v in result.items():
            print(f"{k:>18}: {v}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from fite_core.bench.skinning import bench_skinning
    from fite_core.body.files import load_body

    try:
        res = [int(r) for r in str(args.res).split(",") if r.strip()]
    except ValueError as exc:
        raise FiteError("bad resolution list", field="--res", expected="e.g. 64,128",
                        found=args.res) from exc
    body = load_body(args.body)
    for row in bench_skinning(res, body=body, n_query=args.points, body_spec=str(args.body)):
        print_json(row)
    return 0
