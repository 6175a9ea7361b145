"""The run folder: what a training run writes and how it resumes (stage one, FITE-LS, stage two).
"""

from __future__ import annotations

import json
from pathlib import Path

CONFIG_FILE = "config.toml"
CHECKPOINT_FILE = "checkpoint.pt"
LOG_FILE = "log.jsonl"

def read_log_upto(path: str | Path, step: int) -> list[str]:
    """The lines of a run's ``log.jsonl`` logged at or before ``step`` (what a run resumed
    from that step's checkpoint keeps); event lines and unreadable lines are dropped."""
    path = Path(path)
    if not path.exists():
        return []
    keep = []
    for line in path.read_text("utf-8").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if "step" in rec and "event" not in rec and int(rec["step"]) <= step:
            keep.append(line)
    return keep
