"""SMPL-X (and SMPL-H) body files read in SMPL's 24 joints (the fold), against a plain
55-joint skinning of the same file."""

import dataclasses
import pickle

import numpy as np
import pytest

from fite_core.body.files import SMPLX_BETAS, load_body
from fite_core.body.lbs import pose_body
from fite_core.body.model import SMPL_PARENTS
from fite_core.body.vertex_fit import fit_body_to_vertices
from fite_core.errors import FiteError
from tests.helpers import lbs_reference, smplx_arrays


@pytest.fixture(scope="module")
def smplx(open_body, tmp_path_factory):
    """An SMPL-X-layout file made from the open body, as .npz and .pkl."""
    arrays = smplx_arrays(open_body)
    root = tmp_path_factory.mktemp("smplx")
    np.savez(root / "SMPLX_NEUTRAL.npz", **arrays)
    with open(root / "SMPLX_NEUTRAL.pkl", "wb") as fh:
        pickle.dump(arrays, fh, protocol=2)
    return arrays, root


def _body_pose(rng, frames: int) -> np.ndarray:
    """SMPL poses ``[F,72]`` with random root and body joints and the hands (22, 23) at rest."""
    pose = np.zeros((frames, 72))
    pose[:, :66] = rng.normal(0, 0.3, (frames, 66))
    return pose


@pytest.mark.parametrize("layout", ["smplx", "smplh"])
def test_folded_body_poses_like_the_file_with_all_its_joints(smplx, open_body, layout,
                                                            tmp_path):
    arrays, root = smplx
    path = root / "SMPLX_NEUTRAL.npz"
    if layout == "smplh":
        arrays = smplx_arrays(open_body, face=False)
        path = tmp_path / "SMPLH_NEUTRAL.npz"
        np.savez(path, **arrays)
    body = load_body(path)
    joints = len(arrays["kintree_table"][0])
    assert joints == {"smplx": 55, "smplh": 52}[layout]
    assert list(body.parents) == list(SMPL_PARENTS) and body.weight_row_error() < 1e-6
    assert body.posedirs.shape == (body.num_vertices, 3, 207)
    assert body.shape_space.num_blend_shapes == {"smplx": SMPLX_BETAS, "smplh": 16}[layout]
    betas = np.random.default_rng(0).normal(0, 1, body.shape_space.num_blend_shapes)
    # the hand joints sit at the mean of their finger roots; the fold's share is recorded
    roots = np.arange(joints - 30, joints - 15, 3)
    np.testing.assert_allclose(body.joints[22], arrays["J_regressor"][roots].mean(0)
                               @ arrays["v_template"], atol=1e-6)
    np.testing.assert_allclose(body.folded_weight, arrays["weights"][:, 22:].sum(1), atol=1e-6)
    assert (body.folded_weight > 0.5).sum() > 20
    rng = np.random.default_rng(1)
    shaped = body.shaped(betas)
    pose = _body_pose(rng, 3)
    transl = rng.normal(0, 0.1, (3, 3))
    got = pose_body(shaped, pose, transl).vertices.numpy()
    for i in range(3):
        full = np.concatenate([pose[i, :66], np.zeros((joints - 22) * 3)])  # fingers at rest
        want = lbs_reference(arrays, full, betas, transl[i])
        np.testing.assert_allclose(got[i], want, atol=2e-5)
    if layout == "smplh":
        return
    # the pickle reads the same
    pkl = load_body(root / "SMPLX_NEUTRAL.pkl")
    np.testing.assert_allclose(pkl.weights, body.weights, atol=1e-7)
    np.testing.assert_allclose(pkl.joints, body.joints, atol=1e-6)
    # and the folded body saves and loads with its fold share
    body.save_npz(root / "folded.npz")
    np.testing.assert_array_equal(load_body(root / "folded.npz").folded_weight,
                                  body.folded_weight)


def test_vertex_fit_leaves_out_the_parts_the_fold_cannot_bend(smplx):
    """Fingers curled in the data (which the folded body cannot follow) do not spoil the fit
    of the rest: shape, poses and translation recovered from the other vertices."""
    arrays, root = smplx
    body = load_body(root / "SMPLX_NEUTRAL.npz")
    rng = np.random.default_rng(2)
    betas = rng.normal(0, 1, SMPLX_BETAS)
    pose = _body_pose(rng, 4) * 0.6
    transl = rng.normal(0, 0.05, (4, 3))
    curled = np.zeros(33 * 3)
    curled[9:] = 0.4  # every finger joint bent
    target = np.stack([lbs_reference(arrays, np.concatenate([pose[i, :66], curled]), betas,
                                     transl[i]) for i in range(4)])
    moved = np.linalg.norm(target - np.stack([
        lbs_reference(arrays, np.concatenate([pose[i, :66], np.zeros(99)]), betas, transl[i])
        for i in range(4)]), axis=-1)
    assert moved.max() > 0.01  # the curl moves the fingers by centimetres
    fit = fit_body_to_vertices(body, target.astype(np.float32))
    assert fit.residual.max() < 1e-3  # what remains: palm vertices a finger partly bends
    unmasked = fit_body_to_vertices(dataclasses.replace(body, folded_weight=None),
                                    target.astype(np.float32))
    assert unmasked.residual.mean() > 5 * fit.residual.mean()  # measured: 4.06 vs 0.41 mm
    np.testing.assert_allclose(fit.shape, betas, atol=1e-2)
    np.testing.assert_allclose(fit.transl, transl, atol=1e-3)
    want = pose_body(body.shaped(betas), pose, transl).joints.numpy()
    assert np.linalg.norm(fit.joints - want, axis=-1)[:, :22].max() < 2e-3


def test_other_joint_counts_are_refused(smplx, tmp_path):
    arrays, _ = smplx
    bad = dict(arrays)
    bad["kintree_table"] = arrays["kintree_table"][:, :40]
    bad["weights"] = arrays["weights"][:, :40]
    np.savez(tmp_path / "b.npz", **bad)
    with pytest.raises(FiteError, match="SMPL-X") as exc:
        load_body(tmp_path / "b.npz")
    assert "kintree_table" in str(exc.value) and "40 joints" in str(exc.value)
