"""``fite body info``, ``fite pose``, ``fite motion info/save`` and their bad-input errors."""

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest

from fite_core.body.files import open_body_path
from fite_core.body.lbs import canonical_pose, pose_body
from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.cli import main
from fite_core.geometry.ply import read_ply
from fite_core.motion.files import load_motion, save_amass_npz
from fite_core.motion.sequence import SMPL_REST_PELVIS, PoseSequence


def toy_body(n: int = 60) -> BodyModel:
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(24, 3)).astype(np.float32) * 0.2
    joints[0] = [0.0, 0.9, 0.0]
    verts = (rng.normal(size=(n, 3)) * [0.2, 0.8, 0.1] + [0, 0.9, 0]).astype(np.float32)
    w = rng.random((n, 24)).astype(np.float32) ** 4
    w /= w.sum(1, keepdims=True)
    faces = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)
    return BodyModel(verts, faces, w, joints, np.array(SMPL_PARENTS), name="toy")


@pytest.fixture
def body_path(tmp_path):
    path = tmp_path / "toy_body.npz"
    toy_body().save_npz(path)
    return path


def run_json(capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    return json.loads(out[0])


def run_error(capsys, argv):
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fite: error: "), captured.err
    assert captured.out == ""
    return lines[0]


def test_body_info_toy(capsys, body_path):
    info = run_json(capsys, ["body", "info", "--body", str(body_path), "--json"])
    body = toy_body()
    assert info["joints"] == 24 and info["vertices"] == 60 and info["faces"] == 58
    assert info["height"] == pytest.approx(body.height(), abs=1e-5)
    assert info["max_weight_row_error"] < 1e-5
    assert info["fingerprint"] == body.fingerprint()


def test_body_info_open(capsys):
    assert open_body_path().exists()
    info = run_json(capsys, ["body", "info", "--json"])
    assert info["joints"] == 24 and info["vertices"] > 1000
    assert 1.4 < info["height"] < 2.1 and info["max_weight_row_error"] < 1e-4


def test_pose_writes_ply_frames(capsys, tmp_path, body_path):
    out = tmp_path / "posed"
    summary = run_json(capsys, ["pose", "--body", str(body_path), "--motion", "walk",
                                "--frames", "7", "--batch", "3", "--out", str(out),
                                "--json", "--quiet"])
    files = sorted(out.glob("*.ply"))
    assert summary["frames"] == 7 and len(files) == 7
    body = toy_body()
    first, last = read_ply(files[0]), read_ply(files[-1])
    np.testing.assert_array_equal(first.faces, body.faces)
    want = pose_body(body, canonical_pose()).vertices[0].numpy()
    np.testing.assert_allclose(first.vertices, want, atol=1e-5)
    seq = load_motion("walk:7")
    want_last = pose_body(body, seq.poses[6], seq.transl[6]).vertices[0].numpy()
    np.testing.assert_allclose(last.vertices, want_last, atol=1e-5)


def test_pose_amass_is_turned_y_up(capsys, tmp_path, body_path):
    seq = PoseSequence(np.zeros((4, 72)), np.zeros((4, 3)), 60.0, "z", "t")
    motion = tmp_path / "lying.npz"
    save_amass_npz(motion, seq)
    out = tmp_path / "posed"
    summary = run_json(capsys, ["pose", "--body", str(body_path), "--motion", str(motion),
                                "--fps", "30", "--out", str(out), "--json", "--quiet"])
    assert summary["frames"] == 2 and summary["fps"] == 30.0
    v = read_ply(out / "frame_0000.ply").vertices
    rest = toy_body().vertices
    rot = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # Z-up world seen from Y-up
    j = toy_body().joints[0]
    # the pelvis lands where AMASS's trans (here 0) puts SMPL's rest pelvis, turned Y-up
    np.testing.assert_allclose(v, (rest - j) @ rot.T + SMPL_REST_PELVIS @ rot.T, atol=1e-5)


def test_motion_info_and_save(capsys, tmp_path):
    info = run_json(capsys, ["motion", "info", "squat:45", "--json"])
    assert info == {**info, "frames": 45, "fps": 30.0, "source_format": "builtin",
                    "up_axis": "y"}
    out = tmp_path / "squat.npz"
    saved = run_json(capsys, ["motion", "save", "squat", "--frames", "20", "--out", str(out),
                              "--json"])
    assert saved["frames"] == 20
    amass = run_json(capsys, ["motion", "info", str(out), "--json"])
    assert (amass["frames"], amass["up_axis"], amass["source_format"]) == (20, "z", "amass")
    from fite_core.body.files import load_body
    from fite_core.geometry.rotations import axis_angle_to_quat

    back = load_motion(out).retarget(load_body("open").joints[0])
    want = load_motion("squat:20")
    dots = np.abs((axis_angle_to_quat(back.poses.reshape(-1, 3))
                   * axis_angle_to_quat(want.poses.reshape(-1, 3))).sum(-1))
    assert dots.min() > 1 - 1e-6
    np.testing.assert_allclose(back.transl, want.transl, atol=1e-5)
    with np.load(out) as raw:
        assert raw["poses"].shape == (20, 156)


def bad_files(tmp_path):
    """(argv, substrings of the one error line) for each bad input."""
    text = tmp_path / "notes.npz"
    text.write_text("just some text\n")
    trunc = tmp_path / "trunc.npz"
    toy_body().save_npz(trunc)
    trunc.write_bytes(trunc.read_bytes()[:200])
    nan_body = tmp_path / "nan_body.npz"
    b = toy_body()
    b.vertices[3, 0] = np.nan
    np.savez(nan_body, v_template=b.vertices, f=b.faces, weights=b.weights, joints=b.joints)
    miss = tmp_path / "miss.npz"
    ok = toy_body()
    np.savez(miss, v_template=ok.vertices, f=ok.faces, joints=ok.joints)
    evil = tmp_path / "evil.pkl"
    marker = tmp_path / "PWNED_cli"

    class Evil:
        def __reduce__(self):
            import os
            return (os.system, (f"touch {marker}",))

    evil.write_bytes(pickle.dumps({"v_template": Evil()}, protocol=2))
    p69 = tmp_path / "p69.npz"
    np.savez(p69, poses=np.zeros((5, 69)), trans=np.zeros((5, 3)),
             mocap_framerate=np.array(30.0))
    empty = tmp_path / "empty.npz"
    np.savez(empty, poses=np.zeros((0, 156)), trans=np.zeros((0, 3)),
             mocap_framerate=np.array(30.0))
    nanm = tmp_path / "nanm.npz"
    np.savez(nanm, poses=np.full((5, 156), np.nan), trans=np.zeros((5, 3)),
             mocap_framerate=np.array(30.0))
    info = ["body", "info", "--json", "--body"]
    minfo = ["motion", "info", "--json"]
    return [
        (info + [str(text)], [str(text), "not an .npz archive", "expected", "found"]),
        (info + [str(trunc)], [str(trunc), "not a readable .npz archive", "expected"]),
        (info + [str(nan_body)], [str(nan_body), "field 'v_template'", "finite", "NaN/inf"]),
        (info + [str(miss)], [str(miss), "field 'weights'", "missing key", "found keys"]),
        (info + [str(evil)], [str(evil), "refused global", "system", "expected"]),
        (minfo + [str(p69)], [str(p69), "field 'poses'", "[T,156]", "found [5, 69]"]),
        (minfo + [str(empty)], [str(empty), "field 'poses'", "at least 1 frame", "[0, 156]"]),
        (minfo + [str(nanm)], [str(nanm), "field 'poses'", "finite", "780 NaN/inf"]),
        (minfo + [str(text)], [str(text), "not an .npz archive"]),
        (minfo + [str(trunc)], [str(trunc), "not a readable .npz archive"]),
        (["pose", "--body", str(evil), "--motion", "walk", "--out", str(tmp_path / "o")],
         [str(evil), "refused global"]),
    ], marker


def test_bad_inputs_exit_2_with_one_line(capsys, tmp_path):
    cases, marker = bad_files(tmp_path)
    for argv, parts in cases:
        line = run_error(capsys, argv)
        for part in parts:
            assert part in line, (part, line)
    assert not marker.exists()
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").iterdir())


def test_real_process_exit_code(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_text("nope")
    proc = subprocess.run([sys.executable, "-m", "fite_core.cli", "motion", "info", str(bad)],
                          capture_output=True, text=True, timeout=120,
                          env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith(f"fite: error: {bad}: not an .npz archive")
