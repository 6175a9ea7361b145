"""A smooth analytic skinning field around the joints (tests and benchmarks, not avatars)."""

from __future__ import annotations

import torch

from fite_core.body.lbs import canonical_joints
from fite_core.body.model import BodyModel


class JointGaussianField:
    """A smooth analytic stand-in skinning field (for tests and benchmarks, not for avatars).

    ``w_j(x) = softmax_j(-|x - c_j|^2 / (2 sigma^2))`` with ``c_j`` the body's joints in the
    canonical pose. Same interface as :class:`~fite_core.skinning.diffused.SkinningField`:
    ``query`` and ``query_with_grad`` on canonical points.
    """

    def __init__(self, body: BodyModel, sigma: float = 0.1) -> None:
        self.centers = torch.as_tensor(canonical_joints(body))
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
