"""The subject format: subject.toml, frame files, their validation, the subject's body,
selecting frames by motion."""

from pathlib import Path

import numpy as np
import pytest

from fite_core.data.subject import (
    SubjectInfo,
    filter_motions,
    open_subject,
    read_frame,
    write_frame,
    write_subject_info,
)
from fite_core.errors import FiteError
from tests.helpers import sphere_frame, write_ball_subject, write_broken_frames


def test_frame_round_trip_and_subject(tmp_path):
    root = write_ball_subject(tmp_path / "subj")
    sub = open_subject(root)
    assert sub.info == SubjectInfo(name="ball", outfit="none", shape={"beta0": 0.5, "beta1": -1.0})
    paths = sub.frame_paths("train")
    assert [p.name for p in paths] == ["0000.npz", "0001.npz"]
    original = sphere_frame("0001", 300, seed=1)
    loaded = sub.load_frame(paths[1])
    assert loaded.name == "0001"
    for key in ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(original, key))
    assert loaded.scan_f.dtype == np.int64 and loaded.scan_v.dtype == np.float32
    assert [f.name for f in sub.frames("test")] == ["0000", "0001"]
    with pytest.raises(FiteError, match="split"):
        sub.frame_paths("val")


def test_open_subject_without_info(tmp_path):
    (tmp_path / "s" / "train").mkdir(parents=True)
    with pytest.raises(FiteError, match="subject.toml"):
        open_subject(tmp_path / "s")
    assert open_subject(tmp_path / "s", require_info=False).info.name == "s"


def test_validator_names_file_and_field(tmp_path):
    root = write_ball_subject(tmp_path / "subj")
    cases = write_broken_frames(root)
    sub = open_subject(root)
    sub.load_frame(root / "train" / "0000.npz")  # fixes the subject's N = 300
    for name, part in cases.items():
        with pytest.raises(FiteError) as info:
            sub.load_frame(root / "train" / name)
        msg = str(info.value)
        assert name in msg and part in msg, msg
    bad = sphere_frame("y", 300)
    bad.scan_n = bad.scan_n * 1.01
    with pytest.raises(FiteError, match="unit length"):
        write_frame(tmp_path / "bad.npz", bad)
    bad = sphere_frame("y", 300)
    bad.scan_f = bad.scan_f.copy()
    bad.scan_f[3, 2] = len(bad.scan_v)
    with pytest.raises(FiteError, match="scan_f"):
        write_frame(tmp_path / "bad.npz", bad)
    assert not (tmp_path / "bad.npz").exists()
    with pytest.raises(FiteError, match="file not found"):
        read_frame(tmp_path / "nothing.npz")


def test_subject_body_resolution(tmp_path):
    from fite_core.body.files import load_body

    root = tmp_path / "s"
    write_subject_info(root, SubjectInfo(name="s"))
    assert open_subject(root).load_body().name == "open"
    body = load_body("open")  # its own copy: renamed below
    body.name = "mine"
    body.save_npz(root / "bodies" / "mine.npz")
    write_subject_info(root, SubjectInfo(name="s", body="bodies/mine.npz"))
    sub = open_subject(root)
    assert sub.body_path() == root / "bodies" / "mine.npz"
    assert sub.load_body().fingerprint() == body.fingerprint()
    write_subject_info(root, SubjectInfo(name="s", shape={"height": 0.7}))
    tall = open_subject(root).load_body()
    assert tall.shape_dict()["height"] == pytest.approx(0.7) and tall.height() > body.height()
    write_subject_info(root, SubjectInfo(name="s", shape={"beta0": 1.0}))
    with pytest.raises(FiteError, match=r"subject.toml.*shape.beta0.*unknown shape parameter"):
        open_subject(root).load_body()
    (root / "subject.toml").write_text('name = "s"\ncolour = "red"\n')
    with pytest.raises(FiteError, match="colour"):
        open_subject(root)


def test_filter_motions_keeps_the_named_motions_in_order():
    paths = [Path(f"{m}_{i:04d}.npz") for m in ("run", "squat", "walk") for i in range(3)]
    assert [p.stem for p in filter_motions(paths, ("walk", "run"))] == \
        ["run_0000", "run_0001", "run_0002", "walk_0000", "walk_0001", "walk_0002"]
    assert filter_motions(paths, ()) == paths
