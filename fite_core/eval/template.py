"""How close a stage-one template comes to the scans when posed by LBS alone."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fite_core.body.lbs import canonical_to_posed_transforms, pose_points
from fite_core.body.model import LIMB_ENDS, BodyModel
from fite_core.data.subject import select_frames
from fite_core.errors import FiteError
from fite_core.template.package import ClothedTemplate

# ----------------------------------------------------------------------------- evaluation


def pose_canonical_points(body: BodyModel, points: np.ndarray, normals: np.ndarray | None,
                          weights: np.ndarray, pose: np.ndarray, transl: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray | None]:
    """LBS of canonical points ``[N,3]`` (normals ``[N,3]`` or None, weights ``[N,24]``) to
    one frame's ``pose [72]`` + ``transl [3]``. Returns posed ``(points [N,3], normals
    [N,3] or None)``."""
    def t32(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a, np.float32))

    out, n = pose_points(t32(points), t32(weights), canonical_to_posed_transforms(body, pose),
                         t32(transl).reshape(1, 3), None if normals is None else t32(normals))
    return out[0].numpy(), None if n is None else n[0].numpy()


REACHES: dict[str, tuple[int, int, tuple[int, ...]]] = {
    **{name: (a, b, (a, b)) for name, (a, b) in LIMB_ENDS.items()}, "head": (12, 15, (15,)),
}
"""The limb ends measured: ``name -> (bone start joint, end joint, the joints whose body
vertices make the limb end)``: the hands and feet, and the head."""

def limb_end_errors(body: BodyModel, pose: np.ndarray, transl: np.ndarray,
                    points: np.ndarray, scan: np.ndarray) -> dict[str, float]:
    """How much farther (metres; negative: shorter) each limb end of :data:`REACHES` reaches in
    the posed template's mesh vertices ``points [N,3]`` than in the scan mesh's vertices
    ``scan [M,3]``, for one frame of ``body`` in ``pose [72]``, ``transl [3]`` (mesh
    vertices: dense where a limb ends, unlike a sampled point set).

    A point belongs to a limb end when its nearest posed body vertex is dominated by one of
    the limb's joints; the limb's reach is the farthest such vertex's distance along the
    bone (start joint to end joint) past the end joint."""
    from scipy.spatial import cKDTree

    from fite_core.body.lbs import pose_body

    posed = pose_body(body, pose[None], transl[None])
    verts, joints = posed.vertices[0].numpy(), posed.joints[0].numpy()
    dominant = body.weights.argmax(1)
    tree = cKDTree(verts)
    owner = {"template": dominant[tree.query(points)[1]], "scan": dominant[tree.query(scan)[1]]}
    out = {}
    for name, (start, end, members) in REACHES.items():
        axis = joints[end] - joints[start]
        axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
        reach = {}
        for key, pts in (("template", points), ("scan", scan)):
            sel = np.isin(owner[key], members)
            reach[key] = float(((pts[sel] - joints[end]) @ axis).max()) if sel.any() \
                else np.nan
        out[name] = reach["template"] - reach["scan"]
    return out


def evaluate_template(tpl: ClothedTemplate, subject: Any, split: str = "test",
                      max_frames: int = 0, n_body_points: int | None = None) -> dict[str, Any]:
    """d_cham of the LBS-posed template points and of the posed minimal body against each
    frame's scan points (:func:`fite_core.eval.metrics.point_metrics`), averaged over frames;
    and ``limb_end_mm``, how much farther each limb end reaches in the posed template than
    in the scan (:func:`limb_end_errors`; negative: short), averaged over frames."""
    from fite_core.eval.metrics import point_metrics
    from fite_core.template.package import template_from_body

    body = subject.load_body()
    if tpl.body_id and tpl.body_id != body.fingerprint():
        raise FiteError("the template was made for another body", path=subject.root,
                        field="body_id", expected=tpl.body_id, found=body.fingerprint())
    paths = select_frames(subject.frame_paths(split), max_frames)
    if not paths:
        raise FiteError(f"the subject has no {split} frames", path=subject.root / split)
    minimal = template_from_body(body, n_body_points or tpl.num_points)
    dt, db, st, sb, limbs = [], [], [], [], []
    for p in paths:
        fr = subject.load_frame(p)
        pp, pn = pose_canonical_points(body, tpl.points, tpl.normals, tpl.point_weights,
                                       fr.pose, fr.transl)
        bp, bn = pose_canonical_points(body, minimal.points, minimal.normals,
                                       minimal.point_weights, fr.pose, fr.transl)
        mt = point_metrics(pp, pn, fr.scan_pc, fr.scan_n)
        mb = point_metrics(bp, bn, fr.scan_pc, fr.scan_n)
        mesh, _ = pose_canonical_points(body, tpl.mesh_vertices, None, tpl.mesh_weights,
                                        fr.pose, fr.transl)
        limbs.append(limb_end_errors(body, fr.pose, fr.transl, mesh, fr.scan_v))
        dt.append(mt["d_cham"])
        db.append(mb["d_cham"])
        st.append(mt["s_cos"])
        sb.append(mb["s_cos"])
    return {"frames": len(paths), "d_cham_template": float(np.mean(dt)),
            "d_cham_body": float(np.mean(db)), "ratio": float(np.mean(dt) / np.mean(db)),
            "s_cos_template": float(np.mean(st)), "s_cos_body": float(np.mean(sb)),
            "d_cham_template_x1e5": float(np.mean(dt) * 1e5),
            "d_cham_body_x1e5": float(np.mean(db) * 1e5),
            "limb_end_mm": {k: round(float(np.nanmean([r[k] for r in limbs])) * 1e3, 2)
                            for k in REACHES}}
