"""A recipe as a list of ``fite`` commands, each skipped when its output exists (so a rebuild
resumes where it stopped); used by ``fite demo --retrain`` and ``fite prior train``."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from fite_core.errors import FiteError

#: a step: its name, the file whose existence means it is done, the ``fite`` arguments
Step = tuple[str, Path, list[str]]


def run_fite(argv: list[str]) -> None:
    """Run one ``fite`` command in this process; a non-zero status is an error."""
    from fite_core.cli import main

    print("+ fite " + " ".join(argv), flush=True)
    rc = main(argv)
    if rc:
        raise FiteError(f"step failed with status {rc}: fite {' '.join(argv)}")


def run_steps(steps: Sequence[Step]) -> dict[str, float]:
    """Run the steps not done yet, in order; returns seconds per step run. A training step
    (name ending ``_train``) has no file of its own at the end, so its output is a ``done``
    marker written here when the command returns."""
    timings: dict[str, float] = {}
    for name, output, argv in steps:
        if output.exists():
            print(f"= {name}: {output} exists, skipped", flush=True)
            continue
        t0 = time.perf_counter()
        run_fite(argv)
        if name.endswith("_train"):
            output.write_text("done\n")
        timings[name] = round(time.perf_counter() - t0, 2)
    return timings
