"""Stage two's learning-rate schedule and the offset smoothness term."""

import math

import numpy as np
import torch

from fite_core.avatar.config import profile_config
from fite_core.avatar.losses import LR_FLOOR, lr_factor, offset_roughness, same_side_neighbours


def test_lr_schedule_decays_to_the_floor():
    cfg = profile_config("cpu")
    total = cfg.steps
    f = [lr_factor(cfg, s, total) for s in range(total + 1)]
    start = int((1 - cfg.lr_decay) * total)
    assert all(x == 1.0 for x in f[:start + 1])
    assert all(a >= b for a, b in zip(f, f[1:], strict=False))
    assert math.isclose(f[-1], LR_FLOOR)
    assert all(lr_factor(profile_config("paper"), s, 100) == 1.0 for s in range(101))


def test_offset_roughness_by_hand():
    """Three points in a row, each the others' neighbours: the roughness is the mean squared
    gap between a point's offset and its neighbours' mean."""
    offset = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, 6.0]]])
    nb = torch.tensor([[1, 2], [0, 2], [0, 1]])
    # means: 4.5, 3, 1.5 -> gaps 4.5, 0, 4.5 -> squares 20.25, 0, 20.25
    assert math.isclose(float(offset_roughness(offset, nb)), 40.5 / 3)
    assert float(offset_roughness(offset + torch.tensor([1.0, 2.0, 3.0]), nb)) == \
        float(offset_roughness(offset, nb))  # a shared shift is not rough


def test_neighbours_stay_on_their_side_of_a_thin_part():
    """Two sheets 2 mm apart facing away from each other (a skirt's two sides): no point
    takes a neighbour from the other sheet, though it lies nearer than most of its own."""
    rng = np.random.default_rng(0)
    top = np.c_[rng.random((200, 2)) * 0.1, np.full(200, 0.001)]
    bottom = top * [1, 1, -1]
    points = np.r_[top, bottom]
    normals = np.r_[np.tile([0, 0, 1.0], (200, 1)), np.tile([0, 0, -1.0], (200, 1))]
    nb = same_side_neighbours(points, normals, k=8)
    assert nb.shape == (400, 8)
    side = np.arange(400) >= 200
    assert (side[nb] == side[:, None]).all()
    # and without the normal test they would mix: the nearest point is the one opposite
    from scipy.spatial import cKDTree

    assert (side[cKDTree(points).query(points, k=2)[1][:, 1]] != side).mean() > 0.5


def test_smoothness_term_trains_and_is_logged(tiny_avatar, tmp_path):
    import dataclasses

    from fite_core.avatar.train import train_avatar
    from fite_core.runs import RunFolder

    t = tiny_avatar
    cfg = dataclasses.replace(t.config, lambda_smooth=3e4)
    rec = train_avatar([t.subject], [t.template], tmp_path / "smooth", cfg, progress=False)
    steps = [r for r in RunFolder(tmp_path / "smooth").records() if "reg_s" in r]
    assert steps and all(r["reg_s"] > 0 for r in steps) and np.isfinite(rec["loss"])
    # the term is part of the loss: the same step's loss is larger than without it
    plain = [r for r in RunFolder(t.run).records() if "reg_s" in r]
    assert plain[0]["reg_s"] == 0.0 and steps[0]["loss"] > plain[0]["loss"]
