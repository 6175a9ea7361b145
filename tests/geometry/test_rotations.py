"""Rotations: Rodrigues both ways, the sense of rotation, slerp."""

import math

import numpy as np
import torch

from fite_core.geometry.rotations import (
    axis_angle_to_matrix,
    axis_angle_to_quat,
    matrix_to_axis_angle,
    quat_to_axis_angle,
    slerp,
)


def test_rodrigues_roundtrip_and_orthonormal():
    aa = torch.randn(100, 3, dtype=torch.float64)
    r = axis_angle_to_matrix(aa)
    eye = torch.eye(3, dtype=torch.float64).expand_as(r)
    assert torch.allclose(r @ r.transpose(-1, -2), eye, atol=1e-12)
    back = axis_angle_to_matrix(matrix_to_axis_angle(r))
    assert torch.allclose(back, r, atol=1e-8)
    assert torch.allclose(axis_angle_to_matrix(torch.zeros(3)), torch.eye(3))


def test_rotation_about_z_is_counterclockwise():
    r = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert torch.allclose(r @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]),
                          atol=1e-6)


def test_slerp_takes_shortest_arc_and_is_unit():
    q0 = axis_angle_to_quat(np.array([0.0, 0.0, 0.1]))
    q1 = -axis_angle_to_quat(np.array([0.0, 0.0, 0.5]))  # same rotation, other hemisphere
    mid = quat_to_axis_angle(slerp(q0, q1, 0.5))
    np.testing.assert_allclose(mid, [0.0, 0.0, 0.3], atol=1e-9)
