"""FITE-LS's learned skinning field: weights and their gradient, pretraining, files."""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.errors import FiteError
from fite_core.skinning.learned import (
    LearnedSkinningConfig,
    LearnedSkinningField,
    learned_field_for_body,
    pretrain_on_body,
)
from tests.helpers import CHAIN_JOINTS, learned_toy_field


def test_field_weights_and_gradient():
    field = learned_toy_field()
    x = torch.as_tensor(np.random.default_rng(0).normal(0, 0.3, (5, 3)))
    w = field.query(x)
    assert w.shape == (5, 24)
    assert torch.allclose(w.sum(-1), torch.ones(5, dtype=w.dtype))
    w2, dw = field.query_with_grad(x)
    assert torch.allclose(w, w2) and dw.shape == (5, 24, 3)
    eps = 1e-6
    for a in range(3):
        e = torch.zeros(3, dtype=x.dtype)
        e[a] = eps
        fd = (field.query(x + e) - field.query(x - e)) / (2 * eps)
        assert torch.allclose(dw[..., a], fd, atol=1e-7)


def tube_body() -> BodyModel:
    mesh = trimesh.creation.capsule(height=1.2, radius=0.15, count=[8, 8])
    v = np.asarray(mesh.vertices) + np.array([0.0, 0.0, 0.0])
    v = v[:, [0, 2, 1]]  # capsule axis along y
    d = np.linalg.norm(v[:, None] - CHAIN_JOINTS[None], axis=2)
    w = np.exp(-(d - d.min(1, keepdims=True)) / 0.05)
    w /= w.sum(1, keepdims=True)
    return BodyModel(v, np.asarray(mesh.faces)[:, [0, 2, 1]], w, CHAIN_JOINTS,
                     np.array(SMPL_PARENTS), name="tube")


def test_pretrain_fits_body_weights_and_roundtrip(tmp_path):
    body = tube_body()
    cfg = LearnedSkinningConfig(width=32, depth=2, pretrain_steps=60, pretrain_points=512,
                                pretrain_lr=3e-3, pretrain_noise=0.0)
    field = learned_field_for_body(body, cfg)
    losses = pretrain_on_body(field, body)
    assert len(losses) == 60 and losses[-1] < 0.5 * losses[0]
    path = tmp_path / "ls.npz"
    field.save(path)
    back = LearnedSkinningField.load(path, body=body)
    x = torch.randn(7, 3) * 0.2
    assert torch.allclose(back.query(x), field.query(x).detach())
    assert back.field_id == field.field_id and back.body_id == body.fingerprint()
    other = dataclasses.replace(body, vertices=body.vertices * 1.01)
    with pytest.raises(FiteError, match="another body"):
        LearnedSkinningField.load(path, body=other)
    (tmp_path / "bad.npz").write_text("not a zip")
    with pytest.raises(FiteError, match="bad.npz"):
        LearnedSkinningField.load(tmp_path / "bad.npz")
