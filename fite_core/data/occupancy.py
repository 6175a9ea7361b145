"""Where a scan is: outer-surface sampling and stage one's occupancy samples.

Scans may be open surfaces (simulated garments are), so inside/outside comes from the
generalized winding number of the scan (:func:`fite_core.geometry.mesh.winding_numbers`),
never from ray parity; ``scan_pc`` samples only the outer surface.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from fite_core.data.subject import ScanFrame
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, require_array, save_npz_atomic
from fite_core.geometry.mesh import face_normals, sample_mesh_surface, winding_numbers

HIDDEN_OFFSET = 0.0025
"""Offset (metres) along a surface sample's normal at which "hidden" is tested: a sample is
hidden (under another layer) when the winding number there is above 0.5."""

OCCUPANCY_CACHE_VERSION = 1



def outer_fraction(v: np.ndarray, f: np.ndarray, points: np.ndarray, normals: np.ndarray,
                   offset: float = HIDDEN_OFFSET) -> float:
    """Fraction of ``points [N,3]`` whose winding number ``w`` at ``offset`` along
    ``normals [N,3]`` has ``|w| < 0.5``: points on the outer surface with outward normals (a
    point under another layer has ``w > 0.5``, an inward normal on a closed surface
    ``w < -0.5``); see :func:`outer_surface_samples`."""
    if len(points) == 0:
        return float("nan")
    w = winding_numbers(v, f, np.asarray(points, np.float64) + offset * np.asarray(normals))
    return float((np.abs(w) < 0.5).mean())



def outer_surface_samples(
    v: np.ndarray, f: np.ndarray, n: int, seed: int = 0, offset: float = HIDDEN_OFFSET,
    max_rounds: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples of the OUTER surface of a (possibly open, layered) mesh.

    A sample is kept when the winding number ``w`` at ``offset`` metres along its face normal
    has ``|w| < 0.5``; a point hidden under another layer (a body under a skirt, an inner shell)
    sits inside that layer there (``w > 0.5``) and is dropped. ``w < -0.5`` happens only on a
    surface oriented inside out; such samples are dropped too, so an inside-out mesh is an
    error rather than samples with inward normals. Draws in rounds until ``n`` are kept.

    Returns ``(points [n,3], normals [n,3])`` float32, normals unit (the face normals).
    """
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    if n <= 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    fn = face_normals(v, f)
    rng = np.random.default_rng(seed)
    kept_p: list[np.ndarray] = []
    kept_n: list[np.ndarray] = []
    have, drawn, kept_total = 0, 0, 0
    for _ in range(max_rounds):
        rate = max(kept_total / drawn, 0.05) if drawn else 1.0
        m = int(min(max((n - have) / rate * 1.2 + 64, 256), 4_000_000))
        pts, fidx, _ = sample_mesh_surface(v, f, m, seed=int(rng.integers(2**31)))
        nrm = fn[fidx]
        w = winding_numbers(v, f, pts.astype(np.float64) + offset * nrm.astype(np.float64))
        keep = np.abs(w) < 0.5
        drawn += m
        kept_total += int(keep.sum())
        kept_p.append(pts[keep])
        kept_n.append(nrm[keep])
        have += int(keep.sum())
        if have >= n:
            break
    if have < n:
        raise FiteError("too few outer-surface samples: is the mesh oriented inside out?",
                        field="scan_f", expected=f"{n} visible samples",
                        found=f"{have} of {drawn} drawn")
    pts = np.concatenate(kept_p)[:n]
    nrm = np.concatenate(kept_n)[:n]
    return pts.astype(np.float32), nrm.astype(np.float32)



def outer_faces(v: np.ndarray, f: np.ndarray, offset: float = HIDDEN_OFFSET) -> np.ndarray:
    """``[F]`` bool: the faces of a (possibly layered) mesh on its outer surface, tested at
    each face's centroid like :func:`outer_surface_samples` tests its samples; what a scanner
    would see of a body in a garment (the body under the garment is dropped)."""
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    centroid = v[f].mean(1)
    w = winding_numbers(v, f, centroid + offset * face_normals(v, f).astype(np.float64))
    return np.abs(w) < 0.5


# ---------------------------------------------------------------------------- occupancy


