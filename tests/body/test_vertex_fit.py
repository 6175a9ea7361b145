"""The body fitted to posed vertices of its own mesh: pose, translation and one shape."""

import dataclasses

import numpy as np
import pytest

from fite_core.body.lbs import pose_body
from fite_core.body.vertex_fit import fit_body_to_vertices, initial_pose
from fite_core.errors import FiteError

SHAPE = {"height": 0.65, "weight": 0.4, "muscle": 0.6}


def _posed(body, frames: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    pose = np.zeros((frames, 72), np.float32)
    pose[:, :3] = rng.normal(0, 1.0, (frames, 3))  # any root orientation
    pose[:, 3:] = rng.normal(0, 0.3, (frames, 69))
    transl = rng.normal(0, 0.3, (frames, 3)).astype(np.float32)
    posed = pose_body(body, pose, transl)
    return pose, transl, posed.vertices.numpy(), posed.joints.numpy()


def test_shape_pose_and_translation_recovered(open_body):
    true = open_body.shaped(SHAPE)
    pose, transl, verts, joints = _posed(true, 3)
    # the start alone is within centimetres, and the default-shaped body is far off
    start = initial_pose(true.vertices.astype(np.float64), true.weights, true.parents, verts[0])
    assert np.abs(start - pose[0]).max() < 0.5
    fit = fit_body_to_vertices(open_body, verts)
    assert fit.residual.max() < 1e-5  # metres
    assert np.linalg.norm(fit.joints - joints, axis=-1).max() < 1e-4
    np.testing.assert_allclose(fit.transl, transl, atol=1e-4)
    for key, value in SHAPE.items():
        assert abs(fit.body.shape_dict()[key] - value) < 1e-3
    # a known pose is kept as given; shape and translation still follow
    known = fit_body_to_vertices(open_body, verts, pose=pose)
    np.testing.assert_array_equal(known.pose, pose.astype(np.float64))
    np.testing.assert_allclose(known.transl, transl, atol=1e-4)
    assert known.residual.max() < 1e-4


def test_pose_correctives_are_fitted_through(open_body):
    rng = np.random.default_rng(1)
    body = dataclasses.replace(
        open_body, posedirs=rng.normal(0, 2e-4, (open_body.num_vertices, 3, 207)
                                       ).astype(np.float32))
    pose, transl, verts, joints = _posed(body, 2, seed=3)
    fit = fit_body_to_vertices(body, verts)
    assert fit.residual.max() < 1e-4
    assert np.linalg.norm(fit.joints - joints, axis=-1).max() < 1e-3


def test_vertices_of_another_mesh_are_refused(open_body):
    with pytest.raises(FiteError, match="body_verts"):
        fit_body_to_vertices(open_body, np.zeros((2, 100, 3)))
