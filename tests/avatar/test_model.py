"""The trained avatar: posing points and meshes, budgets, bad input."""

import numpy as np
import pytest

from fite_core.avatar.model import Avatar
from fite_core.errors import FiteError


def test_pose_rejects_bad_input(tiny_avatar):
    av = Avatar.load(tiny_avatar.run)
    with pytest.raises(FiteError, match="poses"):
        av.pose(np.zeros((2, 69)), np.zeros((2, 3)))
    with pytest.raises(FiteError, match="transl"):
        av.pose(np.zeros((2, 72)), np.zeros((3, 3)))
    bad = np.zeros((2, 72))
    bad[1, 7] = np.nan
    with pytest.raises(FiteError, match="non-finite"):
        av.pose(bad, np.zeros((2, 3)))
    with pytest.raises(FiteError, match="non-finite"):
        av.pose_mesh(np.zeros((1, 72)), np.full((1, 3), np.inf))
    with pytest.raises(FiteError):
        av.pose(np.zeros((1, 72)), np.zeros((1, 3)), points=0)
    with pytest.raises(FiteError, match="no checkpoint"):
        Avatar.load(tiny_avatar.root)


def test_pose_shapes_budget_and_mesh(tiny_avatar):
    av = Avatar.load(tiny_avatar.run)
    poses = np.random.default_rng(3).normal(0, 0.2, (3, 72))
    transl = np.random.default_rng(4).normal(0, 0.2, (3, 3))
    p, n = av.pose(poses, transl)
    assert p.shape == n.shape == (3, av.num_points, 3) and p.dtype == np.float32
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    # batching over frames changes nothing; a budget is a fixed subset of the same points
    p1, _ = av.pose(poses[1:2], transl[1:2])
    assert np.allclose(p1[0], p[1], atol=1e-5)
    small, _ = av.pose(poses, transl, points=50)
    assert small.shape == (3, 50, 3)
    dist = np.linalg.norm(small[1][:, None] - p[1][None], axis=-1).min(1)
    assert dist.max() < 1e-5
    assert np.array_equal(av.pose(poses, transl, points=50)[0], small)
    mv = av.pose_mesh(poses, transl)
    assert mv.shape == (3, len(av.mesh_vertex_index), 3)
    assert av.mesh_faces.max() == mv.shape[1] - 1
    assert av.posmaps(poses[0]).shape == (4, 3, 32, 32)


def test_missing_run_folder_and_checkpoint_are_named(tmp_path, tiny_avatar):
    with pytest.raises(FiteError, match="avatar run folder not found"):
        Avatar.load(tmp_path / "no_such_run")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FiteError, match="no checkpoint in the run folder"):
        Avatar.load(tmp_path / "empty")


def test_more_points_than_the_model_has_are_sampled_on_the_template(tiny_avatar):
    """A budget above the model's points keeps the model points and adds samples of the
    kept mesh faces, with features carried over by kNN: the new points lie near the
    model's posed points, the same on every call, and beyond the cap is an error."""
    av = Avatar.load(tiny_avatar.run)
    poses = np.random.default_rng(5).normal(0, 0.2, (2, 72))
    transl = np.zeros((2, 3))
    base, _ = av.pose(poses, transl)
    n = 3 * av.num_points
    dense, normals = av.pose(poses, transl, points=n)
    assert dense.shape == normals.shape == (2, n, 3)
    np.testing.assert_allclose(dense[:, : av.num_points], base, atol=1e-5)
    from scipy.spatial import cKDTree

    gap = cKDTree(base[0]).query(dense[0, av.num_points:])[0]
    spacing = cKDTree(base[0]).query(base[0], k=2)[0][:, 1]
    assert np.median(gap) < 2 * np.median(spacing)  # on the surface, not scattered
    assert np.array_equal(av.pose(poses, transl, points=n)[0], dense)
    with pytest.raises(FiteError, match="points"):
        av.pose(poses, transl, points=10**7)


def test_points_on_faces_the_mesh_mask_drops_leave_the_output(tiny_avatar, tmp_path):
    """The watertight template closes hems with surface no scan has: model points whose
    nearest mesh vertex only dropped faces use are not output (all are without the mask)."""
    import shutil

    from fite_core.avatar.mesh_mask import MeshMaskConfig, save_mesh_masks

    run = tmp_path / "run"
    shutil.copytree(tiny_avatar.run, run)
    full = Avatar.load(run, mesh_mask=False)
    tpl = full.template
    verts = np.asarray(tpl.mesh_vertices)
    keep = verts[np.asarray(tpl.mesh_faces)].mean(1)[:, 1] > np.median(verts[:, 1])  # top half
    save_mesh_masks(run, [keep], MeshMaskConfig())
    masked = Avatar.load(run)
    assert full.num_points == full.state.num_points
    assert 0 < masked.num_points < full.num_points
    pose = np.zeros((1, 72), np.float32)
    every, _ = full.pose(pose, np.zeros((1, 3)))
    some, _ = masked.pose(pose, np.zeros((1, 3)))
    assert some.shape == (1, masked.num_points, 3)
    # the kept points are some of the model points, unchanged
    from scipy.spatial import cKDTree

    assert cKDTree(every[0]).query(some[0])[0].max() < 1e-5
    dense, _ = masked.pose(pose, np.zeros((1, 3)), points=3 * full.num_points)
    assert dense.shape == (1, 3 * full.num_points, 3)
