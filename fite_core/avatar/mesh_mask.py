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

import numpy as np

from fite_core.errors import FiteError
from fite_core.fileio import (
    check_field_types,
    check_fields,
    load_npz_format,
    require_array,
    save_config,
    save_npz_atomic,
)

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
    and its normal under plain LBS is below ``min_normal_dot`` (a folded face). A dropped
    region (faces joined by edges) of less than ``min_hole_area`` square metres of canonical
    area is kept after all: a hole that small would show the inside of the surface as a
    dark speck in a render, while the parts to drop (a hem's cap, webbing) are large. When
    fewer than ``min_kept`` of the faces pass, the avatar does not sit on its scans (too
    short a training, too sparse a scan) and the mask keeps every face instead.
    """

    max_stretch: float = 2.0
    max_distance: float = 0.02
    min_normal_dot: float = 0.5
    min_hole_area: float = 2e-3
    frames: int = 16
    min_kept: float = 0.5

    def __post_init__(self) -> None:
        check_field_types(self)
        check_fields("bad mesh mask config value", [
            ("max_stretch", self.max_stretch >= 1.0, ">= 1", self.max_stretch),
            ("max_distance", self.max_distance > 0, "> 0", self.max_distance),
            ("min_normal_dot", -1.0 <= self.min_normal_dot <= 1.0, "-1..1",
             self.min_normal_dot),
            ("min_hole_area", self.min_hole_area >= 0, ">= 0", self.min_hole_area),
            ("frames", self.frames >= 1, ">= 1", self.frames),
            ("min_kept", 0.0 <= self.min_kept <= 1.0, "0..1", self.min_kept),
        ])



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
    from fite_core.geometry.mesh import face_areas, face_normals

    skinned = posed if skinned is None else skinned
    a0 = np.maximum(face_areas(canonical, faces), 1e-12)
    stretch = np.median([face_areas(v, faces) / a0 for v in posed], axis=0)
    dist = np.median([face_scan_distance(v, faces, s) for v, s in
                      zip(posed, scans, strict=True)], axis=0)
    cosine = np.median([(face_normals(v, faces) * face_normals(r, faces)).sum(1)
                        for v, r in zip(posed, skinned, strict=True)], axis=0)
    keep = ((stretch <= config.max_stretch) & (dist <= config.max_distance)
            & (cosine >= config.min_normal_dot))
    keep = fill_small_holes(canonical, faces, keep, config.min_hole_area)
    if keep.mean() < config.min_kept:
        return np.ones(len(faces), dtype=bool)
    return keep



def fill_small_holes(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray,
                     min_area: float) -> np.ndarray:
    """``keep [F]`` with every dropped region (dropped faces joined by edges) whose area on
    ``(vertices [V,3], faces [F,3])`` is below ``min_area`` kept again."""
    from fite_core.geometry.mesh import face_areas, face_components

    keep = np.asarray(keep, dtype=bool).copy()
    dropped = np.flatnonzero(~keep)
    if len(dropped) == 0 or min_area <= 0:
        return keep
    sub = np.asarray(faces)[dropped]
    labels = face_components(sub)
    area = np.bincount(labels, face_areas(vertices, sub))
    keep[dropped[area[labels] < min_area]] = True
    return keep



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
