"""Canonical correspondences of posed points under a fixed skinning field (paper 3.1, A.1;
docs/design.md §8).

A posed (world-space) point ``x_d`` is explained by the canonical points ``x_c`` with
``LBS(x_c; w(x_c)) = x_d`` (:func:`fite_core.skinning.deformer.forward_skin`). Those roots are
found by Broyden's method from several initial bones and kept when they converge; the
occupancy network's values at all valid candidates are aggregated (a soft max in training,
the max at test). With a learned field (FITE-LS) the roots get implicit-function-theorem
gradients (:class:`ImplicitCorrespondence`).

Because a fixed field makes a correspondence depend only on the field and the pose, never on
the network, training searches each sample once and caches it
(:mod:`fite_core.template.samples`).

Shapes: ``N`` points, ``K`` candidates (initial bones) per point, 24 joints.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import torch

from fite_core.body.model import NUM_JOINTS
from fite_core.errors import FiteError
from fite_core.skinning.deformer import WeightField, deform_jacobian, forward_skin
from fite_core.skinning.learned import LearnedSkinningField
from fite_core.template.network import OccupancyNetwork

TRAIN_INIT_BONES: tuple[int, ...] = (0, 1, 2, 4, 5, 16, 17, 18, 19)
"""Initial bones of the correspondence search in training (pelvis, hips, knees, shoulders,
elbows), as the reference implementation."""

ALL_BONES: tuple[int, ...] = tuple(range(NUM_JOINTS))



@dataclasses.dataclass
class SearchConfig:
    """Broyden root finding of ``LBS(x_c; w(x_c)) = x_d`` (SNARF's settings).

    A candidate is valid when its residual ``|LBS(x_c) - x_d|`` (metres) fell below
    ``cvg_thresh``; a search stops early when the residual exceeds ``dvg_thresh``. Candidates
    within ``unique_tol`` metres of an earlier valid candidate of the same point are the same
    root and are marked invalid (0 keeps them all), so each root is evaluated once. A search
    goes on until its residual is below ``polish * cvg_thresh`` (or ``max_steps``).
    """

    max_steps: int = 50
    cvg_thresh: float = 1e-5
    dvg_thresh: float = 1.0
    chunk: int = 100_000
    unique_tol: float = 1e-4
    polish: float = 0.1



@dataclasses.dataclass
class Correspondences:
    """Output of :func:`search_correspondences`.

    ``xc [N, K, 3]`` canonical candidates, ``valid [N, K]`` bool, ``residual [N, K]`` metres,
    ``steps`` Broyden iterations run (the longest chunk).
    """

    xc: torch.Tensor
    valid: torch.Tensor
    residual: torch.Tensor
    steps: int = 0



def _broyden(field: WeightField, y: torch.Tensor, x0: torch.Tensor, tfs: torch.Tensor,
             cfg: SearchConfig) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Solve ``LBS(x) = y`` for each row; ``y, x0 [M, 3]``. Returns ``(x, residual, steps)``."""
    def g(x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return forward_skin(field, x, tfs) - target

    x = x0.clone()
    gx = g(x, y)
    jac = deform_jacobian(field, x, tfs)
    det_ok = torch.linalg.det(jac).abs() > 1e-8
    eye = torch.eye(3, dtype=x.dtype, device=x.device).expand_as(jac)
    j_inv = torch.linalg.inv(torch.where(det_ok[:, None, None], jac, eye))
    res = gx.norm(dim=-1)
    best_x, best_r = x.clone(), res.clone()
    stop = cfg.cvg_thresh * cfg.polish  # iterate a little past the validity threshold
    active = torch.nonzero((res >= stop) & (res < cfg.dvg_thresh))[:, 0]
    steps = 0
    for _ in range(cfg.max_steps):
        if active.numel() == 0:
            break
        steps += 1
        xa, ga, ja = x[active], gx[active], j_inv[active]
        dx = -(ja @ ga[..., None])[..., 0]
        xn = xa + dx
        gn = g(xn, y[active])
        dg = gn - ga
        jdg = (ja @ dg[..., None])[..., 0]
        denom = (dx * jdg).sum(-1, keepdim=True)
        denom = torch.where(denom.abs() < 1e-20, torch.full_like(denom, 1e-20), denom)
        u = (dx - jdg) / denom
        ja = ja + u[:, :, None] * (dx[:, None, :] @ ja)
        x[active], gx[active], j_inv[active] = xn, gn, ja
        rn = gn.norm(dim=-1)
        rn = torch.where(torch.isfinite(rn), rn, torch.full_like(rn, float("inf")))
        better = rn < best_r[active]
        idx = active[better]
        best_x[idx], best_r[idx] = xn[better], rn[better]
        keep = (rn >= stop) & (rn < cfg.dvg_thresh)
        active = active[keep]
    return best_x, best_r, steps



def search_correspondences(
    field: WeightField,
    xd: torch.Tensor,
    tfs: torch.Tensor,
    transl: torch.Tensor | None = None,
    init_bones: Sequence[int] = TRAIN_INIT_BONES,
    config: SearchConfig | None = None,
) -> Correspondences:
    """Canonical correspondences of posed points, one candidate per initial bone.

    Args:
        field: the fixed skinning field (canonical space).
        xd: posed world-space points ``[N, 3]``.
        tfs: relative transforms canonical -> posed ``[24, 4, 4]`` (of one frame).
        transl: the frame's root translation ``[3]`` (or None).
        init_bones: bones whose inverse rigid transform gives the initial states.
        config: Broyden settings.

    Returns: :class:`Correspondences` with ``xc [N, K, 3]``, ``valid [N, K]``.
    """
    cfg = config or SearchConfig()
    bones = list(init_bones)
    k = len(bones)
    dev = xd.device
    tfs = tfs.to(device=dev, dtype=torch.float32)
    y = xd.to(torch.float32)
    if transl is not None:
        y = y - transl.to(device=dev, dtype=torch.float32)
    inv = torch.linalg.inv(tfs[bones])  # [K,4,4]
    n = y.shape[0]
    xc = torch.empty(n, k, 3, device=dev)
    resid = torch.empty(n, k, device=dev)
    steps = 0
    rows = max(1, cfg.chunk // k)
    with torch.no_grad():
        for s in range(0, n, rows):
            yc = y[s:s + rows]
            x0 = torch.einsum("kab,nb->nka", inv[:, :3, :3], yc) + inv[None, :, :3, 3]
            yr = yc[:, None].expand(-1, k, -1).reshape(-1, 3)
            bx, br, st = _broyden(field, yr, x0.reshape(-1, 3), tfs, cfg)
            xc[s:s + rows] = bx.reshape(-1, k, 3)
            resid[s:s + rows] = br.reshape(-1, k)
            steps = max(steps, st)
    valid = torch.isfinite(resid) & (resid < cfg.cvg_thresh) & torch.isfinite(xc).all(-1)
    if cfg.unique_tol > 0 and k > 1:
        valid = _drop_duplicates(xc, valid, cfg.unique_tol)
    return Correspondences(xc=xc, valid=valid, residual=resid, steps=steps)



def _drop_duplicates(xc: torch.Tensor, valid: torch.Tensor, tol: float) -> torch.Tensor:
    """Invalidate candidates that repeat an earlier valid candidate of the same point (several
    initial bones usually converge to the same root): ``xc [N,K,3]``, ``valid [N,K]``."""
    d = torch.cdist(xc, xc)  # [N,K,K]
    k = xc.shape[1]
    earlier = torch.ones(k, k, dtype=torch.bool, device=xc.device).tril(-1)
    dup = ((d < tol) & earlier & valid[:, None, :]).any(-1)
    return valid & ~dup



# ----------------------------------------------------------------------------- aggregation


def aggregate_occupancy(logits: torch.Tensor, valid: torch.Tensor, mode: str = "softmax",
                        soft_blend: float = 5.0) -> torch.Tensor:
    """Occupancy of posed points from their candidates.

    Args:
        logits: ``[N, K]`` network logits at the candidates (any value where invalid).
        valid: ``[N, K]`` bool.
        mode: ``"softmax"`` (training: probabilities weighted by softmax(soft_blend * p) over
            the valid candidates) or ``"max"`` (test).

    Returns: occupancy probabilities ``[N]`` (0 where no candidate is valid).
    """
    p = torch.sigmoid(logits).masked_fill(~valid, 0.0)
    if mode == "max":
        return p.max(-1).values
    if mode != "softmax":
        raise FiteError("unknown aggregation", field="mode", expected="softmax or max",
                        found=repr(mode))
    s = (soft_blend * p).masked_fill(~valid, float("-inf"))
    any_valid = valid.any(-1, keepdim=True)
    s = torch.where(any_valid, s, torch.zeros_like(s))
    w = torch.softmax(s, -1)
    return (w * p).sum(-1)



def candidate_logits(net: OccupancyNetwork, xc: torch.Tensor, valid: torch.Tensor,
                     cond_emb: torch.Tensor) -> torch.Tensor:
    """Evaluate the network only at valid candidates.

    ``xc [N, K, 3]``, ``valid [N, K]``, ``cond_emb [N, cond_dim]`` (per point) or
    ``[cond_dim]`` -> logits ``[N, K]`` (-inf-free: invalid entries are 0 and must be masked).
    """
    n, k = valid.shape
    out = torch.zeros(n, k, device=xc.device, dtype=torch.float32)
    if not bool(valid.any()):
        return out
    x = xc[valid]
    if cond_emb.ndim == 1:
        emb = cond_emb.expand(x.shape[0], -1)
    else:
        emb = cond_emb[:, None].expand(-1, k, -1)[valid]
    vals = net(x, cond_emb=emb)
    return out.masked_scatter(valid, vals)



class ImplicitCorrespondence(torch.autograd.Function):
    """Canonical correspondences with implicit-function-theorem gradients.

    ``apply(xc_star [M,3], xd [M,3], j_inv [M,3,3], residual_fn, *params) -> xc [M,3]``:
    the value is ``xc_star`` (the root found without gradients); ``residual_fn(xc_star)``
    must return ``LBS_theta(xc_star)`` ``[M,3]`` built from ``params`` (the field's
    parameters). Backward, for an incoming gradient ``g [M,3]``: ``u = J^{-T} g``;
    ``d/d xd = u``, ``d/d params = -u^T d LBS/d params`` (one vector-Jacobian product).
    """

    @staticmethod
    def forward(ctx: Any, xc_star: torch.Tensor, xd: torch.Tensor, j_inv: torch.Tensor,
                residual_fn: Callable[[torch.Tensor], torch.Tensor], *params: torch.Tensor
                ) -> torch.Tensor:
        ctx.save_for_backward(xc_star, j_inv, *params)
        ctx.residual_fn = residual_fn
        return xc_star.clone()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        xc_star, j_inv, *params = ctx.saved_tensors
        u = torch.einsum("mba,mb->ma", j_inv, grad)  # J^{-T} g
        grads: tuple[Any, ...] = (None,) * len(params)
        need = [p for p, n in zip(params, ctx.needs_input_grad[4:], strict=True) if n]
        if need:
            with torch.enable_grad():
                lbs = ctx.residual_fn(xc_star.detach())
                got = torch.autograd.grad(lbs, need, -u, allow_unused=True)
            it = iter(got)
            grads = tuple(next(it) if n else None for n in ctx.needs_input_grad[4:])
        return (None, u if ctx.needs_input_grad[1] else None, None, None, *grads)



def implicit_correspondences(field: LearnedSkinningField, xc_star: torch.Tensor,
                             xd: torch.Tensor, tfs: torch.Tensor,
                             transl: torch.Tensor | None = None) -> torch.Tensor:
    """Attach implicit gradients to roots of ``LBS(x_c; w_theta(x_c)) + transl = x_d``.

    Args:
        field: the learned skinning field (its parameters get the gradient).
        xc_star: converged canonical roots ``[M, 3]`` (found without gradients; only valid
            roots: an unconverged row would give a meaningless Jacobian).
        xd: the posed points ``[M, 3]`` they explain (may require grad).
        tfs: canonical -> posed transforms ``[24, 4, 4]`` of the frame.
        transl: the frame's translation ``[3]``.

    Returns: ``xc [M, 3]`` equal to ``xc_star`` with ``d xc/d theta = -J^{-1} dLBS/d theta``
    and ``d xc / d xd = J^{-1}``.
    """
    xs = xc_star.detach()
    j_inv = torch.linalg.inv(deform_jacobian(field, xs, tfs)).to(xs.dtype)
    params = [p for p in field.parameters()]

    def lbs(x: torch.Tensor) -> torch.Tensor:
        return forward_skin(field, x, tfs, transl)

    return ImplicitCorrespondence.apply(xs, xd, j_inv, lbs, *params)



def newton_correspondences(field: Any, xd: torch.Tensor, tfs: torch.Tensor, x0: torch.Tensor,
                           transl: torch.Tensor | None = None, steps: int = 30,
                           tol: float = 1e-10) -> tuple[torch.Tensor, torch.Tensor]:
    """Newton's method with the exact Jacobian for ``LBS(x) + transl = xd`` from ``x0``
    (``[M, 3]`` each; in the field's dtype, e.g. float64 for gradient checks).

    Returns ``(x [M, 3], residual [M])``. Stage one's training uses the Broyden search of
    :func:`search_correspondences`; this one is for checks and small problems.
    """
    x = x0.detach().clone()
    with torch.no_grad():
        for _ in range(steps):
            r = forward_skin(field, x, tfs, transl) - xd
            if float(r.norm(dim=-1).max()) < tol:
                break
            j = deform_jacobian(field, x, tfs)
            x = x - torch.linalg.solve(j, r[..., None])[..., 0]
        r = forward_skin(field, x, tfs, transl) - xd
    return x, r.norm(dim=-1)
