"""Point and mesh metrics of a trained avatar on a subject's frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.data.subject import load_subject_frames, open_subject
from fite_core.motion.sequence import PoseSequence

# ------------------------------------------------------------------- evaluation


def subject_pelvis(subject_dir: str | Path) -> np.ndarray:
    """The rest pelvis ``[3]`` of the body a subject's frames were made for: its
    ``subject.toml``'s body with its shape and scale (a body that does not load is the
    :class:`~fite_core.errors.FiteError` of :meth:`Subject.load_body`)."""
    return np.asarray(open_subject(subject_dir).load_body().joints[0], np.float64)


def frames_for_avatar(av: Any, poses: np.ndarray, transl: np.ndarray, pelvis: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """A subject's frames as ``fite animate`` drives an avatar with them.

    ``poses [T,72]`` and ``transl [T,3]`` were made for a body whose rest pelvis is ``pelvis
    [3]`` (:func:`subject_pelvis`); they are retargeted to the avatar's own body
    (:meth:`PoseSequence.retarget`: its pelvis follows the subject's pelvis path). For an
    avatar of the subject's own body nothing moves. A scan avatar's body is the one
    ``fite scan fit`` found, whose rest pelvis may sit a centimetre or more from the
    subject's: driven with the raw ``transl``, the whole avatar would be that far off in
    every frame. Returns the poses ``[T,72]`` and translations ``[T,3]``."""
    seq = PoseSequence(poses, transl, pelvis=pelvis).retarget(
        np.asarray(av.template.body_joints[0]))
    return seq.poses, seq.transl


def evaluate_avatar(run: str | Path, subject_dir: str | Path, split: str = "test",
                    subject: int | str = 0, device: str | torch.device | None = None,
                    max_frames: int | None = None, precision: str = "fp32") -> dict[str, Any]:
    """Point metrics (:func:`fite_core.eval.metrics.point_metrics`) of FITE and of the LBS-posed
    template alone on a subject's ``split``, averaged over frames; and of the
    template-topology mesh: ``mesh`` on 200k surface samples (docs/design.md §10),
    ``mesh_equal_samples`` on as many samples as the avatar has points; ``mesh_flipped``,
    the share of the mesh's area turned over against the same mesh posed by plain LBS
    (:func:`~fite_core.eval.metrics.flipped_area_fraction`: folds). The frames drive the
    avatar retargeted to its own body (:func:`frames_for_avatar`). ``precision``: the
    networks' (``fp32``, ``bf16``, ``auto``)."""
    from fite_core.avatar.model import Avatar
    from fite_core.eval.metrics import flipped_area_fraction, mesh_point_metrics, point_metrics

    av = Avatar.load(run, subject=subject, device=device, precision=precision)
    data = load_subject_frames(subject_dir, split)
    poses, transl = frames_for_avatar(av, data.poses, data.transl, subject_pelvis(subject_dir))
    n = data.num_frames if max_frames is None else min(max_frames, data.num_frames)
    fite, base, mesh, mesh_few, flipped = [], [], [], [], []
    faces = av.mesh_faces
    for i in range(n):
        pose_i, transl_i = poses[i:i + 1], transl[i:i + 1]
        pts, nrm = av.pose(pose_i, transl_i)
        bp, bn = av.pose_template(pose_i, transl_i)
        fite.append(point_metrics(pts[0], nrm[0], data.points[i], data.normals[i]))
        base.append(point_metrics(bp[0], bn[0], data.points[i], data.normals[i]))
        mv, lbs = (m[0] for m in av.pose_mesh_and_lbs(pose_i, transl_i))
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
