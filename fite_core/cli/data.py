"""``fite data``: check a subject folder against the training-data format (docs/design.md §6)."""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.cli.output import print_json
from fite_core.data.occupancy import outer_fraction
from fite_core.data.subject import (
    SPLITS,
    ScanFrame,
    frame_from_arrays,
    load_frame_arrays,
    open_subject,
)
from fite_core.errors import FiteError
from fite_core.progress import progress


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("data", help="training data: check a subject folder, import the "
                                         "paper's")
    dsub = parser.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    dsub.required = True
    check = dsub.add_parser(
        "check", help="validate every frame file of a subject and measure its outer surface",
        description="Validate DIR/{train,test}/*.npz (keys, shapes, dtypes, finiteness, unit "
                    "normals, face indices, equal point counts) and estimate the fraction of "
                    "scan_pc points lying on the outer surface (winding number just outside "
                    "along the normal below 0.5). Exit status 1 when any file is bad.")
    check.add_argument("dir", type=Path, help="subject folder (with subject.toml)")
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.add_argument("--points", type=int, default=2000,
                       help="scan_pc points per frame tested for outer_fraction (default 2000)")
    check.add_argument("--max-frames", type=int, default=16,
                       help="frames per split tested for outer_fraction, evenly spaced "
                            "(default 16; 0 = all)")
    check.add_argument("--seed", type=int, default=0)
    check.add_argument("--quiet", action="store_true", help="no progress bar")
    check.set_defaults(func=cmd_check)

    imp = dsub.add_parser(
        "import", help="the paper's data (the FITE layout, POP/CAPE packed frames) as a "
                       "subject folder",
        description="--from fite reads one subject of the reference code's layout: "
                    "ROOT/data_scans/NAME/{train,test}/*.npz, ROOT/data_templates/NAME/"
                    "NAME_minimal_tpose.ply and ROOT/data_templates/gender_list.yaml; it "
                    "validates every frame, fits the body's shape to the minimal T-pose "
                    "(refused above 5 mm mean residual) and links the frames (or copies "
                    "them). --from pop reads ROOT = packed/OUTFIT/{train,test,val}/*.npz "
                    "(scan_pc, scan_n, scan_name, body_verts, vtransf): the body is fitted "
                    "to body_verts (one shape; poses too unless --params gives them) and each "
                    "frame's surface is reconstructed by screened Poisson. Both write "
                    "subject.toml, splits.toml and import.toml and print the report (frames, "
                    "shape, residuals, seconds per frame).")
    imp.add_argument("root", type=Path,
                     help="the layout's root folder (--from pop: the packed outfit folder)")
    imp.add_argument("--from", dest="layout", default="fite", choices=("fite", "pop"),
                     help="fite: the FITE reference code's layout; pop: POP/ReSynth/CAPE "
                          "packed frames")
    imp.add_argument("--subject", help="subject NAME in the layout (--from fite: required; "
                                       "--from pop: the new subject's name, default the "
                                       "folder's)")
    imp.add_argument("--body", default="open",
                     help="open, an SMPL or SMPL-X .pkl/.npz (SMPL-X and SMPL-H are read in "
                          "SMPL's 24 joints), or (--from fite) a folder of them picked by "
                          "gender")
    imp.add_argument("--params", type=Path,
                     help="--from pop: folder of per-frame SCAN_NAME.npz with pose [72] (or "
                          "global_orient + body_pose [69] SMPL / [63] SMPL-X); default: poses "
                          "fitted to body_verts")
    imp.add_argument("--out", required=True, type=Path, help="the new subject folder")
    imp.add_argument("--split-like", default="official", choices=("official", "paper"),
                     help="official: the layout's train/test; paper: train on every second "
                          "official train frame, the rest held out (docs/design.md §6.10)")
    imp.add_argument("--copy", action="store_true",
                     help="--from fite: copy the frames instead of linking")
    imp.add_argument("--quiet", action="store_true", help="no progress bar")
    imp.add_argument("--json", action="store_true", help="print the report as one JSON line")
    imp.set_defaults(func=cmd_import)


def cmd_import(args: argparse.Namespace) -> int:
    from fite_core.data.paper_layouts import (
        FiteImportConfig,
        PopImportConfig,
        import_fite_layout,
        import_pop_packed,
    )

    if args.layout == "fite":
        if not args.subject:
            raise FiteError("--from fite needs the subject's name", field="--subject",
                            expected="a NAME of ROOT/data_scans")
        if args.params:
            raise FiteError("--params is for --from pop (the FITE layout has poses)",
                            field="--params")
        cfg = FiteImportConfig(root=str(args.root), subject=args.subject, body=str(args.body),
                               split=args.split_like, copy=args.copy)
        report = import_fite_layout(cfg, args.out, progress=not args.quiet)
    else:
        if args.copy:
            raise FiteError("--copy is for --from fite (--from pop writes new frames)",
                            field="--copy")
        pcfg = PopImportConfig(root=str(args.root), body=str(args.body),
                               params=str(args.params or ""), split=args.split_like,
                               name=args.subject or "")
        report = import_pop_packed(pcfg, args.out, progress=not args.quiet)
    if args.json:
        print_json(report)
    else:
        f = report["frames"]
        text = (f"imported {report['name']} into {report['subject']}: {f['train']} train + "
                f"{f['test']} test frames of {report['points']} points, body residual "
                f"{report['body_residual_mm']:.2f} mm")
        if "surface_mm" in report:
            text += f", surfaces {report['surface_mm']:.2f} mm from the points"
        print(f"{text}, {report['seconds_per_frame']:.3f} s per frame")
    return 0


