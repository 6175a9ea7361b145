"""Stage two's losses (paper A.4) and their schedules.

Losses per frame (model points ``x`` with normals ``n``; scan points ``s`` with normals
``m``; nearest pairs found without gradient (k-d tree on CPU, chunked distances on CUDA),
gradients through the chosen pairs):

    L = lambda_p (mean_s |s - x(s)|^2 + mean_x ((x - s(x)) . m(x))^2)
      + lambda_n mean_x |n - m(x)|_1 + lambda_c mean |0.005 C(z)|^2
      + lambda_r mean |0.01 r|^2 + lambda_g mean z^2
"""

from __future__ import annotations

import math
from typing import Any

import torch

from fite_core.avatar.config import AvatarConfig

# ------------------------------------------------------------------- losses


def nearest(src: torch.Tensor, dst: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Index ``[M]`` of the nearest ``dst [N,3]`` point to each ``src [M,3]`` (no gradient)."""
    if src.device.type == "cpu":
        from scipy.spatial import cKDTree

        _, idx = cKDTree(dst.detach().numpy()).query(src.detach().numpy(), k=1)
        return torch.as_tensor(idx, dtype=torch.int64)
    with torch.no_grad():
        return torch.cat([torch.cdist(src[i:i + chunk], dst).argmin(1)
                          for i in range(0, src.shape[0], chunk)])



def frame_losses(pred: torch.Tensor, pred_n: torch.Tensor, gt: torch.Tensor, gt_n: torch.Tensor
                 ) -> dict[str, torch.Tensor]:
    """Chamfer terms and the normal term for one frame: ``pred [N,3]``, ``gt [M,3]``."""
    i_s2m = nearest(gt, pred).to(pred.device)
    i_m2s = nearest(pred, gt).to(pred.device)
    s2m = ((gt - pred[i_s2m]) ** 2).sum(-1).mean()
    m = gt_n[i_m2s]
    m2s = (((pred - gt[i_m2s]) * m).sum(-1) ** 2).mean()
    normal = (pred_n - m).abs().sum(-1).mean()
    return {"s2m": s2m, "m2s": m2s, "normal": normal}



LR_FLOOR = 0.05



def lr_factor(config: AvatarConfig, step: int, total: int) -> float:
    """The learning-rate multiplier at ``step`` of ``total``: 1, then over the final
    ``config.lr_decay`` of training a half cosine down to :data:`LR_FLOOR`."""
    start = (1.0 - config.lr_decay) * total
    if config.lr_decay <= 0 or step < start or total <= 0:
        return 1.0
    t = min(1.0, (step - start) / max(total - start, 1e-9))
    return LR_FLOOR + (1.0 - LR_FLOOR) * 0.5 * (1.0 + math.cos(math.pi * t))



def lambda_n_at(config: AvatarConfig, step: int, total: int) -> float:
    return config.lambda_n if step >= config.normal_start * total else config.lambda_n_early



FRAME_TERMS = ("s2m", "m2s", "normal", "reg_r")
"""The terms of :func:`batch_loss` that are means over the batch's frames (the others depend
on the features only)."""


def weighted_loss(config: AvatarConfig, terms: dict, lam_n: float, frame_weight: float = 1.0
                  ) -> Any:
    """The loss from its terms (tensors or floats): the :data:`FRAME_TERMS` part scaled by
    ``frame_weight``, plus the feature regularisers."""
    frame = (config.lambda_p * (terms["s2m"] + terms["m2s"]) + lam_n * terms["normal"]
             + config.lambda_r_reg * terms["reg_r"])
    return frame_weight * frame + config.lambda_c_reg * terms["reg_c"] + \
        config.lambda_g_reg * terms["reg_g"]


def batch_loss(config: AvatarConfig, out: dict[str, torch.Tensor], feats: torch.Tensor,
               gt: torch.Tensor, gt_n: torch.Tensor, lam_n: float, frame_weight: float = 1.0
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of a batch of ``B`` frames and its terms (unweighted).

    ``frame_weight`` scales the :data:`FRAME_TERMS` in the loss (a rank's share of a sharded
    batch, :func:`fite_core.distributed.shard_frames`); the returned terms stay unweighted.
    """
    terms = [frame_losses(out["points"][b], out["normals"][b], gt[b], gt_n[b])
             for b in range(gt.shape[0])]
    s2m = torch.stack([t["s2m"] for t in terms]).mean()
    m2s = torch.stack([t["m2s"] for t in terms]).mean()
    normal = torch.stack([t["normal"] for t in terms]).mean()
    reg_r = (out["offset"] ** 2).sum(-1).mean()
    reg_c = (out["correction"] ** 2).sum(-1).mean()
    reg_g = (feats ** 2).mean()
    loss = weighted_loss(config, {"s2m": s2m, "m2s": m2s, "normal": normal, "reg_r": reg_r,
                                  "reg_c": reg_c, "reg_g": reg_g}, lam_n, frame_weight)
    parts = {"s2m": s2m.item(), "m2s": m2s.item(), "normal": normal.item(),
             "reg_r": reg_r.item(), "reg_c": reg_c.item(), "reg_g": reg_g.item()}
    return loss, parts
