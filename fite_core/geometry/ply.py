"""Minimal PLY reading and writing with numpy (no third-party mesh library).

:func:`write_ply` writes binary little-endian PLY: float32 ``x y z`` (+ ``nx ny nz``) per
vertex and triangles as ``uchar`` count + ``int32`` indices. :func:`read_ply` reads binary
(little or big endian) and ASCII PLY with any scalar vertex properties and polygon faces
(fan-triangulated).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from fite_core.errors import FiteError
from fite_core.fileio import atomic_path

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}



class PlyMesh(NamedTuple):
    """What :func:`read_ply` returns: ``vertices [N,3]`` float32, ``faces [F,3]`` int64 or
    None, ``normals [N,3]`` float32 or None."""

    vertices: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray | None



def _check(arr: np.ndarray | None, name: str, width: int, rows: int | None = None) -> None:
    if arr is None:
        return
    if arr.ndim != 2 or arr.shape[1] != width or (rows is not None and arr.shape[0] != rows):
        want = f"[{'N' if rows is None else rows},{width}]"
        raise FiteError("wrong shape", field=name, expected=want, found=str(list(arr.shape)))



def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None = None,
              normals: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY atomically.

    Args:
        vertices: ``[N, 3]`` positions (written as float32).
        faces: optional ``[F, 3]`` triangle indices into ``vertices``.
        normals: optional ``[N, 3]`` per-vertex normals.
    """
    v = np.asarray(vertices, dtype=np.float32)
    _check(v, "vertices", 3)
    n = None if normals is None else np.asarray(normals, dtype=np.float32)
    _check(n, "normals", 3, v.shape[0])
    f = None if faces is None else np.asarray(faces)
    _check(f, "faces", 3)
    if f is not None and f.size and (f.min() < 0 or f.max() >= len(v)):
        raise FiteError("face index out of range", field="faces", expected=f"0..{len(v) - 1}",
                        found=f"{f.min()}..{f.max()}")
    header = ["ply", "format binary_little_endian 1.0", "comment written by fite_core",
              f"element vertex {len(v)}", "property float x", "property float y",
              "property float z"]
    if n is not None:
        header += ["property float nx", "property float ny", "property float nz"]
    if f is not None:
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    vert_block = np.concatenate([v, n], 1) if n is not None else v
    parts = [("\n".join(header) + "\n").encode("ascii"),
             np.ascontiguousarray(vert_block, dtype="<f4").tobytes()]
    if f is not None:
        rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rec["n"] = 3
        rec["i"] = f
        parts.append(rec.tobytes())
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"".join(parts))



class _Element:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        self.props: list[tuple[str, str, str | None]] = []  # (name, type, list count type)



