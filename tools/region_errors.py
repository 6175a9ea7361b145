"""Where each variant of a ``fite eval`` report loses: d_cham split over body regions.

    .venv/bin/python tools/region_errors.py --report runs/eval_gown --subject data/gown \
        --variants POP+PPE,FITE,LBS --json

For every variant the report trained on ``--subject``, every test frame is posed, and the
model's points and the scan's are labelled by the region of the nearest posed body vertex,
or "away from the body" beyond ``--away`` metres (``fite_core.eval.regions``). Printed per
(variant, split kind): each region's share of d_cham (x 1e5; the shares sum to the frame's
d_cham) and its one-way distances, averaged over the frames. ``--json`` prints one JSON
line per row instead of the table.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def main() -> None:
    from fite_core.body.lbs import pose_body
    from fite_core.data.splits import frame_kinds
    from fite_core.data.subject import open_subject, select_frames
    from fite_core.eval.regions import AWAY_DISTANCE, REGION_NAMES, region_errors, vertex_regions
    from fite_core.eval.variants import EvalConfig, load_variant_model, parse_variants
    from fite_core.fileio import config_from_dict, read_toml
    from fite_core.progress import progress

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--report", required=True, type=Path, help="a `fite eval --out` folder")
    ap.add_argument("--subject", required=True, type=Path)
    ap.add_argument("--variants", default="POP+PPE,FITE,LBS")
    ap.add_argument("--away", type=float, default=AWAY_DISTANCE)
    ap.add_argument("--seed", type=int, default=None,
                    help="the seed whose runs to score (default: the report's first seed)")
    ap.add_argument("--max-frames", type=int, default=0,
                    help="at most N frames, evenly spaced (0 = all)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()

    config = config_from_dict(EvalConfig, read_toml(args.report / "eval.toml"),
                              args.report / "eval.toml")
    subject = open_subject(args.subject)
    body = subject.load_body()
    labels = vertex_regions(body.weights)
    kinds, _ = frame_kinds(subject, config.split)
    paths = select_frames(subject.frame_paths(config.split), args.max_frames)
    seed = config.seed if args.seed is None else args.seed
    rows = []
    for variant in parse_variants(args.variants):
        model = load_variant_model(args.report, subject.info.name, variant, config, seed)
        acc: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for p in progress(paths, f"regions {variant}", quiet=args.quiet):
            frame = subject.load_frame(p)
            pts, _ = model.pose(frame.pose, frame.transl)
            verts = pose_body(body, frame.pose, frame.transl).vertices[0].numpy()
            per = region_errors(pts, frame.scan_pc, verts, labels, args.away)
            for name, r in per.items():
                a = acc[kinds[p.stem]]
                a[f"{name}/share"].append(r["share"])
                a[f"{name}/gt"].append(r["gt_points"] / max(1, len(frame.scan_pc)))
                for side in ("gt_to_pred", "pred_to_gt"):
                    if r[side] is not None:
                        a[f"{name}/{side}"].append(r[side])
        for kind, a in sorted(acc.items()):
            row = {"variant": variant, "seed": seed, "split": kind, "frames": len(a["torso/share"]),
                   "d_cham": float(sum(np.mean(a[f"{n}/share"]) for n in REGION_NAMES))}
            row["regions"] = {n: {
                "share": float(np.mean(a[f"{n}/share"])),
                "scan_fraction": float(np.mean(a[f"{n}/gt"])),
                "gt_to_pred": float(np.mean(a[f"{n}/gt_to_pred"])) if a[f"{n}/gt_to_pred"]
                else None,
                "pred_to_gt": float(np.mean(a[f"{n}/pred_to_gt"])) if a[f"{n}/pred_to_gt"]
                else None} for n in REGION_NAMES}
            rows.append(row)
    if args.json:
        for row in rows:
            print(json.dumps(row))
        return
    for kind in sorted({r["split"] for r in rows}):
        these = [r for r in rows if r["split"] == kind]
        print(f"\n{kind}: share of d_cham x1e5 per region (scan -> model / model -> scan)")
        print("| region | scan share | " + " | ".join(r["variant"] for r in these) + " |")
        print("|---|---:|" + "---:|" * len(these))
        for n in REGION_NAMES:
            frac = these[0]["regions"][n]["scan_fraction"]
            cells = []
            for r in these:
                g = r["regions"][n]
                one_way = "/".join("-" if g[s] is None else f"{g[s]:.1f}"
                                   for s in ("gt_to_pred", "pred_to_gt"))
                cells.append(f"{g['share']:.2f} ({one_way})")
            print(f"| {n} | {100 * frac:.0f} % | " + " | ".join(cells) + " |")
        print("| all | 100 % | " + " | ".join(f"{r['d_cham']:.2f}" for r in these) + " |")


if __name__ == "__main__":
    main()
