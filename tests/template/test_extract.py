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


def test_body_ends_join_an_eroded_occupancy_and_keep_a_larger_one(open_body):
    """Around the left hand, an empty occupancy gets the body's hand (its surface within a
    few mm of the body's, as far out as the body's); an occupancy that already reaches past
    the hand keeps its own values."""
    from fite_core.body.lbs import body_in_canonical_pose
    from fite_core.geometry.mesh import signed_distance
    from fite_core.template.extract import GridLevel, add_body_ends

    canon = body_in_canonical_pose(open_body)
    hand = canon[np.isin(open_body.weights.argmax(1), (20, 22))]
    bmin = np.array([hand[:, 0].min() - 0.05, hand[:, 1].mean() - 0.15,
                     hand[:, 2].mean() - 0.15])
    cell = 0.005
    empty = GridLevel(np.full((61, 61, 61), -1.0), bmin, cell, 0)
    assert add_body_ends(empty, canon, open_body.faces, open_body.weights) > 0
    v, f = grid_mesh(empty)
    d = signed_distance(canon, open_body.faces, v)
    # on the body's surface, but where the joined region ends (up the forearm), closed
    # inside the body
    assert d.max() < 2 * cell and (np.abs(d) < 2 * cell).mean() > 0.8
    assert abs(v[:, 0].max() - hand[:, 0].max()) < cell
    full = GridLevel(np.full((61, 61, 61), 50.0), bmin, cell, 0)
    add_body_ends(full, canon, open_body.faces, open_body.weights)
    assert (full.values == 50.0).all()