def _parse_header(raw: bytes, path: Path) -> tuple[str, list[_Element], int]:
    if not raw.startswith(b"ply"):
        raise FiteError("not a PLY file", path=path, expected="'ply' magic",
                        found=repr(raw[:8]))
    end = raw.find(b"end_header")
    if end < 0:
        raise FiteError("PLY header has no end_header", path=path)
    nl = raw.find(b"\n", end)
    body_start = len(raw) if nl < 0 else nl + 1
    fmt = ""
    elements: list[_Element] = []
    for line in raw[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append(_Element(words[1], int(words[2])))
            elif words[0] == "property":
                if words[1] == "list":
                    elements[-1].props.append((words[4], _PLY_TYPES[words[3]],
                                               _PLY_TYPES[words[2]]))
                else:
                    elements[-1].props.append((words[2], _PLY_TYPES[words[1]], None))
        except (IndexError, KeyError, ValueError) as exc:
            raise FiteError("bad PLY header line", path=path, found=repr(line)) from exc
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FiteError("unknown PLY format", path=path, field="format",
                        expected="ascii, binary_little_endian or binary_big_endian",
                        found=fmt or "missing")
    return fmt, elements, body_start



def _read_binary(buf: bytes, offset: int, el: _Element, endian: str, path: Path
                 ) -> tuple[dict[str, np.ndarray], int]:
    """Read one element; returns per-property arrays (lists as object-free 2-D when uniform,
    else a flat index array plus counts) and the new offset."""
    has_list = any(p[2] is not None for p in el.props)
    try:
        if not has_list:
            dt = np.dtype([(name, endian + typ) for name, typ, _ in el.props])
            arr = np.frombuffer(buf, dtype=dt, count=el.count, offset=offset)
            return {name: arr[name] for name, _, _ in el.props}, offset + dt.itemsize * el.count
        # fast path: one list property, every list of length 3, after fixed scalars
        if len(el.props) == 1 and el.count:
            name, typ, ctyp = el.props[0]
            cdt = np.dtype(endian + ctyp)
            first = int(np.frombuffer(buf, dtype=cdt, count=1, offset=offset)[0])
            dt = np.dtype([("n", endian + ctyp), ("i", endian + typ, (first,))])
            if offset + dt.itemsize * el.count <= len(buf):
                arr = np.frombuffer(buf, dtype=dt, count=el.count, offset=offset)
                if (arr["n"] == first).all():
                    return ({name: arr["i"].astype(np.int64)},
                            offset + dt.itemsize * el.count)
        out: dict[str, list] = {p[0]: [] for p in el.props}
        for _ in range(el.count):
            for name, typ, ctyp in el.props:
                if ctyp is None:
                    dt = np.dtype(endian + typ)
                    out[name].append(np.frombuffer(buf, dt, 1, offset)[0])
                    offset += dt.itemsize
                else:
                    cdt, dt = np.dtype(endian + ctyp), np.dtype(endian + typ)
                    k = int(np.frombuffer(buf, cdt, 1, offset)[0])
                    offset += cdt.itemsize
                    out[name].append(np.frombuffer(buf, dt, k, offset).astype(np.int64))
                    offset += dt.itemsize * k
        return {k: v for k, v in out.items()}, offset  # type: ignore[misc]
    except ValueError as exc:
        raise FiteError("PLY data ends early", path=path, field=el.name,
                        expected=f"{el.count} records", found=str(exc)) from exc



def _read_ascii(lines: list[list[str]], pos: int, el: _Element, path: Path
                ) -> tuple[dict[str, object], int]:
    out: dict[str, list] = {p[0]: [] for p in el.props}
    try:
        for row in lines[pos:pos + el.count]:
            i = 0
            for name, _typ, ctyp in el.props:
                if ctyp is None:
                    out[name].append(float(row[i]))
                    i += 1
                else:
                    k = int(row[i])
                    out[name].append(np.asarray(row[i + 1:i + 1 + k], dtype=np.int64))
                    i += 1 + k
    except (IndexError, ValueError) as exc:
        raise FiteError("bad PLY ascii data", path=path, field=el.name, found=str(exc)) from exc
    if len(lines) < pos + el.count:
        raise FiteError("PLY data ends early", path=path, field=el.name,
                        expected=f"{el.count} rows", found=str(len(lines) - pos))
    return {k: v for k, v in out.items()}, pos + el.count



def _triangulate(polys: object) -> np.ndarray:
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        arr = polys
        if arr.shape[1] == 3:
            return arr.astype(np.int64)
        k = arr.shape[1]
        tris = [np.stack([arr[:, 0], arr[:, j], arr[:, j + 1]], 1) for j in range(1, k - 1)]
        return np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)
    tris = []
    for p in polys:  # type: ignore[attr-defined]
        tris.extend([p[0], p[j], p[j + 1]] for j in range(1, len(p) - 1))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)



def read_ply(path: str | Path) -> PlyMesh:
    """Read a PLY file -> :class:`PlyMesh` (``vertices [N,3]``, ``faces [F,3]`` or None,
    ``normals [N,3]`` or None)."""
    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    raw = path.read_bytes()
    fmt, elements, start = _parse_header(raw, path)
    data: dict[str, dict[str, object]] = {}
    if fmt == "ascii":
        lines = [ln.split() for ln in raw[start:].decode("ascii", "replace").splitlines()
                 if ln.strip()]
        pos = 0
        for el in elements:
            data[el.name], pos = _read_ascii(lines, pos, el, path)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        off = start
        for el in elements:
            data[el.name], off = _read_binary(raw, off, el, endian, path)
    vert = data.get("vertex")
    if vert is None or not all(k in vert for k in ("x", "y", "z")):
        raise FiteError("PLY has no vertex positions", path=path, field="vertex",
                        expected="properties x, y, z", found=str(sorted(vert or {})))
    v = np.stack([np.asarray(vert[k], dtype=np.float32) for k in ("x", "y", "z")], 1)
    normals = None
    if all(k in vert for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vert[k], dtype=np.float32) for k in ("nx", "ny", "nz")],
                           1)
    faces = None
    face = data.get("face")
    if face is not None:
        key = "vertex_indices" if "vertex_indices" in face else "vertex_index"
        if key not in face:
            raise FiteError("PLY faces have no index list", path=path, field="face",
                            expected="vertex_indices", found=str(sorted(face)))
        faces = _triangulate(face[key])
        if faces.size and (faces.min() < 0 or faces.max() >= len(v)):
            raise FiteError("face index out of range", path=path, field="face",
                            expected=f"0..{len(v) - 1}", found=f"{faces.min()}..{faces.max()}")
    return PlyMesh(v, faces, normals)
