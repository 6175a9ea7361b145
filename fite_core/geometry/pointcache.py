"""PC2 point caches for animated avatars (PLY files: :mod:`fite_core.geometry.ply`).

PC2 (the point-cache format Blender's Mesh Cache modifier reads), little-endian::

    char[12] "POINTCACHE2\\0"; int32 version (1); int32 points; float32 start frame;
    float32 sample rate; int32 samples; then float32 [samples, points, 3].

Coordinates are written as given (body space, Y-up); Blender's side converts at the object.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.errors import FiteError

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
    arr = _frames(frames)
    with PC2Writer(path, arr.shape[1], start, sample_rate) as writer:
        for frame in arr:
            writer.append(frame)


class PC2Writer:
    """A PC2 file written frame by frame, so a long bake keeps one frame in memory.

    Frames go to a temporary file beside ``path``; :meth:`close` writes the sample count
    into the header and renames the file onto ``path``, so ``path`` only ever holds a
    complete cache (of the frames appended so far). :meth:`abort` drops the temporary file.
    Use as a context manager: an exception aborts, a normal exit closes.
    """

    def __init__(self, path: str | Path, points: int, start: float = 0.0,
                 sample_rate: float = 1.0) -> None:
        self.path = Path(path)
        self.points = int(points)
        self.start = float(start)
        self.sample_rate = float(sample_rate)
        self.samples = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.partial")
        self._fh: Any = open(self._tmp, "wb")  # noqa: SIM115 - closed by close() / abort()
        self._fh.write(self._header())

    def _header(self) -> bytes:
        return PC2_HEADER.pack(PC2_MAGIC, 1, self.points, self.start, self.sample_rate,
                               self.samples)

    def append(self, frame: np.ndarray) -> None:
        """Add one frame ``[N, 3]``."""
        arr = _frames(frame)
        if arr.shape != (1, self.points, 3):
            raise FiteError("wrong shape", path=self.path, field="frame",
                            expected=f"[{self.points},3]", found=str(list(arr.shape[1:])))
        self._fh.write(np.ascontiguousarray(arr[0], dtype="<f4").tobytes())
        self.samples += 1

    def close(self) -> Path:
        """Finish the header and move the cache onto ``path`` (atomically); returns it."""
        if self._fh is None:
            return self.path
        self._fh.seek(0)
        self._fh.write(self._header())
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._fh = None
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop what was written (``path`` keeps what it held before)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> PC2Writer:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()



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
