"""Numerics of the diffused skinning field (paper A.2): surface gradients and the grid solve.

Discretisation of Eq. (4) on a regular vertex-centred grid of ``R^3`` nodes with spacing
``h`` (unknowns: the weight values at the nodes, one column per channel, stored channels-last
``[R, R, R, C]``; ``w(x)`` is their trilinear interpolant):

* value term   ``lambda_p * sum_k |w(v_k) - w_k|^2``            (sum over body vertices),
* gradient term ``lambda_g * sum_k |grad w(v_k) - g_k|^2``       (exact derivative of the
  trilinear interpolant at the vertex; ``g_k`` the along-surface gradient of Eq. (3)),
* regulariser  ``lambda_reg * int |Hess w|_F^2 dV``              (the full Hessian, so that
  the regulariser's null space is the linear functions, as the paper says), discretised as
  ``h^3 * sum (second difference / h^2)^2 = (1/h) * sum (second difference)^2`` over every
  node where the stencil fits (``d_xx, d_yy, d_zz`` on 3 nodes, the mixed ``d_xy, d_xz,
  d_yz`` on a cell's 4 nodes, counted twice as in ``|H|_F^2``). Natural boundary conditions.

The first two terms are sums over vertices, as the paper's discrete setting states, so
``lambda_p`` and ``lambda_g`` keep the paper's meaning; the third is a volume integral in
metres, so its value does not depend on the resolution. With a body of ~13k vertices the
value term outweighs the regulariser above a length scale of about 5 mm.

The normal equations ``A X = B`` are SPD (the value term pins the linear null space) and the
matrix is shared by every channel. They are solved by CG preconditioned with a geometric
multigrid V-cycle (the same energy rediscretised on grids of about R/2, R/4, ... down to
about 16^3, Chebyshev smoothing, dense Cholesky on the coarsest grid), by nested iteration
(each level's solution, resampled, starts the next finer level). Everything is matrix-free
torch (the Hessian operator as two depthwise 3x3x3 Laplacian convolutions plus a boundary
correction, gather/scatter for the vertex terms), all channels of a chunk at once.
Measured on the open body at 64^3: about 8 finest-level iterations to a relative residual of
1e-4 (Jacobi-preconditioned CG is still far off after 300).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from fite_core.errors import FiteError
from fite_core.geometry.mesh import mesh_edges, vertex_normals


def surface_gradients(
    vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, mode: str = "ls"
) -> np.ndarray:
    """Along-surface gradients of per-vertex values (paper Eq. (2)-(3)).

    Args:
        vertices: ``[V, 3]``.
        faces: ``[F, 3]``.
        values: ``[V, C]`` (e.g. the 24 weight channels).
        mode: ``"mean"`` is Eq. (3) literally, the plain mean over edge neighbours of
            ``(w_j - w_k) / |e|^2 * e``; it returns ``M a`` for a linear function ``a . x``
            with ``M`` the mean of the unit edge directions' outer products (about half the
            tangent identity on a regular mesh). ``"ls"`` (default) is the weighted form the
            paper mentions: the same sum with ``M`` undone in the tangent plane, i.e. the
            least-squares tangent gradient, exact for linear functions on flat patches.

    Returns: ``[V, C, 3]`` float32, tangent to the surface in ``"ls"`` mode.
    """
    if mode not in ("ls", "mean"):
        raise FiteError("unknown gradient mode", field="gradient_mode",
                        expected="'ls' or 'mean'", found=repr(mode))
    v = np.asarray(vertices, dtype=np.float64)
    w = np.asarray(values, dtype=np.float64)
    if w.ndim != 2 or w.shape[0] != v.shape[0]:
        raise FiteError("wrong shape", field="values", expected=f"[{v.shape[0]},C]",
                        found=str(list(w.shape)))
    e = mesh_edges(faces)
    e = np.concatenate([e, e[:, ::-1]], 0)  # both directions: k -> j
    k, j = e[:, 0], e[:, 1]
    d = v[j] - v[k]
    len2 = (d * d).sum(1)
    ok = len2 > 1e-18
    k, j, d, len2 = k[ok], j[ok], d[ok], len2[ok]
    nv = v.shape[0]
    count = np.bincount(k, minlength=nv).astype(np.float64)
    inv = 1.0 / np.maximum(count, 1.0)
    # Eq. (2) per directed edge, summed per vertex: [V, C, 3]
    dw = (w[j] - w[k]) / len2[:, None]  # [E, C]
    grad = np.zeros((nv, w.shape[1], 3))
    for a in range(3):
        grad[:, :, a] = np.stack(
            [np.bincount(k, weights=dw[:, c] * d[:, a], minlength=nv) for c in range(w.shape[1])],
            1)
    grad *= inv[:, None, None]
    if mode == "mean":
        return grad.astype(np.float32)
    # M_k = mean of unit-direction outer products; undo it in the tangent plane
    u = d / np.sqrt(len2)[:, None]
    m = np.zeros((nv, 3, 3))
    for a in range(3):
        for b in range(3):
            m[:, a, b] = np.bincount(k, weights=u[:, a] * u[:, b], minlength=nv)
    m *= inv[:, None, None]
    n = vertex_normals(v, faces)
    # tangent basis t1, t2 per vertex
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, helper)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-20)
    t2 = np.cross(n, t1)
    basis = np.stack([t1, t2], 2)  # [V, 3, 2]
    m2 = np.einsum("vai,vab,vbj->vij", basis, m, basis)
    m2inv = np.linalg.pinv(m2, rcond=1e-6)
    # g = B M2^-1 B^T grad
    proj = np.einsum("vai,vij,vbj->vab", basis, m2inv, basis)  # [V, 3, 3]
    out = np.einsum("vab,vcb->vca", proj, grad)
    flat = np.linalg.norm(n, axis=1) == 0  # isolated vertices: no neighbours, no gradient
    out[flat] = 0.0
    return out.astype(np.float32)



# ---------------------------------------------------------------- grid and stencils


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A cubic vertex-centred grid: node ``(i, j, k)`` sits at ``origin + h * (i, j, k)``.

    Attributes:
        origin: the minimum corner ``(x, y, z)`` in metres.
        side: the cube's edge length in metres.
        resolution: nodes per axis ``R`` (``R^3`` nodes, spacing ``h = side / (R - 1)``).
    """

    origin: tuple[float, float, float]
    side: float
    resolution: int

    @property
    def spacing(self) -> float:
        return self.side / (self.resolution - 1)

    @staticmethod
    def around(points: np.ndarray, resolution: int, scale: float = 1.1) -> GridSpec:
        """The cube centred on the bounding box of ``points [N, 3]``, side ``scale`` x its
        largest extent (docs/design.md §7)."""
        if resolution < 4:
            raise FiteError("grid resolution too small", field="resolution",
                            expected=">= 4", found=str(resolution))
        p = np.asarray(points, dtype=np.float64)
        lo, hi = p.min(0), p.max(0)
        side = float(scale * (hi - lo).max())
        if not side > 0:
            raise FiteError("points have no extent", field="vertices")
        centre = (lo + hi) / 2
        origin = tuple(float(c - side / 2) for c in centre)
        return GridSpec(origin, side, int(resolution))  # type: ignore[arg-type]

    def with_resolution(self, resolution: int) -> GridSpec:
        return GridSpec(self.origin, self.side, int(resolution))



