"""Progress bars on stderr, so that ``--json`` output on stdout stays clean."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(it: Iterable[T], desc: str, total: int | None = None, quiet: bool = False
             ) -> Iterator[T]:
    """A tqdm progress bar on stderr over ``it`` (nothing is drawn when ``quiet``)."""
    return iter(tqdm(it, desc=desc, total=total, disable=quiet, file=sys.stderr,
                     dynamic_ncols=True, leave=False))
