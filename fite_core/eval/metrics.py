"""Evaluation metrics (docs/design.md §10, paper A.4 Eqs. 6-7).

Distances are divided by the ground truth's bounding-box diagonal. ``d_cham`` is the mean of
the two mean squared nearest-neighbour distances (the printed Eq. (6) halved; tables report it
x 1e5); ``s_cos`` is the mean of the two ``|mean dot|`` of matched normals.

:func:`paper_metrics` is the published error protocol as a second metric: both point sets
turned into screened Poisson surfaces first, then sampled (``fite eval --protocol paper``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from fite_core.errors import FiteError
from fite_core.geometry.mesh import face_normals, sample_mesh_surface
from fite_core.geometry.poisson import POISSON_DEPTH, poisson_surface


def _points(a: Any, field: str) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise FiteError("wrong shape", field=field, expected="[N,3] with N >= 1",
                        found=str(list(arr.shape)))
    if not np.isfinite(arr).all():
        raise FiteError("non-finite values", field=field, expected="finite numbers",
                        found=f"{int((~np.isfinite(arr)).sum())} NaN/inf")
    return arr



def _unit(n: np.ndarray) -> np.ndarray:
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)



def bbox_diagonal(points: Any) -> float:
    """Length of the axis-aligned bounding-box diagonal of ``points [N,3]``."""
    p = _points(points, "points")
    return float(np.linalg.norm(p.max(0) - p.min(0)))



def point_metrics(
    pred_pts: Any, pred_n: Any, gt_pts: Any, gt_n: Any, diag: float | None = None
) -> dict[str, float]:
    """Chamfer-L2 and normal cosine similarity between two oriented point sets.

    Args:
        pred_pts: ``[N,3]`` predicted points; pred_n: ``[N,3]`` their normals.
        gt_pts: ``[M,3]`` ground-truth points; gt_n: ``[M,3]`` their normals.
        diag: the length distances are divided by; default the ground truth's bbox diagonal.

    Returns:
        ``{"d_cham", "s_cos", "pred_to_gt", "gt_to_pred", "diag"}``: ``pred_to_gt`` is the
        mean squared normalised distance from each predicted point to its nearest ground-truth
        point (``gt_to_pred`` the other way), ``d_cham`` their mean (NOT x 1e5), ``s_cos`` the
        mean of ``|mean(n_pred . n_gt')|`` and ``|mean(n_gt . n_pred')|`` over nearest pairs.
    """
    p = _points(pred_pts, "pred_pts")
    g = _points(gt_pts, "gt_pts")
    pn = _unit(_points(pred_n, "pred_n"))
    gn = _unit(_points(gt_n, "gt_n"))
    if len(pn) != len(p) or len(gn) != len(g):
        raise FiteError("normals and points differ in count", field="pred_n/gt_n",
                        expected=f"{len(p)} and {len(g)}", found=f"{len(pn)} and {len(gn)}")
    d = bbox_diagonal(g) if diag is None else float(diag)
    if not d > 0:
        raise FiteError("degenerate normalisation length", field="diag", expected="> 0",
                        found=str(d))
    d_pg, i_pg = cKDTree(g).query(p, k=1, workers=-1)
    d_gp, i_gp = cKDTree(p).query(g, k=1, workers=-1)
    pred_to_gt = float(np.mean((d_pg / d) ** 2))
    gt_to_pred = float(np.mean((d_gp / d) ** 2))
    cos_pg = abs(float(np.mean(np.einsum("ij,ij->i", pn, gn[i_pg]))))
    cos_gp = abs(float(np.mean(np.einsum("ij,ij->i", gn, pn[i_gp]))))
    return {
        "d_cham": 0.5 * (pred_to_gt + gt_to_pred),
        "s_cos": 0.5 * (cos_pg + cos_gp),
        "pred_to_gt": pred_to_gt,
        "gt_to_pred": gt_to_pred,
        "diag": d,
    }



def mesh_metrics(
    pred_v: Any, pred_f: Any, gt_v: Any, gt_f: Any, n: int = 200000, seed: int = 0
) -> dict[str, float]:
    """:func:`point_metrics` on ``n`` area-uniform samples of each mesh, with face normals.

    ``pred_v [V,3], pred_f [F,3]``, ``gt_v [V',3], gt_f [F',3]``; distances are divided by the
    bounding-box diagonal of the ground-truth vertices. Adds ``"n"`` to the result.
    """
    pv, gv = _points(pred_v, "pred_v"), _points(gt_v, "gt_v")
    pf = np.asarray(pred_f, dtype=np.int64)
    gf = np.asarray(gt_f, dtype=np.int64)
    for name, f, v in (("pred_f", pf, pv), ("gt_f", gf, gv)):
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise FiteError("wrong shape", field=name, expected="[F,3] with F >= 1",
                            found=str(list(f.shape)))
        if f.min() < 0 or f.max() >= len(v):
            raise FiteError("face index out of range", field=name, expected=f"0..{len(v) - 1}",
                            found=f"{f.min()}..{f.max()}")
    pp, pfi, _ = sample_mesh_surface(pv, pf, n, seed=seed)
    gp, gfi, _ = sample_mesh_surface(gv, gf, n, seed=seed + 1)
    out = point_metrics(pp, face_normals(pv, pf)[pfi], gp, face_normals(gv, gf)[gfi],
                        diag=bbox_diagonal(gv))
    out["n"] = int(n)
    return out



def uniformity_cv(points: Any) -> float:
    """Coefficient of variation (std / mean) of each point's nearest-neighbour distance.

    ``points [N,3]``, N >= 2. 0 for a perfectly even spacing; larger = clumpier.
    """
    p = _points(points, "points")
    if len(p) < 2:
        raise FiteError("too few points", field="points", expected=">= 2", found=str(len(p)))
    dist, _ = cKDTree(p).query(p, k=2, workers=-1)
    nn = dist[:, 1]
    mean = float(nn.mean())
    if mean <= 0:
        return float("inf")
    return float(nn.std() / mean)



def mesh_point_metrics(vertices: np.ndarray, faces: np.ndarray, gt_points: np.ndarray,
                       gt_normals: np.ndarray, samples: int = 200_000, seed: int = 0
                       ) -> dict[str, float]:
    """:func:`fite_core.eval.metrics.point_metrics` of ``samples`` area-uniform surface samples
    of a mesh (``vertices [V,3]``, ``faces [F,3]``; face normals) against a scan's oriented
    points ``[M,3]`` (docs/design.md §10: 200k samples on a mesh)."""
    pts, fidx, _ = sample_mesh_surface(vertices, faces, samples, seed=seed)
    return point_metrics(pts, face_normals(vertices, faces)[fidx], gt_points, gt_normals)


def flipped_area_fraction(vertices: np.ndarray, reference: np.ndarray, faces: np.ndarray
                          ) -> float:
    """The share of a mesh's area whose faces are turned over against the same faces of a
    reference pose of the mesh: ``vertices``, ``reference [V,3]`` (e.g. stage two's mesh
    output and the same mesh posed by plain LBS), ``faces [F,3]``. A fold that the offsets
    put into a surface shows here; 0 for a mesh that only bends smoothly."""
    v = _points(vertices, "vertices").astype(np.float64)
    r = _points(reference, "reference").astype(np.float64)
    if v.shape != r.shape:
        raise FiteError("meshes differ", field="reference", expected=str(list(v.shape)),
                        found=str(list(r.shape)))
    cross = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    ref = face_normals(r, faces)
    area = np.linalg.norm(cross, axis=1)
    total = float(area.sum())
    if total <= 0:
        return 0.0
    return float(area[(cross * ref).sum(1) < 0].sum() / total)


PAPER_SAMPLES = 200_000
"""Surface samples per Poisson mesh in the paper's protocol."""
PAPER_POISSON_DEPTH = POISSON_DEPTH


