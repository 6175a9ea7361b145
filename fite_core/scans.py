"""The per-frame subject format (DESIGN.md section 5), outer-surface sampling and occupancy.

A subject is a folder::

    <subject>/subject.toml          SubjectInfo: which body, betas, outfit, fps, notes
    <subject>/train/*.npz           one file per frame
    <subject>/test/*.npz

Each frame file holds ``pose [72]``, ``transl [3]``, ``scan_v [V,3]``, ``scan_f [F,3]``,
``scan_pc [N,3]`` and ``scan_n [N,3]`` (unit normals, N equal across the subject's frames), in
the scan world frame (metres, Y-up). Scans may be open surfaces (simulated garments are), so
inside/outside comes from the generalized winding number of the scan (libigl's fast winding
number), never from ray parity; ``scan_pc`` samples only the outer surface.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from fite_core.body import BodyModel, load_body
from fite_core.errors import FiteError
from fite_core.fileio import (
    config_from_dict,
    load_npz,
    read_toml,
    require_array,
    save_config,
    save_npz_atomic,
)
from fite_core.template import face_normals, sample_mesh_surface

SPLITS: tuple[str, ...] = ("train", "test")
FRAME_KEYS: tuple[str, ...] = ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n")
SUBJECT_FILE = "subject.toml"
NORMAL_TOLERANCE = 1e-3
HIDDEN_OFFSET = 0.0025
"""Offset (metres) along a surface sample's normal at which "hidden" is tested: a sample is
hidden (under another layer) when the winding number there is above 0.5."""
OCCUPANCY_CACHE_VERSION = 1


# ---------------------------------------------------------------------------- data types


@dataclasses.dataclass
class ScanFrame:
    """One captured or simulated frame (world space, Y-up, metres).

    Attributes:
        name: the frame's file stem.
        pose: ``[72]`` SMPL axis-angle pose.
        transl: ``[3]`` root translation.
        scan_v: ``[V, 3]`` scan vertices.
        scan_f: ``[F, 3]`` int64 triangles (counter-clockwise = outward).
        scan_pc: ``[N, 3]`` points sampled on the outer surface.
        scan_n: ``[N, 3]`` unit normals at ``scan_pc``.
    """

    name: str
    pose: np.ndarray
    transl: np.ndarray
    scan_v: np.ndarray
    scan_f: np.ndarray
    scan_pc: np.ndarray
    scan_n: np.ndarray

    def __post_init__(self) -> None:
        self.name = str(self.name)
        for key in ("pose", "transl", "scan_v", "scan_pc", "scan_n"):
            setattr(self, key, np.ascontiguousarray(getattr(self, key), dtype=np.float32))
        self.scan_f = np.ascontiguousarray(self.scan_f, dtype=np.int64)

    @property
    def num_points(self) -> int:
        return int(self.scan_pc.shape[0])


@dataclasses.dataclass
class SubjectInfo:
    """What ``subject.toml`` says about a subject.

    ``body`` is ``"open"`` (the shipped body) or a body file (SMPL ``.pkl``/``.npz`` or a body
    ``.npz``), relative to the subject folder unless absolute; ``betas`` are applied to it.
    """

    name: str
    body: str = "open"
    betas: tuple = ()
    outfit: str = ""
    fps: float = 30.0
    notes: str = ""


def write_subject_info(root: str | Path, info: SubjectInfo) -> None:
    """Write ``root/subject.toml`` atomically."""
    info = dataclasses.replace(info, betas=tuple(float(b) for b in info.betas))
    save_config(info, Path(root) / SUBJECT_FILE)


def read_subject_info(root: str | Path) -> SubjectInfo:
    path = Path(root) / SUBJECT_FILE
    data = read_toml(path)
    if "name" not in data:
        raise FiteError("missing key", path=path, field="name", expected="a subject name",
                        found=f"keys {sorted(data)}")
    info = config_from_dict(SubjectInfo, data, path)
    try:
        info.betas = tuple(float(b) for b in info.betas)
        info.fps = float(info.fps)
    except (TypeError, ValueError) as exc:
        raise FiteError("wrong type", path=path, field="betas/fps", expected="numbers",
                        found=str(exc)) from exc
    if not info.fps > 0:
        raise FiteError("wrong value", path=path, field="fps", expected="> 0",
                        found=str(info.fps))
    return info


# ---------------------------------------------------------------------------- validation


def check_frame(frame: ScanFrame, path: str | Path, num_points: int | None = None) -> None:
    """Check one frame against the format; any failure is a :class:`FiteError` naming ``path``.

    Checks: shapes (pose ``[72]``, transl ``[3]``, ``[*,3]`` arrays), finiteness, face indices
    in range, ``scan_pc``/``scan_n`` of equal length (``num_points`` when given), unit normals.
    """
    arrays = {k: getattr(frame, k) for k in FRAME_KEYS}
    frame_from_arrays(arrays, path, name=frame.name, num_points=num_points)


def frame_from_arrays(
    data: dict[str, np.ndarray],
    path: str | Path,
    name: str | None = None,
    num_points: int | None = None,
) -> ScanFrame:
    """Build a validated :class:`ScanFrame` from the arrays of a frame file.

    Extra keys are ignored. ``num_points``: the N every frame of the subject must have.
    """
    path = Path(path)
    pose = require_array(data, "pose", path, (72,))
    transl = require_array(data, "transl", path, (3,))
    scan_v = require_array(data, "scan_v", path, (None, 3))
    scan_f = require_array(data, "scan_f", path, (None, 3), dtype_kind="iu")
    scan_pc = require_array(data, "scan_pc", path, (None, 3))
    scan_n = require_array(data, "scan_n", path, (len(scan_pc), 3))
    if len(scan_v) < 3 or len(scan_f) < 1:
        raise FiteError("empty scan mesh", path=path, field="scan_v/scan_f",
                        expected=">= 3 vertices and >= 1 face",
                        found=f"{len(scan_v)} vertices, {len(scan_f)} faces")
    fmin, fmax = int(scan_f.min()), int(scan_f.max())
    if fmin < 0 or fmax >= len(scan_v):
        raise FiteError("face index out of range", path=path, field="scan_f",
                        expected=f"0..{len(scan_v) - 1}", found=f"{fmin}..{fmax}")
    if len(scan_pc) < 1:
        raise FiteError("no points", path=path, field="scan_pc", expected=">= 1 point",
                        found="0")
    if num_points is not None and len(scan_pc) != num_points:
        raise FiteError("point count differs from the subject's other frames", path=path,
                        field="scan_pc", expected=f"{num_points} points",
                        found=str(len(scan_pc)))
    norms = np.linalg.norm(scan_n.astype(np.float64), axis=1)
    err = np.abs(norms - 1.0)
    if err.max() > NORMAL_TOLERANCE:
        bad = int((err > NORMAL_TOLERANCE).sum())
        raise FiteError("normals are not unit length", path=path, field="scan_n",
                        expected=f"|n| within {NORMAL_TOLERANCE} of 1",
                        found=f"{bad} rows off, |n| in [{norms.min():.4g}, {norms.max():.4g}]")
    return ScanFrame(name if name is not None else path.stem, pose, transl, scan_v, scan_f,
                     scan_pc, scan_n)


def load_frame_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The raw arrays of a frame file; a file that is not a zip archive (e.g. text renamed
    ``.npz``) is a :class:`FiteError` saying so, naming the file."""
    path = Path(path)
    if path.is_file() and not zipfile.is_zipfile(path):
        with open(path, "rb") as fh:
            head = fh.read(8)
        raise FiteError("not a readable .npz archive", path=path,
                        expected="a numpy .npz (zip) file", found=f"a file starting {head!r}")
    return load_npz(path)


