"""Strong scaling of stage-two training under torchrun on this machine: one JSON line.

Trains the same run (``cpu`` profile, a posed open-body subject, a body template) three
ways in one go: one process on all cores, one process on one core, and ``--ranks`` gloo
ranks of one core each (``torchrun --standalone``). Reports steps/s from each run's log
(training time only, not start-up), the speed-ups against both single-process runs, and the
step time split into a fixed part and a part per frame (one process at batch 1 and 4).

    python tools/ddp_scaling.py [--steps 30] [--ranks 2] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make_subject(work: Path) -> tuple[Path, Path]:
    sys.path.insert(0, str(ROOT))
    from fite_core.body.files import load_body
    from fite_core.template.package import template_from_body
    from tests.helpers import write_posed_subject

    body = load_body("open")
    tpl = work / "template.npz"
    if not tpl.exists():
        template_from_body(body, 5000, seed=0).save(tpl)
    subject = work / "subject"
    if not subject.exists():
        write_posed_subject(subject, body, 8, 0, points=20000, offset=0.01)
    return subject, tpl


def train(work: Path, name: str, ranks: int, threads: int, subject: Path, tpl: Path,
          steps: int, batch: int = 4) -> float:
    run = work / name
    argv = ["-m", "fite_core.cli", "avatar", "train", "--subjects", str(subject),
            "--template", str(tpl), "--profile", "cpu", "--steps", str(steps),
            "--points", "2000", "--precision", "fp32", "--batch-size", str(batch),
            "--fresh", "--quiet", "--out", str(run)]
    cmd = [sys.executable, *argv] if ranks == 1 else \
        [sys.executable, "-m", "torch.distributed.run", "--standalone",
         "--nproc_per_node", str(ranks), *argv]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONWARNINGS": "ignore"}
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    recs = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    done = [r for r in recs if r.get("event") == "done"][-1]
    return steps / float(done["time"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="fite_ddp_"))
    work.mkdir(parents=True, exist_ok=True)
    subject, tpl = make_subject(work)
    cores = os.cpu_count() or 1
    one_all = train(work, "one_all_cores", 1, cores, subject, tpl, args.steps)
    one_1 = train(work, "one_one_core", 1, 1, subject, tpl, args.steps)
    many = train(work, f"ranks_{args.ranks}", args.ranks, max(1, cores // args.ranks),
                 subject, tpl, args.steps)
    # the step's fixed part (features, correction, optimiser) and per-frame part, from one
    # process on all cores at batch 1 and batch 4: t(b) = fixed + b * per_frame
    t1 = 1.0 / train(work, "batch_1", 1, cores, subject, tpl, args.steps, batch=1)
    t4 = 1.0 / one_all
    per_frame = (t4 - t1) / 3.0
    fixed = t1 - per_frame
    print(json.dumps({
        "bench": "ddp_scaling", "cores": cores, "steps": args.steps, "profile": "cpu",
        "points": 2000, "batch": 4,
        "steps_per_s": {"1_process_all_cores": round(one_all, 3),
                        "1_process_1_core": round(one_1, 3),
                        f"{args.ranks}_ranks": round(many, 3)},
        "speedup_vs_1_process_all_cores": round(many / one_all, 3),
        "speedup_vs_1_process_1_core": round(many / one_1, 3),
        "step_s_fixed": round(fixed, 4), "step_s_per_frame": round(per_frame, 4),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
