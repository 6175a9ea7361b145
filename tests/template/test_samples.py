"""Stage one's samples: the hand region, stable per-frame seeds."""

import numpy as np

from fite_core.body.lbs import body_in_canonical_pose
from fite_core.template.samples import frame_seed, hand_vertex_mask


def test_hand_region_from_weights(open_body):
    mask = hand_vertex_mask(open_body)
    canon = body_in_canonical_pose(open_body)
    assert 0 < mask.sum() < 0.35 * len(mask)
    # the hands are the body's lateral extremes in the T-pose
    assert np.abs(canon[mask, 0]).min() > 0.5 * np.abs(canon[:, 0]).max()


def test_frame_seeds_are_stable_per_frame():
    assert frame_seed("walk_0001.npz", 3) == frame_seed("walk_0001.npz", 7)
    assert frame_seed("walk_0001.npz") != frame_seed("walk_0002.npz")
    assert frame_seed("walk_0001.npz", 10_000) >= 10_000
