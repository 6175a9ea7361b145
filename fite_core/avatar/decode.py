"""Stage two's forward pass: a subject's fixed data and the decoding of its points (paper 3.2,
A.1; docs/design.md §9).

For each template point ``p`` (canonical) with skinning weights ``w`` and learned geometric
feature ``z`` (64 values per point per subject), and a pose with per-point blended LBS
transform ``(R, t)``:

    point  = R (p + 0.005 C(z)) + t + R (0.01 r) + transl
    normal = normalise(R n)

where ``(r, n) = D([pose feature, z, p])`` and the pose feature is sampled from the four
view U-Nets at the point's projected pixel.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fite_core.avatar.config import CORRECTION_SCALE, OFFSET_SCALE
from fite_core.avatar.networks import AvatarNets
from fite_core.avatar.posmap import PosmapConfig, PosmapRenderer
from fite_core.body.lbs import pose_points, relative_transforms
from fite_core.errors import FiteError
from fite_core.geometry.rotations import rotate
from fite_core.template.package import ClothedTemplate


class SubjectState:
    """One subject's fixed data: template, renderer, model points and their projections.

    Tensors (on ``device``): ``points [N,3]``, ``normals [N,3]``, ``weights [N,24]``,
    ``uv [4,N,2]``, ``joints [24,3]``, ``canonical_pose [72]``.
    """

    def __init__(self, name: str, template: ClothedTemplate, point_index: np.ndarray,
                 posmap_config: PosmapConfig, device: torch.device) -> None:
        self.name = name
        self.template = template
        self.device = device
        self.point_index = np.asarray(point_index, dtype=np.int64)
        self.renderer = PosmapRenderer(template, posmap_config).to(device)
        pts = np.asarray(template.points, dtype=np.float32)[self.point_index]
        self.points_np = pts
        self.points = torch.as_tensor(pts, device=device)
        self.normals = torch.as_tensor(
            np.asarray(template.normals, dtype=np.float32)[self.point_index], device=device)
        self.weights = torch.as_tensor(
            np.asarray(template.point_weights, dtype=np.float32)[self.point_index], device=device)
        self.uv = torch.as_tensor(self.renderer.project(pts), device=device)
        self.joints = torch.as_tensor(np.asarray(template.body_joints, dtype=np.float32),
                                      device=device)
        self.canonical_pose = torch.as_tensor(
            np.asarray(template.canonical_pose, dtype=np.float32), device=device)
        self.parents = np.asarray(template.parents, dtype=np.int64)
        self._neighbours: torch.Tensor | None = None

    @property
    def neighbours(self) -> torch.Tensor:
        """The model points' neighbours for the offset smoothness term ``[N,K]``
        (:func:`~fite_core.avatar.losses.same_side_neighbours`), found once."""
        if self._neighbours is None:
            from fite_core.avatar.losses import same_side_neighbours

            idx = same_side_neighbours(self.points_np, self.normals.cpu().numpy())
            self._neighbours = torch.as_tensor(idx, device=self.device)
        return self._neighbours

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def posmaps(self, poses: torch.Tensor) -> torch.Tensor:
        """``[B, 4, 3, H, W]`` for ``poses [B, 72]`` (root rotation removed inside)."""
        return self.renderer.posmaps(poses.to(self.device))

    def transforms(self, poses: torch.Tensor) -> torch.Tensor:
        """Canonical-to-pose joint transforms ``[B, 24, 4, 4]`` (full pose, no transl)."""
        return relative_transforms(poses, self.canonical_pose, self.joints, self.parents)



def decode_points(
    nets: AvatarNets,
    subject: SubjectState,
    features: torch.Tensor,
    poses: torch.Tensor,
    transl: torch.Tensor,
    index: torch.Tensor | None = None,
    canon: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    uv: torch.Tensor | None = None,
    chunk_rows: int | None = None,
    dtype: torch.dtype = torch.float32,
) -> dict[str, torch.Tensor]:
    """Run the model for one subject.

    Args:
        features: geometric features ``[N, 64]`` of the subject's model points (or of the
            points given by ``canon``/``weights``/``uv``, e.g. mesh vertices).
        poses, transl: ``[B, 72]``, ``[B, 3]``.
        index: optional ``[K]`` subset of the points.
        chunk_rows: rows of the decoder per call at inference (default: 131 072 in float32,
            8 192 in bfloat16, whose elementwise softplus runs faster on rows that stay in
            the cache).
        dtype: the precision of the U-Nets and the decoder
            (:func:`fite_core.device.resolve_precision`): at inference the decoder runs
            on its folded weights in it, in training both run under autocast; posing, the
            correction and the outputs stay float32.

    Returns:
        dict with ``points [B,K,3]``, ``normals [B,K,3]`` (unit), ``offset [B,K,3]`` (the
        scaled residual ``0.01 r`` in canonical orientation) and ``correction [K,3]``
        (``0.005 C(z)``).
    """
    canon = subject.points if canon is None else canon
    weights = subject.weights if weights is None else weights
    uv = subject.uv if uv is None else uv
    if index is not None:
        canon, weights, uv, features = canon[index], weights[index], uv[:, index], features[index]
    b, n = poses.shape[0], canon.shape[0]
    posmaps = subject.posmaps(poses)
    training = torch.is_grad_enabled()
    low = dtype != torch.float32
    with torch.autocast(posmaps.device.type, dtype=dtype, enabled=low):
        pose_feat = nets.pose_features(posmaps, uv)  # [B,N,64]
    work = dtype if low and not training else torch.float32
    static = torch.cat([features, canon], 1).to(work)  # [N,67]
    rows = torch.cat([pose_feat.to(work), static[None].expand(b, -1, -1)], 2).reshape(b * n, -1)
    if training:
        with torch.autocast(rows.device.type, dtype=dtype, enabled=low):
            r, nrm = nets.decoder(rows)
        r, nrm = r.float(), nrm.float()
    else:
        step = chunk_rows or (8192 if low else 1 << 17)
        parts = [nets.decoder.infer(rows[i:i + step], work)
                 for i in range(0, rows.shape[0], step)]
        r = torch.cat([p[0] for p in parts])
        nrm = torch.cat([p[1] for p in parts])
    r = r.view(b, n, 3) * OFFSET_SCALE
    nrm = nrm.view(b, n, 3)
    corr = nets.correction(features) * CORRECTION_SCALE  # [N,3]
    t = subject.transforms(poses)  # [B,24,4,4]
    a = (weights @ t.reshape(b, 24, 16)).reshape(b, n, 4, 4)
    rot, trn = a[..., :3, :3], a[..., :3, 3]
    base = canon + corr
    pts = rotate(rot, base[None] + r) + trn
    pts = pts + transl[:, None]
    nrm_w = rotate(rot, nrm)
    nrm_w = nrm_w / nrm_w.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return {"points": pts, "normals": nrm_w, "offset": r, "correction": corr}



def lbs_template(subject: SubjectState, poses: torch.Tensor, transl: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The LBS-posed template points alone (the baseline): ``(points, normals) [B,N,3]``."""
    pts, nrm = pose_points(subject.points, subject.weights, subject.transforms(poses), transl,
                           subject.normals)
    assert nrm is not None
    return pts, nrm



def check_motion(poses: Any, transl: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate ``poses [T,72]`` and ``transl [T,3]`` (FiteError on shape or NaN)."""
    p = np.asarray(poses, dtype=np.float32)
    t = np.asarray(transl, dtype=np.float32) if transl is not None else np.zeros(
        (len(p) if p.ndim == 2 else 1, 3), np.float32)
    if p.ndim == 1 and p.shape[0] == 72:
        p = p[None]
    if t.ndim == 1 and t.shape[0] == 3:
        t = t[None]
    if p.ndim != 2 or p.shape[1] != 72:
        raise FiteError("wrong shape", field="poses", expected="[T,72]", found=str(list(p.shape)))
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] != p.shape[0]:
        raise FiteError("wrong shape", field="transl", expected=f"[{p.shape[0]},3]",
                        found=str(list(t.shape)))
    for name, arr in (("poses", p), ("transl", t)):
        if not np.isfinite(arr).all():
            raise FiteError("non-finite values", field=name, expected="finite numbers",
                            found=f"{int((~np.isfinite(arr)).sum())} NaN/inf")
    return torch.from_numpy(p.copy()), torch.from_numpy(t.copy())