def _outer_indices(count: int, max_frames: int) -> set[int]:
    if max_frames <= 0 or count <= max_frames:
        return set(range(count))
    return {int(round(i)) for i in np.linspace(0, count - 1, max_frames)}


def check_subject(root: Path, points: int = 2000, max_frames: int = 16, seed: int = 0,
                  quiet: bool = False) -> dict[str, Any]:
    """The report of ``fite data check`` as a dict (see the command's help)."""
    subject = open_subject(root, require_info=False)
    rng = np.random.default_rng(seed)
    report: dict[str, Any] = {"subject": str(root), "name": subject.info.name,
                              "info_file": (root / "subject.toml").exists(), "splits": {}}
    good: dict[str, list[tuple[Path, ScanFrame, float | None]]] = {}
    bad: dict[str, list[dict[str, str]]] = {}
    nan: dict[str, int] = {}
    n_files: dict[str, int] = {}
    counts: Counter[int] = Counter()
    for split in SPLITS:
        paths = subject.frame_paths(split)
        n_files[split] = len(paths)
        test_outer = _outer_indices(len(paths), max_frames)
        good[split], bad[split], nan[split] = [], [], 0
        for i, path in enumerate(progress(paths, f"check {split}", quiet=quiet)):
            try:
                data = load_frame_arrays(path)
                nan[split] += sum(int((~np.isfinite(a)).sum()) for a in data.values()
                                  if a.dtype.kind == "f")
                frame = frame_from_arrays(data, path)
            except FiteError as exc:
                bad[split].append({"file": path.name, "error": str(exc)})
                continue
            frac = None
            if i in test_outer:
                n = frame.num_points
                idx = rng.choice(n, size=min(points, n), replace=False) if points > 0 else []
                if len(idx):
                    frac = outer_fraction(frame.scan_v, frame.scan_f, frame.scan_pc[idx],
                                          frame.scan_n[idx])
            good[split].append((path, frame, frac))
            counts[frame.num_points] += 1
    # N must be equal across the subject's frames: the most common count is the reference.
    ref_n = counts.most_common(1)[0][0] if counts else None
    for split in SPLITS:
        frames = []
        for path, frame, frac in good[split]:
            if frame.num_points != ref_n:
                bad[split].append({"file": path.name, "error": str(FiteError(
                    "point count differs from the subject's other frames", path=path,
                    field="scan_pc", expected=f"{ref_n} points", found=str(frame.num_points)))})
            else:
                frames.append((frame, frac))
        poses = np.stack([f.pose for f, _ in frames]) if frames else np.zeros((0, 72))
        fracs = [x for _, x in frames if x is not None]
        bad[split].sort(key=lambda b: b["file"])
        report["splits"][split] = {
            "frames": n_files[split],
            "valid_frames": len(frames),
            "points": ref_n,
            "nan": nan[split],
            "outer_fraction": float(np.mean(fracs)) if fracs else None,
            "outer_frames": len(fracs),
            "outer_points_per_frame": min(points, ref_n) if ref_n else 0,
            "pose_min": float(poses.min()) if len(poses) else None,
            "pose_max": float(poses.max()) if len(poses) else None,
            "bad_files": [b["file"] for b in bad[split]],
            "errors": bad[split],
        }
    report["ok"] = all(not s["bad_files"] for s in report["splits"].values()) and any(
        s["valid_frames"] for s in report["splits"].values())
    return report


def cmd_check(args: argparse.Namespace) -> int:
    report = check_subject(args.dir, points=args.points, max_frames=args.max_frames,
                           seed=args.seed, quiet=args.quiet)
    if args.json:
        print_json(report)
    else:
        print(f"subject {report['name']} ({report['subject']})"
              + ("" if report["info_file"] else "  [no subject.toml: defaults assumed]"))
        for split, s in report["splits"].items():
            of = "-" if s["outer_fraction"] is None else f"{s['outer_fraction']:.4f}"
            pr = ("-" if s["pose_min"] is None
                  else f"[{s['pose_min']:.3f}, {s['pose_max']:.3f}]")
            print(f"  {split}: {s['frames']} frames, {s['points']} points/frame, nan "
                  f"{s['nan']}, outer_fraction {of} ({s['outer_frames']} frames x "
                  f"{s['outer_points_per_frame']} points), pose range {pr}, "
                  f"{len(s['bad_files'])} bad")
            for b in s["errors"]:
                print(f"    BAD {b['error']}")
        if not any(s["valid_frames"] for s in report["splits"].values()):
            print("  no valid frames")
    return 0 if report["ok"] else 1
