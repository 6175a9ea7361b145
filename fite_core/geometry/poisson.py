"""Screened Poisson surface reconstruction of oriented points (Kazhdan and Hoppe 2013),
through pymeshlab: the paper's error protocol and the import of point-only scans use it."""

from __future__ import annotations

import os

import numpy as np

from fite_core.errors import FiteError

POISSON_DEPTH = 8
"""Octree depth of the reconstruction (pymeshlab's default)."""


def _usable_cpus() -> int:
    """The CPU cores this process may run on (all of them where the OS cannot say)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def poisson_surface(points: np.ndarray, normals: np.ndarray, depth: int = POISSON_DEPTH
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The screened Poisson surface of oriented points ``[N, 3]`` (normals need not be unit)
    -> ``(vertices [V, 3] float64, faces [F, 3] int64)``, a closed surface."""
    try:
        import pymeshlab
    except ImportError as exc:
        raise FiteError("screened Poisson reconstruction needs pymeshlab (pip install "
                        "pymeshlab; `make venv` installs it)", field="pymeshlab",
                        found=str(exc)) from exc
    normals = np.asarray(normals, np.float64)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, np.float64),
                               v_normals_matrix=normals))
    # One thread per usable core: pymeshlab's default thread count ran 2x slower on a
    # shared 2-core CPU, and 13 % slower on a quiet one (docs/results.md, the gown section).
    ms.generate_surface_reconstruction_screened_poisson(
        depth=int(depth), preclean=True, threads=_usable_cpus())
    mesh = ms.current_mesh()
    faces = np.asarray(mesh.face_matrix(), np.int64)
    if len(faces) == 0:
        raise FiteError("screened Poisson gave an empty surface", field="points",
                        found=f"{len(points)} points")
    return np.asarray(mesh.vertex_matrix(), np.float64), faces
