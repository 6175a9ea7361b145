"""How far a subject's training frames agree on occupancy once mapped to the canonical pose.

    .venv/bin/python tools/canonical_agreement.py --run RUN --subject data/gown --json

Stage one learns one pose-conditioned occupancy in canonical space, so it can fit its frames
only as well as they agree there. For the stage-one run ``RUN`` (its skinning field: a
diffused grid, nearest-vertex or FITE-LS's learned one), every training frame's occupancy
samples (the run's sample settings, one draw) are mapped to the canonical pose with the run's
correspondence search; samples with exactly one root are kept. For each kept sample, the
samples of *other* frames within ``--radius`` metres of its canonical point are found, and
the fraction of them with the other label is its disagreement. Printed per band of distance
from the posed body (its nearest vertex) and per label: the mean disagreement over all other
frames, over frames of the same motion (name prefix) and over the other motions. A surface
passing through the ball gives some disagreement even for a perfectly consistent subject
(0.13 at 1 cm within 5 cm of the dress's body).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

BANDS = (0.0, 0.02, 0.05, 0.10, 0.20, 0.30, np.inf)
"""Metres from the posed body: the bands of the printed rows."""


def disagreement(canon: np.ndarray, label: np.ndarray, frame_of: np.ndarray,
                 motion: np.ndarray, queries: np.ndarray, radius: float) -> np.ndarray:
    """For each query sample, the fraction of other frames' samples within ``radius`` of its
    canonical point that carry the other label: ``[Q, 3]`` over all other frames, frames of
    the same motion, frames of other motions (NaN where there is none).

    ``canon [N, 3]`` canonical points, ``label [N]`` bool (inside), ``frame_of [N]`` frame
    index, ``motion [N]`` motion name, ``queries [Q]`` indices into them.
    """
    from scipy.spatial import cKDTree

    near_all = cKDTree(canon).query_ball_point(canon[queries], radius)
    scores = np.full((len(queries), 3), np.nan)
    for row, (q, near) in enumerate(zip(queries, near_all, strict=True)):
        near = np.asarray(near, dtype=int)
        near = near[frame_of[near] != frame_of[q]]
        same = motion[near] == motion[q]
        for col, sel in enumerate((near, near[same], near[~same])):
            if len(sel):
                scores[row, col] = float(np.mean(label[sel] != label[q]))
    return scores


def main() -> None:
    import torch
    from scipy.spatial import cKDTree

    from fite_core.body.lbs import pose_body
    from fite_core.data.subject import open_subject
    from fite_core.progress import progress
    from fite_core.template.config import load_run_config
    from fite_core.template.correspondences import search_correspondences
    from fite_core.template.fields import resolve_field, run_field_spec
    from fite_core.template.samples import build_frame_pool
    from fite_core.template.train import training_frames

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--run", required=True, type=Path, help="a stage-one run folder")
    ap.add_argument("--subject", required=True, type=Path)
    ap.add_argument("--points", type=int, default=4000,
                    help="samples searched per frame (drawn from the frame's samples)")
    ap.add_argument("--queries", type=int, default=50_000,
                    help="kept samples whose neighbours are counted")
    ap.add_argument("--radius", type=float, default=0.01, help="metres, canonical space")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    for flag, value in (("--points", args.points), ("--queries", args.queries),
                        ("--radius", args.radius)):
        if not value > 0:
            ap.error(f"{flag} must be > 0, not {value}")

    cfg = load_run_config(args.run)
    subject = open_subject(args.subject)
    body = subject.load_body()
    field, _ = resolve_field(body, args.run, run_field_spec(args.run), progress=not args.quiet)
    paths = training_frames(subject, cfg)
    rng = np.random.default_rng(args.seed)
    canon, label, frame_of, dist = [], [], [], []
    with tempfile.TemporaryDirectory() as cache, torch.no_grad():
        for i, p in enumerate(progress(paths, "canonical samples", quiet=args.quiet)):
            pool, _ = build_frame_pool(subject, p, i, body, SimpleNamespace(field_id="samples"),
                                       cfg.search, cfg.seed, Path(cache), cfg.init_bones, 1,
                                       cfg.samples, search=False)
            pick = rng.choice(len(pool.points), min(args.points, len(pool.points)),
                              replace=False)
            xd = pool.points[pick]
            c = search_correspondences(field, xd, pool.tfs, pool.transl, cfg.init_bones,
                                       cfg.search)
            one = (c.valid.sum(1) == 1).numpy()
            xc = c.xc[torch.arange(len(pick)), c.valid.float().argmax(1)].numpy()
            frame = subject.load_frame(p)
            verts = pose_body(body, frame.pose, frame.transl).vertices[0].numpy()
            canon.append(xc[one])
            label.append(pool.occ.numpy()[pick][one] > 0.5)
            frame_of.append(np.full(int(one.sum()), i))
            dist.append(cKDTree(verts).query(xd.numpy()[one])[0])
    canon, label, frame_of, dist = map(np.concatenate, (canon, label, frame_of, dist))
    motion = np.array([p.stem.rsplit("_", 1)[0] for p in paths])[frame_of]
    queries = rng.choice(len(canon), min(args.queries, len(canon)), replace=False)
    scores = disagreement(canon, label, frame_of, motion, queries, args.radius)
    band = np.digitize(dist[queries], BANDS) - 1
    rows = []
    for b in range(len(BANDS) - 1):
        for lab, name in ((True, "inside"), (False, "outside")):
            m = (band == b) & (label[queries] == lab)
            if not m.any():
                continue
            mean = [None if np.isnan(scores[m, k]).all() else round(float(np.nanmean(
                scores[m, k])), 3) for k in range(3)]
            rows.append({"band_m": [BANDS[b], None if np.isinf(BANDS[b + 1]) else BANDS[b + 1]],
                         "label": name, "samples": int(m.sum()), "disagree_other_frames": mean[0],
                         "disagree_same_motion": mean[1], "disagree_other_motions": mean[2]})
    if args.json:
        for r in rows:
            print(json.dumps({"run": str(args.run), "radius_m": args.radius, **r}))
        return
    print(f"{'metres from body':>18} {'label':>8} {'samples':>8} {'all':>6} {'same':>6} "
          f"{'other':>6}   (disagreement within {args.radius * 100:g} cm, canonical)")
    for r in rows:
        lo, hi = r["band_m"]
        span = f"{lo:.2f}-{hi:.2f}" if hi is not None else f">= {lo:.2f}"
        vals = [("  -" if v is None else f"{v:.3f}") for v in
                (r["disagree_other_frames"], r["disagree_same_motion"],
                 r["disagree_other_motions"])]
        print(f"{span:>18} {r['label']:>8} {r['samples']:8d} {vals[0]:>6} {vals[1]:>6} "
              f"{vals[2]:>6}")


if __name__ == "__main__":
    main()
