#!/usr/bin/env bash
# The CUDA readiness check (docs/cluster.md): on one GPU, in under 5 minutes,
#   1. the tests marked `cuda` (pytest -m cuda),
#   2. `fite bench --json` on CUDA,
#   3. a short `paper`-profile training of stage one and stage two on a tiny subject.
# Usage: bash tools/gpu_check.sh [OUT_DIR]   (default: gpu_check_out; a .venv is used when
# present). Prints one JSON line per part and exits non-zero when any part fails.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-${OUT:-gpu_check_out}}"
mkdir -p "$OUT"
PY="${PYTHON:-python}"
[ -x .venv/bin/python ] && PY=.venv/bin/python
FITE=("$PY" -m fite_core.cli)

"$PY" - <<'PY'
import torch, sys
if not torch.cuda.is_available():
    sys.exit("gpu_check: torch sees no CUDA device (torch %s, built for CUDA %s)"
             % (torch.__version__, torch.version.cuda))
print('{"part": "device", "name": "%s", "torch": "%s", "cuda": "%s", "bf16": %s}'
      % (torch.cuda.get_device_name(0), torch.__version__, torch.version.cuda,
         str(torch.cuda.is_bf16_supported()).lower()))
PY

t0=$(date +%s)
"$PY" -m pytest -q -m cuda tests/test_cuda.py -p no:cacheprovider > "$OUT/cuda_tests.txt" 2>&1 \
  && ok=true || ok=false
echo "{\"part\": \"cuda_tests\", \"ok\": $ok, \"seconds\": $(( $(date +%s) - t0 )), \"summary\": \"$(tail -1 "$OUT/cuda_tests.txt")\"}"
$ok

t0=$(date +%s)
"${FITE[@]}" bench --json --avatar-profiles paper --avatar-points 50000 > "$OUT/bench.jsonl" 2> "$OUT/bench.err"
echo "{\"part\": \"bench\", \"ok\": true, \"seconds\": $(( $(date +%s) - t0 )), \"lines\": $(wc -l < "$OUT/bench.jsonl")}"

# a tiny subject: the open body in 6 + 2 random poses, scans 1 cm out along the normals
t0=$(date +%s)
"$PY" - "$OUT/subject" <<'PY'
import sys
from pathlib import Path
from fite_core.body.files import load_body
from tests.helpers import write_posed_subject
write_posed_subject(Path(sys.argv[1]), load_body("open"), 6, 2, points=20000, offset=0.01)
PY
"${FITE[@]}" template train --subject "$OUT/subject" --profile paper --steps 300 \
  --out "$OUT/stage_one" --quiet --json > "$OUT/stage_one.json"
"${FITE[@]}" template extract "$OUT/stage_one" --out "$OUT/template.npz" --points 20000 \
  --json > "$OUT/extract.json"
"${FITE[@]}" avatar train --subjects "$OUT/subject" --template "$OUT/template.npz" \
  --profile paper --steps 200 --precision auto --out "$OUT/stage_two" --quiet --json \
  > "$OUT/stage_two.json"
"$PY" - "$OUT" "$(( $(date +%s) - t0 ))" <<'PY'
import json, sys
from pathlib import Path
out, secs = Path(sys.argv[1]), int(sys.argv[2])
def steps_per_s(run):
    recs = [json.loads(l) for l in (out / run / "log.jsonl").read_text().splitlines()]
    done = [r for r in recs if r.get("event") == "done"][-1]
    return round(done["step"] / done["time"], 2), done.get("loss")
s1, s2 = steps_per_s("stage_one"), steps_per_s("stage_two")
print(json.dumps({"part": "paper_training", "ok": True, "seconds": secs,
                  "stage_one_steps_per_s": s1[0], "stage_one_loss": s1[1],
                  "stage_two_steps_per_s": s2[0], "stage_two_loss": s2[1]}))
PY
