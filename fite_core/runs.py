"""The run folder: what a training run writes, how it is locked, logged and resumed.

Stage one, FITE-LS and stage two all train through :func:`run_loop` into a
:class:`RunFolder` (docs/design.md §6):

- ``config.toml``: the run's configuration (nested tables), written before training starts;
- ``checkpoint.pt``: everything needed to resume (a dict with a ``format`` tag, read with
  ``torch.load(weights_only=True)``), replaced atomically;
- ``log.jsonl``: one strict JSON object per line (no NaN: a non-finite number is ``null``):
  an ``{"event": "start"}`` record, a record every ``log_every`` steps with the mean of each
  metric since the previous record, ``{"event": "resume"}`` where a process picked the run up
  again, and a final ``{"event": "done"}``;
- ``.lock``: held (``flock``) while a process trains in the folder, so a second process on
  the same folder stops with a clear error instead of writing into it too.

A resumed run drops the log records written after its checkpoint, so its log reads as one
uninterrupted run; a run that is already done is left exactly as it was.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

from fite_core.errors import FiteError
from fite_core.fileio import atomic_path, write_text_atomic
from fite_core.progress import progress as progress_bar

CONFIG_FILE = "config.toml"
CHECKPOINT_FILE = "checkpoint.pt"
LOG_FILE = "log.jsonl"
LOCK_FILE = ".lock"
DONE = "done"


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (strict JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 1) == 0:
        return json_safe(value.item())
    if isinstance(value, Path):
        return str(value)
    return value


def json_line(record: Mapping[str, Any]) -> str:
    """One strict JSON line (``allow_nan=False`` after :func:`json_safe`)."""
    return json.dumps(json_safe(record), allow_nan=False)


def config_differences(old: Mapping[str, Any], new: Mapping[str, Any],
                       free: Collection[str] = (), prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested config dicts (keys in ``free``, at
    any depth by their dotted name, may differ)."""
    out = []
    for key in sorted(set(old) | set(new)):
        name = f"{prefix}{key}"
        if name in free:
            continue
        a, b = old.get(key), new.get(key)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += config_differences(a, b, free, f"{name}.")
        elif _plain(a) != _plain(b):
            out.append(name)
    return out


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, list | tuple) else v


