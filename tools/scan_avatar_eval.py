"""Leave one outfit out: how well ``fite scan avatar`` animates a person from 1, 3 or 10 scans.

The prior is trained without the held-out outfit (``fite prior train --exclude skirt --out
PRIOR``), on other body shapes. From the held-out subject (a synthetic subject of its own
shape, ``runs/prior/skirt``) this script takes K training frames (evenly spaced over the
training list, the first frame for K = 1) and, for each K:

1. writes each frame's scan as a user would have it: the outer surface of the simulated body
   and garment (the body hidden under the cloth dropped), a PLY in metres, Y up;
2. fits the body to them with ``fite scan fit`` (pose per scan, one shape);
3. makes the avatar with ``fite scan avatar FIT --prior PRIOR`` (and, for K = 1, again with
   ``--init random``: the ablation, on the same stage-one template; with ``--seeds N`` both
   K = 1 avatars again at seeds 1..N-1 on that same template, so the spread of the feature
   fit alone is measured beside the difference between the two initialisations);

then scores every avatar on the subject's test frames, interpolation and extrapolation
(ground-truth poses and translations, the avatar's own fitted body), against the LBS-posed
template of the same run and against a stage-two model trained from scratch on all the
subject's training frames with its own stage-one template (the upper reference,
``fite avatar train``). d_cham x1e5 and S_cos as in ``docs/design.md`` §9.

Every step is a command whose output is reused when present, so the script resumes. Results:
``WORK/scan_avatar.json``; ``--write-results`` puts the table into ``docs/results.md``
between its scan-avatar markers.

Usage::

    python tools/scan_avatar_eval.py --subject runs/prior/skirt --template
        runs/prior/skirt.template.npz --prior runs/prior_no_skirt --work runs/scan_eval
        [--scans 1,3,10] [--seeds 1] [--stage fit|avatars|reference|score|all]
        [--write-results]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fite_core.data.occupancy import outer_faces  # noqa: E402
from fite_core.data.splits import frame_kinds  # noqa: E402
from fite_core.data.subject import open_subject  # noqa: E402
from fite_core.fileio import load_npz, write_text_atomic  # noqa: E402
from fite_core.geometry.mesh import drop_unused_vertices  # noqa: E402
from fite_core.geometry.ply import write_ply  # noqa: E402

FITE = [sys.executable, "-m", "fite_core.cli"]
BEGIN, END = "<!-- scan-avatar:begin -->", "<!-- scan-avatar:end -->"


def run(cmd: list[str], log: Path) -> float:
    """Run a ``fite`` command (output to ``log``); returns its seconds."""
    print("+ fite " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    with open(log, "w", encoding="utf-8") as fh:
        rc = subprocess.call(FITE + cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    if rc:
        sys.exit(f"failed ({rc}): see {log}")
    return time.perf_counter() - t0


def pick_frames(subject: Path, k: int) -> list[Path]:
    paths = open_subject(subject).frame_paths("train")
    idx = [0] if k == 1 else np.linspace(0, len(paths) - 1, k).round().astype(int).tolist()
    return [paths[i] for i in idx]


def write_scans(subject: Path, k: int, folder: Path) -> list[Path]:
    """The K scans as PLY files (outer surface, metres, Y up)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for path in pick_frames(subject, k):
        frame = load_npz(path)
        v, f = frame["scan_v"].astype(np.float64), frame["scan_f"].astype(np.int64)
        v, f = drop_unused_vertices(v, f[outer_faces(v, f)])
        ply = folder / f"{path.stem}.ply"
        if not ply.exists():
            write_ply(ply, v.astype(np.float32), f)
        out.append(ply)
    return out


def timed(work: Path, key: str, cmd: list[str]) -> None:
    """Run ``cmd`` (log ``work/KEY.log``) unless ``work/times.json`` has ``key``; record its
    seconds there."""
    path = work / "times.json"
    times = json.loads(path.read_text()) if path.exists() else {}
    if key in times:
        return
    seconds = run(cmd, work / f"{key}.log")
    times = json.loads(path.read_text()) if path.exists() else {}  # another stage's, since
    times[key] = round(seconds, 1)
    write_text_atomic(path, json.dumps(times, indent=1))


