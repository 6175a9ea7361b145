"""PC2 point caches for animated avatars (PLY files: :mod:`fite_core.geometry.ply`).

PC2 (the point-cache format Blender's Mesh Cache modifier reads), little-endian::

    char[12] "POINTCACHE2\\0"; int32 version (1); int32 points; float32 start frame;
    float32 sample rate; int32 samples; then float32 [samples, points, 3].

Coordinates are written as given (body space, Y-up); Blender's side converts at the object.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from fite_core.errors import FiteError
from fite_core.fileio import atomic_path

PC2_MAGIC = b"POINTCACHE2\0"

PC2_HEADER = struct.Struct("<12siiffi")



def _frames(frames: np.ndarray, field: str = "frames") -> np.ndarray:
    arr = np.asarray(frames, dtype=np.float32)
    if arr.ndim == 2 and arr.shape[1] == 3:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1:
        raise FiteError("wrong shape", field=field, expected="[T,N,3]",
                        found=str(list(arr.shape)))
    if not np.isfinite(arr).all():
        raise FiteError("non-finite values", field=field, expected="finite numbers",
                        found=f"{int((~np.isfinite(arr)).sum())} NaN/inf")
    return arr



def write_pc2(path: str | Path, frames: np.ndarray, start: float = 0.0,
              sample_rate: float = 1.0) -> None:
    """Write ``frames [T, N, 3]`` as a PC2 file (atomically)."""
    arr = np.ascontiguousarray(_frames(frames), dtype="<f4")
    header = PC2_HEADER.pack(PC2_MAGIC, 1, arr.shape[1], float(start), float(sample_rate),
                             arr.shape[0])
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(header)
        fh.write(arr.tobytes())



def read_pc2_header(path: str | Path) -> dict[str, float | int]:
    """``{"points", "start", "sample_rate", "samples"}`` of a PC2 file."""
    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    with open(path, "rb") as fh:
        raw = fh.read(PC2_HEADER.size)
    if len(raw) < PC2_HEADER.size:
        raise FiteError("truncated PC2 header", path=path, expected=f"{PC2_HEADER.size} bytes",
                        found=f"{len(raw)} bytes")
    magic, version, n, start, rate, t = PC2_HEADER.unpack(raw)
    if magic != PC2_MAGIC:
        raise FiteError("not a PC2 file", path=path, field="magic", expected="POINTCACHE2",
                        found=repr(magic))
    if version != 1 or n < 0 or t < 0:
        raise FiteError("unsupported PC2 header", path=path, field="version/points/samples",
                        expected="version 1, non-negative counts", found=f"{version}/{n}/{t}")
    return {"points": n, "start": start, "sample_rate": rate, "samples": t}



def read_pc2(path: str | Path) -> np.ndarray:
    """Read a PC2 file -> ``[T, N, 3]`` float32."""
    path = Path(path)
    head = read_pc2_header(path)
    n, t = int(head["points"]), int(head["samples"])
    want = PC2_HEADER.size + 12 * n * t
    size = path.stat().st_size
    if size != want:
        raise FiteError("PC2 size does not match its header", path=path,
                        expected=f"{want} bytes", found=f"{size} bytes")
    data = np.fromfile(path, dtype="<f4", offset=PC2_HEADER.size)
    return data.reshape(t, n, 3).astype(np.float32)