@dataclasses.dataclass
class OccupancySampleConfig:
    """Stage one's per-frame occupancy samples (docs/design.md §8).

    ``n_surface`` points of ``scan_pc`` plus Gaussian noise of ``sigma``; ``uniform_fraction``
    x ``n_surface`` uniform in the cube ``[-box, box]^3`` centred on the frame's ``transl``;
    ``n_focus`` more around the given focus points with noise ``focus_sigma``.
    """

    n_surface: int = 5000
    sigma: float = 0.025
    uniform_fraction: float = 0.125
    box: float = 1.8
    n_focus: int = 0
    focus_sigma: float = 0.01

    def key(self) -> str:
        text = json.dumps(dataclasses.asdict(self), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]



def _frame_digest(frame: ScanFrame) -> str:
    h = hashlib.sha1()
    for a in (frame.pose, frame.transl, frame.scan_v, frame.scan_f, frame.scan_pc):
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:12]



def occupancy_cache_path(cache_dir: str | Path, frame: ScanFrame, config: OccupancySampleConfig,
                         seed: int, focus_points: np.ndarray | None = None) -> Path:
    """Where :func:`occupancy_samples` caches a frame's samples: the frame name plus a hash of
    the config, seed, focus points and frame content."""
    h = hashlib.sha1()
    h.update(f"v{OCCUPANCY_CACHE_VERSION}:{config.key()}:{seed}:{_frame_digest(frame)}".encode())
    if focus_points is not None and config.n_focus > 0:
        h.update(np.ascontiguousarray(focus_points, dtype=np.float32).tobytes())
    return Path(cache_dir) / f"{frame.name}-{h.hexdigest()[:16]}.npz"



def occupancy_samples(
    frame: ScanFrame,
    config: OccupancySampleConfig,
    seed: int,
    focus_points: np.ndarray | None = None,
    cache_dir: str | Path | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy training samples of one frame.

    Args:
        frame: the frame (its scan mesh decides inside/outside by winding number > 0.5).
        config: sample counts and noise.
        seed: random seed (the samples are a function of frame, config, seed, focus points).
        focus_points: ``[K,3]`` extra world-space centres (e.g. the posed hands) around which
            ``config.n_focus`` more samples are drawn; ignored when None or ``n_focus == 0``.
        cache_dir: when given, results are read from / written to an npz there.

    Returns:
        ``(points [M,3] float32 world space, occupancy [M] float32 in {0,1})`` with
        ``M = n_surface + round(uniform_fraction * n_surface) (+ n_focus)``.
    """
    use_focus = focus_points is not None and config.n_focus > 0
    if use_focus:
        focus_points = np.asarray(focus_points, dtype=np.float32).reshape(-1, 3)
        if len(focus_points) == 0:
            raise FiteError("no focus points", field="focus_points", expected="[K,3], K >= 1",
                            found="[0,3]")
    cache_path = None
    if cache_dir is not None:
        cache_path = occupancy_cache_path(cache_dir, frame, config, seed,
                                          focus_points if use_focus else None)
        if cache_path.exists():
            try:
                data = load_npz(cache_path)
                pts = require_array(data, "points", cache_path, (None, 3))
                occ = require_array(data, "occupancy", cache_path, (len(pts),))
                return pts.astype(np.float32), occ.astype(np.float32)
            except FiteError:
                pass  # a damaged cache entry is recomputed and overwritten
    rng = np.random.default_rng(seed)
    n_pc = frame.num_points
    idx = rng.choice(n_pc, size=config.n_surface, replace=config.n_surface > n_pc)
    parts = [frame.scan_pc[idx] + rng.normal(0.0, config.sigma, (config.n_surface, 3))]
    n_uni = int(round(config.uniform_fraction * config.n_surface))
    parts.append(frame.transl[None, :] + rng.uniform(-config.box, config.box, (n_uni, 3)))
    if use_focus:
        assert focus_points is not None
        c = focus_points[rng.integers(len(focus_points), size=config.n_focus)]
        parts.append(c + rng.normal(0.0, config.focus_sigma, (config.n_focus, 3)))
    pts = np.concatenate(parts).astype(np.float32)
    occ = (winding_numbers(frame.scan_v, frame.scan_f, pts) > 0.5).astype(np.float32)
    if cache_path is not None:
        save_npz_atomic(cache_path, compressed=False, points=pts, occupancy=occ)
    return pts, occ
