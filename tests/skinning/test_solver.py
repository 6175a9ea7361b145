"""The diffused field's solver (Eq. 3-4): surface gradients, the grid operator, multigrid,
the grid box."""

import numpy as np
import pytest
import torch
from scipy.spatial import Delaunay

from fite_core.body.lbs import body_in_canonical_pose
from fite_core.errors import FiteError
from fite_core.geometry.mesh import vertex_normals
from fite_core.skinning.solver import GridOperator, GridSpec, solve_field, surface_gradients
from tests.helpers import sphere_body


def hessian_energy_matrix(r: int) -> torch.Tensor:
    """The regulariser of Eq. (4) on an ``r^3`` grid, written out from first differences:
    ``sum_a (D_a D_a)^T (D_a D_a) + 2 sum_{a<b} (D_a D_b)^T (D_a D_b)`` (dense, float64)."""
    def diff(n: int) -> torch.Tensor:  # [n - 1, n]
        return torch.eye(n, dtype=torch.float64)[1:] - torch.eye(n, dtype=torch.float64)[:-1]

    def on_axes(mats: dict[int, torch.Tensor]) -> torch.Tensor:
        eye = torch.eye(r, dtype=torch.float64)
        out = mats.get(0, eye)
        for a in (1, 2):
            out = torch.kron(out, mats.get(a, eye))
        return out

    second = diff(r - 1) @ diff(r)
    h = sum(on_axes({a: second}).T @ on_axes({a: second}) for a in range(3))
    for a, b in ((0, 1), (0, 2), (1, 2)):
        mixed = on_axes({a: diff(r), b: diff(r)})
        h = h + 2.0 * mixed.T @ mixed
    return h


def test_surface_gradients_exact_for_linear_weights_on_flat_mesh():
    rng = np.random.default_rng(1)
    uv = rng.random((300, 2))
    faces = Delaunay(uv).simplices
    v = np.c_[uv, np.zeros(len(uv))] @ np.linalg.qr(rng.normal(size=(3, 3)))[0]  # tilted plane
    a = rng.normal(size=(3, 5))
    n = np.cross(v[faces[0, 1]] - v[faces[0, 0]], v[faces[0, 2]] - v[faces[0, 0]])
    n /= np.linalg.norm(n)
    a_t = a - np.outer(n, n @ a)  # tangential parts: what an along-surface gradient can see
    g = surface_gradients(v, faces, v @ a + 0.3)
    assert g.shape == (300, 5, 3)
    assert np.abs(g - a_t.T[None]).max() < 1e-4
    # Eq. (3) literally (the plain mean) is about half the gradient on an even mesh
    gm = surface_gradients(v, faces, v @ a, mode="mean")
    ratio = np.linalg.norm(gm, axis=2).mean() / np.linalg.norm(g, axis=2).mean()
    assert 0.35 < ratio < 0.65


def test_surface_gradients_tangent_on_sphere_and_zero_for_constants():
    body = sphere_body(subdivisions=3)
    n = vertex_normals(body.vertices, body.faces)  # the tangent plane Eq. (3) works in
    a = np.array([[1.0], [-2.0], [0.5]])
    g = surface_gradients(body.vertices, body.faces, body.vertices @ a)[:, 0]
    expect = a[:, 0] - (n @ a) * n
    assert np.abs((g * n).sum(1)).max() < 1e-4  # tangent
    assert np.abs(g - expect).max() < 0.05 * np.linalg.norm(a)  # curved: close, not exact
    c = surface_gradients(body.vertices, body.faces, np.ones((body.num_vertices, 3)))
    assert np.abs(c).max() < 1e-9
    with pytest.raises(FiteError, match="gradient mode"):
        surface_gradients(body.vertices, body.faces, body.weights, mode="bad")


def test_operator_symmetric_regulariser_and_diagonal():
    grid = GridSpec((0.0, 0.0, 0.0), 1.0, 7)
    pts = np.random.default_rng(0).random((40, 3))
    # without vertex terms the operator is the scaled Hessian energy, whose null space holds
    # the linear functions
    reg = GridOperator(grid, pts, 0.0, 0.0, 1.0).dense_matrix()
    assert torch.allclose(reg, hessian_energy_matrix(7) / grid.spacing, atol=1e-10)
    i = torch.arange(7, dtype=torch.float64)
    lin = 0.3 * i[:, None, None] - i[None, :, None] + 2 * i[None, None, :] + 1.0
    assert float((reg @ lin.reshape(-1)).abs().max()) < 1e-9
    op = GridOperator(grid, pts, 1e3, 5e-2, 1.0)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(7, 7, 7, 2, generator=gen)
    y = torch.randn(7, 7, 7, 2, generator=gen)
    ax, ay = op.apply(x), op.apply(y)
    assert abs(float((ax * y).sum() - (x * ay).sum())) < 1e-3 * float(ax.abs().sum())
    diag = op.diagonal().reshape(-1)
    for k in (0, 17, 171, 342):
        e = torch.zeros(7 ** 3, 1)
        e[k] = 1.0
        assert float(op.apply(e.reshape(7, 7, 7, 1)).reshape(-1)[k]) == pytest.approx(
            float(diag[k]), rel=1e-5)


def test_multigrid_solve_matches_dense_solve():
    body = sphere_body(subdivisions=1)
    grid = GridSpec.around(body.vertices, 11)
    vals = body.weights[:, :3]
    grads = surface_gradients(body.vertices, body.faces, vals)
    x, stats = solve_field(grid, body.vertices, vals, grads, 1e3, 5e-2, 1.0, max_iter=60,
                           tol=1e-6, coarsest=4)
    assert stats.levels == [11, 6]
    assert stats.residual[0] <= 1e-6
    op = GridOperator(grid, body.vertices, 1e3, 5e-2, 1.0)
    n = 11 ** 3
    eye = torch.eye(n).reshape(11, 11, 11, n)
    a = torch.cat([op.apply(c) for c in eye.split(512, dim=-1)], -1).reshape(n, n).double()
    b = op.rhs(torch.from_numpy(vals), torch.from_numpy(grads)).reshape(n, 3).double()
    ref = torch.linalg.solve(0.5 * (a + a.T), b).reshape(11, 11, 11, 3)
    assert np.abs(x - ref.numpy()).max() < 1e-3


def test_grid_box_follows_design():
    body = sphere_body()
    canon = body_in_canonical_pose(body)
    g = GridSpec.around(canon, 33)
    ext = canon.max(0) - canon.min(0)
    assert g.side == pytest.approx(1.1 * ext.max())
    centre = np.asarray(g.origin) + g.side / 2
    assert np.allclose(centre, (canon.max(0) + canon.min(0)) / 2, atol=1e-6)


def test_dense_matrix_matches_operator():
    grid = GridSpec((0.0, 0.0, 0.0), 1.0, 6)
    pts = np.random.default_rng(2).random((30, 3))
    op = GridOperator(grid, pts, 1e3, 5e-2, 1.0)
    dense = op.dense_matrix()
    x = torch.randn(6, 6, 6, 2, generator=torch.Generator().manual_seed(0))
    ref = op.apply(x).reshape(-1, 2).double()
    assert torch.allclose(dense @ x.reshape(-1, 2).double(), ref, rtol=1e-4, atol=1e-2)
    assert torch.allclose(dense, dense.T, atol=1e-6 * float(dense.abs().max()))
