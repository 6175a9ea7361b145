"""``fite synth``: simulate a synthetic clothed subject with Blender's cloth solver.

    fite synth --outfit dress --motions walk,run,squat,twist --frames 36 --out data/dress
    fite synth preview data/dress --frames 0,30,60 --out dress.png
    fite synth stats data/dress --json

Generation and preview import ``bpy`` (lazily); ``stats`` needs only ``fite_core``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from fite_core.errors import FiteError

GARMENT_FILE = "garment.npz"
SPLITS_FILE = "splits.toml"
CONFIG_FILE = "synth.toml"
TIMING_FILE = "synth_timing.toml"
MAX_DISTANCE_M = 0.3
MAX_INSIDE_FRACTION = 0.02
MIN_HEM_MOTION_M = 0.02
SWINGING_OUTFITS = ("dress",)  # outfits whose hem must swing (hem_walk_ok)
SNUG_OUTFITS = ("tight",)  # close-fitting outfits must stay on the body (snug_ok)
MAX_SNUG_DISTANCE_M = 0.1  # a limb out of its sleeve measured 0.2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="simulate a synthetic clothed subject (Blender cloth)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--outfit", default="dress", help="dress, skirt, shirt or tight")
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


def _generate(args: argparse.Namespace) -> int:
    if not args.out:
        raise FiteError("no output folder", field="--out", expected="a subject folder")
    from fite_blender.synth import generate_subject, synth_config
    from fite_core.cli.output import print_json
    from fite_core.progress import progress

    kw = dict(motions=_names(args.motions), motion_file=args.motion_file,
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
    print_json({"subject": str(args.out), **timing})
    return 0


def _preview(args: argparse.Namespace) -> int:
    from fite_blender.synth import render_preview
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


def subject_stats(root: str | Path) -> dict:
    """Physical sanity of a synthetic subject (no bpy).

    - ``max_garment_body_distance``: largest distance (m) of a garment vertex to the posed
      body mesh over every frame (bound: 0.3).
    - ``inside_fraction``: fraction of the garment's ``scan_pc`` samples inside the body
      (winding number of the body mesh > 0.5; bound: 0.02); ``inside_vertex_fraction`` the
      same for garment vertices.
    - ``hem_motion``: per motion, mean distance (m) between the simulated hem and the same hem
      merely skinned from the rest garment (the pose-dependent motion; the dress must exceed
      0.02 while walking: ``hem_walk_ok``); ``garment_motion`` the same over all garment
      vertices.
    - ``max_distance_by_motion``: the largest distance per motion.
    - ``snug_ok`` (close-fitting outfits only): the largest distance is under 0.1 m, i.e. the
      suit stays on the body.
    """
    import igl
    import torch

    from fite_core.body.lbs import canonical_pose, relative_transforms, skin_points
    from fite_core.data.subject import open_subject
    from fite_core.fileio import load_npz, read_toml
    from fite_core.geometry.mesh import winding_numbers

    root = Path(root)
    subj = open_subject(root)
    g = load_npz(root / GARMENT_FILE)
    names = [str(n) for n in g["frame_names"]]
    motions = [str(m) for m in g["frame_motion"]]
    nb, fb = int(g["body_vertex_count"]), int(g["body_face_count"])
    gf = g["garment_faces"].astype(np.int64)
    hem = g["garment_hem"].astype(bool)
    rest = torch.as_tensor(g["garment_rest"])
    gw = torch.as_tensor(g["garment_weights"])
    body = subj.load_body()
    joints = torch.as_tensor(body.joints)
    canon = canonical_pose()
    paths = {p.stem: p for s in ("train", "test") for p in subj.frame_paths(s)}
    missing = [n for n in names if n not in paths]
    if missing:
        raise FiteError("frame files missing", path=root, field="frame_names",
                        expected="every frame listed in garment.npz", found=str(missing[:3]))
    max_d = 0.0
    inside_s = total_s = 0
    inside_v = total_v = 0
    per_motion: dict[str, list[tuple[float, float]]] = {}
    max_by_motion: dict[str, float] = {}
    for k, name in enumerate(names):
        fr = subj.load_frame(paths[name])
        bv = fr.scan_v[:nb].astype(np.float64)
        bf = fr.scan_f[:fb].astype(np.int64)
        gv = g["garment_vertices"][k].astype(np.float64)
        sq, _, _ = igl.point_mesh_squared_distance(gv, bv, bf)
        d_max = float(np.sqrt(sq.max()))
        max_d = max(max_d, d_max)
        max_by_motion[motions[k]] = max(max_by_motion.get(motions[k], 0.0), d_max)
        wv = winding_numbers(bv, bf, gv)
        inside_v += int((wv > 0.5).sum())
        total_v += len(gv)
        sq_g, _, _ = igl.point_mesh_squared_distance(fr.scan_pc.astype(np.float64), gv, gf)
        on_g = sq_g < 1e-8
        if on_g.any():
            ws = winding_numbers(bv, bf, fr.scan_pc[on_g])
            inside_s += int((ws > 0.5).sum())
            total_s += int(on_g.sum())
        rel = relative_transforms(torch.as_tensor(fr.pose)[None], canon, joints, body.parents)
        skinned = skin_points(rest, gw, rel, torch.as_tensor(fr.transl)[None])[0].numpy()
        d = np.linalg.norm(skinned - gv, axis=1)
        per_motion.setdefault(motions[k], []).append(
            (float(d[hem].mean()) if hem.any() else float("nan"), float(d.mean())))
    hem_motion = {m: round(float(np.mean([a for a, _ in v])), 4) for m, v in per_motion.items()}
    garment_motion = {m: round(float(np.mean([b for _, b in v])), 4)
                      for m, v in per_motion.items()}
    inside_frac = inside_s / max(total_s, 1)
    out = {
        "subject": str(root), "outfit": subj.info.outfit, "frames": len(names),
        "garment_vertices": int(len(g["garment_rest"])),
        "max_garment_body_distance": round(max_d, 4),
        "max_distance_by_motion": {m: round(v, 4) for m, v in max_by_motion.items()},
        "inside_fraction": round(inside_frac, 5),
        "garment_samples": total_s,
        "inside_vertex_fraction": round(inside_v / max(total_v, 1), 5),
        "hem_motion": hem_motion, "garment_motion": garment_motion,
    }
    checks = {"max_distance_ok": max_d < MAX_DISTANCE_M,
              "inside_ok": inside_frac < MAX_INSIDE_FRACTION}
    if subj.info.outfit in SNUG_OUTFITS:
        checks["snug_ok"] = max_d < MAX_SNUG_DISTANCE_M
    if "walk" in hem_motion and subj.info.outfit in SWINGING_OUTFITS:
        checks["hem_walk_ok"] = hem_motion["walk"] > MIN_HEM_MOTION_M
    out.update(checks)
    timing_path = root / TIMING_FILE
    if timing_path.exists():
        out["timing"] = read_toml(timing_path)
    return out


def _stats(args: argparse.Namespace) -> int:
    from fite_core.cli.output import print_json

    st = subject_stats(args.subject)
    if args.json:
        print_json(st)
    else:
        print(json.dumps(st, indent=2))
    ok = all(v for k, v in st.items() if k.endswith("_ok"))
    return 0 if ok else 1
