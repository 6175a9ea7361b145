"""Progress bars on stderr, so that ``--json`` output on stdout stays clean."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(it: Iterable[T], desc: str, total: int | None = None, quiet: bool = False
             ) -> Iterator[T]:
    """A tqdm progress bar on stderr over ``it`` (nothing is drawn when ``quiet``)."""
    return iter(tqdm(it, desc=desc, total=total, disable=quiet, file=sys.stderr,
                     dynamic_ncols=True, leave=False))


@contextlib.contextmanager
def progress_counter(desc: str, total: int, quiet: bool = False
                     ) -> Iterator[Callable[..., None]]:
    """A tqdm bar on stderr driven by hand: yields ``show(done, total=None, stage=None)``,
    which sets the count (and, when given, the total and a stage shown after ``desc``)."""
    bar = tqdm(total=total, desc=desc, disable=quiet, file=sys.stderr, dynamic_ncols=True,
               leave=False)

    def show(done: int, total: int | None = None, stage: str | None = None) -> None:
        if total is not None and total != bar.total:
            bar.total = total
        if stage is not None:
            bar.set_description_str(f"{desc} ({stage})", refresh=False)
        bar.update(done - bar.n)

    try:
        yield show
    finally:
        bar.close()
