"""An avatar evaluated frame by frame for an animation host, with a per-frame cache.

A host (the Blender extension's frame handler) asks for the avatar's output at a frame and
the pose it reads there; :class:`LiveAvatar` answers from a byte-bounded LRU cache when
that frame was computed for the same pose, and runs the avatar otherwise. Scrubbing back
is then a copy, not an inference; an edited pose is recomputed.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from typing import Any, Protocol

import numpy as np

DEFAULT_CACHE_MB = 1024.0
MODES: tuple[str, ...] = ("POINTS", "SPLATS", "MESH")

#: One cached frame: ``(pose [72], transl [3], points [N, 3], normals [N, 3] | None)``.
CacheEntry = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]


class AvatarLike(Protocol):
    """What a live avatar needs (``fite_core.avatar.model.Avatar`` has it)."""

    mesh_faces: np.ndarray

    def pose(self, poses: np.ndarray, transl: np.ndarray, points: int | None = None
             ) -> tuple[np.ndarray, np.ndarray]: ...

    def pose_mesh(self, poses: np.ndarray, transl: np.ndarray) -> np.ndarray: ...


def _entry_bytes(entry: CacheEntry) -> int:
    return sum(a.nbytes for a in entry if a is not None)


@dataclasses.dataclass
class LiveAvatar:
    """A loaded avatar bound to one host object, with its per-frame cache.

    ``mode`` is ``"POINTS"`` or ``"SPLATS"`` (points and normals; the host draws them as
    spheres or as discs) or ``"MESH"`` (template-topology mesh vertices, no normals);
    ``num_points`` limits the point count (None = all).
    ``cache[frame]`` is a :data:`CacheEntry`, least recently used first.
    """

    avatar: Any
    run_dir: str
    mode: str
    num_points: int | None
    cache: OrderedDict = dataclasses.field(default_factory=OrderedDict)
    cache_bytes: int = 0
    max_cache_bytes: int = int(DEFAULT_CACHE_MB * 2**20)
    hits: int = 0
    misses: int = 0
    last_eval_s: float = 0.0
    last_handler_s: float = 0.0

    def evaluate(self, pose: np.ndarray, transl: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """Avatar output for ``pose [72]``, ``transl [3]``: ``(points [N, 3], normals
        [N, 3] | None)`` float32, C-contiguous."""
        t0 = time.perf_counter()
        poses = np.asarray(pose, np.float32).reshape(1, 72)
        trans = np.asarray(transl, np.float32).reshape(1, 3)
        if self.mode == "MESH":
            pts, nrm = np.asarray(self.avatar.pose_mesh(poses, trans))[0], None
        else:
            p, n = self.avatar.pose(poses, trans, points=self.num_points)
            pts, nrm = np.asarray(p)[0], np.asarray(n)[0]
        self.last_eval_s = time.perf_counter() - t0
        return (np.ascontiguousarray(pts, np.float32),
                None if nrm is None else np.ascontiguousarray(nrm, np.float32))

    def lookup(self, frame: int, pose: np.ndarray, transl: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """Cached :meth:`evaluate` for ``frame`` (recomputed when the pose changed)."""
        hit = self.cache.get(frame)
        if hit is not None and np.array_equal(hit[0], pose) and np.array_equal(hit[1], transl):
            self.cache.move_to_end(frame)
            self.hits += 1
            return hit[2], hit[3]
        self.misses += 1
        pts, nrm = self.evaluate(pose, transl)
        self.store(frame, pose, transl, pts, nrm)
        return pts, nrm

    def store(self, frame: int, pose: np.ndarray, transl: np.ndarray, pts: np.ndarray,
              nrm: np.ndarray | None) -> None:
        """Cache ``(pose [72], transl [3], pts [N, 3], nrm [N, 3] | None)`` for ``frame``,
        dropping the least recently used frames beyond ``max_cache_bytes`` (the newest
        entry always stays)."""
        old = self.cache.pop(frame, None)
        if old is not None:
            self.cache_bytes -= _entry_bytes(old)
        entry = (np.array(pose, np.float32), np.array(transl, np.float32), pts, nrm)
        self.cache[frame] = entry
        self.cache_bytes += _entry_bytes(entry)
        while self.cache_bytes > self.max_cache_bytes and len(self.cache) > 1:
            _, dropped = self.cache.popitem(last=False)
            self.cache_bytes -= _entry_bytes(dropped)

    def clear(self) -> None:
        """Forget every cached frame."""
        self.cache.clear()
        self.cache_bytes = 0
