"""Stage one of FITE: the implicit clothed template (paper 3.1, A.1, A.4; DESIGN.md section 7).

A pose-conditioned occupancy network lives in the canonical space. A posed (world-space)
point ``x_d`` is explained by the canonical points ``x_c`` with ``LBS(x_c; w(x_c)) = x_d``,
where ``w`` is the FIXED skinning field (the diffused field). Those correspondences are found
by Broyden's method from several initial bones, kept when they converge, and the network's
occupancies at all valid candidates are aggregated (a soft max in training, the max at test).

Because the field is fixed, a correspondence depends only on the field and the pose, never on
the network: training searches each sample once and caches it (``implicit_train``).

Shapes: ``N`` points, ``K`` candidates (initial bones) per point, 24 joints.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fite_core.body import NUM_JOINTS, BodyModel
from fite_core.errors import FiteError
from fite_core.lbs import canonical_pose, relative_transforms

TRAIN_INIT_BONES: tuple[int, ...] = (0, 1, 2, 4, 5, 16, 17, 18, 19)
"""Initial bones of the correspondence search in training (pelvis, hips, knees, shoulders,
elbows), as the reference implementation."""
ALL_BONES: tuple[int, ...] = tuple(range(NUM_JOINTS))
HAND_JOINTS: tuple[int, ...] = (20, 21, 22, 23)
"""L/R wrist and L/R hand: the body region whose skinning weights define "the hands"."""


class WeightField(Protocol):
    """What stage one needs of a skinning field (``fite_core.skinning.SkinningField``,
    ``NearestPointField`` or a test stand-in)."""

    def query(self, points: torch.Tensor) -> torch.Tensor:  # [..., N, 3] -> [..., N, 24]
        ...

    def query_with_grad(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ...  # [N, 3] -> ([N, 24], [N, 24, 3])


# ----------------------------------------------------------------------------- network


@dataclasses.dataclass
class NetworkConfig:
    """The occupancy network (SNARF's shape network, DESIGN.md section 7).

    ``depth`` hidden layers of ``width``, softplus (beta 100) activations, the input point and
    the pose embedding concatenated again at layer ``skip_layer``; geometric (sphere) init.

    ``grid_res > 0`` adds a learned dense feature grid (the CPU profile's choice): ``grid_levels``
    cubes of ``grid_channels`` features at ``grid_res / 2^l`` cells per side over the
    normalised box ``[-grid_extent, grid_extent]^3``, sampled trilinearly at the canonical
    point and concatenated to the first layer's input, whose grid columns start at zero (so the
    initial shape is still the geometric-init sphere). The grid learns ``grid_lr_mult`` times
    faster than the MLP. The pose condition is unchanged.
    """

    width: int = 256
    depth: int = 8
    skip_layer: int = 4
    cond_dim: int = 8
    weight_norm: bool = True
    geometric_init: bool = True
    init_radius: float = 0.5
    softplus_beta: float = 100.0
    logit_scale: float = 10.0
    grid_res: int = 0
    grid_channels: int = 8
    grid_levels: int = 2
    grid_extent: float = 1.5
    grid_init: float = 0.1
    grid_lr_mult: float = 10.0

    @property
    def grid_dim(self) -> int:
        return self.grid_channels * self.grid_levels if self.grid_res > 0 else 0


class OccupancyNetwork(nn.Module):
    """Canonical occupancy, conditioned on the pose.

    ``forward(x [..., 3], cond [..., 69]) -> logits [...]`` where ``cond = pose[3:] / pi``
    (the root rotation is not a condition). Inputs are normalised by the canonical body's
    bounding box (``center``, ``scale`` buffers) so the sphere init sits on the body.
    """

    def __init__(self, config: NetworkConfig, center: Sequence[float] = (0.0, 0.0, 0.0),
                 scale: float = 1.0) -> None:
        super().__init__()
        c = config
        if not 0 < c.skip_layer < c.depth:
            raise FiteError("skip layer out of range", field="skip_layer",
                            expected=f"1..{c.depth - 1}", found=str(c.skip_layer))
        self.config = c
        self.register_buffer("center", torch.tensor(list(center), dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(float(scale), dtype=torch.float32))
        self.cond_embed = nn.Linear(NUM_JOINTS * 3 - 3, c.cond_dim)
        extra = 3 + c.cond_dim
        self.grids = nn.ParameterList()
        if c.grid_res > 0:
            for lv in range(c.grid_levels):
                r = max(2, c.grid_res // 2 ** lv)
                self.grids.append(nn.Parameter(torch.zeros(1, c.grid_channels, r, r, r)))
        layers = []
        for i in range(c.depth + 1):
            d_in = 3 + c.grid_dim if i == 0 else c.width
            d_out = 1 if i == c.depth else (c.width - extra if i + 1 == c.skip_layer
                                            else c.width)
            lin = nn.Linear(d_in, d_out)
            if c.geometric_init:
                self._geometric_init(lin, i, d_in, d_out, extra)
            if c.weight_norm:
                lin = nn.utils.parametrizations.weight_norm(lin)
            layers.append(lin)
        self.layers = nn.ModuleList(layers)
        self.act = nn.Softplus(beta=c.softplus_beta)

    def _geometric_init(self, lin: nn.Linear, i: int, d_in: int, d_out: int, extra: int) -> None:
        c = self.config
        with torch.no_grad():
            if i == c.depth:
                nn.init.normal_(lin.weight, mean=math.sqrt(math.pi) / math.sqrt(d_in), std=1e-4)
                nn.init.constant_(lin.bias, -c.init_radius)
            else:
                nn.init.normal_(lin.weight, 0.0, math.sqrt(2.0) / math.sqrt(d_out))
                nn.init.zeros_(lin.bias)
                if i == 0 and c.grid_dim:
                    # the grids start at zero, their columns small: the initial shape is the
                    # sphere, and a cell no sample reaches keeps zero features, so the MLP's
                    # smooth shape holds there (random grid values made floaters)
                    lin.weight[:, 3:] = c.grid_init * lin.weight[:, 3:]
                if i == c.skip_layer:
                    # the pose-embedding columns start at zero: the initial shape is pose-free
                    lin.weight[:, d_in - c.cond_dim:] = 0.0

    def grid_features(self, xn: torch.Tensor) -> torch.Tensor:
        """Trilinear grid features ``[..., grid_dim]`` at normalised points ``xn [..., 3]``
        (border clamp outside the grid)."""
        lead = xn.shape[:-1]
        q = (xn.reshape(1, -1, 1, 1, 3) / self.config.grid_extent).flip(-1)  # (x,y,z)->(W,H,D)
        feats = [F.grid_sample(g, q, mode="bilinear", padding_mode="border",
                               align_corners=True).reshape(g.shape[1], -1).T
                 for g in self.grids]
        return torch.cat(feats, -1).reshape(*lead, -1)

    def grid_smoothness(self) -> torch.Tensor:
        """Mean squared difference of neighbouring grid cells, summed over levels and axes
        (a total-variation-like prior that keeps the grids from memorising sample noise)."""
        total = torch.zeros((), device=self.center.device)
        for g in self.grids:
            for ax in (2, 3, 4):
                total = total + g.diff(dim=ax).pow(2).mean()
        return total

    def param_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups: the grids at ``lr * grid_lr_mult``, the rest at ``lr``."""
        grid_ids = {id(p) for p in self.grids}
        rest = [p for p in self.parameters() if id(p) not in grid_ids]
        groups = [{"params": rest, "lr": lr, "lr_mult": 1.0}]
        if len(self.grids):
            groups.append({"params": list(self.grids), "lr": lr * self.config.grid_lr_mult,
                           "lr_mult": self.config.grid_lr_mult})
        return groups

    def embed(self, cond: torch.Tensor) -> torch.Tensor:
        """``cond [..., 69]`` -> embedding ``[..., cond_dim]``."""
        return self.cond_embed(cond)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None,
                cond_emb: torch.Tensor | None = None) -> torch.Tensor:
        """Occupancy logits ``[...]`` at canonical points ``x [..., 3]``.

        Give ``cond [..., 69]`` (broadcast against ``x``'s leading dims) or a precomputed
        ``cond_emb [..., cond_dim]``.
        """
        if cond_emb is None:
            if cond is None:
                raise FiteError("the occupancy network needs a pose condition", field="cond")
            cond_emb = self.embed(cond)
        xn = (x - self.center) / self.scale
        cond_emb = cond_emb.expand(*xn.shape[:-1], cond_emb.shape[-1])
        h = torch.cat([xn, self.grid_features(xn)], -1) if len(self.grids) else xn
        last = len(self.layers) - 1
        for i, lin in enumerate(self.layers):
            if i == self.config.skip_layer:
                h = torch.cat([h, xn, cond_emb], -1) / math.sqrt(2.0)
            h = lin(h)
            if i < last:
                h = self.act(h)
        return -self.config.logit_scale * h[..., 0]


