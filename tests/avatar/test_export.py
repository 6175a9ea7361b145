"""Exporting a run for inference: float16 networks, only the trained points, same output."""

import numpy as np
import torch

from fite_core.avatar.export import export_run
from fite_core.avatar.model import Avatar


def test_export_keeps_what_inference_needs(tiny_avatar, tmp_path):
    out = export_run(tiny_avatar.run, tmp_path / "shipped",
                     lambda folder: (folder / "NOTICE.md").write_text("cc0"))
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert "optim" not in ck and "torch_rng" not in ck
    assert all(v.dtype == torch.float16 for v in ck["nets"].values() if v.is_floating_point())
    assert all(f.dtype == torch.float16 for f in ck["features"])
    assert (out / "NOTICE.md").read_text() == "cc0"
    a, b = Avatar.load(tiny_avatar.run), Avatar.load(out)
    assert b.template.num_points == a.state.num_points  # the template keeps the trained points
    pose = np.zeros((1, 72), np.float32)
    pose[0, 5] = 0.3
    pa, _ = a.pose(pose, np.zeros((1, 3)))
    pb, _ = b.pose(pose, np.zeros((1, 3)))
    assert np.abs(pa - pb).max() < 2e-3  # float16 weights: within 2 mm
    # exporting again replaces the folder whole
    export_run(tiny_avatar.run, out)
    assert not (out / "NOTICE.md").exists()
