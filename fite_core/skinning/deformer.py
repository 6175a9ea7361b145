"""The forward skinning deformer of stage one and its Jacobian, for any skinning field.

A skinning field maps canonical points ``[N, 3]`` to 24 weights; the deformer poses a
canonical point by the blend of the 24 canonical-to-posed joint transforms,
``x_d = sum_j w_j(x_c) T_j x_c (+ transl)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from fite_core.body.model import NUM_JOINTS, BodyModel
from fite_core.errors import FiteError


class WeightField(Protocol):
    """What stage one needs of a skinning field
    (:class:`~fite_core.skinning.diffused.SkinningField`, ``NearestPointField``, the learned
    field or a test stand-in)."""

    def query(self, points: torch.Tensor) -> torch.Tensor:  # [..., N, 3] -> [..., N, 24]
        ...

    def query_with_grad(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ...  # [N, 3] -> ([N, 24], [N, 24, 3])



# ----------------------------------------------------------------------------- deformer


def forward_skin(field: Any, xc: torch.Tensor, tfs: torch.Tensor,
                 transl: torch.Tensor | None = None) -> torch.Tensor:
    """The forward deformer ``x_d = sum_j w_j(x_c) T_j x_c (+ transl)``.

    Args:
        field: anything with ``query(points [M, 3]) -> [M, 24]``.
        xc: canonical points ``[..., 3]`` (any leading shape).
        tfs: relative transforms canonical -> posed ``[24, 4, 4]``.
        transl: ``[3]`` or None.

    Returns: posed points of ``xc``'s shape (differentiable w.r.t. points and field).
    """
    flat = xc.reshape(-1, 3)
    w = field.query(flat)
    blend = (w @ tfs.reshape(NUM_JOINTS, 16)[:, :12].to(w.dtype)).reshape(-1, 3, 4)
    out = (blend[..., :3] @ flat.to(w.dtype)[..., None])[..., 0] + blend[..., 3]
    if transl is not None:
        out = out + transl.to(out.dtype)
    return out.reshape(xc.shape)



def deform_jacobian(field: Any, x: torch.Tensor, tfs: torch.Tensor) -> torch.Tensor:
    """``J = d x_d / d x_c`` at ``x [M, 3]``: ``sum_j w_j R_j + sum_j (T_j x)(grad w_j)^T``
    -> ``[M, 3, 3]`` (from ``field.query_with_grad``; no gradient flows through it)."""
    with torch.no_grad():
        w, dw = field.query_with_grad(x)
        t = tfs.to(w.dtype)
        rot = t[:, :3, :3]
        xt = x.to(w.dtype)
        tx = torch.einsum("jab,mb->mja", rot, xt) + t[None, :, :3, 3]
        return torch.einsum("mj,jab->mab", w, rot) + torch.einsum("mja,mjb->mab", tx, dw)



def check_field_body(field: Any, body: BodyModel, where: str | Path) -> None:
    """A :class:`FiteError` when ``field`` was built for another body than ``body``."""
    fid = getattr(field, "body_id", "")
    if fid:
        shape = getattr(field, "meta", {}).get("body_shape", {})
        refuse_other_body(body, fid, shape, where)


def refuse_other_body(body: BodyModel, body_id: str, shape: dict[str, float],
                      path: str | Path | None = None) -> None:
    """Raise unless ``body_id`` (a field's recorded :meth:`BodyModel.fingerprint`) is
    ``body``'s; the message gives both bodies' shapes (a field is solved per shape)."""
    if body.fingerprint() == body_id:
        return
    raise FiteError("the skinning field was built for another body (or another shape of it)",
                    path=path, field="body_id",
                    expected=f"{body.fingerprint()} ({body.name}, shape {body.shape_dict()})",
                    found=f"{body_id} (shape {shape})")



def flatten_points(points: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, tuple[int, ...]]:
    p = torch.as_tensor(points)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise FiteError("wrong shape", field="points", expected="[N,3] or [B,N,3]",
                        found=str(list(p.shape)))
    return p.reshape(-1, 3), tuple(p.shape[:-1])
