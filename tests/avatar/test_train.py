"""Stage two's training: the run folder, reproducibility, resuming, refusing another
configuration."""

import numpy as np
import pytest
import torch

from fite_core.avatar.config import profile_config
from fite_core.avatar.model import Avatar
from fite_core.avatar.train import train_avatar
from fite_core.errors import FiteError
from fite_core.runs import RunFolder


def test_run_folder_layout(tiny_avatar):
    run, steps = tiny_avatar.run, tiny_avatar.config.steps
    assert (run / "config.toml").exists() and (run / "checkpoint.pt").exists()
    ck = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ck["step"] == steps
    lines = RunFolder(run).records()
    assert len(lines) == len((run / "log.jsonl").read_text().splitlines())  # all readable
    assert lines[0]["event"] == "start" and lines[-1]["event"] == "done"
    assert [r["step"] for r in lines[1:-1]] == list(range(1, steps + 1))
    assert all({"step", "total", "loss", "time", "epoch", "lambda_n"} <= set(r)
               for r in lines[1:-1])


def test_outputs_reproducible_for_a_seed(tiny_avatar, tmp_path):
    t = tiny_avatar
    train_avatar([t.subject], [t.template], tmp_path / "again", t.config, progress=False)
    poses = np.random.default_rng(5).normal(0, 0.2, (2, 72))
    transl = np.zeros((2, 3))
    a = Avatar.load(t.run).pose(poses, transl)
    b = Avatar.load(tmp_path / "again").pose(poses, transl)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_resume_equals_uninterrupted_run(tiny_avatar, tmp_path):
    t, cfg = tiny_avatar, tiny_avatar.config
    out = tmp_path / "resumed"
    rec = train_avatar([t.subject], [t.template], out, cfg, stop_after=3, progress=False)
    assert rec["step"] == 3 and "event" not in rec
    # a stray log line past the checkpoint is dropped on resume
    RunFolder(out).append({"step": 99, "total": 6, "loss": 0.0, "time": 0.0})
    train_avatar([t.subject], [t.template], out, cfg, progress=False)
    a = torch.load(t.run / "checkpoint.pt", weights_only=True)
    b = torch.load(out / "checkpoint.pt", weights_only=True)
    assert a["step"] == b["step"] == cfg.steps
    for k in a["nets"]:
        assert torch.equal(a["nets"][k], b["nets"][k]), k
    assert torch.equal(a["features"][0], b["features"][0])
    la, lb = RunFolder(t.run).records(), RunFolder(out).records()
    assert [r["event"] for r in lb if "event" in r] == ["start", "resume", "done"]
    assert [r.get("loss") for r in la if r.get("event") != "resume"] == \
        [r.get("loss") for r in lb if r.get("event") != "resume"]
    # another configuration in the same folder is refused
    with pytest.raises(FiteError, match="another configuration"):
        train_avatar([t.subject], [t.template], out, profile_config("tiny", seed=3),
                     progress=False)


def test_training_in_bfloat16_runs_and_stays_near_float32(tiny_avatar, tmp_path):
    """``precision = "bf16"``: the networks train under autocast, the losses in float32; the
    run records its precision and ends near the float32 run's loss."""
    import dataclasses

    from fite_core.fileio import read_toml

    t = tiny_avatar
    cfg = dataclasses.replace(t.config, precision="bf16")
    rec = train_avatar([t.subject], [t.template], tmp_path / "bf16", cfg, progress=False)
    assert read_toml(tmp_path / "bf16" / "config.toml")["precision"] == "bf16"
    ref = RunFolder(t.run).records()[-2]["loss"]
    assert np.isfinite(rec["loss"]) and abs(rec["loss"] - ref) < 0.25 * abs(ref)
