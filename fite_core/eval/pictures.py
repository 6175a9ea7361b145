"""Pictures for inspecting a model: colour ramps, a loss curve, posmaps, a field slice.

Plain RGBA float arrays in [0, 1] (images with row 0 at the top), for any viewer: the
Blender extension copies them into images and colour attributes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fite_core.avatar.posmap import posmap_image

#: The ends and middle of :func:`weight_colors`' ramp (RGB).
RAMP_LOW = (0.05, 0.15, 0.8)
RAMP_MID = (1.0, 1.0, 1.0)
RAMP_HIGH = (0.85, 0.1, 0.05)
LOSS_BACKGROUND = 0.08
LOSS_MIDLINE = 0.15
LOSS_LINE = (0.95, 0.6, 0.15)


def weight_colors(values: np.ndarray) -> np.ndarray:
    """A blue-white-red ramp: ``values [N]`` in [0, 1] (clipped) -> RGBA ``[N, 4]`` float32."""
    v = np.clip(np.asarray(values, np.float32).reshape(-1), 0.0, 1.0)[:, None]
    low, mid, high = (np.array(c, np.float32) for c in (RAMP_LOW, RAMP_MID, RAMP_HIGH))
    rgb = np.where(v < 0.5, low + (mid - low) * (v * 2), mid + (high - mid) * (v * 2 - 1))
    return np.concatenate([rgb, np.ones_like(v)], 1)


def pca_colors(features: np.ndarray) -> np.ndarray:
    """The first three principal components of ``features [N, C]`` as RGBA ``[N, 4]``
    float32 (each component stretched between its 2nd and 98th percentile)."""
    f = np.asarray(features, np.float64)
    f = f - f.mean(0)
    _, _, vt = np.linalg.svd(f, full_matrices=False)
    proj = f @ vt[:3].T
    if proj.shape[1] < 3:
        proj = np.pad(proj, ((0, 0), (0, 3 - proj.shape[1])))
    lo, hi = np.percentile(proj, 2, 0), np.percentile(proj, 98, 0)
    rgb = np.clip((proj - lo) / np.maximum(hi - lo, 1e-12), 0, 1)
    return np.concatenate([rgb, np.ones((len(rgb), 1))], 1).astype(np.float32)


def loss_curve_pixels(steps: list[int] | np.ndarray, losses: list[float] | np.ndarray,
                      width: int = 256, height: int = 128) -> np.ndarray:
    """A loss curve, ``log10(loss)`` over ``steps`` (both ``[K]``), as RGBA pixels
    ``[height, width, 4]`` float32, row 0 at the top: dark background, a grey middle line,
    the curve drawn column by column (connected vertically)."""
    img = np.zeros((height, width, 4), np.float32)
    img[..., :3], img[..., 3] = LOSS_BACKGROUND, 1.0
    img[height // 2, :, :3] = LOSS_MIDLINE
    vals = np.log10(np.maximum(np.asarray(losses, np.float64), 1e-12))
    if len(vals) < 2:
        return img
    x = np.asarray(steps, np.float64)
    xs = (x - x.min()) / max(x.max() - x.min(), 1e-9) * (width - 1)
    lo, hi = vals.min(), vals.max()
    ys = (1.0 - (vals - lo) / max(hi - lo, 1e-9)) * (height - 1)
    y = np.round(np.interp(np.arange(width), xs, ys)).astype(np.int64)  # [width]
    prev = np.concatenate([y[:1], y[:-1]])
    rows = np.arange(height)[:, None]
    on = (rows >= np.minimum(y, prev)) & (rows <= np.maximum(y, prev))  # [height, width]
    img[on, :3] = LOSS_LINE
    return img


def posmap_pictures(posmaps: Any) -> list[np.ndarray]:
    """A frame's four posmaps ``[4, 3, H, W]`` (array or tensor) -> four RGBA images
    ``[H, W, 4]`` float32 (positions normalised per channel over the covered pixels of all
    four, as :func:`fite_core.avatar.posmap.posmap_image`; uncovered pixels black)."""
    strip = posmap_image(posmaps).astype(np.float32)  # [H, 4W, 3]
    alpha = np.ones(strip.shape[:2] + (1,), np.float32)
    return np.split(np.concatenate([strip, alpha], 2), 4, axis=1)


def slice_points(body_vertices: np.ndarray, axis: str, offset: float, res: int) -> np.ndarray:
    """A square grid of ``res x res`` points ``[res*res, 3]`` (float32, row-major, row 0 at
    the top) through the centre of ``body_vertices [V, 3]``'s bounding box, normal to
    ``axis`` ("X", "Y" or "Z") and moved ``offset`` metres along it; the square spans 1.1
    times the box's largest side, the lower of the two other axes across, the higher up."""
    verts = np.asarray(body_vertices, np.float32)
    lo, hi = verts.min(0), verts.max(0)
    centre, half = (lo + hi) / 2, float((hi - lo).max()) * 0.55
    a = {"X": 0, "Y": 1, "Z": 2}[axis]
    u_ax, v_ax = [i for i in range(3) if i != a]
    g = np.linspace(-half, half, res, dtype=np.float32)
    uu, vv = np.meshgrid(g, g[::-1])
    pts = np.tile(centre, (res * res, 1)).astype(np.float32)
    pts[:, u_ax] += uu.reshape(-1)
    pts[:, v_ax] += vv.reshape(-1)
    pts[:, a] += offset
    return pts


def field_slice_image(field: Any, body_vertices: np.ndarray, joint: int, axis: str,
                      offset: float, res: int = 128) -> np.ndarray:
    """The weight of ``joint`` in a skinning field (anything with ``query(points [N, 3]
    tensor) -> weights [N, J]``) on :func:`slice_points`, as a :func:`weight_colors` image
    ``[res, res, 4]``."""
    import torch

    pts = slice_points(body_vertices, axis, offset, res)
    with torch.no_grad():
        w = field.query(torch.as_tensor(pts))
    vals = np.asarray(w[..., joint].reshape(res, res).cpu().numpy(), np.float32)
    return weight_colors(vals.reshape(-1)).reshape(res, res, 4)
