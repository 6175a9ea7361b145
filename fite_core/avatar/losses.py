"""Stage two's losses (paper A.4) and their schedules.

Losses per frame (model points ``x`` with normals ``n``; scan points ``s`` with normals
``m``; nearest pairs found without gradient (k-d tree on CPU, chunked distances on CUDA),
gradients through the chosen pairs):

    L = lambda_p (mean_s |s - x(s)|^2 + mean_x ((x - s(x)) . m(x))^2)
      + lambda_n mean_x |n - m(x)|_1 + lambda_c mean |0.005 C(z)|^2
      + lambda_r mean |0.01 r|^2 + lambda_g mean z^2
      + lambda_s mean |0.01 r_i - mean_j 0.01 r_j|^2

The last term (``lambda_smooth``, not in the paper, 0 in its profile) ties each point's
offset to its template neighbours' (:func:`same_side_neighbours`)
so that poses unlike the training ones do not fold the surface.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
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



FRAME_TERMS = ("s2m", "m2s", "normal", "reg_r", "reg_s")
"""The terms of :func:`batch_loss` that are means over the batch's frames (the others depend
on the features only)."""


def weighted_loss(config: AvatarConfig, terms: dict, lam_n: float, frame_weight: float = 1.0
                  ) -> Any:
    """The loss from its terms (tensors or floats): the :data:`FRAME_TERMS` part scaled by
    ``frame_weight``, plus the feature regularisers."""
    frame = (config.lambda_p * (terms["s2m"] + terms["m2s"]) + lam_n * terms["normal"]
             + config.lambda_r_reg * terms["reg_r"] + config.lambda_smooth * terms["reg_s"])
    return frame_weight * frame + config.lambda_c_reg * terms["reg_c"] + \
        config.lambda_g_reg * terms["reg_g"]


SMOOTH_NEIGHBOURS = 8
"""Neighbours per point in the offset smoothness term."""


def same_side_neighbours(points: np.ndarray, normals: np.ndarray, k: int = SMOOTH_NEIGHBOURS
                         ) -> np.ndarray:
    """Each point's ``k`` nearest other points ``[N,k]`` (int64) on its own side of the
    surface: a neighbour whose normal is more than 60 degrees off (the other side of a thin
    part, across a fold) is replaced by the point itself. ``points``, ``normals [N,3]``."""
    from scipy.spatial import cKDTree

    k = min(k, len(points) - 1)
    _, idx = cKDTree(points).query(points, k=k + 1)
    idx = idx[:, 1:]
    same_side = (normals[idx] * normals[:, None]).sum(-1) > 0.5
    return np.where(same_side, idx, np.arange(len(points))[:, None]).astype(np.int64)


def offset_roughness(offset: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """Mean squared difference between each point's offset and its neighbours' mean:
    ``offset [B,N,3]``, ``neighbours [N,K]`` (indices into N)."""
    return ((offset - offset[:, neighbours].mean(2)) ** 2).sum(-1).mean()


def batch_loss(config: AvatarConfig, out: dict[str, torch.Tensor], feats: torch.Tensor,
               gt: torch.Tensor, gt_n: torch.Tensor, lam_n: float, frame_weight: float = 1.0,
               neighbours: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of a batch of ``B`` frames and its terms (unweighted).

    ``neighbours [N,K]``: each point's template neighbours, for the smoothness term (needed
    when ``config.lambda_smooth > 0``).

    ``frame_weight`` scales the :data:`FRAME_TERMS` in the loss (a rank's share of a sharded
    batch, :func:`fite_core.distributed.shard_frames`); the returned terms stay unweighted.
    """
    terms = [frame_losses(out["points"][b], out["normals"][b], gt[b], gt_n[b])
             for b in range(gt.shape[0])]
    s2m = torch.stack([t["s2m"] for t in terms]).mean()
    m2s = torch.stack([t["m2s"] for t in terms]).mean()
    normal = torch.stack([t["normal"] for t in terms]).mean()
    reg_r = (out["offset"] ** 2).sum(-1).mean()
    reg_s = offset_roughness(out["offset"], neighbours) if config.lambda_smooth > 0 \
        else torch.zeros((), device=reg_r.device)
    reg_c = (out["correction"] ** 2).sum(-1).mean()
    reg_g = (feats ** 2).mean()
    terms = {"s2m": s2m, "m2s": m2s, "normal": normal, "reg_r": reg_r, "reg_s": reg_s,
             "reg_c": reg_c, "reg_g": reg_g}
    loss = weighted_loss(config, terms, lam_n, frame_weight)
    return loss, {k: v.item() for k, v in terms.items()}
