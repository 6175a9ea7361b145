"""Which template points a model uses, and features carried between point sets by kNN
inverse-distance weighting (paper A.6).
"""

from __future__ import annotations

import numpy as np

from fite_core.template.package import ClothedTemplate


def model_point_index(template: ClothedTemplate, num_points: int, seed: int) -> np.ndarray:
    """The template points a model uses: all, or a fixed random subset (sorted) ``[N]``."""
    n = template.num_points
    if num_points <= 0 or num_points >= n:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng([seed, 7])
    return np.sort(rng.choice(n, size=num_points, replace=False)).astype(np.int64)



def idw_features(src_points: np.ndarray, src_feats: np.ndarray, dst_points: np.ndarray,
                 k: int = 16) -> np.ndarray:
    """Inverse-distance-weighted kNN transfer ``[M, C]`` of ``src_feats [N, C]`` at
    ``src_points [N, 3]`` to ``dst_points [M, 3]``."""
    from scipy.spatial import cKDTree

    k = max(1, min(k, len(src_points)))
    dist, idx = cKDTree(src_points).query(dst_points, k=k)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    w = 1.0 / np.maximum(dist, 1e-8)
    w /= w.sum(1, keepdims=True)
    return (src_feats[idx] * w[..., None]).sum(1).astype(np.float32)