def trilinear_stencil(
    grid: GridSpec, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trilinear interpolation stencils of points ``[N, 3]`` (clamped into the grid).

    Returns ``(index [N, 8] int64 flat node ids, weight [N, 8], dweight [N, 8, 3])``; the
    interpolant is ``sum_c weight_c X[index_c]`` and its spatial gradient
    ``sum_c dweight_c X[index_c]`` (already divided by ``h``).
    """
    r, h = grid.resolution, grid.spacing
    u = (np.asarray(points, dtype=np.float64) - np.asarray(grid.origin)) / h
    u = np.clip(u, 0.0, r - 1.0)
    i0 = np.minimum(np.floor(u), r - 2).astype(np.int64)
    f = u - i0
    idx = np.empty((len(u), 8), np.int64)
    wt = np.empty((len(u), 8))
    dwt = np.empty((len(u), 8, 3))
    for c in range(8):
        o = ((c >> 2) & 1, (c >> 1) & 1, c & 1)
        ii = i0 + np.array(o)
        idx[:, c] = (ii[:, 0] * r + ii[:, 1]) * r + ii[:, 2]
        lin = [f[:, a] if o[a] else 1.0 - f[:, a] for a in range(3)]
        sgn = [1.0 if o[a] else -1.0 for a in range(3)]
        wt[:, c] = lin[0] * lin[1] * lin[2]
        dwt[:, c, 0] = sgn[0] * lin[1] * lin[2] / h
        dwt[:, c, 1] = lin[0] * sgn[1] * lin[2] / h
        dwt[:, c, 2] = lin[0] * lin[1] * sgn[2] / h
    return idx, wt, dwt



# ---------------------------------------------------------------- the operator








def _cl_view(x: torch.Tensor) -> torch.Tensor:
    """``[R0, R1, R2, C]`` contiguous -> the same memory as a ``channels_last_3d``
    ``[1, C, R0, R1, R2]`` tensor (strides set explicitly so torch recognises the format)."""
    r0, r1, r2, c = x.shape
    x = x.contiguous()
    return x.as_strided((1, c, r0, r1, r2), (r0 * r1 * r2 * c, 1, r1 * r2 * c, r2 * c, c))



def _channels_last_conv(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Depthwise 3x3x3 convolution of ``x [R, R, R, C]`` with replicated borders."""
    xp = F.pad(_cl_view(x), (1, 1, 1, 1, 1, 1), mode="replicate")
    out = F.conv3d(xp.contiguous(memory_format=torch.channels_last_3d), kernel,
                   groups=x.shape[-1])
    out = out.contiguous(memory_format=torch.channels_last_3d)
    return out[0].permute(1, 2, 3, 0)



class GridOperator:
    """The normal-equation operator ``A`` of the discretised Eq. (4) on one grid.

    ``apply(X)`` for ``X [R, R, R, C]`` returns ``A X``; ``rhs(values, grads)`` builds ``B``;
    ``diagonal()`` returns ``diag(A)`` ``[R, R, R, 1]`` for Jacobi preconditioning.
    """

    def __init__(self, grid: GridSpec, points: np.ndarray, lambda_p: float, lambda_g: float,
                 lambda_reg: float, device: str | torch.device = "cpu") -> None:
        self.grid = grid
        self.device = torch.device(device)
        self.r = grid.resolution
        self.reg_scale = float(lambda_reg) / grid.spacing
        idx, wt, dwt = trilinear_stencil(grid, points)
        self.idx = torch.from_numpy(idx).to(self.device)  # [V, 8]
        # rows of the vertex terms: sqrt(lambda_p) P, sqrt(lambda_g) G_x, G_y, G_z -> [4, V, 8]
        coef = np.concatenate([math.sqrt(lambda_p) * wt[None],
                               math.sqrt(lambda_g) * np.moveaxis(dwt, 2, 0)], 0)
        self.coef = torch.from_numpy(coef.astype(np.float32)).to(self.device)
        self.sqrt_lp = math.sqrt(lambda_p)
        self.sqrt_lg = math.sqrt(lambda_g)

    # -- vertex terms
    def _rows(self, x_flat: torch.Tensor) -> torch.Tensor:
        """``M X`` for flat ``X [R^3, C]`` -> ``[4, V, C]``."""
        g = x_flat[self.idx]  # [V, 8, C]
        return torch.einsum("kvs,vsc->kvc", self.coef, g)

    def _rows_t(self, y: torch.Tensor, c: int) -> torch.Tensor:
        """``M^T y`` for ``y [4, V, C]`` -> flat ``[R^3, C]``."""
        contrib = torch.einsum("kvs,kvc->vsc", self.coef, y)
        out = torch.zeros(self.r ** 3, c, dtype=y.dtype, device=y.device)
        out.index_add_(0, self.idx.reshape(-1), contrib.reshape(-1, c))
        return out

    def rhs(self, values: torch.Tensor, grads: torch.Tensor) -> torch.Tensor:
        """``B = M^T [sqrt(lp) w; sqrt(lg) g]`` for ``values [V, C]``, ``grads [V, C, 3]`` ->
        ``[R, R, R, C]``."""
        y = torch.cat([self.sqrt_lp * values[None], self.sqrt_lg * grads.permute(2, 0, 1)], 0)
        c = values.shape[1]
        return self._rows_t(y.float(), c).reshape(self.r, self.r, self.r, c)

    # -- regulariser
    @staticmethod
    def _neumann_laplacian(x: torch.Tensor) -> torch.Tensor:
        """``sum_a D_a^T D_a x`` (first differences ``D_a``): the 7-point Laplacian with
        Neumann ends (positive semidefinite), i.e. ``6 x - sum of the 6 neighbours`` with
        replicated ghost nodes. ``x [R, R, R, C]`` channels-last is the memory layout of a
        ``channels_last_3d`` ``[1, C, R, R, R]`` tensor, so this is one depthwise conv3d."""
        c = x.shape[-1]
        k = torch.zeros(c, 1, 3, 3, 3, dtype=x.dtype, device=x.device)
        k[:, 0, 1, 1, 1] = 6.0
        for d in ((0, 1, 1), (2, 1, 1), (1, 0, 1), (1, 2, 1), (1, 1, 0), (1, 1, 2)):
            k[:, 0, d[0], d[1], d[2]] = -1.0
        return _channels_last_conv(x, k)

    def _reg(self, x: torch.Tensor) -> torch.Tensor:
        """``sum_a D_aa^T D_aa x + 2 sum_{a<b} D_ab^T D_ab x`` (unscaled Hessian energy).

        With ``N`` the 1D Neumann second-difference matrix and ``K`` the 1D second
        difference on interior centres, the operator is ``sum_a K_a^T K_a + 2 sum_{a<b}
        N_a N_b = (sum_a N_a)^2 + sum_a (K^T K - N^2)_a``, and ``K^T K - N^2`` is ``-N`` on
        the two end pairs of nodes only; so two Laplacians and a correction in the four
        outermost slices per axis.
        """
        out = self._neumann_laplacian(self._neumann_laplacian(x))
        for dim in range(3):
            n = x.shape[dim]
            for a, b in ((0, 1), (n - 1, n - 2)):
                d = x.narrow(dim, a, 1) - x.narrow(dim, b, 1)
                out.narrow(dim, a, 1).sub_(d)
                out.narrow(dim, b, 1).add_(d)
        return out

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """``A X`` for ``X [R, R, R, C]``."""
        c = x.shape[-1]
        out = self._reg(x)
        out.mul_(self.reg_scale)
        flat = out.view(-1, c)
        flat += self._rows_t(self._rows(x.reshape(-1, c)), c)
        return out

    def dense_matrix(self) -> torch.Tensor:
        """``A`` as a dense float64 ``[R^3, R^3]`` matrix (for the coarsest multigrid level):
        the regulariser applied to unit columns plus the vertex terms' ``8 x 8`` blocks."""
        n = self.r ** 3
        cols = []
        for j0 in range(0, n, 512):
            k = min(n, j0 + 512) - j0
            e = torch.zeros(n, k, device=self.device)
            e[torch.arange(j0, j0 + k), torch.arange(k)] = 1.0
            cols.append(self._reg(e.reshape(self.r, self.r, self.r, k)).reshape(n, k))
        dense = torch.cat(cols, 1).double() * self.reg_scale
        c = self.coef.double()
        blocks = torch.einsum("kvs,kvt->vst", c, c)  # [V, 8, 8]
        rows = self.idx[:, :, None].expand(-1, -1, 8).reshape(-1)
        colsi = self.idx[:, None, :].expand(-1, 8, -1).reshape(-1)
        dense.index_put_((rows, colsi), blocks.reshape(-1), accumulate=True)
        return dense

    def diagonal(self) -> torch.Tensor:
        """``diag(A)`` as ``[R, R, R, 1]``."""
        r = self.r
        i = np.arange(r)
        # d_xx: centres m = 1..r-2 give coefficient^2 1, 4, 1 to m-1, m, m+1
        dxx = np.zeros(r)
        for off, c2 in ((-1, 1.0), (0, 4.0), (1, 1.0)):
            m = i - off
            dxx += np.where((m >= 1) & (m <= r - 2), c2, 0.0)
        ncell = np.where((i == 0) | (i == r - 1), 1.0, 2.0)  # cells touching a node, per axis
        a, b, cc = np.ix_(dxx, dxx, dxx)
        na, nb, nc = np.ix_(ncell, ncell, ncell)
        diag = (a + b + cc) + 2.0 * (na * nb + na * nc + nb * nc)
        out = torch.from_numpy((self.reg_scale * diag).astype(np.float32)).reshape(-1)
        out = out.to(self.device)
        sq = (self.coef ** 2).sum(0)  # [V, 8]
        out.index_add_(0, self.idx.reshape(-1), sq.reshape(-1))
        return out.reshape(r, r, r, 1)



# ---------------------------------------------------------------- multigrid


def level_resolutions(resolution: int, coarsest: int = 10) -> list[int]:
    """Grid sizes from fine to coarse: halving ``(R + 1) // 2`` while the next one is at
    least ``coarsest`` (so the coarsest level has fewer than ``2 * coarsest`` nodes per
    axis)."""
    levels = [int(resolution)]
    while (levels[-1] + 1) // 2 >= coarsest:
        levels.append((levels[-1] + 1) // 2)
    return levels



def resample(x: torch.Tensor, resolution: int) -> torch.Tensor:
    """Trilinear resampling of node values ``[R, R, R, C]`` onto an ``R'`` grid of the same
    box (node-aligned corners): the prolongation of the multigrid."""
    t = x.permute(3, 0, 1, 2)[None]
    y = F.interpolate(t, size=(resolution,) * 3, mode="trilinear", align_corners=True)
    return y[0].permute(1, 2, 3, 0).contiguous()



def restrict(r: torch.Tensor, resolution: int) -> torch.Tensor:
    """The transpose of :func:`resample` from ``resolution`` to ``r``'s grid, applied to
    ``r [R, R, R, C]`` -> ``[R', R', R', C]``."""
    c = r.shape[-1]
    with torch.enable_grad():
        x = torch.zeros((resolution,) * 3 + (c,), dtype=r.dtype, device=r.device,
                        requires_grad=True)
        (g,) = torch.autograd.grad(resample(x, r.shape[0]), x, r)
    return g



class MultigridPreconditioner:
    """A symmetric V-cycle for :class:`GridOperator` systems.

    Levels are the same energy rediscretised on coarser grids of the same box (so
    ``A_coarse ~ P^T A P`` with ``P`` trilinear prolongation), Chebyshev smoothing
    (``degree`` sweeps of ``D^-1 A`` on ``[lambda_max / 30, 1.1 lambda_max]``, before and
    after), and a dense Cholesky solve on the coarsest grid. Applying it is SPD, so it can
    precondition CG.
    """

    def __init__(self, ops: list[GridOperator], degree: int = 3, seed: int = 0) -> None:
        self.ops = ops
        self.degree = degree
        self.inv_diag = [1.0 / op.diagonal() for op in ops]
        gen = torch.Generator().manual_seed(seed)
        self.lmax = [self._lambda_max(op, d, gen) for op, d in zip(ops[:-1], self.inv_diag,
                                                                      strict=False)]
        coarse = ops[-1]
        dense = coarse.dense_matrix()
        dense = 0.5 * (dense + dense.T)
        self.chol = torch.linalg.cholesky(dense)

    @staticmethod
    def _lambda_max(op: GridOperator, inv_d: torch.Tensor, gen: torch.Generator,
                    iters: int = 12) -> float:
        x = (torch.rand((op.r,) * 3 + (1,), generator=gen) - 0.5).to(op.device)
        lam = 1.0
        for _ in range(iters):
            y = inv_d * op.apply(x)
            lam = float(y.norm() / x.norm().clamp_min(1e-30))
            x = y / y.norm().clamp_min(1e-30)
        return lam

    def _smooth(self, level: int, b: torch.Tensor, x: torch.Tensor | None) -> torch.Tensor:
        op, inv_d, lmax = self.ops[level], self.inv_diag[level], self.lmax[level]
        upper, lower = 1.1 * lmax, lmax / 30.0
        theta, delta = (upper + lower) / 2, (upper - lower) / 2
        sigma = theta / delta
        rho = 1.0 / sigma
        r = b.clone() if x is None else b - op.apply(x)
        d = inv_d * r / theta
        x = d.clone() if x is None else x + d
        for _ in range(self.degree - 1):
            r -= op.apply(d)
            rho_new = 1.0 / (2.0 * sigma - rho)
            d = (rho_new * rho) * d + (2.0 * rho_new / delta) * (inv_d * r)
            rho = rho_new
            x += d
        return x

    def _coarse_solve(self, b: torch.Tensor) -> torch.Tensor:
        r = self.ops[-1].r
        c = b.shape[-1]
        sol = torch.cholesky_solve(b.reshape(-1, c).double(), self.chol)
        return sol.float().reshape(r, r, r, c)

    def vcycle(self, b: torch.Tensor, level: int = 0) -> torch.Tensor:
        """Approximately solve ``A_level x = b`` (``b [R, R, R, C]``)."""
        if level == len(self.ops) - 1:
            return self._coarse_solve(b)
        op = self.ops[level]
        x = self._smooth(level, b, None)
        r = b - op.apply(x)
        rc = restrict(r, self.ops[level + 1].r)
        del r
        x += resample(self.vcycle(rc, level + 1), op.r)
        return self._smooth(level, b, x)

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        return self.vcycle(r, 0)

    def at(self, level: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """The V-cycle started on ``level`` (a preconditioner for that level's system)."""
        return lambda r: self.vcycle(r, level)



def pcg(
    op: GridOperator,
    b: torch.Tensor,
    x0: torch.Tensor,
    precond: Callable[[torch.Tensor], torch.Tensor],
    max_iter: int,
    tol: float,
    on_iter: Callable[[int, float], None] | None = None,
) -> tuple[torch.Tensor, int, float]:
    """Preconditioned CG for every channel at once (one step length per channel).

    ``b, x0 [R, R, R, C]``; stops when every channel's residual norm is below ``tol`` times
    its right-hand side norm, or after ``max_iter`` iterations. Polak-Ribiere ``beta`` (safe
    with a slightly inexact preconditioner). Returns ``(x, iterations, worst relative
    residual)``.
    """
    c = b.shape[-1]

    def dot(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return (u * v).reshape(-1, c).sum(0)

    x = x0.clone()
    r = b - op.apply(x)
    bnorm = b.reshape(-1, c).norm(dim=0).clamp_min(1e-30)
    z = precond(r)
    p = z.clone()
    rz = dot(r, z)
    rel = float((r.reshape(-1, c).norm(dim=0) / bnorm).max())
    it = 0
    while it < max_iter and rel > tol:
        ap = op.apply(p)
        pap = dot(p, ap)
        alpha = torch.where(pap > 0, rz / pap.clamp_min(1e-30), torch.zeros_like(rz))
        x.add_(p * alpha)
        r.sub_(ap * alpha)
        del ap
        z_new = precond(r)
        rz_new = dot(r, z_new)
        beta = torch.where(rz > 0, (rz_new - dot(r, z)) / rz.clamp_min(1e-30),
                           torch.zeros_like(rz)).clamp_min(0.0)
        p = z_new + p * beta
        z, rz = z_new, rz_new
        it += 1
        rel = float((r.reshape(-1, c).norm(dim=0) / bnorm).max())
        if on_iter is not None:
            on_iter(it, rel)
    return x, it, rel



@dataclasses.dataclass
class SolveStats:
    """What one solve did: finest-level CG ``iterations`` (and the total on coarser levels
    of the nested start, ``coarse_iterations``) and final worst relative ``residual`` per
    channel chunk, the multigrid ``levels`` (resolutions) and ``setup_s`` (seconds)."""

    levels: list[int] = dataclasses.field(default_factory=list)
    iterations: list[int] = dataclasses.field(default_factory=list)
    coarse_iterations: list[int] = dataclasses.field(default_factory=list)
    residual: list[float] = dataclasses.field(default_factory=list)
    setup_s: float = 0.0



def solve_field(
    grid: GridSpec,
    points: np.ndarray,
    values: np.ndarray,
    grads: np.ndarray,
    lambda_p: float,
    lambda_g: float,
    lambda_reg: float,
    max_iter: int = 40,
    tol: float = 1e-4,
    coarsest: int = 10,
    smoother_degree: int = 3,
    channel_chunk: int = 24,
    on_iter: Callable[[int], None] | None = None,
    device: str | torch.device = "cpu",
) -> tuple[np.ndarray, SolveStats]:
    """Solve Eq. (4) for all channels: multigrid-preconditioned CG, nested iteration.

    Each level's system is solved to ``tol`` by CG preconditioned with the V-cycle started
    on that level, from the previous (coarser) level's solution resampled; the coarsest
    level is solved directly. Only the finest level's iterations are budgeted for progress.

    Args:
        grid: the grid (its resolution is the finest level).
        points: constraint positions ``[V, 3]`` (the canonical body vertices).
        values: ``[V, C]`` target values; grads: ``[V, C, 3]`` target gradients.
        max_iter: CG iterations at most (each one V-cycle).
        tol: relative residual (worst channel) at which CG stops.
        coarsest: see :func:`level_resolutions`.
        smoother_degree: Chebyshev sweeps before and after each coarse correction.
        channel_chunk: channels solved together (memory ~ 12 x chunk x R^3 x 4 bytes).
        on_iter: called with the number of CG iterations just done (for progress bars).
        device: where the solve runs (``"cpu"`` or a CUDA device).

    Returns: ``(X [R, R, R, C] float32 node values, stats)``.
    """
    import time

    t0 = time.perf_counter()
    values_t = torch.as_tensor(np.asarray(values, dtype=np.float32)).to(device)
    grads_t = torch.as_tensor(np.asarray(grads, dtype=np.float32)).to(device)
    c_total = values_t.shape[1]
    levels = level_resolutions(grid.resolution, coarsest)
    ops = [GridOperator(grid.with_resolution(r), points, lambda_p, lambda_g, lambda_reg, device)
           for r in levels]
    mg = MultigridPreconditioner(ops, degree=smoother_degree)
    stats = SolveStats(levels=levels, setup_s=time.perf_counter() - t0)
    out = np.empty((grid.resolution,) * 3 + (c_total,), np.float32)
    chunk = max(1, int(channel_chunk))
    for c0 in range(0, c_total, chunk):
        cs = slice(c0, min(c_total, c0 + chunk))
        x = mg._coarse_solve(ops[-1].rhs(values_t[:, cs], grads_t[:, cs]))
        coarse_its = 0
        for lv in range(len(ops) - 2, 0, -1):
            b = ops[lv].rhs(values_t[:, cs], grads_t[:, cs])
            x, n_it, _ = pcg(ops[lv], b, resample(x, ops[lv].r), mg.at(lv), max_iter, tol)
            coarse_its += n_it
        b = ops[0].rhs(values_t[:, cs], grads_t[:, cs])
        x0 = resample(x, ops[0].r) if len(ops) > 1 else torch.zeros_like(b)

        def cb(it: int, rel: float) -> None:
            if on_iter is not None:
                on_iter(1)

        x, n_it, rel = pcg(ops[0], b, x0, mg, max_iter, tol, cb)
        stats.coarse_iterations.append(coarse_its)
        if on_iter is not None and n_it < max_iter:
            on_iter(max_iter - n_it)
        stats.iterations.append(n_it)
        stats.residual.append(rel)
        out[..., cs] = x.cpu().numpy()
        del b, x
    return out, stats



def total_iterations(max_iter: int, channels: int, channel_chunk: int) -> int:
    """The number of CG iterations :func:`solve_field` budgets (for a progress total)."""
    return max_iter * math.ceil(channels / max(1, channel_chunk))
