"""How close a stage-one template comes to the scans when posed by LBS alone."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fite_core.body.lbs import canonical_to_posed_transforms, pose_points
from fite_core.body.model import BodyModel
from fite_core.data.subject import select_frames
from fite_core.errors import FiteError
from fite_core.template.package import ClothedTemplate

# ----------------------------------------------------------------------------- evaluation


def pose_canonical_points(body: BodyModel, points: np.ndarray, normals: np.ndarray,
                          weights: np.ndarray, pose: np.ndarray, transl: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """LBS of canonical points ``[N,3]`` (normals ``[N,3]``, weights ``[N,24]``) to one frame's
    ``pose [72]`` + ``transl [3]``. Returns posed ``(points [N,3], normals [N,3])``."""
    def t32(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a, np.float32))

    out, n = pose_points(t32(points), t32(weights), canonical_to_posed_transforms(body, pose),
                         t32(transl).reshape(1, 3), t32(normals))
    assert n is not None
    return out[0].numpy(), n[0].numpy()


def evaluate_template(tpl: ClothedTemplate, subject: Any, split: str = "test",
                      max_frames: int = 0, n_body_points: int | None = None) -> dict[str, Any]:
    """d_cham of the LBS-posed template points and of the posed minimal body against each
    frame's scan points (:func:`fite_core.eval.metrics.point_metrics`), averaged over frames."""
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
    dt, db, st, sb = [], [], [], []
    for p in paths:
        fr = subject.load_frame(p)
        pp, pn = pose_canonical_points(body, tpl.points, tpl.normals, tpl.point_weights,
                                       fr.pose, fr.transl)
        bp, bn = pose_canonical_points(body, minimal.points, minimal.normals,
                                       minimal.point_weights, fr.pose, fr.transl)
        mt = point_metrics(pp, pn, fr.scan_pc, fr.scan_n)
        mb = point_metrics(bp, bn, fr.scan_pc, fr.scan_n)
        dt.append(mt["d_cham"])
        db.append(mb["d_cham"])
        st.append(mt["s_cos"])
        sb.append(mb["s_cos"])
    return {"frames": len(paths), "d_cham_template": float(np.mean(dt)),
            "d_cham_body": float(np.mean(db)), "ratio": float(np.mean(dt) / np.mean(db)),
            "s_cos_template": float(np.mean(st)), "s_cos_body": float(np.mean(sb)),
            "d_cham_template_x1e5": float(np.mean(dt) * 1e5),
            "d_cham_body_x1e5": float(np.mean(db) * 1e5)}
