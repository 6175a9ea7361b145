"""The development tools under tools/: argument checks, and small runs of the diagnostics."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("flag, value, bad, known", [
    ("--shapes", "tall,default", "tall", "tall-thin, short-heavy, default"),
    ("--outfits", "bare,dres", "dres", "bare, dress, gown, skirt, shirt, tight"),
])
def test_scan_fit_accuracy_names_an_unknown_shape_or_outfit(tmp_path, flag, value, bad, known):
    """A misspelt name stops the tool before any simulation, naming the option, the name and
    the names it knows (it used to fail with a bare KeyError after the simulations)."""
    out = subprocess.run([sys.executable, str(REPO / "tools" / "scan_fit_accuracy.py"),
                          "--work", str(tmp_path / "work"), flag, value],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert f"{flag}: unknown '{bad}'; known: {known}" in out.stderr
    assert not (tmp_path / "work").exists()


@pytest.mark.parametrize("flag, value, shown", [("--points", "0", "0"),
                                                ("--queries", "-1", "-1"),
                                                ("--radius", "0", "0.0")])
def test_canonical_agreement_refuses_a_count_or_radius_that_is_not_positive(tmp_path, flag,
                                                                           value, shown):
    """Stopped before any file is read, naming the option (a zero radius used to print a
    table of empty rows)."""
    out = subprocess.run([sys.executable, str(REPO / "tools" / "canonical_agreement.py"),
                          "--run", str(tmp_path / "run"), "--subject", str(tmp_path / "s"),
                          flag, value], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert f"{flag} must be > 0, not {shown}" in out.stderr


def _tool_module(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_canonical_disagreement_against_a_hand_computed_case():
    """Frames 0 and 1 are of motion a, frame 2 of motion b. Near the origin frame 1 says
    outside where frames 0 and 2 say inside. A sample far away has no neighbour (NaN); a
    frame's own samples never count."""
    disagreement = _tool_module("canonical_agreement").disagreement
    canon = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0.001], [0, 0, 0.001], [1, 1, 1],
                      [0, 0, 0.0005]], float)
    label = np.array([True, True, False, True, True, True])
    frame_of = np.array([0, 0, 1, 2, 0, 0])
    motion = np.array(["a", "a", "a", "b", "a", "a"])
    scores = disagreement(canon, label, frame_of, motion, np.array([0, 2, 3, 4]), 0.01)
    # sample 0 (frame 0, inside): others are 2 (frame 1, outside, same motion), 3 (frame 2,
    # inside, other motion)
    np.testing.assert_allclose(scores[0], [0.5, 1.0, 0.0])
    # sample 2 (frame 1, outside): 0, 1, 5 (frame 0, inside, same motion), 3 (inside, other)
    np.testing.assert_allclose(scores[1], [1.0, 1.0, 1.0])
    # sample 3 (frame 2, motion b, inside): 0, 1, 5 inside, 2 outside, all of motion a
    np.testing.assert_allclose(scores[2][[0, 2]], [0.25, 0.25])
    assert np.isnan(scores[2][1])
    assert np.isnan(scores[3]).all()


def _agreement_rows(root: Path, body, inflate: float) -> list[dict]:
    """The tool's rows for a subject of two frames in one pose (motions ``walk`` and
    ``run``), the second scan pushed ``inflate`` metres out along the vertex normals."""
    from fite_core.geometry.mesh import vertex_normals
    from fite_core.template.config import profile_config
    from fite_core.template.train import train_template
    from tests.helpers import posed_frames, write_subject

    pose = np.zeros((2, 72), np.float32)
    pose[:, 3:] = np.random.default_rng(0).normal(0, 0.15, 69)
    a, b = posed_frames(body, pose, names=["walk_0000", "run_0000"], points=1000)
    b.scan_v = b.scan_v + inflate * vertex_normals(b.scan_v, b.scan_f)
    subj = write_subject(root / "subj", {"train": [a, b]})
    cfg = profile_config("tiny", eval_frames=0, samples={"n_surface": 3000, "n_focus": 0})
    train_template(subj, root / "run", cfg, progress=False)
    out = subprocess.run([sys.executable, str(REPO / "tools" / "canonical_agreement.py"),
                          "--run", str(root / "run"), "--subject", str(subj),
                          "--points", "3000", "--queries", "3000", "--radius", "0.03",
                          "--json", "--quiet"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return [json.loads(line) for line in out.stdout.splitlines()]


def test_canonical_agreement_finds_frames_that_disagree(tmp_path, open_body):
    """Two frames in the same pose: when the second scan is the first pushed 4 cm out, the
    samples 2-5 cm outside the body are inside the other frame's scan, and the tool says so;
    when the scans are the same, they agree. Every row is a fraction, by band and label."""
    same = _agreement_rows(tmp_path / "same", open_body, 0.0)
    apart = _agreement_rows(tmp_path / "apart", open_body, 0.04)
    for rows in (same, apart):
        assert {r["label"] for r in rows} == {"inside", "outside"}
        assert 0 < sum(r["samples"] for r in rows) <= 3000
        for r in rows:
            assert r["disagree_same_motion"] is None  # one frame per motion
            assert r["disagree_other_frames"] is None or 0 <= r["disagree_other_frames"] <= 1

    def band(rows: list[dict]) -> float:
        (row,) = [r for r in rows if r["label"] == "outside" and r["band_m"] == [0.02, 0.05]]
        assert row["samples"] > 50
        return row["disagree_other_frames"]

    assert band(same) < 0.1
    assert band(apart) > band(same) + 0.25
