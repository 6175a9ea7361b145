"""Fitting a new scan: only the new subject's features change."""

import numpy as np
import torch

from fite_core.avatar.fit_scan import fit_scan
from fite_core.avatar.model import Avatar
from tests.helpers import write_posed_subject


def test_fit_scan_optimises_only_features(tiny_avatar, tmp_path):
    body = tiny_avatar.body
    new = write_posed_subject(tmp_path / "new", body, 2, 1, points=500, offset=0.02, seed=7)
    rec = fit_scan(tiny_avatar.run, new, tmp_path / "fitted", steps=2, progress=False)
    assert rec["event"] == "done" and rec["step"] == 2
    a = torch.load(tiny_avatar.run / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "fitted" / "checkpoint.pt", weights_only=True)
    for k in a["nets"]:
        assert torch.equal(a["nets"][k], b["nets"][k]), k
    assert not torch.equal(a["features"][0], b["features"][0])
    av = Avatar.load(tmp_path / "fitted")
    assert av.subjects == ["new"]
    assert av.pose(np.zeros((1, 72)), np.zeros((1, 3)))[0].shape == (1, av.num_points, 3)
