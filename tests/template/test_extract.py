"""Extracting the template: multiresolution marching cubes, the extraction condition."""

import numpy as np
import pytest
import torch

from fite_core.body.lbs import canonical_pose
from fite_core.errors import FiteError
from fite_core.geometry.mesh import is_watertight, mesh_components, signed_volume
from fite_core.template.extract import extraction_condition, grid_mesh, multires_grid
from fite_core.template.network import pose_condition
from tests.helpers import random_pose


def test_marching_cubes_of_sphere_has_right_radius():
    center, radius = torch.tensor([0.1, 0.9, -0.05]), 0.37

    def fn(p):
        return 10.0 * (radius - (p - center).norm(dim=-1))

    lo = (center - 0.5).numpy()
    grids = multires_grid(fn, lo, lo + 1.0, coarse_res=16, levels=2)
    assert grids[-1].values.shape == (65, 65, 65)
    assert grids[-1].evaluated < 0.5 * 65 ** 3  # only near the surface
    v, f = grid_mesh(grids[-1])
    r = np.linalg.norm(v - center.numpy(), axis=1)
    assert abs(r.mean() - radius) < 2e-3 and r.std() < 2e-3
    assert is_watertight(f) and mesh_components(f, len(v))[0] == 1
    # outward orientation: positive volume close to the sphere's
    assert abs(signed_volume(v, f) / (4 / 3 * np.pi * radius ** 3) - 1) < 0.02


def test_extraction_condition_modes():
    poses = np.stack([random_pose(1), random_pose(2)])
    assert torch.allclose(extraction_condition("mean", poses),
                          pose_condition(poses).mean(0))
    assert torch.equal(extraction_condition("zero", poses), torch.zeros(69))
    can = extraction_condition("canonical", poses)
    assert can.shape == (69,) and torch.allclose(can, pose_condition(canonical_pose()))
    assert can.abs().max() > 0  # the legs are opened
    with pytest.raises(FiteError, match="condition"):
        extraction_condition("median", poses)
