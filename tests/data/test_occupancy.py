"""Occupancy samples and the outer-surface samples of scans."""

import numpy as np
import pytest

from fite_core.data.occupancy import OccupancySampleConfig, occupancy_samples, outer_surface_samples
from fite_core.errors import FiteError
from tests.helpers import merge_meshes, sphere_frame, sphere_mesh, tube_mesh


def test_outer_samples_drop_inner_closed_shell():
    big, small = sphere_mesh(0.5), sphere_mesh(0.2, center=(0.05, 0, 0))
    v, f = merge_meshes(big, small)
    pts, nrm = outer_surface_samples(v, f, 2000, seed=3)
    assert pts.shape == (2000, 3) and nrm.shape == (2000, 3)
    r = np.linalg.norm(pts, axis=1)
    assert np.all(r > 0.45), "a sample on the inner sphere was kept"
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", nrm, pts) > 0), "normals must point outward"


def test_outer_samples_under_open_garment():
    body = tube_mesh(0.15, -0.6, 0.6, capped=True)   # closed body-like cylinder
    skirt = tube_mesh(0.22, -0.2, 0.4)               # open tube over its middle
    v, f = merge_meshes(body, skirt)
    pts, _ = outer_surface_samples(v, f, 6000, seed=1)
    r = np.hypot(pts[:, 0], pts[:, 1])
    on_body_side = r < 0.18
    z = pts[:, 2]
    under = on_body_side & (z > -0.1) & (z < 0.3)
    assert under.sum() == 0, f"{under.sum()} samples hidden under the tube were kept"
    below = on_body_side & (z < -0.35)
    above = on_body_side & (z > 0.55)
    assert below.sum() > 100 and above.sum() > 100
    assert (r > 0.2).sum() > 500  # the garment itself is sampled
    # with no garment the body's middle is visible (the rule is about the layer, not z)
    bp, _ = outer_surface_samples(*body, 2000, seed=1)
    assert ((bp[:, 2] > -0.1) & (bp[:, 2] < 0.3)).sum() > 300


def test_outer_samples_inside_out_mesh_is_an_error():
    v, f = sphere_mesh(0.5, subdiv=2)
    with pytest.raises(FiteError, match="inside out"):
        outer_surface_samples(v, f[:, ::-1], 500, max_rounds=3)


def test_occupancy_of_sphere_matches_analytic(tmp_path):
    frame = sphere_frame("ball_07", 1000, seed=2)
    frame.transl = np.array([0.05, -0.02, 0.0], np.float32)
    cfg = OccupancySampleConfig(n_surface=800, n_focus=200)
    focus = np.array([[0.5, 0.0, 0.0]], np.float32)
    pts, occ = occupancy_samples(frame, cfg, seed=5, focus_points=focus, cache_dir=tmp_path)
    assert pts.shape == (800 + 100 + 200, 3) and occ.shape == (1100,)
    assert pts.dtype == np.float32 and occ.dtype == np.float32
    assert set(np.unique(occ)) <= {0.0, 1.0}
    r = np.linalg.norm(pts.astype(np.float64), axis=1)
    clear = np.abs(r - 0.5) > 0.01  # icosphere faceting is under 1 cm at this size
    np.testing.assert_array_equal(occ[clear], (r[clear] < 0.5).astype(np.float32))
    assert 0.2 < occ.mean() < 0.8
    uni = pts[800:900]
    assert np.all(np.abs(uni - frame.transl) <= 1.8 + 1e-6)
    assert np.abs(uni - frame.transl).max() > 1.0  # they fill the box, not the surface band
    focus_d = np.linalg.norm(pts[900:] - focus, axis=1)
    assert focus_d.max() < 0.1
    # cached: same result from disk, a new seed makes a new entry
    cached = sorted(tmp_path.glob("ball_07-*.npz"))
    assert len(cached) == 1
    pts2, occ2 = occupancy_samples(frame, cfg, seed=5, focus_points=focus, cache_dir=tmp_path)
    np.testing.assert_array_equal(pts2, pts)
    np.testing.assert_array_equal(occ2, occ)
    occupancy_samples(frame, cfg, seed=6, focus_points=focus, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("ball_07-*.npz"))) == 2
    cached[0].write_text("garbage")  # a damaged entry is recomputed
    pts3, _ = occupancy_samples(frame, cfg, seed=5, focus_points=focus, cache_dir=tmp_path)
    np.testing.assert_array_equal(pts3, pts)
