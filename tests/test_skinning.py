import json

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import Delaunay

from fite_core.bench.skinning import reference_grid_sample
from fite_core.body.lbs import body_in_canonical_pose
from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.cli import main as fite_main
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, save_npz_atomic
from fite_core.geometry.mesh import vertex_normals
from fite_core.skinning.diffused import (
    DiffusedFieldConfig,
    SkinningField,
    build_diffused_field,
    check_field,
    probe_lines,
)
from fite_core.skinning.nearest import NearestPointField
from fite_core.skinning.solver import GridOperator, GridSpec, solve_field, surface_gradients


def sphere_body(weights: np.ndarray | None = None, subdivisions: int = 2, seed: int = 0
                ) -> BodyModel:
    """A toy body: an icosphere of radius 0.4 around y = 0.9 with smooth random weights."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.4)
    v = np.asarray(m.vertices) + np.array([0.0, 0.9, 0.0])
    rng = np.random.default_rng(seed)
    if weights is None:
        centres = rng.normal(size=(24, 3))
        logits = 3.0 * (v - [0, 0.9, 0]) @ centres.T / 0.4
        w = np.exp(logits - logits.max(1, keepdims=True))
        weights = w / w.sum(1, keepdims=True)
    joints = np.array([0.0, 0.9, 0.0]) + rng.normal(size=(24, 3)) * 0.2
    return BodyModel(v, np.asarray(m.faces), np.broadcast_to(weights, (len(v), 24)), joints,
                     np.array(SMPL_PARENTS), name="sphere")


def small_config(res: int = 16, **kw) -> DiffusedFieldConfig:
    return DiffusedFieldConfig(resolution=res, coarsest=6, **kw)


@pytest.fixture(scope="module")
def sphere_field() -> tuple[BodyModel, SkinningField]:
    body = sphere_body()
    return body, build_diffused_field(body, small_config(20), progress=False)


# ---------------------------------------------------------------- Eq. (3)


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


# ---------------------------------------------------------------- operator and solver


def test_operator_symmetric_reference_and_linear_null_space():
    grid = GridSpec((0.0, 0.0, 0.0), 1.0, 7)
    pts = np.random.default_rng(0).random((40, 3))
    op = GridOperator(grid, pts, 1e3, 5e-2, 1.0)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(7, 7, 7, 2, generator=gen, dtype=torch.float64)
    y = torch.randn(7, 7, 7, 2, generator=gen, dtype=torch.float64)
    assert torch.allclose(op._reg(x), op._reg_reference(x), atol=1e-10)
    ax, ay = op.apply(x.float()), op.apply(y.float())
    assert abs(float((ax * y.float()).sum() - (x.float() * ay).sum())) < 1e-3 * float(
        ax.abs().sum())
    i = torch.arange(7, dtype=torch.float64)
    lin = (0.3 * i[:, None, None] - i[None, :, None] + 2 * i[None, None, :])[..., None] + 1.0
    assert float(op._reg(lin).abs().max()) < 1e-9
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


def test_constant_weights_are_reproduced_everywhere():
    c = np.random.default_rng(3).random(24) ** 3
    c /= c.sum()
    body = sphere_body(weights=c)
    field = build_diffused_field(body, small_config(16, tol=1e-7, max_iter=60), progress=False)
    assert np.abs(field.values.numpy() - c).max() < 1e-4
    far = torch.tensor([[5.0, -3.0, 2.0], [0.0, 0.9, 0.0], [0.1, 1.2, -0.3]])
    assert torch.allclose(field.query(far), torch.from_numpy(c).float()[None], atol=1e-4)


def test_field_fits_body_and_is_a_partition_of_unity(sphere_field):
    body, field = sphere_field
    canon = body_in_canonical_pose(body)
    w = field.query(torch.from_numpy(canon))
    l1 = float((w - torch.from_numpy(body.weights)).abs().sum(1).mean())
    assert l1 < 0.1
    assert float(field.values.min()) >= 0.0 and float(field.values.max()) <= 1.0
    assert float((field.values.sum(-1) - 1).abs().max()) < 1e-5
    assert field.meta["config"]["lambda_p"] == 1e3 and field.body_id == body.fingerprint()


# ---------------------------------------------------------------- queries


def test_query_shapes_reference_and_border_clamp(sphere_field):
    _, field = sphere_field
    gen = torch.Generator().manual_seed(0)
    lo = torch.tensor(field.grid.origin)
    pts = lo + torch.rand(500, 3, generator=gen) * field.grid.side
    w = field.query(pts)
    assert w.shape == (500, 24) and w.dtype == torch.float32
    assert torch.allclose(w, reference_grid_sample(field, pts), atol=1e-5)
    assert field.query(pts.reshape(5, 100, 3)).shape == (5, 100, 24)
    assert torch.allclose(field.query(pts.reshape(5, 100, 3)).reshape(500, 24), w)
    outside = pts + torch.tensor([10.0, 0.0, -10.0])
    clamped = pts.clone()
    clamped[:, 0] = lo[0] + field.grid.side
    clamped[:, 2] = lo[2]
    assert torch.allclose(field.query(outside), field.query(clamped), atol=1e-6)
    with pytest.raises(FiteError, match="wrong shape"):
        field.query(torch.zeros(4, 2))


def test_query_with_grad_matches_finite_differences_and_autograd(sphere_field):
    _, field = sphere_field
    gen = torch.Generator().manual_seed(1)
    # inside cells, away from the faces where the trilinear interpolant has kinks
    r, h = field.resolution, field.grid.spacing
    cells = torch.randint(r // 4, 3 * r // 4, (64, 3), generator=gen).float()
    pts = torch.tensor(field.grid.origin) + h * (cells + 0.2 + 0.6 * torch.rand(
        64, 3, generator=gen))
    w, jac = field.query_with_grad(pts)
    assert w.shape == (64, 24) and jac.shape == (64, 24, 3)
    assert torch.allclose(w, field.query(pts), atol=1e-6)
    eps = field.grid.spacing * 1e-2
    for a in range(3):
        d = torch.zeros(3)
        d[a] = eps
        fd = (field.query(pts + d).double() - field.query(pts - d).double()) / (2 * eps)
        assert torch.allclose(jac[..., a].double(), fd, atol=2e-2 * float(fd.abs().max()) + 1e-3)
    p = pts.clone().requires_grad_(True)
    field.query(p)[:, 5].sum().backward()
    assert torch.allclose(p.grad, jac[:, 5], atol=1e-4)
    _, jac_out = field.query_with_grad(pts + torch.tensor([9.0, 0.0, 0.0]))
    assert float(jac_out[..., 0].abs().max()) == 0.0


# ---------------------------------------------------------------- files


@pytest.mark.parametrize("storage", ["float32", "float16"])
def test_save_load_round_trip(sphere_field, tmp_path, storage):
    body, field = sphere_field
    path = tmp_path / f"field_{storage}.npz"
    field.save(path, storage=storage)
    assert path.with_suffix(".toml").exists()
    back = SkinningField.load(path, body=body)
    assert back.field_id == field.field_id and back.body_id == field.body_id
    assert back.resolution == field.resolution and back.grid == field.grid
    tol = 0.0 if storage == "float32" else 2e-3
    assert float((back.values - field.values).abs().max()) <= tol
    assert float((back.values.sum(-1) - 1).abs().max()) < 1e-5
    assert back.meta["body_spec"] == "sphere"
    assert back.config() == field.config()
    if storage == "float16":
        assert load_npz(path)["values"].dtype == np.float16


def test_load_refuses_other_body_and_bad_metadata(sphere_field, tmp_path):
    body, field = sphere_field
    path = tmp_path / "field.npz"
    field.save(path)
    other = sphere_body(seed=5)
    with pytest.raises(FiteError, match="another body") as exc:
        SkinningField.load(path, body=other)
    assert "body_id" in str(exc.value) and str(path) in str(exc.value)
    with pytest.raises(FiteError, match="another body"):
        check_field(field, other)
    data = load_npz(path)
    cases = {
        "format": dict(data, format=np.array("something-else")),
        "values": dict(data, values=data["values"][:-1]),
        "side": dict(data, side=np.array(-1.0)),
    }
    nobody = dict(data)
    del nobody["body_id"]
    cases["body_id"] = nobody
    nan = data["values"].copy()
    nan[0, 0, 0, 0] = np.nan
    cases["non-finite"] = dict(data, values=nan)
    for name, arrays in cases.items():
        bad = tmp_path / f"bad_{name}.npz"
        save_npz_atomic(bad, **arrays)
        with pytest.raises(FiteError) as exc:
            SkinningField.load(bad)
        assert str(bad) in str(exc.value), name
    with pytest.raises(FiteError, match="not found"):
        SkinningField.load(tmp_path / "missing.npz")


# ---------------------------------------------------------------- FITE-NS and checks


def test_nearest_point_field():
    body = sphere_body()
    nn = NearestPointField(body)
    canon = torch.from_numpy(body_in_canonical_pose(body))
    assert torch.equal(nn.query(canon), torch.from_numpy(body.weights))
    assert nn.query(canon[None].expand(2, -1, -1)).shape == (2, body.num_vertices, 24)
    p = (canon[:10] * 1.3).requires_grad_(True)
    nn.query(p).sum().backward()
    assert p.grad is not None and float(p.grad.abs().max()) == 0.0
    w, j = nn.query_with_grad(canon[:7])
    assert w.shape == (7, 24) and j.shape == (7, 24, 3)
    assert nn.body_id == body.fingerprint()


def test_probe_lines_and_check(sphere_field):
    body, field = sphere_field
    lines = probe_lines(body)
    assert len(lines) == 14
    for line in lines:
        steps = np.linalg.norm(np.diff(line, axis=0), axis=1)
        assert steps.max() <= 1.0001e-3
    out = check_field(field, body, band=(0.0, 1.0))
    for key in ("surface_l1", "max_jump", "max_jump_nearest", "value_min", "value_max",
                "sum_err", "resolution"):
        assert key in out
    assert out["probe_samples"] > 0
    assert out["sum_err"] < 1e-5 and 0.0 <= out["value_min"] <= out["value_max"] <= 1.0
    assert out["max_jump"] < out["max_jump_nearest"]


def test_cli_build_and_check(tmp_path, capsys):
    body = sphere_body(subdivisions=1)
    body_path = tmp_path / "toy_body.npz"
    body.save_npz(body_path)
    out = tmp_path / "f.npz"
    rc = fite_main(["skinning", "build", "--body", str(body_path), "--res", "12", "--out",
                    str(out), "--quiet", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["resolution"] == 12
    assert fite_main(["skinning", "check", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["resolution"] == 12 and result["sum_err"] < 1e-5
    other = tmp_path / "other.npz"
    sphere_body(subdivisions=1, seed=9).save_npz(other)
    assert fite_main(["skinning", "check", str(out), "--body", str(other), "--json"]) == 2
    assert "another body" in capsys.readouterr().err


def test_config_validation():
    with pytest.raises(FiteError, match="resolution"):
        DiffusedFieldConfig(resolution=2).validate()
    with pytest.raises(FiteError, match="storage"):
        DiffusedFieldConfig(storage="int8").validate()
    assert DiffusedFieldConfig(resolution=128).chunk() in (8, 12)
    assert DiffusedFieldConfig(resolution=32).chunk() == 24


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
