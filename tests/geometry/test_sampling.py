"""Farthest-point sampling, plain and blocked."""

import torch

from fite_core.eval.metrics import uniformity_cv
from fite_core.geometry.sampling import blocked_fps, farthest_point_sampling


def test_farthest_point_sampling_spreads_points():
    pts = torch.rand(4000, 3)
    for sel in (farthest_point_sampling(pts, 500), blocked_fps(pts, 500, blocks=8)):
        assert len(sel) == 500 and len(set(sel.tolist())) == 500
        assert uniformity_cv(pts[sel].numpy()) < 0.6 * uniformity_cv(pts[:500].numpy())
