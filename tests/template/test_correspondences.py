"""Stage one's correspondences: Broyden's search, the aggregation of candidates, Newton's
refinement and its implicit gradient (with the learned field of FITE-LS)."""

import numpy as np
import pytest
import torch

from fite_core.body.lbs import body_in_canonical_pose, canonical_to_posed_transforms
from fite_core.errors import FiteError
from fite_core.skinning.deformer import forward_skin
from fite_core.template.correspondences import (
    TRAIN_INIT_BONES,
    SearchConfig,
    aggregate_occupancy,
    implicit_correspondences,
    newton_correspondences,
    search_correspondences,
)
from tests.helpers import learned_toy_problem, random_pose


def test_broyden_recovers_canonical_points_and_flags_failures(open_body, gaussian_field):
    canon = torch.as_tensor(body_in_canonical_pose(open_body))
    g = torch.Generator().manual_seed(0)
    xc = canon[torch.randint(len(canon), (600,), generator=g)]
    xc = xc + 0.02 * torch.randn(600, 3, generator=g)
    tfs = canonical_to_posed_transforms(open_body, random_pose(3, 0.3))[0]
    transl = torch.tensor([0.2, -0.1, 0.3])
    xd = forward_skin(gaussian_field, xc, tfs, transl)
    c = search_correspondences(gaussian_field, xd, tfs, transl, TRAIN_INIT_BONES)
    assert c.xc.shape == (600, len(TRAIN_INIT_BONES), 3)
    assert c.valid.any(1).all()
    err = (c.xc - xc[:, None]).norm(dim=-1)
    one = c.valid.sum(1) == 1  # one root: the mapping is one-to-one there
    assert one.float().mean() > 0.5
    assert err[one][c.valid[one]].max() < 1e-5
    # elsewhere the true canonical point is almost always among the valid roots
    best = torch.where(c.valid, err, torch.full_like(err, 1.0)).min(1).values
    assert (best < 1e-5).float().mean() > 0.95
    # every valid candidate really solves LBS(x_c) = x_d
    flat = c.xc[c.valid]
    rep = xd[:, None].expand_as(c.xc)[c.valid]
    assert (forward_skin(gaussian_field, flat, tfs, transl) - rep).norm(dim=-1).max() < 2e-5
    # with one Broyden step most searches do not converge; the flags agree with residuals
    short = search_correspondences(gaussian_field, xd, tfs, transl, TRAIN_INIT_BONES,
                                   SearchConfig(max_steps=1, unique_tol=0.0))
    res = (forward_skin(gaussian_field, short.xc.reshape(-1, 3), tfs, transl)
           - xd[:, None].expand_as(short.xc).reshape(-1, 3)).norm(dim=-1).reshape(600, -1)
    assert (~short.valid).float().mean() > 0.5
    assert (res[~short.valid] >= 1e-5 * 0.999).all()
    assert (res[short.valid] < 1e-5 * 1.001).all()


def test_aggregation_masks_invalid_candidates():
    logits = torch.tensor([[5.0, -5.0, 9.0], [-3.0, 2.0, 0.0], [1.0, 1.0, 1.0]])
    valid = torch.tensor([[True, True, False], [True, True, True], [False, False, False]])
    mx = aggregate_occupancy(logits, valid, "max")
    sm = aggregate_occupancy(logits, valid, "softmax", 5.0)
    assert torch.allclose(mx, torch.tensor([torch.sigmoid(torch.tensor(5.0)).item(),
                                            torch.sigmoid(torch.tensor(2.0)).item(), 0.0]))
    assert sm[2] == 0.0 and (sm[:2] <= mx[:2] + 1e-6).all() and sm[0] > 0.5
    with pytest.raises(FiteError):
        aggregate_occupancy(logits, valid, "mean")


def test_newton_finds_the_root():
    field, tfs, xc_true, xd = learned_toy_problem()
    x, r = newton_correspondences(field, xd, tfs, xc_true + 0.02)
    assert float(r.max()) < 1e-10
    assert torch.allclose(x, xc_true, atol=1e-8)


def test_implicit_gradient_matches_finite_differences():
    field, tfs, xc_true, xd = learned_toy_problem()
    xs, _ = newton_correspondences(field, xd, tfs, xc_true + 0.01)
    coef = torch.as_tensor(np.random.default_rng(5).normal(size=xs.shape))
    xd_var = xd.clone().requires_grad_(True)
    xc = implicit_correspondences(field, xs, xd_var, tfs)
    assert torch.equal(xc.detach(), xs)  # the value is the root itself
    field.zero_grad()
    (coef * xc).sum().backward()

    def objective() -> float:
        x, r = newton_correspondences(field, xd, tfs, xs, tol=1e-14)
        assert float(r.max()) < 1e-12
        return float((coef * x).sum())

    eps = 1e-6
    checked = 0
    for name, p in field.named_parameters():
        flat = p.data.view(-1)
        grad = p.grad.view(-1)
        for i in np.random.default_rng(len(name)).choice(flat.numel(), 3, replace=False):
            old = float(flat[i])
            flat[i] = old + eps
            up = objective()
            flat[i] = old - eps
            down = objective()
            flat[i] = old
            fd = (up - down) / (2 * eps)
            assert float(grad[i]) == pytest.approx(fd, rel=1e-4, abs=1e-8), (name, i)
            checked += abs(fd) > 1e-6
    assert checked >= 3  # the check is not vacuous
    # d xc / d xd = J^{-1}: compare one row against re-solving with a moved target
    k, a = 2, 1
    xd2 = xd.clone()
    xd2[k, a] += eps
    x_up, _ = newton_correspondences(field, xd2, tfs, xs, tol=1e-14)
    xd2[k, a] -= 2 * eps
    x_dn, _ = newton_correspondences(field, xd2, tfs, xs, tol=1e-14)
    fd_row = (coef[k] * (x_up[k] - x_dn[k])).sum() / (2 * eps)
    assert float(xd_var.grad[k, a]) == pytest.approx(float(fd_row), rel=1e-5)
