"""The metrics of Eq. (6-7): Chamfer distance and normal consistency of points and meshes,
uniformity."""

import math

import numpy as np
import pytest
import torch
import trimesh

from fite_core.errors import FiteError
from fite_core.eval.metrics import (
    flipped_area_fraction,
    mesh_metrics,
    mesh_point_metrics,
    point_metrics,
    uniformity_cv,
)
from tests.helpers import plane_grid


def grid(k: int = 5, spacing: float = 0.1) -> np.ndarray:
    a = np.arange(k) * spacing
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)


def random_normals(n: int, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_identical_sets():
    p = grid()
    n = random_normals(len(p))
    m = point_metrics(p, n, p, n)
    assert m["d_cham"] == 0.0 and m["s_cos"] == pytest.approx(1.0)
    # torch tensors are accepted too
    m2 = point_metrics(torch.as_tensor(p), torch.as_tensor(n), p, n)
    assert m2["d_cham"] == 0.0


def test_shift_gives_squared_relative_distance():
    gt = grid(5, 0.1)             # box side 0.4, diagonal 0.4 * sqrt(3)
    d = 0.03                      # < half the spacing: partners are the nearest neighbours
    pred = gt + np.array([d, 0.0, 0.0])
    n = np.tile([0.0, 0.0, 1.0], (len(gt), 1))
    m = point_metrics(pred, n, gt, n)
    diag = 0.4 * math.sqrt(3)
    assert m["diag"] == pytest.approx(diag)
    assert m["pred_to_gt"] == pytest.approx((d / diag) ** 2, rel=1e-9)
    assert m["gt_to_pred"] == pytest.approx((d / diag) ** 2, rel=1e-9)
    assert m["d_cham"] == pytest.approx((d / diag) ** 2, rel=1e-9)
    assert m["s_cos"] == pytest.approx(1.0)
    m = point_metrics(pred, n, gt, n, diag=2.0)
    assert m["d_cham"] == pytest.approx((d / 2.0) ** 2, rel=1e-9)


def test_one_sided_distance():
    gt = grid(3, 1.0)                           # 27 points, diagonal 2 sqrt(3)
    pred = gt[:1]                               # one point at the origin
    n = np.tile([1.0, 0.0, 0.0], (27, 1))
    m = point_metrics(pred, n[:1], gt, n)
    assert m["pred_to_gt"] == 0.0
    sq = (gt ** 2).sum(1) / 12.0                # squared distances / diag^2
    assert m["gt_to_pred"] == pytest.approx(sq.mean())
    assert m["d_cham"] == pytest.approx(sq.mean() / 2)


def test_normals_flipped_orthogonal_and_mixed():
    p = grid()
    n = random_normals(len(p), seed=1)
    assert point_metrics(p, -n, p, n)["s_cos"] == pytest.approx(1.0)
    ex = np.tile([1.0, 0.0, 0.0], (len(p), 1))
    ey = np.tile([0.0, 2.0, 0.0], (len(p), 1))  # not unit: normalised inside
    assert point_metrics(p, ex, p, ey)["s_cos"] == pytest.approx(0.0, abs=1e-12)
    # the absolute value is of the MEAN (Eq. 7): half flipped cancels
    half = ex.copy()
    half[::2] *= -1
    s = point_metrics(p, half, p, ex)["s_cos"]
    flipped = len(half[::2])
    assert s == pytest.approx(abs(len(p) - 2 * flipped) / len(p))


def test_point_metrics_rejects_bad_input():
    p = grid()
    n = random_normals(len(p))
    bad = p.copy()
    bad[3, 0] = np.nan
    with pytest.raises(FiteError, match="pred_pts"):
        point_metrics(bad, n, p, n)
    with pytest.raises(FiteError, match="gt_n"):
        point_metrics(p, n, p, n[:10])


def test_mesh_metrics_spheres():
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    same = mesh_metrics(v, f, v, f, n=20000)
    assert same["d_cham"] < 2e-5 and same["s_cos"] > 0.99 and same["n"] == 20000
    big = mesh_metrics(v * 1.1, f, v, f, n=20000)       # radial gap 0.05, gt diagonal sqrt(3)
    expect = (0.05 / math.sqrt(3)) ** 2
    assert big["d_cham"] == pytest.approx(expect, rel=0.1)
    assert big["diag"] == pytest.approx(math.sqrt(3), rel=1e-3)
    assert big["s_cos"] > 0.98


def test_uniformity_cv():
    assert uniformity_cv(grid()) == pytest.approx(0.0, abs=1e-6)
    line = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]])
    # nearest spacings 1, 1, 2: mean 4/3, std sqrt(2)/3
    assert uniformity_cv(line) == pytest.approx((math.sqrt(2) / 3) / (4 / 3))
    rnd = np.random.default_rng(0).random((2000, 3))
    assert uniformity_cv(rnd) > 0.3
    with pytest.raises(FiteError):
        uniformity_cv(line[:1])


def test_mesh_metric_is_zero_on_its_own_surface():
    v, f = plane_grid(11, 0.1)
    pts = np.random.default_rng(0).uniform(0, 1, (20000, 2))
    gt = np.c_[pts, np.zeros(len(pts))]
    n = np.tile([0.0, 0.0, 1.0], (len(gt), 1))
    same = mesh_point_metrics(v, f, gt, n, samples=20000)
    lifted = mesh_point_metrics(v + [0, 0, 0.1], f, gt, n, samples=20000)
    assert same["d_cham"] < 1e-4 * lifted["d_cham"] * 100 and same["s_cos"] > 0.999
    assert lifted["d_cham"] == pytest.approx((0.1 / np.sqrt(2)) ** 2, rel=0.05)


def test_paper_protocol_on_spheres():
    """Screened Poisson surfaces of two sampled unit spheres: the same sphere scores about 0,
    a sphere of radius 1.1 about the squared gap over the bounding-box diagonal."""
    from fite_core.eval.metrics import paper_metrics

    rng = np.random.default_rng(0)
    p = rng.normal(size=(6000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    q = rng.normal(size=(6000, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    same = paper_metrics(p, p, q, q, samples=20000)
    assert same["d_cham"] < 2e-5 and same["s_cos"] > 0.99
    bigger = paper_metrics(p * 1.1, p, q, q, samples=20000)
    expected = (0.1 / same["diag"]) ** 2
    assert 0.7 * expected < bigger["d_cham"] < 1.3 * expected


def test_flipped_area_fraction_counts_turned_over_faces_by_area():
    """A plane bent smoothly has no flipped area; one face pushed through its neighbours
    turns over, and counts by its own area; a mismatched reference is refused."""
    verts, faces = plane_grid(6)
    bent = verts.copy()
    bent[:, 2] = 0.3 * np.sin(bent[:, 0] * 3)
    assert flipped_area_fraction(bent, verts, faces) == 0.0
    folded = verts.copy()
    f0 = faces[0]
    folded[f0[0]], folded[f0[1]] = verts[f0[1]], verts[f0[0]]  # the triangle's winding turns
    from fite_core.geometry.mesh import face_normals

    area = np.linalg.norm(np.cross(folded[faces][:, 1] - folded[faces][:, 0],
                                   folded[faces][:, 2] - folded[faces][:, 0]), axis=1)
    turned = (face_normals(folded, faces) @ np.array([0, 0, 1.0])) < 0
    assert turned.any()
    want = area[turned].sum() / area.sum()
    assert flipped_area_fraction(folded, verts, faces) == pytest.approx(want)
    with pytest.raises(FiteError, match="meshes differ"):
        flipped_area_fraction(verts[:-1], verts, faces)
