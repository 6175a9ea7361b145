"""How well a body fit matches the truth: surface distance, joint error, height error.

For scans made from a known body (synthetic scans, :func:`fite_core.eval.fitting.fit_errors`)
the fitted posed body is compared with the true posed body:

- ``surface_m``: the mean two-sided surface distance, the mean of (true samples -> fitted
  surface) and (fitted samples -> true surface), each over ``samples`` area-uniform points;
- ``joint_m``: the mean distance between fitted and true posed joints (24);
- ``height_m``: the difference of the two rest bodies' heights (fitted minus true).
"""

from __future__ import annotations

import numpy as np

from fite_core.body.lbs import pose_body
from fite_core.body.model import BodyModel
from fite_core.geometry.mesh import sample_mesh_surface


def _one_way(a: np.ndarray, faces_a: np.ndarray, b: np.ndarray, faces_b: np.ndarray,
             samples: int, seed: int) -> float:
    import igl

    pts, _, _ = sample_mesh_surface(a, faces_a, samples, seed=seed)
    d2, _, _ = igl.point_mesh_squared_distance(pts.astype(np.float64), b.astype(np.float64),
                                               faces_b.astype(np.int64))
    return float(np.sqrt(d2).mean())


def fit_errors(fit_body: BodyModel, fit_pose: np.ndarray, fit_transl: np.ndarray,
               true_body: BodyModel, true_pose: np.ndarray, true_transl: np.ndarray,
               samples: int = 20000, seed: int = 0) -> dict[str, float]:
    """Errors of one fit (see the module docstring); poses ``[72]``, translations ``[3]``."""
    fit = pose_body(fit_body, np.asarray(fit_pose)[None], np.asarray(fit_transl)[None])
    true = pose_body(true_body, np.asarray(true_pose)[None], np.asarray(true_transl)[None])
    fv, tv = fit.vertices[0].numpy(), true.vertices[0].numpy()
    surface = 0.5 * (_one_way(tv, true_body.faces, fv, fit_body.faces, samples, seed)
                     + _one_way(fv, fit_body.faces, tv, true_body.faces, samples, seed + 1))
    joints = np.linalg.norm(fit.joints[0].numpy() - true.joints[0].numpy(), axis=1)
    return {"surface_m": surface, "joint_m": float(joints.mean()),
            "joint_max_m": float(joints.max()),
            "height_m": fit_body.height() - true_body.height()}
