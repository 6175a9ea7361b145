import numpy as np
import pytest

from fite_core.avatar.mesh_mask import (
    MeshMaskConfig,
    fit_face_mask,
    load_mesh_mask,
    save_mesh_masks,
)
from fite_core.errors import FiteError
from fite_core.eval.metrics import mesh_point_metrics
from fite_core.fileio import save_npz_atomic
from fite_core.geometry.mesh import compact_faces, face_normals


def grid(n=6, h=0.01):
    """An ``n x n`` vertex grid in the z = 0 plane (spacing ``h``), two triangles per cell."""
    xs, ys = np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [(a, b, c), (a, c, d)]
    return v, np.array(faces)


def test_stretched_and_off_scan_faces_are_dropped():
    v, f = grid()
    scan = v + np.array([0.0, 0.0, 0.001])  # the scan hugs the mesh
    posed = v.copy()
    posed[0] += np.array([-0.05, -0.05, 0.0])  # corner vertex dragged away: its face stretches
    cfg = MeshMaskConfig(max_stretch=2.0, max_distance=0.02)
    keep = fit_face_mask(v, f, [posed] * 3, [scan] * 3, cfg)
    uses_corner = (f == 0).any(1)
    assert not keep[uses_corner].any() and keep[~uses_corner].all()
    # faces over a part the scan lacks are dropped
    far = v.copy()
    far[:, 2] += (v[:, 0] > 0.035) * 0.05
    keep = fit_face_mask(v, f, [far], [scan], cfg)
    off = (v[f][:, :, 0] > 0.035).any(1)
    assert not keep[off].any() and keep[~off].all()
    # faces that fold against their plain-LBS copy are dropped
    tilted = v.copy()
    tilted[:, 2] += np.maximum(v[:, 0] - 0.035, 0) * 10
    cos = (face_normals(v, f) * face_normals(tilted, f)).sum(1)
    keep = fit_face_mask(v, f, [v], [scan], cfg, skinned=[tilted])
    assert 0 < (~keep).sum() < len(f) and np.array_equal(keep, cos >= cfg.min_normal_dot)
    # a fit that would drop most of the surface keeps it all
    assert fit_face_mask(v, f, [v + [0, 0, 1.0]], [scan], cfg).all()
    with pytest.raises(FiteError, match="one scan per posed frame"):
        fit_face_mask(v, f, [v, v], [scan], cfg)


def test_compact_faces_renumbers_the_kept_triangles():
    v, f = grid(4)
    keep = np.zeros(len(f), bool)
    keep[[0, 5, 7]] = True
    vi, fk = compact_faces(f, keep, len(v))
    assert np.array_equal(vi[fk], f[keep]) and np.all(np.diff(vi) > 0)
    assert set(vi.tolist()) == set(f[keep].ravel().tolist())
    vi, fk = compact_faces(f, None, len(v))
    assert np.array_equal(fk, f) and len(vi) == len(v)


def test_mesh_mask_file_round_trip_and_errors(tmp_path):
    keep = np.array([True, False, True])
    save_mesh_masks(tmp_path, [keep], MeshMaskConfig())
    assert np.array_equal(load_mesh_mask(tmp_path, 0, 3), keep)
    assert load_mesh_mask(tmp_path / "none", 0, 3) is None
    with pytest.raises(FiteError, match="keep_0"):
        load_mesh_mask(tmp_path, 0, 4)
    with pytest.raises(FiteError, match="keep_1"):
        load_mesh_mask(tmp_path, 1, 3)
    save_mesh_masks(tmp_path, [np.zeros(3, bool)], MeshMaskConfig())
    with pytest.raises(FiteError, match="keeps no face"):
        load_mesh_mask(tmp_path, 0, 3)
    save_npz_atomic(tmp_path / "mesh_mask.npz", format=np.array("other"), keep_0=keep)
    with pytest.raises(FiteError, match="not a mesh mask"):
        load_mesh_mask(tmp_path, 0, 3)


def test_mesh_metric_is_zero_on_its_own_surface():
    v, f = grid(11, 0.1)
    pts = np.random.default_rng(0).uniform(0, 1, (20000, 2))
    gt = np.c_[pts, np.zeros(len(pts))]
    n = np.tile([0.0, 0.0, 1.0], (len(gt), 1))
    same = mesh_point_metrics(v, f, gt, n, samples=20000)
    lifted = mesh_point_metrics(v + [0, 0, 0.1], f, gt, n, samples=20000)
    assert same["d_cham"] < 1e-4 * lifted["d_cham"] * 100 and same["s_cos"] > 0.999
    assert lifted["d_cham"] == pytest.approx((0.1 / np.sqrt(2)) ** 2, rel=0.05)
