"""Which test frames are interpolation and which extrapolation: splits.toml, else the notes."""

import pytest

from fite_core.data.splits import frame_kinds
from fite_core.data.subject import SubjectInfo, open_subject, write_subject_info
from fite_core.errors import FiteError
from fite_core.fileio import toml_text, write_text_atomic


def test_frame_kinds_sources(tmp_path):
    write_subject_info(tmp_path, SubjectInfo(
        name="s", notes="fite synth: motions walk,twist, held out twist"))
    (tmp_path / "test").mkdir()
    for n in ("walk_0005", "walk_0015", "twist_0000"):
        (tmp_path / "test" / f"{n}.npz").write_bytes(b"")
    subj = open_subject(tmp_path)
    kinds, src = frame_kinds(subj)
    assert kinds == {"twist_0000": "extrapolation", "walk_0005": "interpolation",
                     "walk_0015": "interpolation"} and "notes" in src
    write_text_atomic(tmp_path / "splits.toml", toml_text(
        {"interpolation": ["walk_0005"], "extrapolation": ["walk_0015", "twist_0000"]}))
    kinds, src = frame_kinds(subj)
    assert kinds["walk_0015"] == "extrapolation" and src.endswith("splits.toml")
    write_text_atomic(tmp_path / "splits.toml", toml_text({"interpolation": ["walk_0005"]}))
    with pytest.raises(FiteError, match="splits.toml"):
        frame_kinds(subj)
