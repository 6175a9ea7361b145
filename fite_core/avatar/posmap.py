"""Projection-based pose encoding (paper 3.2; docs/design.md §9).

Four orthographic views of the canonical clothed template. Each pixel of a view's position
map ("posmap") stores the POSED position of the template surface point seen there, with the
root rotation removed (the template is posed with ``pose[:3] = 0`` and no translation).
Which template point a pixel sees never changes for a subject, so the canonical template
mesh is rasterised once (triangle id + barycentrics per pixel, depth-tested) and every
frame's posmaps are a gather: the canonical surface point and skinning weights of every
covered pixel are stored once, and a frame only blends 24 joint transforms per pixel.

Views (y_rot, x_rot) in degrees, as the reference: rightfront (45, 30), rightback (135, -30),
leftback (225, 30), leftfront (315, -30); each rotates about y, then about x, and projects
orthographically with x stretched by 1.25. The reference's fixed window (x in [-1, 1], y in
[-1.25, 0.75]) assumes SMPL's coordinates; bodies here may stand on y = 0 instead, so the
window is fitted to the template: the canonical mesh's bounding-box centre maps to the image
centre and one scale makes every view fit within ``margin`` of the border.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import torch

from fite_core.body.lbs import as_batch, joint_transforms
from fite_core.errors import FiteError
from fite_core.fileio import atomic_path
from fite_core.template.package import ClothedTemplate

VIEW_NAMES: tuple[str, ...] = ("rightfront", "rightback", "leftback", "leftfront")

VIEW_ANGLES: tuple[tuple[float, float], ...] = ((45.0, 30.0), (135.0, -30.0), (225.0, 30.0),
                                                (315.0, -30.0))



@dataclasses.dataclass
class PosmapConfig:
    """How posmaps are rendered.

    Attributes:
        resolution: posmap side in pixels (256 in the paper).
        x_scale: horizontal stretch of the orthographic projection (1.25 (impl)).
        margin: the fitted window leaves this fraction of the half-width free at the border.
    """

    resolution: int = 256
    x_scale: float = 1.25
    margin: float = 0.05



def view_rotations(angles: tuple[tuple[float, float], ...] = VIEW_ANGLES) -> np.ndarray:
    """Rotation matrices ``[4, 3, 3]``: about y by y_rot, then about x by x_rot."""
    out = []
    for y_deg, x_deg in angles:
        a, b = math.radians(y_deg), math.radians(x_deg)
        ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
        out.append(rx @ ry)
    return np.stack(out).astype(np.float64)



def rasterize(
    verts: np.ndarray, faces: np.ndarray, height: int, width: int, chunk_pairs: int = 4_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Depth-tested triangle rasterisation, vectorised over triangles and their pixels.

    Args:
        verts: ``[V, 3]`` in pixel space: x (column, 0 = left edge), y (row, 0 = top edge),
            depth (larger = nearer the viewer).
        faces: ``[F, 3]``.
        height, width: image size; pixel (r, c) has its centre at (c + 0.5, r + 0.5).

    Returns:
        ``(tri_id [H, W] int64 (-1 = background), bary [H, W, 3] float32)``.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    tri = verts[faces]  # [F,3,3]
    x0, y0 = tri[:, 0, 0], tri[:, 0, 1]
    x1, y1 = tri[:, 1, 0], tri[:, 1, 1]
    x2, y2 = tri[:, 2, 0], tri[:, 2, 1]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    cmin = np.clip(np.ceil(tri[:, :, 0].min(1) - 0.5), 0, width).astype(np.int64)
    cmax = np.clip(np.floor(tri[:, :, 0].max(1) - 0.5), -1, width - 1).astype(np.int64)
    rmin = np.clip(np.ceil(tri[:, :, 1].min(1) - 0.5), 0, height).astype(np.int64)
    rmax = np.clip(np.floor(tri[:, :, 1].max(1) - 0.5), -1, height - 1).astype(np.int64)
    bw = np.maximum(cmax - cmin + 1, 0)
    bh = np.maximum(rmax - rmin + 1, 0)
    count = bw * bh
    count[np.abs(area) < 1e-12] = 0
    best_depth = np.full(height * width, -np.inf)
    best_tri = np.full(height * width, -1, dtype=np.int64)
    best_bary = np.zeros((height * width, 3))
    todo = np.nonzero(count)[0]
    csum = np.cumsum(count[todo])
    start = 0
    while start < len(todo):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + chunk_pairs, side="right"))
        stop = max(stop, start + 1)
        ids = todo[start:stop]
        cnt = count[ids]
        fid = np.repeat(ids, cnt)
        first = np.repeat(np.cumsum(cnt) - cnt, cnt)
        off = np.arange(len(fid)) - first
        col = cmin[fid] + off % bw[fid]
        row = rmin[fid] + off // bw[fid]
        px, py = col + 0.5, row + 0.5
        a = area[fid]
        w0 = ((x1[fid] - px) * (y2[fid] - py) - (x2[fid] - px) * (y1[fid] - py)) / a
        w1 = ((x2[fid] - px) * (y0[fid] - py) - (x0[fid] - px) * (y2[fid] - py)) / a
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        fid, w0, w1, w2 = fid[inside], w0[inside], w1[inside], w2[inside]
        pix = (row * width + col)[inside]
        depth = w0 * tri[fid, 0, 2] + w1 * tri[fid, 1, 2] + w2 * tri[fid, 2, 2]
        order = np.lexsort((-depth, pix))
        pix_o = pix[order]
        keep = np.ones(len(order), dtype=bool)
        keep[1:] = pix_o[1:] != pix_o[:-1]
        sel = order[keep]
        p = pix[sel]
        better = depth[sel] > best_depth[p]
        sel, p = sel[better], p[better]
        best_depth[p] = depth[sel]
        best_tri[p] = fid[sel]
        best_bary[p] = np.stack([w0[sel], w1[sel], w2[sel]], 1)
        start = stop
    return (best_tri.reshape(height, width),
            best_bary.reshape(height, width, 3).astype(np.float32))



class PosmapRenderer:
    """The four views of one subject's template: rasterised once, then posmaps by gather.

    Attributes:
        tri_id: ``[4, H, W]`` int64 triangle seen at each pixel (-1 = background).
        bary: ``[4, H, W, 3]`` barycentric coordinates there.
        centre: ``[3]`` canonical point mapped to the image centre; ``scale``: canonical units
            to normalised image units.
    """

    def __init__(self, template: ClothedTemplate, config: PosmapConfig | None = None) -> None:
        self.config = config or PosmapConfig()
        res = int(self.config.resolution)
        if res < 2:
            raise FiteError("posmap resolution too small", field="resolution",
                            expected=">= 2", found=str(res))
        self.template = template
        self.rotations = view_rotations()
        mv = np.asarray(template.mesh_vertices, dtype=np.float64)
        self.centre = 0.5 * (mv.min(0) + mv.max(0))
        q = np.einsum("kij,vj->kvi", self.rotations, mv - self.centre)
        extent = max(np.abs(q[..., 0]).max() * self.config.x_scale, np.abs(q[..., 1]).max())
        self.scale = (1.0 - self.config.margin) / max(extent, 1e-9)
        tri_ids, barys = [], []
        for k in range(4):
            uvd = self._project_np(mv, k)
            pix = np.stack([(uvd[:, 0] + 1) * 0.5 * res, (1 - uvd[:, 1]) * 0.5 * res,
                            uvd[:, 2]], 1)
            t, b = rasterize(pix, template.mesh_faces, res, res)
            tri_ids.append(t)
            barys.append(b)
        self.tri_id = np.stack(tri_ids)
        self.bary = np.stack(barys)
        flat = self.tri_id.reshape(-1)
        covered = flat >= 0
        faces = np.asarray(template.mesh_faces, dtype=np.int64)
        vid = faces[flat[covered]]  # [P,3]
        bc = self.bary.reshape(-1, 3)[covered][:, :, None].astype(np.float64)
        pts = (np.asarray(template.mesh_vertices, dtype=np.float64)[vid] * bc).sum(1)
        w = (np.asarray(template.mesh_weights, dtype=np.float64)[vid] * bc).sum(1)
        self._pix = torch.as_tensor(np.nonzero(covered)[0])
        self._pix_p = torch.as_tensor(pts.astype(np.float32))  # [P,3]
        self._pix_w = torch.as_tensor(w.astype(np.float32))  # [P,24]
        self._joints = torch.as_tensor(np.asarray(template.body_joints, dtype=np.float32))
        self._canon = torch.as_tensor(np.asarray(template.canonical_pose, dtype=np.float32))
        ph = torch.cat([self._pix_p, torch.ones(len(self._pix_p), 1)], 1)  # [P,4]
        q = (self._pix_w[:, :, None] * ph[:, None, :]).reshape(-1, 96)  # [P, 24*4]
        self._pix_qt = q.t().contiguous()  # [96, P]
        hw = res * res
        view, local = self._pix // hw, self._pix % hw
        # flat position of (pixel, channel) in [4, 3, H, W], channel-major per batch row
        self._pix_pos = torch.cat([view * 3 * hw + c * hw + local for c in range(3)])  # [3P]
        t_can, _ = joint_transforms(self._canon[None], self._joints, template.parents)
        self._canon_inv = torch.linalg.inv(t_can[0])  # [24,4,4]

    def to(self, device: str | torch.device) -> PosmapRenderer:
        """Move the per-pixel tables to ``device`` (posmaps are then made there); returns self."""
        for name in ("_pix_qt", "_pix_pos", "_joints", "_canon_inv"):
            setattr(self, name, getattr(self, name).to(device))
        return self

    @property
    def resolution(self) -> int:
        return int(self.config.resolution)

    def coverage(self) -> float:
        """Fraction of pixels that see the template (all four views)."""
        return float((self.tri_id >= 0).mean())

    def _project_np(self, points: np.ndarray, view: int) -> np.ndarray:
        q = (np.asarray(points, dtype=np.float64) - self.centre) @ self.rotations[view].T
        return np.stack([q[:, 0] * self.config.x_scale * self.scale, q[:, 1] * self.scale,
                         q[:, 2] * self.scale], 1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Normalised image coordinates ``[4, N, 2]`` of canonical points ``[N, 3]``, in
        ``torch.nn.functional.grid_sample``'s convention (x: -1 left .. 1 right, y: -1 top ..
        1 bottom, ``align_corners=False``)."""
        out = []
        for k in range(4):
            uvd = self._project_np(points, k)
            out.append(np.stack([uvd[:, 0], -uvd[:, 1]], 1))
        return np.stack(out).astype(np.float32)

    def posmaps(self, poses: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Posmaps ``[B, 4, 3, H, W]`` for ``poses [B, 72]`` (or ``[72]`` -> ``[1, ...]``):
        each covered pixel holds the LBS-posed position of the canonical surface point it
        shows (pose with the root rotation removed, no translation); background is 0."""
        poses = as_batch(torch.as_tensor(poses, dtype=torch.float32), 72, "pose").clone()
        poses[:, :3] = 0.0
        dev = poses.device
        b, res = poses.shape[0], self.resolution
        t_pose, _ = joint_transforms(poses, self._joints.to(dev), self.template.parents)
        t = t_pose @ self._canon_inv.to(dev)  # [B,24,4,4] canonical -> pose
        # posed[p, i] = sum_{j,m} T[j,i,m] w[p,j] ph[p,m]: one GEMM [3B, 96] x [96, P]
        tm = t[:, :, :3, :].permute(0, 2, 1, 3).reshape(3 * b, 96)
        vals = (tm @ self._pix_qt.to(dev)).reshape(b, -1)  # [B, 3P], channel-major
        out = torch.zeros(b, 4 * 3 * res * res, dtype=vals.dtype, device=dev)
        out.index_copy_(1, self._pix_pos.to(dev), vals)
        return out.view(b, 4, 3, res, res)

    def canonical_pixel_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per covered pixel: ``(flat index into [4*H*W] [P], canonical point [P,3],
        interpolated skinning weights [P,24])``."""
        return self._pix.numpy(), self._pix_p.numpy(), self._pix_w.numpy()



def posmap_image(posmaps: torch.Tensor | np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """The four posmaps ``[4, 3, H, W]`` side by side as an RGB image ``[H, 4W, 3]`` in
    [0, 1]: each channel normalised over the covered pixels (``mask [4, H, W]``, default:
    non-zero pixels); background black."""
    pm = np.asarray(posmaps.detach().cpu() if isinstance(posmaps, torch.Tensor) else posmaps,
                    dtype=np.float64)
    if pm.ndim != 4 or pm.shape[1] != 3:
        raise FiteError("wrong shape", field="posmaps", expected="[4,3,H,W]",
                        found=str(list(pm.shape)))
    if mask is None:
        mask = np.abs(pm).sum(1) > 0
    img = np.zeros_like(pm)
    for c in range(3):
        vals = pm[:, c][mask]
        if vals.size:
            lo, hi = vals.min(), vals.max()
            img[:, c] = np.where(mask, (pm[:, c] - lo) / max(hi - lo, 1e-9), 0.0)
    return np.concatenate(list(img.transpose(0, 2, 3, 1)), axis=1).clip(0, 1)



def save_posmap_png(path: str | Path, posmaps: torch.Tensor | np.ndarray,
                    mask: np.ndarray | None = None) -> None:
    """Write one frame's posmaps ``[4, 3, H, W]`` as a PNG strip (atomically)."""
    import matplotlib.image

    img = (posmap_image(posmaps, mask) * 255).round().astype(np.uint8)
    with atomic_path(path) as tmp:
        matplotlib.image.imsave(tmp, img, format="png")
