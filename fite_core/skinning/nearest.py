"""FITE-NS: the skinning weights of the nearest canonical body vertex."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fite_core.body.lbs import body_in_canonical_pose
from fite_core.body.model import NUM_JOINTS, BodyModel
from fite_core.skinning.deformer import flatten_points


class NearestPointField:
    """FITE-NS: the weights of the nearest canonical body vertex (same query interface)."""

    kind = "nearest"

    def __init__(self, body: BodyModel) -> None:
        from scipy.spatial import cKDTree

        self.canonical_vertices = body_in_canonical_pose(body)
        self._tree = cKDTree(self.canonical_vertices.astype(np.float64))
        self._weights = torch.from_numpy(body.weights.copy())
        self.body_id = body.fingerprint()
        self.field_id = f"nearest-{self.body_id}"
        self.meta: dict[str, Any] = {"body_spec": body.name}

    @property
    def device(self) -> torch.device:
        return self._weights.device

    def to(self, device: str | torch.device) -> NearestPointField:
        self._weights = self._weights.to(device)
        return self

    def query(self, points: torch.Tensor | np.ndarray) -> torch.Tensor:
        """``[N, 3]`` or ``[B, N, 3]`` -> ``[..., N, 24]``; piecewise constant, so the
        gradient w.r.t. the points is zero (but flows)."""
        p, lead = flatten_points(points)
        _, idx = self._tree.query(p.detach().cpu().double().numpy(), workers=1)
        out = self._weights[torch.from_numpy(np.asarray(idx, np.int64)).to(self.device)]
        if p.requires_grad:
            out = out + 0.0 * p[:, :1].to(out)
        return out.reshape(*lead, NUM_JOINTS)

    def query_with_grad(self, points: torch.Tensor | np.ndarray
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        w = self.query(torch.as_tensor(points).detach())
        return w, torch.zeros(*w.shape, 3, dtype=w.dtype, device=w.device)