def stage_fit(args: argparse.Namespace) -> None:
    for k in args.scans:
        scans = write_scans(args.subject, k, args.work / f"scans_{k}")
        out = args.work / f"fit_{k}"
        timed(args.work, f"fit_{k}", ["scan", "fit", *map(str, scans), "--unit", "m", "--up",
                                      "y", "--out", str(out), "--json", "--quiet"])


def avatar_runs(args: argparse.Namespace) -> list[tuple[str, int, str, int]]:
    """``(name, K, init, seed)`` of every scan avatar: seed 0 for every K, and for K = 1 the
    random ablation and both initialisations at the further ``--seeds``."""
    out = [(f"scans_{k}_prior", k, "prior", 0) for k in args.scans]
    if 1 in args.scans:
        extra = [("scans_1_random", 1, "random", 0)]
        for seed in range(1, args.seeds):
            extra += [(f"scans_1_{init}_seed{seed}", 1, init, seed)
                      for init in ("prior", "random")]
        out[1:1] = extra
    return out


def share_template(src: Path, dst: Path) -> None:
    """The random-initialisation ablation and the further seeds reuse the seed-0 prior run's
    stage one (the same scans and profile): its template and stage-one folder, and their
    seconds. Only the feature initialisation and the feature fit's batches differ."""
    if not (src / "template.npz").exists() or (dst / "template.npz").exists():
        return
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src / "stage_one", dst / "stage_one")
    for name in ("template.npz", "template.toml"):
        shutil.copy2(src / name, dst / name)
    stages = json.loads((src / "stages.json").read_text())
    kept = {k: v for k, v in stages.items() if k in ("stage_one", "extract")}
    (dst / "stages.json").write_text(json.dumps(kept, indent=1) + "\n")


def stage_avatars(args: argparse.Namespace) -> None:
    for name, k, init, seed in avatar_runs(args):
        out = args.work / name
        first = args.work / f"scans_{k}_prior"
        if out != first:
            share_template(first, out)
        timed(args.work, name, ["scan", "avatar", str(args.work / f"fit_{k}"), "--prior",
                                str(args.prior), "--out", str(out), "--init", init,
                                "--profile", args.profile, "--seed", str(seed), "--json",
                                "--quiet"])


def stage_reference(args: argparse.Namespace) -> None:
    out = args.work / "from_scratch"
    timed(args.work, "from_scratch", ["avatar", "train", "--subjects", str(args.subject),
                                      "--template", str(args.template), "--profile",
                                      args.profile, "--precision", "auto", "--out", str(out),
                                      "--quiet", "--json"])


def score_run(run_dir: Path, subject: Path) -> dict:
    """Point metrics per kind of test frame for FITE and the run's LBS-posed template."""
    import torch

    from fite_core.avatar.model import Avatar
    from fite_core.eval.metrics import point_metrics

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    av = Avatar.load(run_dir)
    subj = open_subject(subject)
    kinds, _ = frame_kinds(subj, "test")
    rows: dict[str, dict[str, list]] = {}
    for path in subj.frame_paths("test"):
        f = subj.load_frame(path)
        pts, nrm = av.pose(f.pose[None], f.transl[None])
        bp, bn = av.pose_template(f.pose[None], f.transl[None])
        kind = kinds[path.stem]
        for key, (p, n) in (("fite", (pts[0], nrm[0])), ("lbs", (bp[0], bn[0]))):
            m = point_metrics(p, n, f.scan_pc, f.scan_n)
            rows.setdefault(kind, {}).setdefault(key, []).append(m)
    out = {}
    for kind, by in rows.items():
        out[kind] = {key: {"d_cham_x1e5": float(np.mean([m["d_cham"] for m in ms]) * 1e5),
                           "s_cos": float(np.mean([m["s_cos"] for m in ms])),
                           "frames": len(ms)} for key, ms in by.items()}
    return out


def stage_score(args: argparse.Namespace) -> dict:
    times = json.loads((args.work / "times.json").read_text())
    result: dict = {"subject": str(args.subject), "prior": str(args.prior),
                    "profile": args.profile, "runs": {}, "times_s": times}
    for name, k, init, seed in avatar_runs(args):
        stages = json.loads((args.work / name / "stages.json").read_text())
        result["runs"][name] = {"scans": k, "init": init, "seed": seed, "scores": score_run(
            args.work / name, args.subject), "stages_s": stages,
            "fit_s": times.get(f"fit_{k}"), "avatar_s": times.get(name)}
    if (args.work / "from_scratch" / "checkpoint.pt").exists():
        result["runs"]["from_scratch"] = {"scans": len(open_subject(args.subject).frame_paths(
            "train")), "init": "trained", "scores": score_run(args.work / "from_scratch",
                                                              args.subject),
            "avatar_s": times.get("from_scratch")}
    write_text_atomic(args.work / "scan_avatar.json", json.dumps(result, indent=1) + "\n")
    return result