def poisson_samples(points: np.ndarray, normals: np.ndarray, samples: int = PAPER_SAMPLES,
                    depth: int = PAPER_POISSON_DEPTH, seed: int = 0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``samples`` area-uniform points ``[S, 3]`` and their face normals on the screened
    Poisson surface of oriented points."""
    v, f = poisson_surface(points, normals, depth)
    pts, fidx, _ = sample_mesh_surface(v, f, samples, seed=seed)
    return pts.astype(np.float32), face_normals(v, f)[fidx].astype(np.float32)


def paper_metrics(pred_pts: np.ndarray, pred_n: np.ndarray, gt_pts: np.ndarray,
                  gt_n: np.ndarray, samples: int = PAPER_SAMPLES,
                  depth: int = PAPER_POISSON_DEPTH, seed: int = 0,
                  gt_samples: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, float]:
    """The paper's error protocol: screened Poisson surfaces of the prediction and of the
    ground truth, ``samples`` points on each, then :func:`point_metrics` (squared distances
    over the ground truth's bounding-box diagonal, averaged over both directions).
    ``gt_samples``: the ground truth's samples when already made (the same scan for every
    model)."""
    gs, gsn = gt_samples if gt_samples is not None else poisson_samples(
        gt_pts, gt_n, samples, depth, seed)
    ps, psn = poisson_samples(pred_pts, pred_n, samples, depth, seed + 1)
    return point_metrics(ps, psn, gs, gsn, diag=bbox_diagonal(_points(gt_pts, "gt_pts")))
