"""The avatar's template-topology mesh: which template faces it keeps, and its metric.

Stage one's template is a closed surface, so it closes what the real garment leaves open
(the cap across a dress's hem, webbing between the legs and a skirt). Stage two's points
slide off such parts, and the mesh faces there stretch across empty space or fold. Once per
trained avatar, :func:`fit_mesh_masks` poses the whole template mesh into some training
frames and keeps a face only where, in the median frame, it keeps its area
(``max_stretch``), stays on the scan (``max_distance``) and does not fold against plain
LBS (``min_normal_dot``). The result is one face subset per subject, so every frame still
has the same vertices and faces (Mesh Cache, shape keys and Alembic want that).

Files in the run folder: ``mesh_mask.npz`` (``format``, ``keep_<i> [Fm]`` bool per subject)
and ``mesh_mask.toml`` (the :class:`MeshMaskConfig` plus per-subject ``faces`` and
``kept`` counts). A run without them poses the full closed template mesh.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.errors import FiteError
from fite_core.fileio import load_npz_format, require_array, save_config, save_npz_atomic

MESH_MASK_FILE = "mesh_mask.npz"
MESH_MASK_CONFIG_FILE = "mesh_mask.toml"
MESH_MASK_FORMAT = "fite-mesh-mask-1"
_FACE_SAMPLES = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5],
                          [0.5, 0.0, 0.5], [0.7, 0.15, 0.15], [0.15, 0.7, 0.15],
                          [0.15, 0.15, 0.7]])
"""Barycentric points per face where its distance to the scan is probed."""


@dataclasses.dataclass
class MeshMaskConfig:
    """Which template faces the avatar's mesh keeps (saved as ``mesh_mask.toml``).

    A face is dropped when, over ``frames`` training frames (evenly spread), the median of
    its posed-to-canonical area ratio exceeds ``max_stretch``, the median of the largest
    distance from its probe points (centroid, edge midpoints, three inner points) to the
    frame's scan exceeds ``max_distance`` metres, or the median cosine between its normal
    and its normal under plain LBS is below ``min_normal_dot`` (a folded face). When fewer
    than ``min_kept`` of the faces pass, the avatar does not sit on its scans (too short a
    training, too sparse a scan) and the mask keeps every face instead.
    """

    max_stretch: float = 2.0
    max_distance: float = 0.02
    min_normal_dot: float = 0.5
    frames: int = 16
    min_kept: float = 0.5


def face_scan_distance(vertices: np.ndarray, faces: np.ndarray, scan: np.ndarray) -> np.ndarray:
    """``[F]`` largest distance from each face's probe points to the point set ``scan
    [M,3]``."""
    from scipy.spatial import cKDTree

    probes = np.einsum("bk,fkc->fbc", _FACE_SAMPLES, np.asarray(vertices)[faces])
    d, _ = cKDTree(scan).query(probes.reshape(-1, 3), workers=-1)
    return d.reshape(len(faces), -1).max(1)


def fit_face_mask(canonical: np.ndarray, faces: np.ndarray, posed: Sequence[np.ndarray],
                  scans: Sequence[np.ndarray], config: MeshMaskConfig,
                  skinned: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """The kept faces ``[F]`` (bool) of a mesh from its posed copies.

    ``canonical [V,3]`` and ``faces [F,3]`` the template mesh; ``posed``: per frame the
    posed vertices ``[V,3]``; ``scans``: per frame the scan points ``[M,3]``; ``skinned``:
    per frame the same mesh posed by plain LBS (None: ``posed`` itself, no fold test).
    """
    if len(posed) != len(scans) or not len(posed):
        raise FiteError("one scan per posed frame", field="scans",
                        expected=f"{len(posed)} (>= 1)", found=str(len(scans)))
    from fite_core.template import face_areas, face_normals

    skinned = posed if skinned is None else skinned
    a0 = np.maximum(face_areas(canonical, faces), 1e-12)
    stretch = np.median([face_areas(v, faces) / a0 for v in posed], axis=0)
    dist = np.median([face_scan_distance(v, faces, s) for v, s in
                      zip(posed, scans, strict=True)], axis=0)
    cosine = np.median([(face_normals(v, faces) * face_normals(r, faces)).sum(1)
                        for v, r in zip(posed, skinned, strict=True)], axis=0)
    keep = ((stretch <= config.max_stretch) & (dist <= config.max_distance)
            & (cosine >= config.min_normal_dot))
    if keep.mean() < config.min_kept:
        return np.ones(len(faces), dtype=bool)
    return keep


def compact_faces(faces: np.ndarray, keep: np.ndarray | None, num_vertices: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The kept faces renumbered onto the vertices they use.

    Returns ``(vertex_index [Vk], faces [Fk,3])``: ``vertex_index`` lists the template mesh
    vertices used by a kept face (ascending); all ``num_vertices`` vertices and every face
    when ``keep`` is None.
    """
    faces = np.asarray(faces, dtype=np.int64)
    if keep is None:
        return np.arange(int(num_vertices), dtype=np.int64), faces
    kept = faces[np.asarray(keep, dtype=bool)]
    vertex_index, inverse = np.unique(kept.reshape(-1), return_inverse=True)
    return vertex_index.astype(np.int64), inverse.reshape(-1, 3).astype(np.int64)