def read_frame(path: str | Path, num_points: int | None = None) -> ScanFrame:
    """Read and validate one frame file (a :class:`FiteError` naming the file on failure)."""
    path = Path(path)
    return frame_from_arrays(load_frame_arrays(path), path, num_points=num_points)


def write_frame(path: str | Path, frame: ScanFrame) -> None:
    """Validate ``frame`` and write it to ``path`` (``.npz``, atomically, uncompressed)."""
    path = Path(path)
    check_frame(frame, path)
    faces = frame.scan_f.astype(np.int32 if len(frame.scan_v) < 2**31 else np.int64)
    save_npz_atomic(path, compressed=False, pose=frame.pose, transl=frame.transl,
                    scan_v=frame.scan_v, scan_f=faces, scan_pc=frame.scan_pc,
                    scan_n=frame.scan_n)


# ---------------------------------------------------------------------------- subjects


class Subject:
    """A subject folder (see the module docstring).

    ``load_frame`` remembers the point count of the first frame it reads and refuses frames
    with another count (N is equal across a subject's frames).
    """

    def __init__(self, root: Path, info: SubjectInfo) -> None:
        self.root = root
        self.info = info
        self._num_points: int | None = None

    def __repr__(self) -> str:
        return f"Subject({str(self.root)!r}, name={self.info.name!r})"

    def body_path(self) -> str | Path:
        """``"open"`` or the resolved path of the subject's body file."""
        if self.info.body == "open":
            return "open"
        p = Path(self.info.body).expanduser()
        return p if p.is_absolute() else self.root / p

    def load_body(self) -> BodyModel:
        """The subject's minimal body, with ``betas`` applied when given."""
        body = load_body(self.body_path())
        if len(self.info.betas):
            body = body.with_betas(np.asarray(self.info.betas, dtype=np.float32))
        return body

    def frame_paths(self, split: str) -> list[Path]:
        """Sorted ``*.npz`` frame files of ``split`` ("train" or "test"); [] if absent."""
        if split not in SPLITS:
            raise FiteError("unknown split", path=self.root, field="split",
                            expected=f"one of {list(SPLITS)}", found=repr(split))
        folder = self.root / split
        if not folder.is_dir():
            return []
        return sorted(p for p in folder.glob("*.npz") if p.is_file())

    def load_frame(self, path: str | Path) -> ScanFrame:
        """Read and validate one frame (a :class:`FiteError` naming the file on failure)."""
        frame = read_frame(path, num_points=self._num_points)
        if self._num_points is None:
            self._num_points = frame.num_points
        return frame

    def frames(self, split: str) -> Iterator[ScanFrame]:
        """Validated frames of ``split`` in file-name order."""
        for path in self.frame_paths(split):
            yield self.load_frame(path)


