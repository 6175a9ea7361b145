"""PLY files (meshes and point clouds) through trimesh.

:func:`write_ply` writes binary little-endian PLY: float32 ``x y z``, optional float32
``nx ny nz`` and uchar ``red green blue alpha`` per vertex, and optional triangles (a point
cloud has no face element). :func:`read_ply` reads binary (either endian) and ASCII PLY with
any vertex properties and polygon faces (triangulated); every failure is a
:class:`~fite_core.errors.FiteError` naming the file. Blender's PLY importer and other tools
open these files.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fite_core.errors import FiteError
from fite_core.fileio import atomic_path

_EMPTY_FACES = b"element face 0\nproperty list uchar int vertex_indices\n"


class PlyMesh(NamedTuple):
    """What :func:`read_ply` returns: ``vertices [N,3]`` float32, ``faces [F,3]`` int64 or
    None, ``normals [N,3]`` float32 or None, ``colors [N,4]`` uint8 RGBA or None."""

    vertices: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray | None
    colors: np.ndarray | None = None


def _check(arr: np.ndarray | None, name: str, width: int, rows: int | None = None) -> None:
    if arr is None:
        return
    if arr.ndim != 2 or arr.shape[1] != width or (rows is not None and arr.shape[0] != rows):
        want = f"[{'N' if rows is None else rows},{width}]"
        raise FiteError("wrong shape", field=name, expected=want, found=str(list(arr.shape)))


def ply_bytes(vertices: np.ndarray, faces: np.ndarray | None = None,
              normals: np.ndarray | None = None, colors: np.ndarray | None = None) -> bytes:
    """The binary PLY of ``vertices [N,3]`` with optional ``faces [F,3]``, ``normals [N,3]``
    and ``colors [N,3|4]`` (uint8, or floats in [0, 1])."""
    import trimesh

    v = np.asarray(vertices, dtype=np.float32)
    _check(v, "vertices", 3)
    n = None if normals is None else np.asarray(normals, dtype=np.float32)
    _check(n, "normals", 3, v.shape[0])
    f = None if faces is None else np.asarray(faces, dtype=np.int64)
    _check(f, "faces", 3)
    if f is not None and f.size and (f.min() < 0 or f.max() >= len(v)):
        raise FiteError("face index out of range", field="faces", expected=f"0..{len(v) - 1}",
                        found=f"{f.min()}..{f.max()}")
    c = None
    if colors is not None:
        c = np.asarray(colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise FiteError("wrong shape", field="colors", expected=f"[{len(v)},3|4]",
                            found=str(list(c.shape)))
        if c.dtype.kind == "f":
            c = np.clip(np.round(c * 255.0), 0, 255)
        c = c.astype(np.uint8)
        if c.shape[1] == 3:
            c = np.concatenate([c, np.full((len(c), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(vertices=v, faces=np.zeros((0, 3), np.int64) if f is None else f,
                           vertex_normals=n, vertex_colors=c, process=False, validate=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary",
                                           vertex_normal=n is not None,
                                           include_attributes=False)
    if f is None:  # a point cloud: no (empty) face element
        end = data.index(b"end_header\n")
        data = data[:end].replace(_EMPTY_FACES, b"") + data[end:]
    return data


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None = None,
              normals: np.ndarray | None = None, colors: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY atomically (see :func:`ply_bytes`)."""
    data = ply_bytes(vertices, faces, normals, colors)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def read_ply(path: str | Path) -> PlyMesh:
    """Read a PLY file -> :class:`PlyMesh`."""
    import trimesh

    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    raw = path.read_bytes()
    if not raw.startswith(b"ply"):
        raise FiteError("not a PLY file", path=path, expected="'ply' magic",
                        found=repr(raw[:8]))
    if b"end_header" not in raw[:65536]:
        raise FiteError("PLY header has no end_header", path=path)
    try:
        data = trimesh.exchange.ply.load_ply(io.BytesIO(raw), fix_texture=False)
    except KeyError as exc:
        raise FiteError("PLY has no vertex positions", path=path, field="vertex",
                        expected="properties x, y, z", found=f"no property {exc}") from None
    except (ValueError, IndexError, TypeError, OverflowError) as exc:
        what = "PLY data ends early" if "length" in str(exc) else "unreadable PLY data"
        raise FiteError(what, path=path, found=f"{type(exc).__name__}: {exc}") from None
    v = data.get("vertices")
    if v is None or np.asarray(v).ndim != 2 or np.asarray(v).shape[1] != 3:
        raise FiteError("PLY has no vertex positions", path=path, field="vertex",
                        expected="properties x, y, z", found="none")
    v = np.asarray(v, dtype=np.float32)
    faces = data.get("faces")
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int64)
        if faces.ndim == 2 and faces.shape[1] > 3:  # polygons of one size: fan triangles
            faces = np.concatenate([faces[:, [0, j, j + 1]]
                                    for j in range(1, faces.shape[1] - 1)])
        faces = faces.reshape(-1, 3)
        if faces.size and (faces.min() < 0 or faces.max() >= len(v)):
            raise FiteError("face index out of range", path=path, field="face",
                            expected=f"0..{len(v) - 1}", found=f"{faces.min()}..{faces.max()}")
        if not faces.size:
            faces = None
    normals = data.get("vertex_normals")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    colors = data.get("vertex_colors")
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8)
    return PlyMesh(v, faces, normals, colors)
