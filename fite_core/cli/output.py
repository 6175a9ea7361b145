"""What the command line prints: one JSON object per line, or ``key: value`` summaries."""

from __future__ import annotations

import json
import sys
from typing import Any


def print_json(obj: Any) -> None:
    """One JSON object on one line of stdout."""
    print(json.dumps(obj, sort_keys=False, default=_json_default))
    sys.stdout.flush()


def print_info(info: dict[str, Any], as_json: bool) -> None:
    """A summary: one JSON line with ``--json``, else ``key: value`` lines."""
    if as_json:
        print_json(info)
    else:
        for k, v in info.items():
            print(f"{k}: {v}")


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "__fspath__"):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