def _cell(scores: list[dict], kind: str) -> str:
    """``d_cham / S_cos`` of one kind of test frame; ``mean ± std`` over several seeds."""
    d = [sc[kind]["fite"]["d_cham_x1e5"] for sc in scores]
    c = [sc[kind]["fite"]["s_cos"] for sc in scores]
    if len(scores) == 1:
        return f"{d[0]:.2f} / {c[0]:.3f}"
    return (f"{np.mean(d):.2f} ± {np.std(d, ddof=1):.2f} / "
            f"{np.mean(c):.3f} ± {np.std(c, ddof=1):.3f}")


def table(result: dict) -> str:
    """The markdown table: one row per (scans, init), seeds pooled (the seconds are seed
    0's)."""
    kinds = ("interpolation", "extrapolation")
    head = ("| | scans | seeds | " + " | ".join(f"{k} d_cham x1e5 / S_cos" for k in kinds)
            + " | seconds: fit + stage one + features |\n|---|---:|---:|" + "---:|" * len(kinds)
            + "---:|\n")
    first = next(iter(result["runs"].values()))["scores"]
    lbs = " | ".join(f"{first[k]['lbs']['d_cham_x1e5']:.2f} / {first[k]['lbs']['s_cos']:.3f}"
                     for k in kinds)
    lines = [f"| LBS-posed template of the one-scan avatar | 1 | | {lbs} | |"]
    groups: dict[tuple[int, str], list[dict]] = {}
    for r in result["runs"].values():
        groups.setdefault((r["scans"], r["init"]), []).append(r)
    for (scans, init), runs in groups.items():
        r = runs[0]
        cells = " | ".join(_cell([x["scores"] for x in runs], k) for k in kinds)
        if "stages_s" in r:  # the random ablation's stage one is the prior run's, counted
            secs = f"{(r.get('fit_s') or 0) + sum(r['stages_s'].values()):.0f}"
        else:
            secs = f"stage two {r.get('avatar_s') or 0:.0f}"
        label = {"prior": "scan avatar, features from the prior",
                 "random": "scan avatar, random features",
                 "trained": "from scratch on every training frame (upper reference)"}[init]
        lines.append(f"| {label} | {scans} | {len(runs)} | {cells} | {secs} |")
    return head + "\n".join(lines) + "\n"


def write_results(text: str) -> None:
    path = REPO / "docs" / "results.md"
    doc = path.read_text("utf-8")
    if BEGIN in doc:
        a, b = doc.index(BEGIN), doc.index(END) + len(END)
        doc = doc[:a] + BEGIN + "\n" + text + END + doc[b:]
    else:
        doc += "\n" + BEGIN + "\n" + text + END + "\n"
    write_text_atomic(path, doc)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--subject", type=Path, required=True)
    p.add_argument("--template", type=Path, required=True,
                   help="the subject's own stage-one template (for the upper reference)")
    p.add_argument("--prior", type=Path, required=True)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--scans", default="1,3,10")
    p.add_argument("--seeds", type=int, default=1,
                   help="seeds of the one-scan prior / random pair (on one stage-one template)")
    p.add_argument("--profile", default="draft",
                   help="stage two of the avatars and the reference; stage one: cpu")
    p.add_argument("--stage", default="all",
                   choices=("fit", "avatars", "reference", "score", "all"))
    p.add_argument("--write-results", action="store_true")
    args = p.parse_args()
    args.scans = [int(s) for s in args.scans.split(",")]
    if args.seeds < 1:
        p.error(f"--seeds must be at least 1, got {args.seeds}")
    args.work.mkdir(parents=True, exist_ok=True)
    if args.stage in ("fit", "all"):
        stage_fit(args)
    if args.stage in ("avatars", "all"):
        stage_avatars(args)
    if args.stage in ("reference", "all"):
        stage_reference(args)
    if args.stage in ("score", "all"):
        result = stage_score(args)
        text = table(result)
        print(text)
        if args.write_results:
            write_results(text)


if __name__ == "__main__":
    main()
