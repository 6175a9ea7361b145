"""The forward skinning deformer and its Jacobian."""

import numpy as np
import torch

from fite_core.skinning.deformer import deform_jacobian, forward_skin
from tests.helpers import chain_transforms, learned_toy_field


def test_deformer_jacobian_matches_finite_differences():
    field, tfs = learned_toy_field(), chain_transforms()
    x = torch.as_tensor(np.random.default_rng(0).normal(0, 0.3, (5, 3)))
    j = deform_jacobian(field, x, tfs)
    assert j.shape == (5, 3, 3)
    eps = 1e-6
    for a in range(3):
        e = torch.zeros(3, dtype=x.dtype)
        e[a] = eps
        fd = (forward_skin(field, x + e, tfs) - forward_skin(field, x - e, tfs)) / (2 * eps)
        assert torch.allclose(j[..., a], fd, atol=1e-7)
