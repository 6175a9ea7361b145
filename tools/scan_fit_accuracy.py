"""How accurately ``fite scan fit`` recovers a known body: synthetic scans, bare and clothed.

For three body shapes (tall and thin, short and heavy, the default) in three poses the fitter
never saw (the last frame of the built-in ``lunge``, ``kick`` and ``arms_down`` motions),
each turned by a different yaw about the up axis:

- **bare**: the posed shaped body itself, written as a PLY;
- **tight** and **dress**: a synthetic subject (``fite synth --shape ... --outfit ...``, the
  Blender cloth simulation) of the same shape and motions; the scan is the outer surface of
  its body-plus-garment mesh (what a scanner sees: the body under the dress is dropped), an
  open mesh, written in centimetres with Z up as an OBJ.

Every scan is fitted alone through the command line (``fite scan fit SCAN --json``), and the
fit is compared with the truth (:func:`fite_core.eval.fitting.fit_errors`). ``--jobs N`` runs N
fits (and simulations) side by side, each on its share of the cores; every row records it,
since a fit's seconds depend on it. One JSON line per fit goes to ``WORK/accuracy.jsonl`` as it
finishes; a rerun in the same ``WORK`` keeps the rows there and fits only the missing scans
(``--refit`` fits every scan again). The markdown table (means per outfit, and every row)
goes to stdout, or into ``docs/results.md`` between its scan-fit markers with
``--write-results``; ``--picture`` draws three scans with their fits.

Usage::

    python tools/scan_fit_accuracy.py --work /tmp/scanfit [--outfits bare,tight,dress]
        [--jobs 2] [--refit] [--write-results] [--picture docs/images/scan_fit.png]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fite_core.body.files import load_body  # noqa: E402
from fite_core.body.lbs import pose_body, turned_about_up  # noqa: E402
from fite_core.body.model import BodyModel  # noqa: E402
from fite_core.data.garments import OUTFITS  # noqa: E402
from fite_core.data.occupancy import outer_faces  # noqa: E402
from fite_core.data.subject import open_subject  # noqa: E402
from fite_core.eval.fitting import fit_errors  # noqa: E402
from fite_core.fileio import load_npz, write_text_atomic  # noqa: E402
from fite_core.geometry.mesh import drop_unused_vertices  # noqa: E402
from fite_core.geometry.ply import write_ply  # noqa: E402
from fite_core.motion.builtin import procedural_motion  # noqa: E402

SHAPES: dict[str, str] = {
    "tall-thin": "height=0.7,weight=0.2,muscle=0.4",
    "short-heavy": "height=0.25,weight=0.85,gender=0.3",
    "default": "",
}
POSES: tuple[str, ...] = ("lunge", "kick", "arms_down")
YAW_DEG: dict[str, float] = {"lunge": 35.0, "kick": 160.0, "arms_down": 250.0}
FRAMES = 30  # per motion; the last one is the scan
MARK_BEGIN = "<!-- scan-fit-accuracy:begin -->"
MARK_END = "<!-- scan-fit-accuracy:end -->"
TARGETS = {"bare": (0.015, 0.02), "tight": (0.015, 0.02), "dress": (0.03, 0.04)}


def fite(*args: str, threads: int | None = None) -> str:
    """Run the ``fite`` command line (on ``threads`` CPU threads, when given); its stdout."""
    cmd = [sys.executable, "-m", "fite_core.cli", *args]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{res.stderr[-3000:]}")
    return res.stdout


def bare_scans(work: Path, shape_name: str, body: BodyModel) -> list[dict]:
    rows = []
    for motion in POSES:
        seq = procedural_motion(motion, FRAMES)
        pose, transl, _ = turned_about_up(body, seq.poses[-1], seq.transl[-1], YAW_DEG[motion])
        v = pose_body(body, pose[None], transl[None]).vertices[0].numpy()
        path = work / "scans" / f"bare_{shape_name}_{motion}.ply"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_ply(path, v, body.faces)
        rows.append({"outfit": "bare", "shape": shape_name, "pose_name": motion,
                     "scan": str(path), "true_pose": pose, "true_transl": transl})
    return rows


def clothed_scans(work: Path, shape_name: str, shape: str, outfit: str,
                  threads: int | None = None) -> list[dict]:
    subject = work / "subjects" / f"{outfit}_{shape_name}"
    if not (subject / "subject.toml").exists():
        args = ["synth", "--outfit", outfit, "--motions", ",".join(POSES), "--frames",
                str(FRAMES), "--holdout-motions", "", "--out", str(subject), "--quiet"]
        if shape:
            args += ["--shape", shape]
        fite(*args, threads=threads)
    sub = open_subject(subject)
    body = sub.load_body()
    rows = []
    for motion in POSES:
        paths = sorted(p for split in ("train", "test") for p in sub.frame_paths(split)
                       if p.stem.startswith(motion))
        frame = load_npz(paths[-1])
        v, f = frame["scan_v"].astype(np.float64), frame["scan_f"].astype(np.int64)
        keep = outer_faces(v, f)
        v, f = drop_unused_vertices(v, f[keep])
        pose, transl, rot = turned_about_up(body, frame["pose"], frame["transl"], YAW_DEG[motion])
        v = v @ rot.T
        path = work / "scans" / f"{outfit}_{shape_name}_{motion}.obj"
        path.parent.mkdir(parents=True, exist_ok=True)
        cm_z_up = np.stack([v[:, 0], -v[:, 2], v[:, 1]], 1) * 100.0  # Y-up m -> Z-up cm
        lines = [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in cm_z_up]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
        write_text_atomic(path, "\n".join(lines) + "\n")
        rows.append({"outfit": outfit, "shape": shape_name, "pose_name": motion,
                     "scan": str(path), "true_pose": pose, "true_transl": transl,
                     "body": body})
    return rows


def fit_row(work: Path, row: dict, open_body: BodyModel, true_body: BodyModel,
            jobs: int = 1) -> dict:
    out = work / "fits" / Path(row["scan"]).stem
    info = json.loads(fite("scan", "fit", row["scan"], "--out", str(out), "--json",
                           "--quiet", threads=threads_per_job(jobs)))
    fit = load_npz(out / "fit.npz")
    fitted = open_subject(out).load_body() if (out / "subject.toml").exists() else \
        open_body.shaped(fit["shape"]).scaled(float(fit["scale"]))
    err = fit_errors(fitted, fit["pose"][0], fit["transl"][0], true_body, row["true_pose"],
                     row["true_transl"])
    return {"outfit": row["outfit"], "shape": row["shape"], "pose": row["pose_name"],
            "scan": row["scan"], "surface_cm": round(100 * err["surface_m"], 2),
            "joint_cm": round(100 * err["joint_m"], 2),
            "joint_max_cm": round(100 * err["joint_max_m"], 2),
            "height_err_cm": round(100 * err["height_m"], 2),
            "mean_scan_to_body_cm": round(100 * info["per_scan"][0]["mean_scan_to_body_m"], 2),
            "inside_fraction": info["per_scan"][0]["inside_fraction"],
            "start": info["per_scan"][0]["start"], "fit_s": info["fit_s"], "jobs": jobs,
            "out": str(out)}


def threads_per_job(jobs: int) -> int:
    """CPU threads for each of ``jobs`` runs side by side: an equal share of the cores."""
    return max(1, (os.cpu_count() or 1) // jobs)


def side_by_side(tasks: list[Callable[[], dict | list[dict]]], jobs: int) -> list:
    """The tasks' results in the tasks' order, ``jobs`` of them running at a time (each task
    waits on a subprocess, so threads are enough)."""
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return [f.result() for f in [pool.submit(t) for t in tasks]]


def table(rows: list[dict]) -> str:
    head = ("| outfit | surface (cm) | joints (cm) | |height error| (cm) | s per scan | "
            "targets: surface, joints |\n|---|---|---|---|---|---|")
    lines = [head]
    for outfit in TARGETS:
        sel = [r for r in rows if r["outfit"] == outfit]
        if not sel:
            continue
        ts, tj = TARGETS[outfit]
        surface = np.mean([r["surface_cm"] for r in sel])
        lines.append(f"| {outfit} ({len(sel)} scans) | {surface:.2f}"
                     f" | {np.mean([r['joint_cm'] for r in sel]):.2f} | "
                     f"{np.mean([abs(r['height_err_cm']) for r in sel]):.2f} | "
                     f"{np.mean([r['fit_s'] for r in sel]):.0f} | "
                     f"<= {100 * ts:g}, <= {100 * tj:g} |")
    lines += ["", "| outfit | shape | pose | surface (cm) | joints (cm) | worst joint (cm) | "
              "height error (cm) | scan to body (cm) | start | s |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['outfit']} | {r['shape']} | {r['pose']} | {r['surface_cm']} | "
                     f"{r['joint_cm']} | {r['joint_max_cm']} | {r['height_err_cm']} | "
                     f"{r['mean_scan_to_body_cm']} | {r['start']} | {r['fit_s']:.0f} |")
    return "\n".join(lines)


def write_results(text: str) -> None:
    path = REPO / "docs" / "results.md"
    doc = path.read_text("utf-8")
    block = f"{MARK_BEGIN}\n{text}\n{MARK_END}"
    if MARK_BEGIN in doc:
        a, b = doc.index(MARK_BEGIN), doc.index(MARK_END) + len(MARK_END)
        doc = doc[:a] + block + doc[b:]
    else:
        doc = doc.rstrip("\n") + "\n\n" + block + "\n"
    write_text_atomic(path, doc)


def picture(rows: list[dict], path: Path) -> None:
    """Three scans (grey points) with their fitted bodies (blue mesh edges), front views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fite_core.data.scans import load_scan
    from fite_core.geometry.ply import read_ply

    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 4.8))
    for ax, r in zip(np.atleast_1d(axes), rows, strict=True):
        scan = load_scan(r["scan"])
        fitted = read_ply(Path(r["out"]) / "fitted" / f"{Path(r['scan']).stem}.ply")
        fv = scan.to_body(np.asarray(fitted.vertices))
        pts, _ = scan.sample(6000, seed=0)
        ax.scatter(pts[:, 0], pts[:, 1], s=0.4, c="0.6", linewidths=0)
        edges = np.asarray(fitted.faces)[::3][:, [0, 1]]
        seg = fv[edges][:, :, :2]
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(seg, colors=(0.1, 0.3, 0.9, 0.35), linewidths=0.3))
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"{r['outfit']}, {r['shape']}, {r['pose']}\n"
                     f"surface {r['surface_cm']} cm, joints {r['joint_cm']} cm", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--outfits", default="bare,tight,dress")
    parser.add_argument("--shapes", default=",".join(SHAPES))
    parser.add_argument("--jobs", type=int, default=1,
                        help="fits (and simulations) side by side (default 1)")
    parser.add_argument("--refit", action="store_true",
                        help="fit every scan again, not only those missing from the log")
    parser.add_argument("--write-results", action="store_true")
    parser.add_argument("--picture", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, not {args.jobs}")
    for flag, given, known in (("--shapes", args.shapes, SHAPES),
                               ("--outfits", args.outfits, ("bare", *OUTFITS))):
        unknown = [n for n in given.split(",") if n not in known]
        if unknown:
            parser.error(f"{flag}: unknown {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(known)}")
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    open_body = load_body("open")
    threads = threads_per_job(args.jobs)
    groups: list[Callable[[], list[dict]]] = []
    for shape_name in args.shapes.split(","):
        shape = SHAPES[shape_name]
        true_body = open_body.shaped(open_body.shape_space.parse(shape)) if shape else open_body
        for outfit in args.outfits.split(","):
            if outfit == "bare":
                groups.append(lambda s=shape_name, b=true_body: [
                    dict(r, body=b) for r in bare_scans(work, s, b)])
            else:
                groups.append(lambda n=shape_name, s=shape, o=outfit: clothed_scans(
                    work, n, s, o, threads))
    rows_in = [row for group in side_by_side(groups, args.jobs) for row in group]
    log = work / "accuracy.jsonl"
    done: dict[str, dict] = {}
    if log.exists() and not args.refit:
        for line in log.read_text("utf-8").splitlines():
            if line.strip():
                res = json.loads(line)
                done[res["scan"]] = res
    lock = threading.Lock()
    with open(log, "w" if args.refit else "a") as fh:
        def fit_one(row: dict) -> dict:
            if row["scan"] in done:
                return done[row["scan"]]
            res = fit_row(work, row, open_body, row["body"], args.jobs)
            with lock:
                fh.write(json.dumps(res) + "\n")
                fh.flush()
                print(json.dumps(res), file=sys.stderr)
            return res

        results = side_by_side([lambda r=row: fit_one(r) for row in rows_in], args.jobs)
    text = table(results)
    print(text)
    if args.write_results:
        write_results(text)
    if args.picture is not None:
        pick = []
        for outfit, shape_name, pose in (("bare", "short-heavy", "kick"),
                                         ("tight", "tall-thin", "lunge"),
                                         ("dress", "default", "arms_down")):
            pick += [r for r in results if (r["outfit"], r["shape"], r["pose"])
                     == (outfit, shape_name, pose)]
        picture(pick or results[:3], args.picture)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