def pose_condition(pose: torch.Tensor | np.ndarray) -> torch.Tensor:
    """The network's pose condition ``pose[..., 3:] / pi``: ``[..., 72] -> [..., 69]``."""
    p = torch.as_tensor(pose, dtype=torch.float32)
    return p[..., 3:] / math.pi


# ----------------------------------------------------------------------------- deformer


def canonical_to_posed_transforms(body: BodyModel, pose: torch.Tensor | np.ndarray
                                  ) -> torch.Tensor:
    """RELATIVE transforms ``[B, 24, 4, 4]`` from FITE's canonical pose to ``pose [B, 72]``."""
    p = torch.as_tensor(pose, dtype=torch.float32)
    if p.ndim == 1:
        p = p[None]
    return relative_transforms(p, canonical_pose(), torch.as_tensor(body.joints), body.parents)


def forward_deform(field: WeightField, xc: torch.Tensor, tfs: torch.Tensor,
                   transl: torch.Tensor | None = None) -> torch.Tensor:
    """The forward deformer ``x_d = sum_j w_j(x_c) T_j x_c + transl``.

    Args:
        xc: canonical points ``[N, 3]``.
        tfs: relative transforms ``[24, 4, 4]`` (canonical -> posed).
        transl: ``[3]`` or None.

    Returns: posed points ``[N, 3]``.
    """
    w = field.query(xc)
    blend = (w @ tfs.reshape(NUM_JOINTS, 16)[:, :12].to(w.dtype)).reshape(-1, 3, 4)
    out = (blend[..., :3] @ xc[..., None])[..., 0] + blend[..., 3]
    return out if transl is None else out + transl


