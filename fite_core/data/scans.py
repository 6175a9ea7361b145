"""Scans from users: OBJ, PLY, STL and glTF/GLB files read into body space (docs/design.md §12).

:func:`load_scan` reads a triangle mesh or a point cloud through trimesh and returns a
:class:`Scan` in body space (metres, Y-up, §3.2), together with the unit and up axis the file
was in, so that anything fitted to it can be written back over the user's file
(:meth:`Scan.to_file`).

- **Formats**: ``.obj``, ``.ply`` (through :func:`fite_core.geometry.ply.read_ply`), ``.stl``
  (binary or ASCII), ``.gltf`` and ``.glb`` (every mesh of the scene with its node
  transforms; cameras and lights are ignored). Polygons come triangulated by trimesh. A PLY
  or glTF without faces, or an OBJ with vertices only, is a point cloud; a PLY point cloud
  keeps its ``nx ny nz`` normals.
- **Kept as they are**: open, non-manifold, layered and multi-part meshes; degenerate
  faces. Exactly coincident vertices are merged (STL stores three per triangle) and
  vertices no face uses are dropped; neither changes the surface.
- **Up axis** (``up``): ``"y"``, ``"z"`` or ``"auto"``, the one of Y and Z along which the
  scan is longer. A Z-up file maps ``(x, y, z) -> (x, z, -y)``
  (:func:`fite_core.geometry.axes.z_up_to_y_up`).
- **Unit** (``unit``): ``"m"``, ``"cm"``, ``"mm"`` or ``"auto"``, decided from the height
  along the up axis, which for a person is :data:`PERSON_HEIGHT_M` (0.5 to 2.5 m): a height
  in [0.5, 2.5] is metres, [50, 250] centimetres, [500, 2500] millimetres; any other height
  is an error that asks for the unit.
- **Bad files** raise one :class:`~fite_core.errors.FiteError` naming the file: missing,
  unknown extension, empty (no vertices), not a mesh or point cloud, truncated, NaN or
  infinite coordinates, or a single flat plane (:data:`FLAT_RATIO`).

Nothing here loops over faces in Python; a scan of millions of faces loads in seconds and is
kept whole (the fitter samples and reduces it itself).
"""

from __future__ import annotations

import dataclasses
import json
import struct
from pathlib import Path

import numpy as np

from fite_core.errors import FiteError
from fite_core.geometry.axes import Z_UP_TO_Y_UP, y_up_to_z_up, z_up_to_y_up
from fite_core.geometry.mesh import (
    face_normals,
    is_watertight,
    mesh_components,
    sample_mesh_surface,
    vertex_normals,
)

SCAN_FORMATS: dict[str, str] = {
    ".obj": "obj", ".ply": "ply", ".stl": "stl", ".gltf": "gltf", ".glb": "glb",
}
"""File extension (lower case) -> format name."""

UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""Unit name -> metres per file unit."""

UP_AXES: tuple[str, ...] = ("y", "z")

PERSON_HEIGHT_M: tuple[float, float] = (0.5, 2.5)
"""The heights (metres) ``unit="auto"`` accepts as a person's: the height along the up axis,
in file units, must lie in this range times 1, 100 or 1000."""

FLAT_RATIO = 0.02
"""A scan whose smallest principal extent is below this fraction of its largest is a flat
plane (no thickness) and refused."""

_GLB_MAGIC = b"glTF"
_STL_HEADER = 84
_STL_FACET = 50


@dataclasses.dataclass
class Scan:
    """A user's scan in body space (metres, Y-up, docs/design.md §3).

    Attributes:
        path: the file it was read from.
        format: ``"obj"``, ``"ply"``, ``"stl"``, ``"gltf"`` or ``"glb"``.
        vertices: ``[V, 3]`` float32, body space.
        faces: ``[F, 3]`` int64 triangles (the file's winding), or None for a point cloud.
        normals: ``[V, 3]`` float32 unit vertex normals: from the faces for a mesh
            (:func:`mesh_vertex_normals`), the file's (normalised) for a point cloud; None
            for a point cloud without normals.
        colors: ``[V, 4]`` uint8 RGBA when the file has vertex colours (on every part of a
            scene), else None.
        unit: what the file's numbers were: ``"m"``, ``"cm"`` or ``"mm"``.
        up: the file's up axis, ``"y"`` or ``"z"``.
        scale: metres per file unit (``UNITS[unit]``).
    """

    path: str
    format: str
    vertices: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray | None
    colors: np.ndarray | None
    unit: str
    up: str
    scale: float

    @property
    def is_point_cloud(self) -> bool:
        """True when the scan has no faces."""
        return self.faces is None

    @property
    def height(self) -> float:
        """Extent along body Y in metres."""
        y = self.vertices[:, 1]
        return float(y.max() - y.min())

    @property
    def file_to_body(self) -> np.ndarray:
        """``[4, 4]`` float64 matrix taking homogeneous file coordinates to body space."""
        return file_to_body_matrix(self.unit, self.up)

    def to_body(self, points: np.ndarray) -> np.ndarray:
        """File points ``[..., 3]`` (file units and axes) -> body space ``[..., 3]`` float64."""
        return to_body(points, self.unit, self.up)

    def to_file(self, points: np.ndarray) -> np.ndarray:
        """Body-space points ``[..., 3]`` -> the file's units and axes ``[..., 3]`` float64;
        the inverse of the import transform, for writing results over the user's file."""
        p = np.asarray(points, dtype=np.float64)
        if self.up == "z":
            p = y_up_to_z_up(p)
        return p / self.scale

    def sample(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points on the scan with unit normals: ``(points [n,3], normals [n,3])``
        float32, body space.

        On a mesh: area-uniform random surface points with their face's normal. On a point
        cloud: a random subset of ``n`` distinct points with their normals (the cloud must
        have normals and at least ``n`` points).
        """
        if n < 0:
            raise FiteError("a sample count must be non-negative", found=str(n))
        if self.faces is not None:
            try:
                pts, fidx, _ = sample_mesh_surface(self.vertices, self.faces, n, seed=seed)
            except FiteError as exc:  # every face of zero area
                raise FiteError("no surface to sample", path=self.path,
                                found=str(exc)) from None
            return pts, face_normals(self.vertices, self.faces[fidx])
        if self.normals is None:
            raise FiteError("the point cloud has no normals to sample with", path=self.path,
                            expected="nx, ny, nz per point")
        count = len(self.vertices)
        if n > count:
            raise FiteError("not enough points to sample", path=self.path,
                            expected=f"at most {count} points", found=str(n))
        idx = np.random.default_rng(seed).choice(count, size=n, replace=False)
        return self.vertices[idx].copy(), self.normals[idx].copy()

    def summary(self) -> dict:
        """The facts ``fite scan info`` prints (JSON-ready)."""
        v = self.vertices
        mesh = self.faces is not None
        return {
            "path": self.path,
            "format": self.format,
            "vertices": int(len(v)),
            "faces": int(len(self.faces)) if mesh else 0,
            "point_cloud": not mesh,
            "unit": self.unit,
            "up": self.up,
            "height_m": round(self.height, 6),
            "bbox_min": [round(float(x), 6) for x in v.min(0)],
            "bbox_max": [round(float(x), 6) for x in v.max(0)],
            "parts": mesh_components(self.faces, len(v))[0] if mesh else None,
            "watertight": bool(is_watertight(self.faces)) if mesh else False,
            "has_normals": self.normals is not None,
            "has_colors": self.colors is not None,
        }


# ---------------------------------------------------------------------------- transforms


def file_to_body_matrix(unit: str, up: str) -> np.ndarray:
    """``[4, 4]`` float64: homogeneous file coordinates in ``unit``/``up`` -> body space."""
    m = np.eye(4)
    m[:3, :3] = (Z_UP_TO_Y_UP if up == "z" else np.eye(3)) * UNITS[unit]
    return m


def to_body(points: np.ndarray, unit: str, up: str) -> np.ndarray:
    """File points ``[..., 3]`` in ``unit`` with ``up`` -> body space ``[..., 3]`` float64."""
    p = np.asarray(points, dtype=np.float64) * UNITS[unit]
    return z_up_to_y_up(p) if up == "z" else p


def decide_up(vertices: np.ndarray, up: str = "auto") -> str:
    """The file's up axis: ``up`` itself, or for ``"auto"`` the one of Y and Z along which
    ``vertices [V,3]`` (file coordinates) extend further."""
    if up != "auto":
        return up
    ext = vertices.max(0) - vertices.min(0)
    return "z" if ext[2] > ext[1] else "y"


def decide_unit(file_height: float, unit: str = "auto", path: str | Path | None = None) -> str:
    """The file's unit: ``unit`` itself, or for ``"auto"`` the one that makes
    ``file_height`` (the extent along the up axis, file units) a person's height
    (:data:`PERSON_HEIGHT_M`)."""
    if unit != "auto":
        return unit
    lo, hi = PERSON_HEIGHT_M
    for name in ("m", "cm", "mm"):
        if lo <= file_height * UNITS[name] <= hi:
            return name
    raise FiteError(
        "cannot tell the unit from the height; give it with --unit m|cm|mm", path=path,
        expected=f"a height along the up axis in [{lo:g}, {hi:g}] m, [{lo * 100:g}, "
                 f"{hi * 100:g}] cm or [{lo * 1000:g}, {hi * 1000:g}] mm",
        found=f"{file_height:.6g} file units")


# ---------------------------------------------------------------------------- reading


@dataclasses.dataclass
class _Raw:
    """What a reader returns, in file coordinates: ``vertices [V,3]`` float64, ``faces
    [F,3]`` int64 or None, ``normals [V,3]`` or None, ``colors [V,4]`` uint8 or None."""

    vertices: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None


def _read_ply(path: Path) -> _Raw:
    from fite_core.geometry.ply import read_ply

    try:
        ply = read_ply(path)  # a FiteError naming the file for what it recognises
    except (ValueError, IndexError, TypeError) as exc:  # e.g. a cut-short ASCII face list
        raise FiteError("unreadable PLY data (cut short or malformed)", path=path,
                        found=f"{type(exc).__name__}: {exc}") from None
    return _Raw(np.asarray(ply.vertices, np.float64), ply.faces, ply.normals, ply.colors)


def _check_glb(path: Path) -> None:
    """A GLB's 12-byte header: magic ``glTF`` and a declared length the file must hold."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(12)
    if head[:4] == _GLB_MAGIC and len(head) < 12:
        raise FiteError("the GLB file is truncated", path=path,
                        expected="a 12-byte header", found=f"{size} bytes")
    if len(head) < 12 or head[:4] != _GLB_MAGIC:
        raise FiteError("not a GLB file", path=path, expected="a 12-byte header starting "
                        "with 'glTF'", found=repr(head[:12]))
    declared = struct.unpack("<I", head[8:12])[0]
    if size < declared:
        raise FiteError("the GLB file is truncated", path=path,
                        expected=f"{declared} bytes (its header's length)",
                        found=f"{size} bytes")


def _stl_problem(path: Path) -> FiteError:
    """Why an STL file gave trimesh no triangles: truncated binary, or not an STL at all."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(1024)
    text = head.lstrip().lower().startswith(b"solid") or all(
        32 <= b < 127 or b in (9, 10, 13) for b in head)
    if size >= _STL_HEADER and not text:
        count = struct.unpack("<I", head[80:84])[0]
        want = _STL_HEADER + _STL_FACET * count
        if count > 0 and size < want:
            return FiteError("the binary STL file is truncated", path=path,
                             expected=f"{want} bytes for the {count} triangles its header "
                                      "declares", found=f"{size} bytes")
    return FiteError("no triangles in the file: not an STL mesh", path=path,
                     expected="binary STL or ASCII 'solid ... facet ... endsolid'")


def _read_scene(path: Path, fmt: str) -> _Raw:
    """OBJ, STL, glTF and GLB through ``trimesh.load_scene``: every mesh (or, when there is
    none, every point cloud) of the scene, moved by its node transform, concatenated.
    Materials and textures are not read (vertex colours are)."""
    import trimesh

    if fmt == "glb":
        _check_glb(path)
    try:
        with np.errstate(all="ignore"):  # NaN/inf coordinates are reported below, once
            scene = trimesh.load_scene(str(path), file_type=fmt, process=False,
                                       **({} if fmt == "stl" else {"skip_materials": True}))
    except FileNotFoundError as exc:  # glTF: a missing buffer, or text trimesh's JSON fails on
        if isinstance(exc.__context__, json.JSONDecodeError):
            raise FiteError("not a glTF file (not JSON)", path=path,
                            found=str(exc.__context__)) from None
        raise FiteError("it refers to a file that is missing", path=path,
                        found=str(exc)) from None
    except json.JSONDecodeError as exc:
        raise FiteError(f"unreadable {fmt.upper()} data (its JSON is cut short or broken)",
                        path=path, found=str(exc)) from None
    except (ValueError, IndexError, KeyError, TypeError, struct.error,
            UnicodeDecodeError) as exc:
        raise FiteError(f"unreadable {fmt.upper()} data", path=path,
                        found=f"{type(exc).__name__}: {exc}") from None
    meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
    clouds: list[tuple[np.ndarray, np.ndarray | None]] = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if geom is None:
            continue
        v = np.asarray(geom.vertices, dtype=np.float64).reshape(-1, 3)
        if not len(v):
            continue
        transform = np.asarray(transform, dtype=np.float64)
        if not np.allclose(transform, np.eye(4)):
            v = v @ transform[:3, :3].T + transform[:3, 3]
        if isinstance(geom, trimesh.Trimesh):
            f = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
            if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring node: keep faces outward
                f = f[:, ::-1]
            visual = getattr(geom, "visual", None)
            colors = None
            if visual is not None and visual.kind == "vertex":
                colors = np.asarray(visual.vertex_colors, dtype=np.uint8)
            if len(f):
                meshes.append((v, f, colors))
            else:
                clouds.append((v, colors))
        elif isinstance(geom, trimesh.PointCloud):
            colors = np.asarray(geom.colors) if len(geom.colors) == len(v) else None
            clouds.append((v, None if colors is None else colors.astype(np.uint8)))
    if meshes:
        offsets = np.cumsum([0] + [len(v) for v, _, _ in meshes])
        vertices = np.concatenate([v for v, _, _ in meshes])
        faces = np.concatenate([f + o for (_, f, _), o in zip(meshes, offsets[:-1],
                                                                 strict=True)])
        cols = [c for _, _, c in meshes]
        colors = (np.concatenate(cols) if all(c is not None and c.shape[1] == 4 for c in cols)
                  else None)
        return _Raw(vertices, faces, None, colors)
    if clouds:
        cols = [c for _, c in clouds]
        colors = (np.concatenate(cols) if all(c is not None and c.shape[1] == 4 for c in cols)
                  else None)
        return _Raw(np.concatenate([v for v, _ in clouds]), None, None, colors)
    if fmt == "stl":
        raise _stl_problem(path)
    raise FiteError("no mesh or point cloud in the file (no vertices)", path=path,
                    expected=f"triangles or points in this {fmt.upper()} file")


def _merge_vertices(raw: _Raw) -> _Raw:
    """Merge exactly coincident vertices (first occurrence order) and drop vertices no face
    uses; a point cloud is returned as it is."""
    import trimesh

    if raw.faces is None:
        return raw
    v, f = raw.vertices, raw.faces
    unique, inverse = trimesh.grouping.unique_rows(v, keep_order=True)
    faces = np.asarray(inverse, dtype=np.int64).reshape(-1)[f]
    vertices = v[unique]
    colors = None if raw.colors is None else raw.colors[unique]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        faces = remap[faces]
        vertices = vertices[used]
        colors = None if colors is None else colors[used]
    return _Raw(vertices, faces, None, colors)


def _check_finite(raw: _Raw, path: Path) -> None:
    bad = ~np.isfinite(raw.vertices).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise FiteError("coordinates are NaN or infinite", path=path,
                        expected="finite vertex positions",
                        found=f"{int(bad.sum())} of {len(bad)} vertices, the first at index "
                              f"{first}: {raw.vertices[first].tolist()}")
    if raw.normals is not None and not np.isfinite(raw.normals).all():
        rows = int((~np.isfinite(raw.normals).all(axis=1)).sum())
        raise FiteError("normals are NaN or infinite", path=path,
                        expected="finite nx, ny, nz", found=f"{rows} points")


def _check_thickness(vertices: np.ndarray, path: Path) -> None:
    """Refuse a single flat plane (or a line, or a point): the smallest extent along the
    principal axes of ``vertices [V,3]`` below :data:`FLAT_RATIO` of the largest."""
    centred = vertices - vertices.mean(0)
    _, axes = np.linalg.eigh(centred.T @ centred)
    proj = centred @ axes
    ext = proj.max(0) - proj.min(0)
    largest, smallest = float(ext.max()), float(ext.min())
    if largest <= 0.0:
        raise FiteError("every vertex is at the same point", path=path,
                        found=f"{len(vertices)} vertices at {vertices[0].tolist()}")
    if smallest < FLAT_RATIO * largest:
        raise FiteError("the scan is a single flat plane (no thickness)", path=path,
                        expected=f"a smallest extent at least {FLAT_RATIO:.0%} of the largest",
                        found=f"{smallest:.6g} against {largest:.6g} file units")


def mesh_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals ``[V, 3]`` float32 of a mesh: area-weighted
    (:func:`fite_core.geometry.mesh.vertex_normals`), and where those cancel (two surfaces
    meeting back to back at a vertex) the normal of the vertex's largest face; zero only at
    a vertex whose faces all have zero area."""
    normals = vertex_normals(vertices, faces)
    zero = np.linalg.norm(normals, axis=1) < 0.5
    if zero.any():
        fn = face_normals(vertices, faces)
        tri = np.asarray(vertices, dtype=np.float64)[faces]
        area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        order = np.argsort(area, kind="stable")
        order = order[area[order] > 0]
        largest = np.zeros_like(normals)
        for corner in range(3):  # later (larger) faces overwrite earlier ones
            largest[faces[order, corner]] = fn[order]
        normals[zero] = largest[zero]
    return normals.astype(np.float32)


def _unit_normals(normals: np.ndarray, path: Path) -> np.ndarray:
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    zero = length[:, 0] < 1e-12
    if zero.any():
        raise FiteError("point normals of zero length", path=path,
                        expected="a direction nx, ny, nz per point",
                        found=f"{int(zero.sum())} of {len(normals)} points")
    return normals / length


def load_scan(path: str | Path, unit: str = "auto", up: str = "auto") -> Scan:
    """Read a scan file into body space.

    Args:
        path: an ``.obj``, ``.ply``, ``.stl``, ``.gltf`` or ``.glb`` file.
        unit: ``"m"``, ``"cm"``, ``"mm"``, or ``"auto"`` (from the height; see the module).
        up: ``"y"``, ``"z"``, or ``"auto"`` (the longer of Y and Z).

    Returns:
        A :class:`Scan` with ``vertices [V,3]`` float32 in body space, ``faces [F,3]`` int64
        or None, ``normals [V,3]``, ``colors [V,4]`` and the decided ``unit`` and ``up``.

    Raises:
        FiteError: naming the file, for a missing file, an unknown extension, an unreadable,
            truncated or empty file, NaN or infinite coordinates, a flat plane, or a height
            that fits no unit (with ``unit="auto"``).
    """
    if unit not in ("auto", *UNITS):
        raise FiteError("unknown unit", field="unit", expected="auto, m, cm or mm",
                        found=repr(unit))
    if up not in ("auto", *UP_AXES):
        raise FiteError("unknown up axis", field="up", expected="auto, y or z", found=repr(up))
    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    if not path.is_file():
        raise FiteError("not a file", path=path, expected="a scan file")
    fmt = SCAN_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise FiteError("unknown scan file type", path=path,
                        expected=", ".join(SCAN_FORMATS), found=repr(path.suffix or "none"))
    if path.stat().st_size == 0:
        raise FiteError("the file is empty (0 bytes)", path=path)
    raw = _read_ply(path) if fmt == "ply" else _read_scene(path, fmt)
    if not len(raw.vertices):
        raise FiteError("the scan is empty (no vertices)", path=path)
    if raw.faces is not None and raw.faces.size and (
            raw.faces.min() < 0 or raw.faces.max() >= len(raw.vertices)):
        raise FiteError("face index out of range", path=path,
                        expected=f"0..{len(raw.vertices) - 1}",
                        found=f"{raw.faces.min()}..{raw.faces.max()}")
    _check_finite(raw, path)
    raw = _merge_vertices(raw)
    _check_thickness(raw.vertices, path)
    up = decide_up(raw.vertices, up)
    axis = 2 if up == "z" else 1
    unit = decide_unit(float(np.ptp(raw.vertices[:, axis])), unit, path)
    vertices = to_body(raw.vertices, unit, up).astype(np.float32)
    if raw.faces is not None:
        normals = mesh_vertex_normals(vertices, raw.faces)
    elif raw.normals is not None:
        n = _unit_normals(np.asarray(raw.normals, dtype=np.float64), path)
        normals = (z_up_to_y_up(n) if up == "z" else n).astype(np.float32)
    else:
        normals = None
    colors = raw.colors
    if colors is not None:
        colors = np.ascontiguousarray(colors, dtype=np.uint8)
        if colors.shape != (len(vertices), 4):
            colors = None
    return Scan(path=str(path), format=fmt, vertices=vertices, faces=raw.faces,
                normals=normals, colors=colors, unit=unit, up=up, scale=UNITS[unit])