def _lookup(data: Mapping[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(data, Mapping):
            return None
        data = data.get(part)  # type: ignore[assignment]
    return data


class RunFolder:
    """A training run's folder (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT_FILE

    @property
    def log_path(self) -> Path:
        return self.path / LOG_FILE

    # ------------------------------------------------------------------ lock

    @contextlib.contextmanager
    def lock(self) -> Iterator[RunFolder]:
        """Hold the folder's lock while the block runs; a :class:`FiteError` when another
        process holds it. The lock dies with the process, so a killed run never leaves the
        folder locked."""
        self.path.mkdir(parents=True, exist_ok=True)
        path = self.path / LOCK_FILE
        fh = open(path, "a+", encoding="utf-8")  # noqa: SIM115 - held for the block
        try:
            if not _try_lock(fh):
                fh.seek(0)
                owner = fh.read().strip() or "unknown"
                raise FiteError("another process is training in this run folder (use another "
                                "--out, or wait for it to finish)", path=self.path,
                                field=LOCK_FILE, expected="an unlocked run folder",
                                found=f"locked by process {owner}")
            fh.seek(0)
            fh.truncate()
            fh.write(f"{os.getpid()}\n")
            fh.flush()
            yield self
        finally:
            _unlock(fh)
            fh.close()

    # ------------------------------------------------------------------ checkpoint

    def save_checkpoint(self, state: Mapping[str, Any]) -> None:
        """Write ``state`` (a dict with a ``format`` tag) atomically: an interrupted write
        leaves the previous checkpoint in place."""
        import torch

        with atomic_path(self.checkpoint_path) as tmp:
            torch.save(dict(state), tmp)

    def load_checkpoint(self, formats: str | Collection[str]) -> dict[str, Any] | None:
        """The checkpoint (``weights_only``), None when there is none; a :class:`FiteError`
        when it is unreadable or of another kind of run (its ``format`` not in ``formats``)."""
        if not self.checkpoint_path.exists():
            return None
        return load_checkpoint_file(self.checkpoint_path, formats)

    # ------------------------------------------------------------------ log

    def append(self, record: Mapping[str, Any]) -> None:
        """Append one strict JSON line to ``log.jsonl``."""
        self.path.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("a", encoding="utf-8") as fh:
            fh.write(json_line(record) + "\n")
            fh.flush()

    def records(self) -> list[dict[str, Any]]:
        """Every readable record of ``log.jsonl`` in order (a torn last line is skipped)."""
        if not self.log_path.exists():
            return []
        out = []
        for line in self.log_path.read_text("utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict):
                out.append(rec)
        return out

    def step_records(self) -> list[dict[str, Any]]:
        """The logged steps (records with a ``step`` and no ``event``)."""
        return [r for r in self.records() if "step" in r and "event" not in r]

    def final_record(self) -> dict[str, Any] | None:
        """The ``done`` record when the log ends with one, else None."""
        recs = self.records()
        return recs[-1] if recs and recs[-1].get("event") == DONE else None

    def finished(self) -> bool:
        """A checkpoint and a log that ends with ``done`` at its total."""
        last = self.final_record()
        return bool(self.checkpoint_path.exists() and last is not None
                    and int(last.get("step", -1)) >= int(last.get("total", 0)))

    def trim(self, step: int) -> None:
        """Keep the records up to ``step`` (what a run resumed from that step's checkpoint
        keeps): later steps and any ``done`` record go."""
        keep = [r for r in self.records()
                if int(r.get("step", 0)) <= step and r.get("event") != DONE]
        write_text_atomic(self.log_path, "".join(json_line(r) + "\n" for r in keep))

    # ------------------------------------------------------------------ config

    def check_resume(self, old: Mapping[str, Any], new: Mapping[str, Any],
                     free: Collection[str] = ()) -> None:
        """A :class:`FiteError` naming the first key in which the configuration a checkpoint
        was trained with (``old``) differs from the one asked for now (``new``)."""
        diff = config_differences(old, new, free)
        if diff:
            raise FiteError("the run folder holds a checkpoint of another configuration (use "
                            "a new --out, or delete the folder)", path=self.checkpoint_path,
                            field=diff[0], expected=repr(_lookup(old, diff[0])),
                            found=repr(_lookup(new, diff[0])))


def load_checkpoint_file(path: str | Path, formats: str | Collection[str]) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` and check its ``format`` tag."""
    import torch

    path = Path(path)
    wanted = (formats,) if isinstance(formats, str) else tuple(formats)
    if not path.exists():
        raise FiteError("file not found", path=path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is a user error
        raise FiteError("not a readable checkpoint", path=path, expected="a torch checkpoint",
                        found=f"{type(exc).__name__}: {exc}") from exc
    fmt = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
    if fmt not in wanted:
        raise FiteError("the checkpoint is of another kind of run", path=path, field="format",
                        expected=" or ".join(wanted), found=str(fmt))
    return ck


def _try_lock(fh: Any) -> bool:
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            msvcrt.locking(fh.fileno(), msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def _unlock(fh: Any) -> None:
    try:
        import fcntl
    except ImportError:
        import msvcrt

        with contextlib.suppress(OSError):
            msvcrt.locking(fh.fileno(), msvcrt.LK_UNLCK, 1)
        return
    with contextlib.suppress(OSError):
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


# ---------------------------------------------------------------- the resumable loop


@dataclasses.dataclass
class LoopResult:
    """What :func:`run_loop` did: the ``step`` reached of ``total``, the last logged
    ``record`` (the ``done`` record once finished), the training ``elapsed`` seconds, and
    whether the run was already ``finished`` before (then nothing was written)."""

    step: int
    total: int
    record: dict[str, Any]
    elapsed: float
    finished: bool = False

    @property
    def done(self) -> bool:
        return self.step >= self.total


StepFn = Callable[[int], Mapping[str, float]]


def run_loop(
    run: RunFolder,
    *,
    start: int,
    total: int,
    step_fn: StepFn,
    state_fn: Callable[[int, float], Mapping[str, Any]],
    log_every: int,
    checkpoint_every: int,
    desc: str,
    elapsed: float = 0.0,
    stop_after: int | None = None,
    start_info: Mapping[str, Any] | None = None,
    log_extra: Callable[[int], Mapping[str, Any]] | None = None,
    done_extra: Callable[[], Mapping[str, Any]] | None = None,
    callback: Callable[[int, Mapping[str, float]], None] | None = None,
    progress: bool = True,
    writer: bool = True,
) -> LoopResult:
    """Train steps ``start .. total-1`` (or up to ``stop_after``) with logging, checkpoints and
    resume bookkeeping.

    Args:
        run: the run folder (lock it around the call).
        start: the first step to run (0, or the checkpoint's step).
        total: the run's length in steps.
        step_fn: ``step_fn(s)`` runs 0-based step ``s`` and returns its metrics (floats); the
            log records their means since the previous record.
        state_fn: ``state_fn(step, elapsed)`` returns the checkpoint dict after ``step``
            steps; saved every ``checkpoint_every`` steps and at the last step.
        log_every: steps between log records (the last step is always logged).
        desc: the progress bar's label.
        elapsed: training seconds already spent (from the checkpoint).
        start_info: extra fields of the ``start`` record (preparation time, data sizes).
        log_extra: ``log_extra(step)`` adds fields to a step record (learning rate,
            evaluation), called with the number of steps done.
        done_extra: fields added to the ``done`` record.
        callback: called after every step with ``(steps done, metrics)``; may raise to stop.
        writer: False on the ranks of a distributed run other than rank 0: the same loop,
            with nothing written (no log, no checkpoint).

    Returns: :class:`LoopResult`. A run already done (``start >= total`` and a log that ends
    with ``done``) is returned as it is, its log untouched.
    """
    end = total if stop_after is None else min(total, int(stop_after))
    if start >= total:
        final = run.final_record()
        if final is not None:
            return LoopResult(start, total, final, elapsed, finished=True)

    def append(record: Mapping[str, Any]) -> None:
        if writer:
            run.append(record)

    if writer and start == 0:
        write_text_atomic(run.log_path, "")
        append({"event": "start", "step": 0, "total": total, **(start_info or {})})
    elif writer:
        run.trim(start)
        append({"event": "resume", "step": start, "total": total,
                "time": round(elapsed, 3), **(start_info or {})})
    t_start = time.perf_counter() - elapsed
    sums: dict[str, float] = {}
    count = 0
    last: dict[str, Any] = {}
    step = start
    for s in progress_bar(range(start, end), desc, total=max(0, end - start),
                          quiet=not progress):
        metrics = step_fn(s)
        step = s + 1
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v)
        count += 1
        if step % max(1, log_every) == 0 or step == end:
            last = {"step": step, "total": total, **{k: v / count for k, v in sums.items()},
                    "time": round(time.perf_counter() - t_start, 3)}
            if log_extra is not None:
                last.update(log_extra(step))
            append(last)
            sums, count = {}, 0
        if writer and (step % max(1, checkpoint_every) == 0 or step == end):
            run.save_checkpoint(state_fn(step, time.perf_counter() - t_start))
        if callback is not None:
            callback(step, metrics)
    elapsed = time.perf_counter() - t_start if end > start else elapsed
    if step >= total:
        keep = {k: v for k, v in last.items() if k not in ("step", "total", "time")}
        last = {"event": DONE, "step": step, "total": total, "time": round(elapsed, 3),
                **keep, **(done_extra() if done_extra is not None else {})}
        append(last)
    return LoopResult(step, total, last, elapsed)
