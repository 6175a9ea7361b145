"""The diffused skinning field: building it, queries and their gradients, files, checks."""

import dataclasses

import numpy as np
import pytest
import torch

from fite_core.bench.skinning import reference_grid_sample
from fite_core.body.lbs import body_in_canonical_pose
from fite_core.body.model import BodyModel
from fite_core.body.shape import ShapeSpace
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, save_npz_atomic
from fite_core.skinning.diffused import (
    DiffusedFieldConfig,
    SkinningField,
    build_diffused_field,
    check_field,
    probe_lines,
)
from tests.helpers import sphere_body


def small_config(res: int = 16, **kw) -> DiffusedFieldConfig:
    return DiffusedFieldConfig(resolution=res, coarsest=6, **kw)


@pytest.fixture(scope="module")
def sphere_field() -> tuple[BodyModel, SkinningField]:
    body = sphere_body()
    return body, build_diffused_field(body, small_config(20), progress=False)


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
    # another shape of the same body is another body; the message names both shapes
    v = body.num_vertices
    space = ShapeSpace.smpl(np.full((v, 3, 2), 0.01, np.float32),
                            np.full((24, v), 1.0 / v, np.float32))
    shaped = dataclasses.replace(body, shape_space=space).shaped([1.0, 0.0])
    with pytest.raises(FiteError, match=r"another shape.*beta0': 1\.0.*found.*shape \{\}"):
        SkinningField.load(path, body=shaped)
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


def test_config_validation():
    with pytest.raises(FiteError, match="resolution"):
        DiffusedFieldConfig(resolution=2).validate()
    with pytest.raises(FiteError, match="storage"):
        DiffusedFieldConfig(storage="int8").validate()
    assert DiffusedFieldConfig(resolution=128).chunk() in (8, 12)
    assert DiffusedFieldConfig(resolution=32).chunk() == 24
