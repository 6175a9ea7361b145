"""Point and mesh metrics of a trained avatar on a subject's frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.data.subject import load_subject_frames

# ------------------------------------------------------------------- evaluation


def evaluate_avatar(run: str | Path, subject_dir: str | Path, split: str = "test",
                    subject: int | str = 0, device: str | torch.device | None = None,
                    max_frames: int | None = None, precision: str = "fp32") -> dict[str, Any]:
    """Point metrics (:func:`fite_core.eval.metrics.point_metrics`) of FITE and of the LBS-posed
    template alone on a subject's ``split``, averaged over frames; and of the
    template-topology mesh: ``mesh`` on 200k surface samples (docs/design.md §10),
    ``mesh_equal_samples`` on as many samples as the avatar has points; ``mesh_flipped``,
    the share of the mesh's area turned over against the same mesh posed by plain LBS
    (:func:`~fite_core.eval.metrics.flipped_area_fraction`: folds). ``precision``: the
    networks' (``fp32``, ``bf16``, ``auto``)."""
    from fite_core.avatar.model import Avatar
    from fite_core.eval.metrics import flipped_area_fraction, mesh_point_metrics, point_metrics

    av = Avatar.load(run, subject=subject, device=device, precision=precision)
    data = load_subject_frames(subject_dir, split)
    n = data.num_frames if max_frames is None else min(max_frames, data.num_frames)
    fite, base, mesh, mesh_few, flipped = [], [], [], [], []
    faces = av.mesh_faces
    for i in range(n):
        pts, nrm = av.pose(data.poses[i:i + 1], data.transl[i:i + 1])
        bp, bn = av.pose_template(data.poses[i:i + 1], data.transl[i:i + 1])
        fite.append(point_metrics(pts[0], nrm[0], data.points[i], data.normals[i]))
        base.append(point_metrics(bp[0], bn[0], data.points[i], data.normals[i]))
        mv, lbs = (m[0] for m in av.pose_mesh_and_lbs(data.poses[i:i + 1],
                                                       data.transl[i:i + 1]))
        flipped.append(flipped_area_fraction(mv, lbs, faces))
        mesh.append(mesh_point_metrics(mv, faces, data.points[i], data.normals[i], seed=i))
        mesh_few.append(mesh_point_metrics(mv, faces, data.points[i], data.normals[i],
                                           samples=av.num_points, seed=i))

    def mean(rows: list[dict[str, float]], key: str) -> float:
        return float(np.mean([r[key] for r in rows]))

    d_f, d_b = mean(fite, "d_cham"), mean(base, "d_cham")
    return {"run": str(run), "subject": data.name, "split": split, "frames": n,
            "points": av.num_points,
            "fite": {"d_cham": d_f, "d_cham_x1e5": d_f * 1e5, "s_cos": mean(fite, "s_cos")},
            "lbs_template": {"d_cham": d_b, "d_cham_x1e5": d_b * 1e5,
                             "s_cos": mean(base, "s_cos")},
            **{key: {"d_cham": mean(rows, "d_cham"), "d_cham_x1e5": mean(rows, "d_cham") * 1e5,
                     "s_cos": mean(rows, "s_cos")}
               for key, rows in (("mesh", mesh), ("mesh_equal_samples", mesh_few))},
            "mesh_flipped": float(np.mean(flipped)), "mesh_faces": int(len(faces)),
            "template_faces": int(len(av.template.mesh_faces)),
            "d_cham_reduction": float(1 - d_f / d_b) if d_b > 0 else float("nan")}
