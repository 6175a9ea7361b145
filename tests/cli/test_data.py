"""``fite data check``: a subject's report, and the bad files it names."""

import json

import numpy as np
import pytest

from fite_core.cli import main as fite_main
from fite_core.data.subject import open_subject
from tests.helpers import write_ball_subject, write_broken_frames


def test_data_check_cli(tmp_path, capsys):
    root = write_ball_subject(tmp_path / "subj", frames=2)
    assert fite_main(["data", "check", str(root), "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    train = report["splits"]["train"]
    assert train["frames"] == 2 and train["points"] == 300 and train["nan"] == 0
    assert train["bad_files"] == []
    assert train["outer_fraction"] == pytest.approx(1.0, abs=0.01)
    poses = np.stack([f.pose for f in open_subject(root).frames("train")])
    assert train["pose_min"] == pytest.approx(float(poses.min()))
    assert train["pose_max"] == pytest.approx(float(poses.max()))

    cases = write_broken_frames(root)
    assert fite_main(["data", "check", str(root), "--json", "--quiet"]) == 1
    report = json.loads(capsys.readouterr().out)
    train = report["splits"]["train"]
    assert sorted(train["bad_files"]) == sorted(cases)
    assert train["frames"] == 2 + len(cases) and train["points"] == 300
    assert train["nan"] == 1
    assert report["splits"]["test"]["bad_files"] == []
    for err in train["errors"]:
        assert err["file"] in err["error"] and cases[err["file"]] in err["error"]
