"""Procedural garments: geometry around the canonical body (stand-in body, coarse)."""

import numpy as np
import pytest

from fite_core.body.lbs import body_in_canonical_pose, canonical_joints
from fite_core.data.garments import OUTFITS, GarmentConfig, clip_mesh, make_garment
from fite_core.errors import FiteError
from fite_core.geometry.mesh import boundary_vertices, winding_numbers
from tests.helpers import stand_in_body


@pytest.fixture(scope="module")
def body():
    return stand_in_body(0.03)


def _edge_face_counts(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    _, cnt = np.unique(e, axis=0, return_counts=True)
    return cnt


@pytest.mark.parametrize("outfit", OUTFITS)
def test_garment_encloses_body_without_intersecting(body, outfit):
    g = make_garment(body, GarmentConfig(outfit=outfit, resolution=0.05))
    cv, joints = body_in_canonical_pose(body), canonical_joints(body)
    assert g.vertices.dtype == np.float32 and g.faces.dtype == np.int64
    assert g.weights.shape == (g.num_vertices, 24)
    assert np.allclose(g.weights.sum(1), 1.0, atol=1e-4)
    # manifold-ish: every edge has one or two faces, and there is a boundary (openings)
    cnt = _edge_face_counts(g.faces)
    assert cnt.max() <= 2
    assert boundary_vertices(g.num_vertices, g.faces).any()
    # no garment vertex inside the body
    wn = winding_numbers(cv, body.faces, g.vertices)
    assert (wn > 0.5).sum() == 0
    # it surrounds the body: points of the torso axis are inside the garment's hull in x-z
    y_mid = float(np.median(g.vertices[:, 1]))
    ring = g.vertices[np.abs(g.vertices[:, 1] - y_mid) < 0.05]
    c = joints[0, [0, 2]]
    ang = np.arctan2(ring[:, 2] - c[1], ring[:, 0] - c[0])
    assert np.histogram(ang, bins=8, range=(-np.pi, np.pi))[0].min() > 0
    assert (g.pin > 0.5).sum() > 0
    assert g.hem.sum() > 0
    # faces point outwards: most face normals point away from the vertical axis
    tri = g.vertices[g.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    radial = tri.mean(1) - np.array([joints[0, 0], 0.0, joints[0, 2]])
    radial[:, 1] = 0
    assert ((n * radial).sum(1) > 0).mean() > 0.6


def test_dress_is_long_and_flared(body):
    g = make_garment(body, GarmentConfig(outfit="dress", resolution=0.04))
    joints = canonical_joints(body)
    knee_y = joints[[4, 5], 1].mean()
    assert g.vertices[:, 1].min() < knee_y - 0.02  # below the knee
    # fitted (pinned) through the hips, free below them down to the hem
    assert g.pin[g.hem].max() == 0.0
    assert g.pin[g.vertices[:, 1] > joints[0, 1]].min() == 1.0
    free = g.vertices[g.pin == 0, 1]
    assert free.max() - free.min() > 0.5 * (joints[0, 1] - knee_y)
    hem = g.vertices[g.hem]
    top = g.vertices[g.vertices[:, 1] > g.vertices[:, 1].max() - 0.01]
    assert np.ptp(hem[:, 0]) > np.ptp(top[:, 0])  # wider at the hem than at the top
    assert len(g.quads) > 0 and len(g.faces) == 2 * len(g.quads)


def test_gown_reaches_the_ankles_and_its_hem_stands_off_the_legs(body):
    from scipy.spatial import cKDTree

    g = make_garment(body, GarmentConfig(outfit="gown", resolution=0.04))
    joints = canonical_joints(body)
    ankle_y = joints[[7, 8], 1].mean()
    assert g.vertices[:, 1].min() < ankle_y + 0.03  # ankle length
    assert g.pin[g.hem].max() == 0.0  # the skirt swings
    gap = cKDTree(body_in_canonical_pose(body)).query(g.vertices[g.hem])[0]
    assert gap.min() > 0.3  # 30 cm off the legs everywhere, standing
    dress = make_garment(body, GarmentConfig(outfit="dress", resolution=0.04))
    assert g.vertices[:, 1].min() < dress.vertices[:, 1].min() - 0.2


def test_stand_in_body_is_closed_and_outward(body):
    cv, joints = body_in_canonical_pose(body), canonical_joints(body)
    assert _edge_face_counts(body.faces).min() == 2
    w = winding_numbers(cv, body.faces, joints[[0, 9, 4]] + np.array([0, 0, 0.0]))
    assert np.all(w > 0.9)
    assert np.allclose(body.weights.sum(1), 1.0, atol=1e-5)


def test_clip_mesh_cuts_cleanly():
    # a unit square of two triangles, cut at x = 0.25
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    cv, cf = clip_mesh(v, f, 0.25 - v[:, 0])
    assert cv[:, 0].max() == pytest.approx(0.25)
    tri = cv[cf]
    area = 0.5 * np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]).sum()
    assert area == pytest.approx(0.25)


def test_bad_outfit_and_resolution(body):
    with pytest.raises(FiteError, match="outfit"):
        make_garment(body, GarmentConfig(outfit="cape"))
    with pytest.raises(FiteError, match="resolution"):
        make_garment(body, GarmentConfig(resolution=1.0))


def test_tight_suit_is_pinned_everywhere(body):
    g = make_garment(body, GarmentConfig(outfit="tight", resolution=0.05))
    assert g.pin.min() >= 0.5 and (g.pin == 1.0).any()