def save_mesh_masks(run_dir: str | Path, masks: Sequence[np.ndarray], config: MeshMaskConfig
                    ) -> Path:
    """Write ``mesh_mask.npz`` and ``mesh_mask.toml`` into ``run_dir`` (atomically)."""
    run_dir = Path(run_dir)
    arrays = {f"keep_{i}": np.asarray(m, dtype=bool) for i, m in enumerate(masks)}
    summary = {**dataclasses.asdict(config), "faces": [int(len(m)) for m in masks],
               "kept": [int(np.sum(m)) for m in masks]}
    save_config(summary, run_dir / MESH_MASK_CONFIG_FILE)
    save_npz_atomic(run_dir / MESH_MASK_FILE, format=np.array(MESH_MASK_FORMAT), **arrays)
    return run_dir / MESH_MASK_FILE


def load_mesh_mask(run_dir: str | Path, subject: int, num_faces: int) -> np.ndarray | None:
    """Subject ``subject``'s kept faces ``[num_faces]`` (bool), or None when the run has no
    ``mesh_mask.npz``. A file that does not fit the template is a :class:`FiteError`."""
    path = Path(run_dir) / MESH_MASK_FILE
    if not path.exists():
        return None
    data = load_npz_format(path, MESH_MASK_FORMAT, "mesh mask")
    keep = require_array(data, f"keep_{subject}", path, shape=(num_faces,), dtype_kind="b")
    if not keep.any():
        raise FiteError("the mesh mask keeps no face", path=path, field=f"keep_{subject}",
                        expected="at least one kept face", found="0")
    return keep.astype(bool)


def fit_mesh_masks(avatar_run: str | Path, frames: Sequence[Any],
                   config: MeshMaskConfig | None = None, device: Any = None) -> list[np.ndarray]:
    """Fit and save the face mask of every subject of a trained run.

    ``frames``: per subject of the run, its training frames (``SubjectFrames``: ``poses
    [T,72]``, ``transl [T,3]``, ``points [T,M,3]``). Returns the masks.
    """
    from fite_core.avatar import Avatar

    config = config or MeshMaskConfig()
    first = Avatar.load(avatar_run, device=device, mesh_mask=False)
    if len(first.subjects) != len(frames):
        raise FiteError("one subject folder per subject of the run", path=avatar_run,
                        field="subjects", expected=f"{len(first.subjects)} ({first.subjects})",
                        found=str(len(frames)))
    masks = []
    for s, data in enumerate(frames):
        av = first if s == 0 else Avatar.load(avatar_run, subject=s, device=device,
                                              mesh_mask=False)
        count = min(max(1, config.frames), data.num_frames)
        pick = np.unique(np.linspace(0, data.num_frames - 1, count).round().astype(int))
        posed = av.pose_mesh(data.poses[pick], data.transl[pick])
        skinned = av.pose_mesh_lbs(data.poses[pick], data.transl[pick])
        masks.append(fit_face_mask(np.asarray(av.template.mesh_vertices), av.mesh_faces,
                                   list(posed), [data.points[i] for i in pick], config,
                                   list(skinned)))
    save_mesh_masks(avatar_run, masks, config)
    return masks


def mesh_point_metrics(vertices: np.ndarray, faces: np.ndarray, gt_points: np.ndarray,
                       gt_normals: np.ndarray, samples: int = 200_000, seed: int = 0
                       ) -> dict[str, float]:
    """:func:`fite_core.metrics.point_metrics` of ``samples`` area-uniform surface samples
    of a mesh (``vertices [V,3]``, ``faces [F,3]``; face normals) against a scan's oriented
    points ``[M,3]`` (DESIGN.md section 9: 200k samples on a mesh)."""
    from fite_core.metrics import point_metrics
    from fite_core.template import face_normals, sample_mesh_surface

    pts, fidx, _ = sample_mesh_surface(vertices, faces, samples, seed=seed)
    return point_metrics(pts, face_normals(vertices, faces)[fidx], gt_points, gt_normals)
