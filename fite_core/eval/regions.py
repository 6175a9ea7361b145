"""Where an avatar's error lies: the Chamfer distance split over body regions.

Every scan point and every predicted point takes the region of its nearest posed body
vertex (the body part whose joint dominates that vertex's skinning weights), or
:data:`AWAY` where it lies more than ``away`` metres from the body: the part of a loose
garment (a gown's skirt between and around the legs) that a body template must reach with
long offsets. Each region's share of ``d_cham`` sums to the whole
(:func:`fite_core.eval.metrics.point_metrics`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from fite_core.body.model import NUM_JOINTS
from fite_core.errors import FiteError
from fite_core.eval.metrics import bbox_diagonal

BODY_REGIONS: dict[str, tuple[int, ...]] = {
    "torso": (0, 3, 6, 9, 13, 14),
    "head": (12, 15),
    "arms": (16, 17, 18, 19),
    "hands": (20, 21, 22, 23),
    "thighs": (1, 2),
    "shins": (4, 5),
    "feet": (7, 8, 10, 11),
}
"""SMPL joints (indices) of each body region; every joint is in exactly one."""

AWAY = "away from the body"

AWAY_DISTANCE = 0.10
"""Metres from the posed body beyond which a point counts as :data:`AWAY`."""

REGION_NAMES: tuple[str, ...] = (*BODY_REGIONS, AWAY)


def vertex_regions(weights: np.ndarray) -> np.ndarray:
    """``[V]`` index into :data:`REGION_NAMES` of each body vertex, from its skinning weights
    ``[V, 24]`` (the region of the joint with the largest weight)."""
    w = np.asarray(weights)
    if w.ndim != 2 or w.shape[1] != NUM_JOINTS:
        raise FiteError("skinning weights of the wrong shape", field="weights",
                        expected=f"[V, {NUM_JOINTS}]", found=str(list(w.shape)))
    of_joint = np.empty(NUM_JOINTS, np.int64)
    for r, joints in enumerate(BODY_REGIONS.values()):
        of_joint[list(joints)] = r
    return of_joint[np.argmax(w, axis=1)]


def point_regions(points: np.ndarray, body_vertices: np.ndarray | cKDTree,
                  body_regions: np.ndarray,
                  away: float = AWAY_DISTANCE) -> np.ndarray:
    """``[N]`` region index of ``points [N, 3]``: the region of the nearest of the posed
    ``body_vertices [V, 3]`` (or a k-d tree of them; labelled ``body_regions [V]``), or
    :data:`AWAY`'s index beyond ``away`` metres."""
    tree = body_vertices if isinstance(body_vertices, cKDTree) else cKDTree(
        np.asarray(body_vertices))
    dist, nearest = tree.query(np.asarray(points), k=1, workers=-1)
    labels = np.asarray(body_regions)[nearest]
    return np.where(dist > away, REGION_NAMES.index(AWAY), labels)


def region_errors(pred_pts: np.ndarray, gt_pts: np.ndarray, body_vertices: np.ndarray,
                  body_regions: np.ndarray, away: float = AWAY_DISTANCE,
                  diag: float | None = None) -> dict[str, dict[str, Any]]:
    """Per region of :data:`REGION_NAMES`: ``gt_points`` and ``pred_points`` (counts),
    ``gt_to_pred`` (mean squared normalised distance from the region's scan points to the
    nearest predicted point anywhere, x 1e5), ``pred_to_gt`` (the other way, for the
    region's predicted points), and ``share`` (x 1e5): the region's part of ``d_cham``, so the
    shares of all regions sum to ``point_metrics``' ``d_cham`` x 1e5. A region with no points
    on one side has ``None`` there.

    ``pred_pts [N, 3]``, ``gt_pts [M, 3]``, ``body_vertices [V, 3]`` (the posed body),
    ``body_regions [V]`` (:func:`vertex_regions`); ``diag`` defaults to the scan's bounding-box
    diagonal, as in ``point_metrics``.
    """
    p, g = np.asarray(pred_pts, np.float64), np.asarray(gt_pts, np.float64)
    d = bbox_diagonal(g) if diag is None else float(diag)
    d_pg = (cKDTree(g).query(p, k=1, workers=-1)[0] / d) ** 2 * 1e5
    d_gp = (cKDTree(p).query(g, k=1, workers=-1)[0] / d) ** 2 * 1e5
    body = cKDTree(np.asarray(body_vertices))
    lab_p = point_regions(p, body, body_regions, away)
    lab_g = point_regions(g, body, body_regions, away)
    out: dict[str, dict[str, Any]] = {}
    for r, name in enumerate(REGION_NAMES):
        in_p, in_g = lab_p == r, lab_g == r
        out[name] = {
            "gt_points": int(in_g.sum()), "pred_points": int(in_p.sum()),
            "gt_to_pred": float(d_gp[in_g].mean()) if in_g.any() else None,
            "pred_to_gt": float(d_pg[in_p].mean()) if in_p.any() else None,
            "share": 0.5 * (float(d_gp[in_g].sum()) / len(g) + float(d_pg[in_p].sum()) / len(p)),
        }
    return out
