"""Helpers shared by the command modules: JSON output, progress bars, device choice."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

import torch
from tqdm import tqdm

T = TypeVar("T")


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


def progress(it: Iterable[T], desc: str, total: int | None = None, quiet: bool = False
             ) -> Iterator[T]:
    """A tqdm progress bar on stderr (so ``--json`` output on stdout stays clean)."""
    return iter(tqdm(it, desc=desc, total=total, disable=quiet, file=sys.stderr,
                     dynamic_ncols=True, leave=False))


def default_device() -> torch.device:
    """CUDA when present, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
