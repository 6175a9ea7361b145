"""The run folder: lock, strict JSON log, resume bookkeeping, config checks, finished runs."""

import json
import math
import subprocess
import sys
import textwrap
import time

import pytest

from fite_core.errors import FiteError
from fite_core.runs import RunFolder, config_differences, json_line, run_loop
from tests.helpers import write_posed_subject


def _strict(text: str) -> list[dict]:
    def refuse(name: str) -> None:
        raise AssertionError(f"non-strict JSON constant {name}")

    return [json.loads(line, parse_constant=refuse) for line in text.splitlines()]


def _toy_loop(run: RunFolder, total: int = 6, stop_after: int | None = None,
              fail_at: int | None = None) -> object:
    """A loop whose 'model' is a counter: checkpoint = {"step", "value"}."""
    ck = run.load_checkpoint("toy-1")
    state = {"value": 0.0 if ck is None else float(ck["value"])}
    start = 0 if ck is None else int(ck["step"])

    def step_fn(s: int) -> dict[str, float]:
        if fail_at is not None and s == fail_at:
            raise KeyboardInterrupt
        state["value"] += s
        return {"loss": 1.0 / (s + 1), "odd": math.nan if s == 2 else float(s)}

    return run_loop(run, start=start, total=total, step_fn=step_fn,
                    state_fn=lambda n, t: {"format": "toy-1", "step": n, "value": state["value"]},
                    log_every=2, checkpoint_every=2, desc="toy", stop_after=stop_after,
                    log_extra=lambda n: {"lr": 0.1 * n}, progress=False)


def test_log_is_strict_json_with_start_and_done(tmp_path):
    run = RunFolder(tmp_path / "r")
    res = _toy_loop(run)
    recs = _strict(run.log_path.read_text())
    assert [r.get("event") for r in recs] == ["start", None, None, None, "done"]
    assert [r["step"] for r in recs] == [0, 2, 4, 6, 6]
    assert recs[2]["odd"] is None  # the mean over steps 2 and 3 holds a NaN: null, not NaN
    assert recs[1]["loss"] == pytest.approx((1.0 + 0.5) / 2) and recs[1]["lr"] == 0.2
    assert res.done and res.record["event"] == "done" and res.record["loss"] == recs[3]["loss"]
    line = json_line({"x": float("inf"), "y": [float("nan"), 1.0]})
    assert line == '{"x": null, "y": [null, 1.0]}'


def test_resume_trims_and_marks_the_resume(tmp_path):
    straight = RunFolder(tmp_path / "a")
    _toy_loop(straight)
    run = RunFolder(tmp_path / "b")
    with pytest.raises(KeyboardInterrupt):
        _toy_loop(run, fail_at=3)  # checkpoint at step 2, log up to step 2
    run.append({"step": 99, "total": 6, "loss": 0.0})  # a stray record past the checkpoint
    res = _toy_loop(run)
    recs = run.records()
    assert [r.get("event") for r in recs] == ["start", None, "resume", None, None, "done"]
    assert recs[2]["step"] == 2 and all(r["step"] != 99 for r in recs)
    steps = [(r["step"], r["loss"]) for r in run.step_records()]
    assert steps == [(r["step"], r["loss"]) for r in straight.step_records()]
    assert res.done and run.load_checkpoint("toy-1")["value"] == sum(range(6))


def test_finished_run_is_left_as_it_was(tmp_path):
    run = RunFolder(tmp_path / "r")
    _toy_loop(run)
    before = run.log_path.read_bytes()
    res = _toy_loop(run)
    assert res.finished and res.record == run.final_record()
    assert run.log_path.read_bytes() == before and run.finished()


def test_checkpoint_kind_and_config_checks(tmp_path):
    run = RunFolder(tmp_path / "r")
    run.save_checkpoint({"format": "toy-1", "step": 3})
    with pytest.raises(FiteError, match="another kind of run"):
        run.load_checkpoint("other-1")
    (tmp_path / "r" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(FiteError, match="not a readable checkpoint"):
        run.load_checkpoint("toy-1")
    old = {"steps": 10, "network": {"width": 32, "depth": 4}, "bones": [0, 1]}
    new = {"steps": 20, "network": {"width": 64, "depth": 4}, "bones": (0, 1)}
    assert config_differences(old, new) == ["network.width", "steps"]
    assert config_differences(old, new, free=("steps", "network")) == []
    with pytest.raises(FiteError, match=r"field 'network.width'.*expected 32, found 64"):
        run.check_resume(old, new, free=("steps",))


def test_a_second_process_cannot_train_in_a_locked_folder(tmp_path):
    run = RunFolder(tmp_path / "r")
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from fite_core.runs import RunFolder
        with RunFolder({str(run.path)!r}).lock():
            print("locked", flush=True)
            time.sleep(30)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(FiteError, match=rf"locked by process {holder.pid}"), run.lock():
            pass
    finally:
        holder.kill()
        holder.wait()
    t0 = time.time()
    with run.lock():  # the lock died with its process
        assert time.time() - t0 < 5


def test_two_trainings_on_one_out_folder_one_refused(tmp_path, open_body):
    """What ``torchrun --nproc_per_node 2`` on a single-process command does: two processes on
    one --out. One trains; the other stops at once with the lock error, exit status 2."""
    subject = write_posed_subject(tmp_path / "subj", open_body, 2, 0, points=500)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fite_core.cli", "template", "train", "--subject", str(subject),
           "--profile", "tiny", "--field", "nearest", "--steps", "200", "--out", str(out),
           "--quiet"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    refused = next(err for rc, err in results if rc == 2)
    assert "another process is training in this run folder" in refused
    assert RunFolder(out).finished()
    assert [r.get("event") for r in RunFolder(out).records()].count("start") == 1
