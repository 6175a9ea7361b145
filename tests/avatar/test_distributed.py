"""Stage two under ``torchrun``: two gloo ranks on the CPU against one process.

Run through the real launcher (``python -m torch.distributed.run``) and the real CLI. The
subject has 5 training frames in batches of 2, so each epoch also has a one-frame batch that
leaves one rank without frames.

Why the weights are compared as they are: parameters whose exact gradient is zero (a bias
that a batch norm cancels, a weight on an input a ReLU keeps at 0) get only rounding noise as
gradient, and Adam's normalisation turns that noise into steps of about the learning rate
whose sign is the noise's. One process on 1 and on 2 threads differs there just as much. So
the test asks every loss and feature to match, almost every network weight, and the posed
output of both avatars.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from fite_core.distributed import DistContext, GlobalBatchNorm, shard_frames
from tests.helpers import procedural_body, write_posed_subject

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def odd_subject(tmp_path_factory) -> tuple[Path, Path]:
    from fite_core.template.package import template_from_body

    root = tmp_path_factory.mktemp("ddp")
    body = procedural_body(subdivisions=2)
    template_from_body(body, 400, seed=0).save(root / "tpl.npz")
    subject = write_posed_subject(root / "toy", body, 5, 2, points=500, offset=0.01)
    return subject, root / "tpl.npz"


def _train_argv(subject: Path, template: Path, out: Path, steps: int) -> list[str]:
    return ["-m", "fite_core.cli", "avatar", "train", "--subjects", str(subject),
            "--template", str(template), "--profile", "tiny", "--steps", str(steps),
            "--quiet", "--out", str(out)]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def _launch(ranks: int, argv: list[str]) -> list[str]:
    if ranks == 1:
        return [sys.executable, *argv]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone",
            "--nproc_per_node", str(ranks), *argv]


def _run(ranks: int, argv: list[str]) -> subprocess.CompletedProcess:
    res = subprocess.run(_launch(ranks, argv), cwd=ROOT, env=_env(), capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def _losses(run: Path) -> list[float]:
    recs = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    return [r["loss"] for r in recs if "event" not in r]


def _checkpoint(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=True)


def test_shard_frames_weights_average_to_the_whole_batch():
    frames = np.array([7, 3, 9])
    parts = [shard_frames(frames, DistContext(rank=r, world=2)) for r in range(2)]
    assert [list(p[0]) for p in parts] == [[7, 9], [3]]
    # mean over ranks of weight * (mean over the rank's frames) = mean over the batch
    values = {7: 1.0, 3: 2.0, 9: 6.0}
    got = np.mean([w * np.mean([values[f] for f in fr]) for fr, w in parts])
    assert got == pytest.approx(np.mean(list(values.values())))
    # more ranks than frames: the spare rank decodes a stand-in frame with weight 0
    fr, w = shard_frames(np.array([5]), DistContext(rank=1, world=2))
    assert list(fr) == [5] and w == 0.0
    fr, w = shard_frames(frames, DistContext())
    assert list(fr) == [7, 3, 9] and w == 1.0


def test_global_batch_norm_is_plain_batch_norm_in_one_process():
    torch.manual_seed(0)
    bn = torch.nn.BatchNorm2d(5)
    ref = torch.nn.BatchNorm2d(5)
    ref.load_state_dict(bn.state_dict())
    bn.__class__ = GlobalBatchNorm
    x = torch.randn(3, 5, 4, 4)
    torch.testing.assert_close(bn(x), ref(x))
    torch.testing.assert_close(bn.running_var, ref.running_var)
    assert set(bn.state_dict()) == set(ref.state_dict())


def test_two_gloo_ranks_train_as_one_process(odd_subject, tmp_path):
    from fite_core.avatar.model import Avatar
    from fite_core.data.subject import load_subject_frames

    subject, template = odd_subject
    one, two = tmp_path / "one", tmp_path / "two"
    _run(1, _train_argv(subject, template, one, 20))
    res = _run(2, _train_argv(subject, template, two, 20))
    assert res.stdout.count("avatar run") == 1  # rank 0 alone reports

    a, b = _losses(one), _losses(two)
    assert len(a) == len(b) == 20
    np.testing.assert_allclose(b, a, rtol=1e-4)

    ca, cb = _checkpoint(one), _checkpoint(two)
    for fa, fb in zip(ca["features"], cb["features"], strict=True):
        np.testing.assert_allclose(fb.numpy(), fa.numpy(), atol=1e-5)
    weights = [k for k in ca["nets"] if k.endswith("weight") or k.split(".")[-1] in
               ("head_w1", "head_w2")]
    diffs = torch.cat([(ca["nets"][k].float() - cb["nets"][k].float()).abs().flatten()
                       for k in weights])
    assert diffs.numel() > 10_000
    assert float((diffs <= 1e-5).float().mean()) >= 0.9999, float(diffs.max())
    assert float(diffs.max()) < 1e-4

    test = load_subject_frames(subject, "test")
    pa, _ = Avatar.load(one).pose(test.poses, test.transl)
    pb, _ = Avatar.load(two).pose(test.poses, test.transl)
    assert np.abs(pa - pb).max() < 5e-5  # metres
    # rank 0 wrote the finished run as one process does
    assert (two / "mesh_mask.npz").exists() and (two / "done").exists() is (one / "done").exists()


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(p.name))
    return out


def _rank_of(pid: int) -> int | None:
    try:
        env = (Path("/proc") / str(pid) / "environ").read_bytes().split(b"\0")
    except OSError:
        return None
    for item in env:
        if item.startswith(b"RANK="):
            return int(item[5:])
    return None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds ranks through /proc")
def test_killed_rank_fails_the_job_clearly_and_the_run_resumes_on_one_rank(odd_subject,
                                                                           tmp_path):
    from fite_core.avatar.model import CHECKPOINT_FORMAT
    from fite_core.runs import load_checkpoint_file

    subject, template = odd_subject
    run = tmp_path / "run"
    argv = _train_argv(subject, template, run, 150)
    job = subprocess.Popen(_launch(2, argv), cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while not (run / "checkpoint.pt").exists() or len(_losses(run)) < 8:
            assert job.poll() is None and time.time() < deadline, "the job never got going"
            time.sleep(0.2)
        victims = [p for p in _children(job.pid) if _rank_of(p) == 1]
        assert len(victims) == 1
        os.kill(victims[0], 9)
        _, err = job.communicate(timeout=120)
    finally:
        if job.poll() is None:
            job.kill()
    assert job.returncode != 0
    assert "rank 0 of 2 stopped at step" in err and "resumes from it" in err
    ck = load_checkpoint_file(run / "checkpoint.pt", CHECKPOINT_FORMAT)
    assert 0 < ck["step"] < 150

    _run(1, argv)  # the same command on one rank picks it up
    recs = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if r.get("event") == "resume"] == [ck["step"]]
    assert recs[-1]["event"] == "done" and recs[-1]["step"] == 150
    assert [r["step"] for r in recs if "event" not in r] == list(range(1, 151))
