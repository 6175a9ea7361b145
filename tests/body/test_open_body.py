"""The committed open default body (fite_core/assets/open_body.npz)."""

import math

import igl
import numpy as np
import pytest

from fite_core.body.files import open_body_path
from fite_core.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS


@pytest.fixture
def body(open_body):
    return open_body


def joint(body, name: str) -> np.ndarray:
    return body.joints[body.joint_names.index(name)]


def test_loads_with_smpl_joints_and_parents(body):
    assert body.name == "open"
    assert body.joint_names == SMPL_JOINT_NAMES
    assert body.parents.tolist() == list(SMPL_PARENTS)
    assert body.joints.shape == (24, 3)
    assert body.weights.shape == (body.num_vertices, 24)
    assert 10_000 < body.num_vertices < 20_000
    assert body.vertices.dtype == np.float32 and body.weights.dtype == np.float32
    assert np.isfinite(body.vertices).all() and np.isfinite(body.joints).all()


def test_asset_size_and_notice():
    path = open_body_path()
    assert path.stat().st_size < 4 * 1024 * 1024  # 3.4 MB, most of it the shape space
    notice = path.with_name("OPEN_BODY_NOTICE.md").read_text("utf-8")
    assert "CC0" in notice and "anny" in notice and "0.6.2" in notice
    assert "tools/build_open_body.py" in notice


def test_weights_are_a_partition_of_unity(body):
    w = body.weights.astype(np.float64)
    assert w.min() >= 0.0
    assert np.abs(w.sum(1) - 1.0).max() < 1e-5
    # every joint drives some part of the body
    assert (w.max(0) > 0.3).all(), w.max(0)
    assert ((w > 0.01).sum(0) >= 20).all(), (w > 0.01).sum(0)


def test_height_ground_and_units(body):
    v = body.vertices
    assert 1.5 < body.height() < 1.9
    assert abs(float(v[:, 1].min())) < 0.01
    # pelvis over the origin, roughly half-way up
    pelvis = joint(body, "pelvis")
    assert abs(pelvis[0]) < 1e-4 and abs(pelvis[2]) < 1e-4
    assert 0.4 * body.height() < pelvis[1] < 0.65 * body.height()


def test_arms_horizontal_t_pose(body):
    for side in ("L", "R"):
        for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("shoulder", "wrist")):
            d = joint(body, f"{side}_{b}") - joint(body, f"{side}_{a}")
            angle = math.degrees(math.asin(abs(d[1]) / np.linalg.norm(d)))
            assert angle < 10.0, (side, a, b, angle)
    # arm span much wider than the shoulders: a T, not an A
    span = body.vertices[:, 0].max() - body.vertices[:, 0].min()
    assert span > 0.85 * body.height()


def test_left_is_plus_x_and_symmetric(body):
    for name in ("hip", "knee", "ankle", "foot", "collar", "shoulder", "elbow", "wrist", "hand"):
        left, right = joint(body, f"L_{name}"), joint(body, f"R_{name}")
        assert left[0] > 0.0 > right[0], name
        assert np.allclose(left * [-1, 1, 1], right, atol=2e-3), name


def test_faces_forward_plus_z(body):
    v = body.vertices
    head = joint(body, "head")
    in_head = (v[:, 1] > head[1] - 0.05) & (np.abs(v[:, 0]) < 0.05)
    dz = v[in_head, 2] - head[2]
    assert dz.max() > -dz.min() + 0.01  # the nose sticks out further than the back of the head
    ankle = joint(body, "L_ankle")
    in_foot = (v[:, 1] < 0.12) & (v[:, 0] > 0.0)
    fz = v[in_foot, 2] - ankle[2]
    assert fz.max() > 2.0 * -fz.min()  # toes far in front of the ankle, heel just behind it
    assert joint(body, "L_foot")[2] > ankle[2] + 0.05


def test_closed_outward_mesh_with_joints_inside(body):
    v = body.vertices.astype(np.float64)
    f = body.faces
    assert f.min() >= 0 and f.max() == body.num_vertices - 1  # every vertex used
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # closed manifold: no helpers or holes left
    wn = igl.winding_number(v, f, body.joints.astype(np.float64))
    assert np.allclose(wn, 1.0, atol=0.05), wn  # outward faces and every joint inside


def test_vertices_follow_their_dominant_joint(body):
    # a vertex is near the bone chain of the joint that drives it most
    dominant = body.weights.argmax(1)
    dist = np.linalg.norm(body.vertices - body.joints[dominant], axis=1)
    assert np.percentile(dist, 95) < 0.35
