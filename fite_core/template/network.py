"""Stage one's occupancy network (SNARF's shape network) and its pose condition."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fite_core.body.model import NUM_JOINTS
from fite_core.errors import FiteError

COND_SIZE = NUM_JOINTS * 3 - 3
"""Values in a pose condition: every joint's axis-angle but the root's."""

# ----------------------------------------------------------------------------- network


@dataclasses.dataclass
class NetworkConfig:
    """The occupancy network (SNARF's shape network, docs/design.md §8).

    ``depth`` hidden layers of ``width``, softplus (beta 100) activations, the input point and
    the pose embedding concatenated again at layer ``skip_layer``; geometric (sphere) init.

    ``grid_res > 0`` adds a learned dense feature grid (the CPU profile's choice): ``grid_levels``
    cubes of ``grid_channels`` features at ``grid_res / 2^l`` cells per side over the
    normalised box ``[-grid_extent, grid_extent]^3``, sampled trilinearly at the canonical
    point and concatenated to the first layer's input, whose grid columns start at zero (so the
    initial shape is still the geometric-init sphere). The grid learns ``grid_lr_mult`` times
    faster than the MLP. The pose condition is unchanged.

    ``cond_variance``: the pose condition keeps only the directions that carry this fraction of
    the training frames' condition variance (:meth:`OccupancyNetwork.set_condition_subspace`);
    ``1.0`` keeps every direction.
    """

    width: int = 256
    depth: int = 8
    skip_layer: int = 4
    cond_dim: int = 8
    cond_variance: float = 0.999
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

    def __post_init__(self) -> None:
        if not 0.0 < self.cond_variance <= 1.0:
            raise FiteError("the condition's variance fraction is out of range",
                            field="cond_variance", expected="0 < value <= 1",
                            found=str(self.cond_variance))

    @property
    def grid_dim(self) -> int:
        return self.grid_channels * self.grid_levels if self.grid_res > 0 else 0



class OccupancyNetwork(nn.Module):
    """Canonical occupancy, conditioned on the pose.

    ``forward(x [..., 3], cond [..., 69]) -> logits [...]`` where ``cond = pose[3:] / pi``
    (the root rotation is not a condition). Inputs are normalised by the canonical body's
    bounding box (``center``, ``scale`` buffers) so the sphere init sits on the body.

    Before its embedding, a condition is projected onto the affine subspace of the training
    frames' conditions (``cond_mean [69]``, ``cond_projector [69, 69]`` buffers, set by
    :meth:`set_condition_subspace`; the identity until then, and in checkpoints saved without
    them): a pose direction the training frames did not move along cannot move the network.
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
        self.register_buffer("cond_mean", torch.zeros(COND_SIZE))
        self.register_buffer("cond_projector", torch.eye(COND_SIZE))
        self._register_load_state_dict_pre_hook(_full_condition_when_missing)
        self.cond_embed = nn.Linear(COND_SIZE, c.cond_dim)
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

    def set_condition_subspace(self, conds: torch.Tensor) -> int:
        """Keep the principal directions of the training conditions ``conds [N, 69]`` that
        carry ``config.cond_variance`` of their variance (all when it is ``1``; none when
        the frames share one pose: then every condition becomes theirs). Returns how many
        directions are kept.

        Measured on the dress (docs/results.md, "The pose condition's subspace"): its three
        training motions span six directions; the held-out twist moves along ones they
        barely touch, and there the unprojected network's occupancy was arbitrary.
        """
        conds = conds.detach().to(self.cond_mean).reshape(-1, COND_SIZE)
        mean = conds.mean(0)
        if self.config.cond_variance == 1.0:
            projector, kept = torch.eye(len(mean)).to(mean), len(mean)
        else:
            _, s, vt = torch.linalg.svd(conds - mean, full_matrices=False)
            var = s.square() / len(conds)
            # a direction whose spread is below 1e-6 (rounding) is never kept
            kept = min(int((var.cumsum(0) < self.config.cond_variance * var.sum()).sum()) + 1,
                       int((var > 1e-12).sum()))
            basis = vt[:kept]
            projector = basis.T @ basis
        self.cond_mean.copy_(mean)
        self.cond_projector.copy_(projector)
        return kept

    def embed(self, cond: torch.Tensor) -> torch.Tensor:
        """``cond [..., 69]`` -> embedding ``[..., cond_dim]`` (of its projection onto the
        training conditions' subspace)."""
        projected = self.cond_mean + (cond - self.cond_mean) @ self.cond_projector
        return self.cond_embed(projected)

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



def _full_condition_when_missing(state: dict, prefix: str, *_: object) -> None:
    """Load hook: a checkpoint saved before the condition subspace existed keeps the full
    condition it was trained with (zero mean, identity projector)."""
    for name, value in (("cond_mean", torch.zeros(COND_SIZE)),
                        ("cond_projector", torch.eye(COND_SIZE))):
        state.setdefault(prefix + name, value)


def pose_condition(pose: torch.Tensor | np.ndarray) -> torch.Tensor:
    """The network's pose condition ``pose[..., 3:] / pi``: ``[..., 72] -> [..., 69]``."""
    p = torch.as_tensor(pose, dtype=torch.float32)
    return p[..., 3:] / math.pi
