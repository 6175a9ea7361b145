"""Which template points a model uses, and features carried between point sets by kNN
inverse-distance weighting (paper A.6).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fite_core.template.package import ClothedTemplate


def model_point_index(template: ClothedTemplate, num_points: int, seed: int) -> np.ndarray:
    """The template points a model uses: all, or a fixed random subset (sorted) ``[N]``."""
    n = template.num_points
    if num_points <= 0 or num_points >= n:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng([seed, 7])
    return np.sort(rng.choice(n, size=num_points, replace=False)).astype(np.int64)



def idw_weights(src_points: np.ndarray, dst_points: np.ndarray, k: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``dst_points [M, 3]``: its ``k`` nearest ``src_points`` (indices ``[M, k]``)
    and their normalised inverse-distance weights ``[M, k]``."""
    from scipy.spatial import cKDTree

    k = max(1, min(k, len(src_points)))
    dist, idx = cKDTree(src_points).query(dst_points, k=k)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    w = 1.0 / np.maximum(dist, 1e-8)
    return idx, w / w.sum(1, keepdims=True)


def idw_features(src_points: np.ndarray, src_feats: np.ndarray, dst_points: np.ndarray,
                 k: int = 16) -> np.ndarray:
    """Inverse-distance-weighted kNN transfer ``[M, C]`` of ``src_feats [N, C]`` at
    ``src_points [N, 3]`` to ``dst_points [M, 3]``."""
    idx, w = idw_weights(src_points, dst_points, k)
    return (src_feats[idx] * w[..., None]).sum(1).astype(np.float32)


def carry_to_body(points: np.ndarray, from_body: np.ndarray, to_body: np.ndarray,
                  k: int = 4) -> np.ndarray:
    """Points ``[M, 3]`` near the canonical body ``from_body [V, 3]`` moved with it onto
    another shape of the same body, ``to_body [V, 3]`` (same vertex order): each point moves
    by the inverse-distance mean displacement of its ``k`` nearest vertices. Bodies with
    different vertex counts (another body model) leave the points where they are."""
    if from_body.shape != to_body.shape:
        return np.asarray(points, dtype=np.float32)
    idx, w = idw_weights(from_body, points, k)
    shift = ((to_body - from_body)[idx] * w[..., None]).sum(1)
    return (points + shift).astype(np.float32)


def features_from_subjects(sources: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                           dst_points: np.ndarray, dst_body: np.ndarray, k: int = 16
                           ) -> np.ndarray:
    """Paper A.6's initial features ``[M, C]`` of a new template's points: per trained
    subject, kNN (``k``) inverse-distance interpolation of its features, then the mean over
    subjects.

    ``sources``: per subject ``(points [N, 3], features [N, C], body_vertices [V, 3])``, all in
    that subject's canonical pose; ``dst_points [M, 3]`` and ``dst_body [V, 3]`` the same for
    the new template. Each subject is queried at the new points carried onto its own body
    shape (:func:`carry_to_body`), so a taller subject's hem features land on the new
    subject's hem rather than at its knees.
    """
    if not sources:
        raise ValueError("features_from_subjects needs at least one subject")
    out = [idw_features(pts, feats, carry_to_body(dst_points, dst_body, body), k=k)
           for pts, feats, body in sources]
    return np.mean(out, axis=0).astype(np.float32)
