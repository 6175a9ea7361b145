"""Colours carried from a coloured scan onto other points (an avatar's, posed like it)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from fite_core.errors import FiteError


def transfer_colors(points: np.ndarray, source_points: np.ndarray, source_colors: np.ndarray,
                    k: int = 4) -> np.ndarray:
    """RGBA ``[N, 4]`` float32 in [0, 1] for ``points [N, 3]``: the inverse-distance mean of
    the ``k`` nearest of ``source_points [M, 3]`` with ``source_colors [M, 3|4]`` (floats in
    [0, 1] or uint8); alpha 1 where the source has none."""
    src = np.asarray(source_points, np.float64)
    col = np.asarray(source_colors)
    if col.ndim != 2 or col.shape[0] != len(src) or col.shape[1] not in (3, 4):
        raise FiteError("colours do not match the points", field="colors",
                        expected=f"[{len(src)}, 3|4]", found=str(list(col.shape)))
    if len(src) == 0:
        raise FiteError("no coloured points to take colours from", field="colors",
                        expected=">= 1 point", found="0")
    col = col.astype(np.float64) / 255.0 if col.dtype.kind in "ui" else col.astype(np.float64)
    if col.shape[1] == 3:
        col = np.concatenate([col, np.ones((len(col), 1))], 1)
    k = max(1, min(int(k), len(src)))
    dist, idx = cKDTree(src).query(np.asarray(points, np.float64), k=k)
    dist, idx = dist.reshape(len(idx), k), idx.reshape(len(idx), k)
    w = 1.0 / np.maximum(dist, 1e-9)
    w /= w.sum(1, keepdims=True)
    return np.clip((col[idx] * w[..., None]).sum(1), 0.0, 1.0).astype(np.float32)