def open_subject(root: str | Path, require_info: bool = True) -> Subject:
    """Open a subject folder. Without ``subject.toml`` it is an error unless
    ``require_info`` is False (then the info is the default: the open body)."""
    root = Path(root)
    if not root.is_dir():
        raise FiteError("subject folder not found", path=root, expected="a directory")
    if (root / SUBJECT_FILE).exists():
        info = read_subject_info(root)
    elif require_info:
        raise FiteError("no subject.toml in the subject folder (write one with "
                        "fite_core.scans.write_subject_info)", path=root / SUBJECT_FILE)
    else:
        info = SubjectInfo(name=root.name)
    return Subject(root, info)


# ---------------------------------------------------------------------------- winding numbers


def winding_numbers(v: np.ndarray, f: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Generalized winding numbers of mesh ``(v [V,3], f [F,3])`` at ``queries [M,3]``.

    Returns ``[M]`` float64: about 1 inside a closed, outward-oriented surface, about 0
    outside, and a smooth in-between value near the holes of an open surface (libigl's fast
    winding number for triangle soups).
    """
    q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    if len(q) == 0:
        return np.zeros(0, dtype=np.float64)
    import igl

    return np.asarray(igl.fast_winding_number(
        np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64), q))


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


# ---------------------------------------------------------------------------- occupancy


@dataclasses.dataclass
class OccupancySampleConfig:
    """Stage one's per-frame occupancy samples (DESIGN.md section 7).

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
