"""``fite synth``: simulate a synthetic clothed subject with Blender's cloth solver.

    fite synth --outfit dress --motions walk,run,squat,twist --frames 36 --out data/dress
    fite synth --outfit tight --shape height=0.7,weight=0.2 --motions lunge,kick --out data/tall
    fite synth preview data/dress --frames 0,30,60 --out dress.png
    fite synth stats data/dress --json

``--shape`` shapes the open body (``fite body info`` lists the parameters and their ranges):
the garment is made around the shaped body, which every frame shows, and ``subject.toml``
records the shape. Generation and preview import ``bpy`` (lazily, through
:mod:`fite_blender.headless.synth`); ``stats`` needs only ``fite_core``
(:func:`fite_core.data.synthetic.subject_stats`).
"""

from __future__ import annotations

import argparse
import json

from fite_core.cli.body import SHAPE_HELP
from fite_core.errors import FiteError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="simulate a synthetic clothed subject (Blender cloth)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--outfit", default="dress", help="dress, gown, skirt, shirt or tight")
    p.add_argument("--shape", default=None,
                   help=f"{SHAPE_HELP}; the subject is made on the shaped open body")
    p.add_argument("--motions", default="walk,run,squat,twist",
                   help="comma-separated built-in motions")
    p.add_argument("--motion-file", default="", help="an AMASS/FITE motion file (one more motion)")
    p.add_argument("--holdout-motions", default="",
                   help="comma-separated motions for the extrapolation split (default: the last)")
    p.add_argument("--frames", type=int, default=36, help="frames per motion after the warm-up")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--points", type=int, default=20000, help="scan_pc samples per frame")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resolution", type=float, default=0.025, help="garment edge length, metres")
    p.add_argument("--lead-frames", type=int, default=45,
                   help="frames of a built-in motion's ease-in simulated but not exported")
    p.add_argument("--quality", type=int, default=5, help="cloth solver steps per frame")
    p.add_argument("--interp-every", type=int, default=10,
                   help="every n-th frame of a training motion is an interpolation test frame")
    p.add_argument("--tiny", action="store_true",
                   help="a seconds-long test subject: 2 motions x 6 frames, coarse garment")
    p.add_argument("--out", help="the subject folder to write")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_generate)
    s = p.add_subparsers(dest="synth_command", metavar="{preview,stats}")
    s.required = False
    pv = s.add_parser("preview", help="render a few frames side by side (Cycles, CPU)")
    pv.add_argument("subject", help="a subject folder written by fite synth")
    pv.add_argument("--frames", dest="preview_frames", default="0,30,60",
                    help="frame indices in generation order")
    pv.add_argument("--out", dest="preview_out", required=True, help="PNG to write")
    pv.add_argument("--samples", type=int, default=8)
    pv.add_argument("--size", default="240x360", help="WIDTHxHEIGHT of each frame")
    pv.set_defaults(func=_preview)
    st = s.add_parser("stats", help="physical sanity of a synthetic subject")
    st.add_argument("subject")
    st.add_argument("--json", action="store_true", help="one JSON line")
    st.set_defaults(func=_stats)


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _shape(text: str | None) -> dict[str, float]:
    """``--shape`` text as ``SynthConfig.shape``: every parameter of the open body's shape
    space (those not named keep their default), checked; errors name ``--shape``."""
    if text is None:
        return {}
    from fite_core.body.files import load_body
    from fite_core.cli.body import shaped_body

    body = shaped_body(load_body("open"), text, "--shape")
    return {n: float(v) for n, v in zip(body.shape_space.names, body.shape_values, strict=True)}


def _generate(args: argparse.Namespace) -> int:
    if not args.out:
        raise FiteError("no output folder", field="--out", expected="a subject folder")
    shape = _shape(args.shape)  # checked before Blender starts
    from fite_blender.headless.synth import generate_subject
    from fite_core.cli.output import print_json
    from fite_core.data.synthetic import synth_config
    from fite_core.progress import progress

    kw = dict(shape=shape, motions=_names(args.motions), motion_file=args.motion_file,
              frames=args.frames, fps=args.fps, points=args.points, seed=args.seed,
              resolution=args.resolution, holdout_motions=_names(args.holdout_motions),
              interp_every=args.interp_every, quality=args.quality,
              lead_frames=args.lead_frames)
    if args.tiny:
        kw.update(motions=_names(args.motions)[:2] if args.motions != "walk,run,squat,twist"
                  else ("walk", "squat"), frames=min(args.frames, 6),
                  points=min(args.points, 2000), resolution=max(args.resolution, 0.06),
                  settle_frames=4, blend_frames=4, lead_frames=min(args.lead_frames, 4),
                  quality=min(args.quality, 4))
    if kw["frames"] < 1 or kw["points"] < 1:
        raise FiteError("frames and points must be positive", field="--frames/--points",
                        expected=">= 1", found=f"{kw['frames']}/{kw['points']}")
    cfg = synth_config(args.outfit, **kw)

    def bar(it, desc, total):
        return progress(it, desc, total=total, quiet=args.quiet)

    timing = generate_subject(args.out, cfg, progress=bar)
    print_json({"subject": str(args.out), **({"shape": cfg.shape} if cfg.shape else {}),
                **timing})
    return 0


def _preview(args: argparse.Namespace) -> int:
    from fite_blender.headless.synth import render_preview
    from fite_core.cli.output import print_json

    try:
        frames = [int(x) for x in _names(args.preview_frames)]
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError as exc:
        raise FiteError("bad number", field="--frames/--size",
                        expected="e.g. --frames 0,30,60 --size 240x360",
                        found=str(exc)) from exc
    out = render_preview(args.subject, frames, args.preview_out, samples=args.samples,
                         size=(w, h))
    print_json({"preview": str(out), "frames": frames})
    return 0


def _stats(args: argparse.Namespace) -> int:
    from fite_core.cli.output import print_json
    from fite_core.data.synthetic import subject_stats

    st = subject_stats(args.subject)
    if args.json:
        print_json(st)
    else:
        print(json.dumps(st, indent=2))
    ok = all(v for k, v in st.items() if k.endswith("_ok"))
    return 0 if ok else 1
