"""The Chamfer distance split over body regions (fite_core.eval.regions)."""

import numpy as np
import pytest

from fite_core.errors import FiteError
from fite_core.eval.metrics import point_metrics
from fite_core.eval.regions import (
    AWAY,
    BODY_REGIONS,
    REGION_NAMES,
    region_errors,
    vertex_regions,
)


def test_every_joint_is_in_one_region():
    joints = sorted(j for js in BODY_REGIONS.values() for j in js)
    assert joints == list(range(24))


def test_vertex_regions_take_the_dominant_joint():
    w = np.zeros((3, 24), np.float32)
    w[0, 0], w[0, 1] = 0.6, 0.4  # pelvis > hip: torso
    w[1, 4] = 1.0  # knee: shins
    w[2, 22], w[2, 20] = 0.7, 0.3  # hand joint: hands
    names = [REGION_NAMES[i] for i in vertex_regions(w)]
    assert names == ["torso", "shins", "hands"]
    with pytest.raises(FiteError, match="weights"):
        vertex_regions(np.ones((3, 23)))


def test_region_errors_by_hand():
    """Two body vertices (torso at the origin, shins 1 m below); the scan has a point on each
    and one 0.5 m out (away from the body). The prediction misses the torso point by 3 cm,
    hits the shin point and has nothing out there."""
    body = np.array([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    regions = np.array([REGION_NAMES.index("torso"), REGION_NAMES.index("shins")])
    gt = np.array([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.5, 0.0, 0.0]])
    pred = np.array([[0.0, 0.0, 0.03], [0.0, -1.0, 0.0]])
    diag = 2.0
    out = region_errors(pred, gt, body, regions, diag=diag)
    s = 1e5 / diag**2
    # torso: its scan point is 0.03 from the nearest prediction, its predicted point 0.03 away
    assert out["torso"]["gt_to_pred"] == pytest.approx(0.03**2 * s)
    assert out["torso"]["pred_to_gt"] == pytest.approx(0.03**2 * s)
    assert out["shins"]["gt_to_pred"] == pytest.approx(0.0)
    # the far scan point's nearest prediction is the torso one: sqrt(0.25 + 0.0009)
    assert out[AWAY]["gt_to_pred"] == pytest.approx((0.25 + 0.0009) * s)
    assert out[AWAY]["pred_to_gt"] is None and out[AWAY]["pred_points"] == 0
    assert out["arms"]["gt_points"] == 0 and out["arms"]["share"] == 0.0
    # shares: each side's sum over all points, halved, so they add up to d_cham
    assert out[AWAY]["share"] == pytest.approx(0.5 * (0.25 + 0.0009) * s / 3)
    total = point_metrics(pred, np.tile([0, 0, 1.0], (2, 1)), gt, np.tile([0, 0, 1.0], (3, 1)),
                          diag=diag)["d_cham"] * 1e5
    assert sum(r["share"] for r in out.values()) == pytest.approx(total)


def test_shares_sum_to_d_cham_on_random_clouds():
    rng = np.random.default_rng(0)
    body = rng.normal(size=(200, 3)) * 0.3
    regions = rng.integers(0, len(BODY_REGIONS), 200)
    gt, pred = rng.normal(size=(500, 3)) * 0.35, rng.normal(size=(400, 3)) * 0.35
    out = region_errors(pred, gt, body, regions)
    n = np.tile([0, 0, 1.0], (500, 1))
    total = point_metrics(pred, n[:400], gt, n)["d_cham"] * 1e5
    assert sum(r["share"] for r in out.values()) == pytest.approx(total)
    assert sum(r["gt_points"] for r in out.values()) == 500
    assert out[AWAY]["gt_points"] > 0