def _deform_jacobian(field: WeightField, x: torch.Tensor, tfs: torch.Tensor) -> torch.Tensor:
    """``d x_d / d x_c`` at ``x [M, 3]``: ``sum_j w_j R_j + sum_j (T_j x) (grad w_j)^T``
    -> ``[M, 3, 3]``."""
    w, dw = field.query_with_grad(x)
    rot = tfs[:, :3, :3]
    tx = torch.einsum("jab,mb->mja", rot, x) + tfs[None, :, :3, 3]  # [M,24,3]
    return torch.einsum("mj,jab->mab", w, rot) + torch.einsum("mja,mjb->mab", tx, dw)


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
    tf12 = tfs.reshape(NUM_JOINTS, 16)[:, :12]

    def g(x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        b = (field.query(x) @ tf12).reshape(-1, 3, 4)
        return (b[..., :3] @ x[..., None])[..., 0] + b[..., 3] - target

    x = x0.clone()
    gx = g(x, y)
    jac = _deform_jacobian(field, x, tfs)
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


def posed_occupancy(
    net: OccupancyNetwork,
    field: WeightField,
    body: BodyModel,
    points: torch.Tensor,
    pose: torch.Tensor | np.ndarray,
    transl: torch.Tensor | np.ndarray,
    init_bones: Sequence[int] = ALL_BONES,
    search: SearchConfig | None = None,
    mode: str = "max",
    chunk: int = 20_000,
) -> torch.Tensor:
    """Occupancy probabilities ``[N]`` of world-space ``points [N, 3]`` in one frame.

    ``pose [72]``, ``transl [3]``; candidates from ``init_bones`` (all 24 at test).
    """
    dev = points.device
    tfs = canonical_to_posed_transforms(body, pose)[0].to(dev)
    tr = torch.as_tensor(transl, dtype=torch.float32, device=dev)
    with torch.no_grad():
        emb = net.embed(pose_condition(pose).to(dev))
        outs = []
        for s in range(0, points.shape[0], chunk):
            c = search_correspondences(field, points[s:s + chunk], tfs, tr, init_bones, search)
            lg = candidate_logits(net, c.xc, c.valid, emb)
            outs.append(aggregate_occupancy(lg, c.valid, mode))
    return torch.cat(outs) if outs else torch.zeros(0, device=dev)


def hand_vertex_mask(body: BodyModel, threshold: float = 0.5) -> np.ndarray:
    """Body vertices ``[V]`` bool whose skinning weight on the hand joints (20-23) exceeds
    ``threshold`` (any body: found from weights, not from vertex numbers)."""
    hw = body.weights[:, list(HAND_JOINTS)].sum(1)
    mask = hw > threshold
    if not mask.any():
        mask = hw >= 0.5 * hw.max() if hw.max() > 0 else mask
    return mask


class JointGaussianField:
    """A smooth analytic stand-in skinning field (for tests and benchmarks, not for avatars).

    ``w_j(x) = softmax_j(-|x - c_j|^2 / (2 sigma^2))`` with ``c_j`` the body's joints in the
    canonical pose. Same interface as ``fite_core.skinning.SkinningField``: ``query`` and
    ``query_with_grad`` on canonical points.
    """

    def __init__(self, body: BodyModel, sigma: float = 0.1) -> None:
        tfs, joints = canonical_joint_positions(body)
        del tfs
        self.centers = joints
        self.sigma = float(sigma)
        self.field_id = f"joint-gaussian-{sigma:g}-{body.fingerprint()}"
        self.body_id = body.fingerprint()

    def to(self, device: torch.device | str) -> JointGaussianField:
        self.centers = self.centers.to(device)
        return self

    def _logits(self, points: torch.Tensor) -> torch.Tensor:
        d2 = ((points[..., None, :] - self.centers) ** 2).sum(-1)
        return -d2 / (2.0 * self.sigma ** 2)

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """``[..., N, 3] -> [..., N, 24]``."""
        return torch.softmax(self._logits(points), -1)

    def query_with_grad(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[N, 3] -> (weights [N, 24], dW/dx [N, 24, 3])``."""
        w = self.query(points)
        g = -(points[:, None, :] - self.centers) / self.sigma ** 2  # [N,24,3]
        mean_g = (w[..., None] * g).sum(1, keepdim=True)
        return w, w[..., None] * (g - mean_g)


def canonical_joint_positions(body: BodyModel) -> tuple[torch.Tensor, torch.Tensor]:
    """``(transforms [24, 4, 4], joints [24, 3])`` of the body in FITE's canonical pose."""
    from fite_core.lbs import joint_transforms

    t, j = joint_transforms(canonical_pose(), torch.as_tensor(body.joints), body.parents)
    return t[0], j[0]
