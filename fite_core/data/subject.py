"""The subject folder: the training-data format (docs/design.md §6).

A subject is a folder::

    <subject>/subject.toml          SubjectInfo: which body, its shape, outfit, fps, notes
    <subject>/train/*.npz           one file per frame
    <subject>/test/*.npz

Each frame file holds ``pose [72]``, ``transl [3]``, ``scan_v [V,3]``, ``scan_f [F,3]``,
``scan_pc [N,3]`` and ``scan_n [N,3]`` (unit normals, N equal across the subject's frames), in
the scan world frame (metres, Y-up). Scans may be open surfaces; ``scan_pc`` samples only the
outer surface (:mod:`fite_core.data.occupancy`).
"""

from __future__ import annotations

import dataclasses
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from fite_core.body.files import load_body
from fite_core.body.model import BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import (
    config_from_dict,
    load_npz,
    read_toml,
    require_array,
    save_config,
    save_npz_atomic,
)

SPLITS: tuple[str, ...] = ("train", "test")

FRAME_KEYS: tuple[str, ...] = ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n")

SUBJECT_FILE = "subject.toml"

NORMAL_TOLERANCE = 1e-3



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
    ``.npz``), relative to the subject folder unless absolute. ``shape`` is a table of the
    body's shape parameters (``{name: value}``: the open body's phenotype such as ``height``,
    or SMPL's ``beta0``...; :mod:`fite_core.body.shape`), the others keep their default;
    ``scale`` then scales the shaped body uniformly (a fitted scan outside the shape space's
    heights).
    """

    name: str
    body: str = "open"
    shape: dict = dataclasses.field(default_factory=dict)
    scale: float = 1.0
    outfit: str = ""
    fps: float = 30.0
    notes: str = ""



def write_subject_info(root: str | Path, info: SubjectInfo) -> None:
    """Write ``root/subject.toml`` atomically."""
    info = dataclasses.replace(info, shape={str(k): float(v) for k, v in info.shape.items()})
    save_config(info, Path(root) / SUBJECT_FILE)



def read_subject_info(root: str | Path) -> SubjectInfo:
    path = Path(root) / SUBJECT_FILE
    data = read_toml(path)
    if "name" not in data:
        raise FiteError("missing key", path=path, field="name", expected="a subject name",
                        found=f"keys {sorted(data)}")
    info = config_from_dict(SubjectInfo, data, path)
    if not isinstance(info.shape, dict):
        raise FiteError("wrong type", path=path, field="shape",
                        expected="a [shape] table of name = value", found=repr(info.shape))
    try:
        info.shape = {str(k): float(v) for k, v in info.shape.items()}
        info.fps = float(info.fps)
        info.scale = float(info.scale)
    except (TypeError, ValueError) as exc:
        raise FiteError("wrong type", path=path, field="shape/fps", expected="numbers",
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
        """The subject's minimal body, with its ``shape`` and ``scale`` applied."""
        body = load_body(self.body_path())
        if self.info.shape or self.info.scale != 1.0:
            try:
                body = body.shaped(self.info.shape).scaled(self.info.scale)
            except FiteError as exc:
                raise FiteError(exc.message, path=self.root / SUBJECT_FILE, field=exc.field,
                                expected=exc.expected, found=exc.found) from exc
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
                        "fite_core.data.subject.write_subject_info)", path=root / SUBJECT_FILE)
    else:
        info = SubjectInfo(name=root.name)
    return Subject(root, info)



def filter_motions(paths: list[Path], motions: tuple | list) -> list[Path]:
    """Frames whose name starts with one of ``motions`` (``walk`` keeps ``walk_0003.npz``);
    all frames when ``motions`` is empty."""
    if not motions:
        return paths
    keep = tuple(f"{m}_" for m in motions) + tuple(motions)
    return [p for p in paths if p.stem.startswith(keep)]



def select_frames(paths: list[Path], limit: int) -> list[Path]:
    if limit and len(paths) > limit:
        keep = np.linspace(0, len(paths) - 1, limit).round().astype(int)
        return [paths[i] for i in sorted(set(keep.tolist()))]
    return paths



@dataclasses.dataclass
class SubjectFrames:
    """A subject's training frames held in memory: ``poses [F,72]``, ``transl [F,3]``,
    ``points [F,N,3]``, ``normals [F,N,3]`` (float32 numpy)."""

    name: str
    poses: np.ndarray
    transl: np.ndarray
    points: np.ndarray
    normals: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])



def load_subject_frames(root: str | Path, split: str = "train") -> SubjectFrames:
    """Read a subject folder's ``split`` into a :class:`SubjectFrames`."""

    subj = open_subject(root)
    frames = list(subj.frames(split))
    if not frames:
        raise FiteError("no frames", path=Path(root) / split, expected="*.npz frame files",
                        found="none")
    return SubjectFrames(
        subj.info.name, np.stack([f.pose for f in frames]), np.stack([f.transl for f in frames]),
        np.stack([f.scan_pc for f in frames]), np.stack([f.scan_n for f in frames]))
