"""Pose sequences: AMASS and FITE/POP readers, resampling, up-axis conversion, procedural motions.

A :class:`PoseSequence` holds SMPL axis-angle poses ``[T, 72]`` and root translations
``[T, 3]`` at a frame rate, in a world that is Y-up (body space, FITE/POP data, procedural
motions) or Z-up (AMASS). :meth:`PoseSequence.to_y_up` converts the latter exactly.

Rotations are interpolated on the unit quaternion sphere (slerp, shortest arc); translations
linearly.
"""

from __future__ import annotations

import dataclasses
import math
import zipfile
import zlib
from pathlib import Path
from types import MappingProxyType

import numpy as np

from fite_core.errors import FiteError
from fite_core.fileio import read_toml, require_array, save_npz_atomic

BUILTIN_MOTIONS: tuple[str, ...] = ("walk", "run", "arm_raise", "squat", "twist", "random")
DEFAULT_BUILTIN_FRAMES = 120
DEFAULT_FOLDER_FPS = 30.0
AMASS_WIDTHS = {72: "smpl", 156: "smplh", 165: "smplx"}
AMASS_LAYOUT_WIDTH = {"smpl": 72, "smplh": 156, "smplx": 165}
BODY_POSE_VALUES = 66  # root + 21 body joints shared by SMPL, SMPL-H and SMPL-X

# Rough per-joint limits of the axis-angle components (radians, SMPL axes: x = left, y = up,
# z = forward; for the left side +z raises/abducts, for the right side -z does).
_LIMITS_DEG: tuple[tuple[tuple[float, float], ...], ...] = (
    ((-20, 20), (-30, 30), (-12, 12)),     # pelvis
    ((-95, 30), (-30, 30), (-10, 55)),     # L_hip
    ((-95, 30), (-30, 30), (-55, 10)),     # R_hip
    ((-15, 35), (-20, 20), (-15, 15)),     # spine1
    ((0, 125), (-5, 5), (-3, 3)),          # L_knee
    ((0, 125), (-5, 5), (-3, 3)),          # R_knee
    ((-10, 25), (-20, 20), (-12, 12)),     # spine2
    ((-40, 30), (-15, 15), (-15, 15)),     # L_ankle
    ((-40, 30), (-15, 15), (-15, 15)),     # R_ankle
    ((-10, 25), (-20, 20), (-12, 12)),     # spine3
    ((-20, 20), (-5, 5), (-5, 5)),         # L_foot
    ((-20, 20), (-5, 5), (-5, 5)),         # R_foot
    ((-30, 35), (-40, 40), (-25, 25)),     # neck
    ((-10, 10), (-15, 15), (-15, 20)),     # L_collar
    ((-10, 10), (-15, 15), (-20, 15)),     # R_collar
    ((-25, 30), (-35, 35), (-20, 20)),     # head
    ((-60, 60), (-80, 35), (-80, 75)),     # L_shoulder
    ((-60, 60), (-35, 80), (-75, 80)),     # R_shoulder
    ((-20, 20), (-130, 0), (-5, 5)),       # L_elbow
    ((-20, 20), (0, 130), (-5, 5)),        # R_elbow
    ((-35, 35), (-25, 25), (-40, 40)),     # L_wrist
    ((-35, 35), (-25, 25), (-40, 40)),     # R_wrist
    ((-10, 10), (-10, 10), (-10, 10)),     # L_hand
    ((-10, 10), (-10, 10), (-10, 10)),     # R_hand
)


# ---------------------------------------------------------------- quaternions (w, x, y, z)


def axis_angle_to_quat(aa: np.ndarray) -> np.ndarray:
    """Axis-angle ``[..., 3]`` -> unit quaternions ``[..., 4]`` (w, x, y, z), float64."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * theta
    small = theta < 1e-6
    # sin(theta/2)/theta with its Taylor series near zero
    k = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half), aa * k], -1)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` (need not be unit) -> axis-angle ``[..., 3]``, angle in
    ``[0, pi]``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    k = np.where(small, 2.0 / np.maximum(w, 1e-12), angle / np.where(small, 1.0, s))
    return v * k


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``[..., 4]`` quaternions (rotation ``R_a R_b``)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Shortest-arc spherical interpolation of unit quaternions ``[..., 4]``; ``t`` broadcasts
    against ``[...]``. Results are unit quaternions."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    near = sin < 1e-6
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def slerp_axis_angle(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Slerp between axis-angle rotations ``[..., 3]`` -> ``[..., 3]``."""
    return quat_to_axis_angle(slerp(axis_angle_to_quat(a), axis_angle_to_quat(b), t))


def _rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# Z-up world (AMASS) -> Y-up body world: -90 degrees about X, (x, y, z) -> (x, z, -y).
Z_UP_TO_Y_UP: np.ndarray = _rot_x(-90.0)
Z_UP_TO_Y_UP.setflags(write=False)


def _matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """A single rotation matrix ``[3,3]`` -> quaternion ``[4]``."""
    tr = np.trace(m)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    return np.asarray(q)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ---------------------------------------------------------------- the sequence


@dataclasses.dataclass
class PoseSequence:
    """SMPL pose sequence.

    Attributes:
        poses: axis-angle ``[T, 72]`` float32 (root first, SMPL joint order).
        transl: root translation ``[T, 3]`` float32, metres.
        fps: frames per second.
        up_axis: ``"y"`` (body space) or ``"z"`` (AMASS worlds).
        source: where it came from (file path or ``builtin:<name>``).
        betas: shape coefficients ``[S]`` when the source had them.
        gender: ``"male"``/``"female"``/``"neutral"`` when the source said so.
        source_format: ``"amass"``, ``"frames"`` (per-frame folder), ``"fite-frame"``,
            ``"builtin"`` or ``""``.
    """

    poses: np.ndarray
    transl: np.ndarray
    fps: float = 30.0
    up_axis: str = "y"
    source: str = ""
    betas: np.ndarray | None = None
    gender: str | None = None
    source_format: str = ""

    def __post_init__(self) -> None:
        where = self.source or "pose sequence"
        self.poses = np.ascontiguousarray(self.poses, dtype=np.float32)
        self.transl = np.ascontiguousarray(self.transl, dtype=np.float32)
        if self.poses.ndim != 2 or self.poses.shape[1] != 72:
            raise FiteError("wrong shape", path=where, field="poses", expected="[T,72]",
                            found=str(list(self.poses.shape)))
        t = self.poses.shape[0]
        if t == 0:
            raise FiteError("empty sequence", path=where, field="poses",
                            expected="at least 1 frame", found="0 frames")
        if self.transl.shape != (t, 3):
            raise FiteError("wrong shape", path=where, field="transl", expected=f"[{t},3]",
                            found=str(list(self.transl.shape)))
        for name, arr in (("poses", self.poses), ("transl", self.transl)):
            if not np.isfinite(arr).all():
                raise FiteError("non-finite values", path=where, field=name,
                                expected="finite numbers",
                                found=f"{int((~np.isfinite(arr)).sum())} NaN/inf")
        self.fps = float(self.fps)
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise FiteError("bad frame rate", path=where, field="fps", expected="> 0",
                            found=str(self.fps))
        if self.up_axis not in ("y", "z"):
            raise FiteError("bad up axis", path=where, field="up_axis", expected="'y' or 'z'",
                            found=repr(self.up_axis))
        if self.betas is not None:
            self.betas = np.asarray(self.betas, dtype=np.float32).reshape(-1)

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    def _with(self, **changes: object) -> PoseSequence:
        return dataclasses.replace(self, **changes)

    def slice(self, a: int, b: int | None = None) -> PoseSequence:
        """Frames ``a:b`` (Python slice semantics); an empty range is a :class:`FiteError`."""
        return self._with(poses=self.poses[a:b].copy(), transl=self.transl[a:b].copy())

    def _convert_up(self, rot: np.ndarray, root_joint: np.ndarray) -> tuple[np.ndarray, ...]:
        """Premultiply the world by ``rot [3,3]``. SMPL rotates the root about the rest pelvis
        joint ``j``: x' = R0 (x - j) + j + t, so the new world needs R0' = C R0 and
        t' = C (j + t) - j."""
        j = np.asarray(root_joint, dtype=np.float64).reshape(3)
        q_c = _matrix_to_quat(rot)
        root = quat_to_axis_angle(quat_mul(q_c[None], axis_angle_to_quat(self.poses[:, :3])))
        poses = self.poses.copy()
        poses[:, :3] = root
        transl = (self.transl.astype(np.float64) + j) @ rot.T - j
        return poses, transl

    def to_y_up(self, root_joint: np.ndarray) -> PoseSequence:
        """The sequence in a Y-up world (a copy if already Y-up).

        ``root_joint [3]`` is the body's rest pelvis position (``body.joints[0]``); with it the
        conversion is exact: posing the result equals posing the original and rotating the
        vertices by -90 degrees about X.
        """
        if self.up_axis == "y":
            return self._with(poses=self.poses.copy(), transl=self.transl.copy())
        poses, transl = self._convert_up(Z_UP_TO_Y_UP, root_joint)
        return self._with(poses=poses, transl=transl, up_axis="y")

    def to_z_up(self, root_joint: np.ndarray) -> PoseSequence:
        """Inverse of :meth:`to_y_up` (for writing AMASS files)."""
        if self.up_axis == "z":
            return self._with(poses=self.poses.copy(), transl=self.transl.copy())
        poses, transl = self._convert_up(Z_UP_TO_Y_UP.T, root_joint)
        return self._with(poses=poses, transl=transl, up_axis="z")

    def resample(self, fps: float) -> PoseSequence:
        """Resample to ``fps`` over the same time span (frame k at time k/fps): slerp for every
        joint rotation, linear for translation. 60 -> 30 fps halves the frame count."""
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise FiteError("bad frame rate", path=self.source or None, field="fps",
                            expected="> 0", found=str(fps))
        if abs(fps - self.fps) < 1e-9:
            return self._with(poses=self.poses.copy(), transl=self.transl.copy())
        n_old = self.num_frames
        n_new = int(math.floor((n_old - 1) * fps / self.fps + 1e-6)) + 1
        pos = np.arange(n_new) * (self.fps / fps)
        i0 = np.minimum(np.floor(pos + 1e-9).astype(np.int64), n_old - 1)
        i1 = np.minimum(i0 + 1, n_old - 1)
        frac = np.clip(pos - i0, 0.0, 1.0)
        aa = self.poses.reshape(n_old, 24, 3)
        rot = slerp_axis_angle(aa[i0], aa[i1], frac[:, None])
        tr = self.transl[i0] * (1.0 - frac[:, None]) + self.transl[i1] * frac[:, None]
        return self._with(poses=rot.reshape(n_new, 72), transl=tr, fps=fps)

    def without_root(self) -> PoseSequence:
        """Root rotation and translation removed (the body articulates in place, facing +Z)."""
        poses = self.poses.copy()
        poses[:, :3] = 0.0
        return self._with(poses=poses, transl=np.zeros_like(self.transl))


def remove_root_rotation(poses: np.ndarray) -> np.ndarray:
    """``poses [..., 72]`` with the root's axis-angle zeroed (a copy)."""
    out = np.array(poses, dtype=np.float32, copy=True)
    out[..., :3] = 0.0
    return out


def warmup(sequence: PoseSequence, frames: int, start_transl: np.ndarray | None = None
           ) -> PoseSequence:
    """Prepend ``frames`` frames that ease (smoothstep + slerp) from FITE's canonical pose at
    ``start_transl`` (default the origin) into the sequence's first frame; a Y-up sequence is
    required (the canonical pose stands in Y-up body space)."""
    if frames <= 0:
        return sequence
    if sequence.up_axis != "y":
        raise FiteError("warm-up needs a Y-up sequence; convert with to_y_up first",
                        path=sequence.source or None, field="up_axis", expected="'y'",
                        found=repr(sequence.up_axis))
    from fite_core.lbs import canonical_pose

    canon = canonical_pose().numpy().astype(np.float64).reshape(24, 3)
    first = sequence.poses[0].astype(np.float64).reshape(24, 3)
    s = _smoothstep(np.arange(frames) / frames)
    rot = slerp_axis_angle(np.broadcast_to(canon, (frames, 24, 3)),
                           np.broadcast_to(first, (frames, 24, 3)), s[:, None])
    t0 = np.zeros(3) if start_transl is None else np.asarray(start_transl, np.float64)
    tr = t0[None] * (1.0 - s[:, None]) + sequence.transl[0].astype(np.float64)[None] * s[:, None]
    return sequence._with(poses=np.concatenate([rot.reshape(frames, 72), sequence.poses]),
                          transl=np.concatenate([tr, sequence.transl]))


# ---------------------------------------------------------------- readers


def require_zip(path: Path) -> None:
    """A :class:`FiteError` unless ``path`` exists and starts like a zip archive (an ``.npz``);
    catches text or other files renamed ``.npz`` before numpy guesses at them."""
    if not path.exists():
        raise FiteError("file not found", path=path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):
        what = "an empty file" if not head else (
            "a single .npy array" if head.startswith(b"\x93NUMPY") else f"bytes {head!r}")
        raise FiteError("not an .npz archive", path=path, expected="a numpy .npz (zip) file",
                        found=what)


def _read_npz_keys(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Read only ``keys`` (those present) from an ``.npz``, without pickles; every failure is
    a :class:`FiteError` naming the file (and the key when one member is bad)."""
    require_zip(path)
    out: dict[str, np.ndarray] = {}
    key = None
    try:
        with np.load(path, allow_pickle=False) as data:
            out["__keys__"] = np.array(sorted(data.files))
            for key in keys:
                if key in data.files:
                    out[key] = data[key]
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error, KeyError) as exc:
        raise FiteError("not a readable .npz archive", path=path, field=key,
                        expected="a numpy .npz (zip) file",
                        found=f"{type(exc).__name__}: {exc}") from None
    except ValueError as exc:
        msg = str(exc)
        what = "plain numeric arrays" if "pickle" in msg else "a readable array"
        raise FiteError("unreadable array", path=path, field=key, expected=what,
                        found=msg) from None
    return out


def _keys_of(data: dict[str, np.ndarray]) -> list[str]:
    return [str(k) for k in data.get("__keys__", np.array([])).tolist()]


def _scalar(data: dict[str, np.ndarray], key: str, path: Path) -> float:
    arr = require_array(data, key, path)
    if arr.size != 1:
        raise FiteError("wrong shape", path=path, field=key, expected="a scalar",
                        found=str(list(arr.shape)))
    return float(arr.reshape(-1)[0])


def _text(arr: np.ndarray) -> str:
    val = np.asarray(arr).reshape(-1)[0] if np.asarray(arr).size else ""
    if isinstance(val, bytes):
        return val.decode("utf-8", "replace")
    return str(val)


def _amass_poses(data: dict[str, np.ndarray], path: Path) -> tuple[np.ndarray, str]:
    if "poses" in data:
        poses = require_array(data, "poses", path, (None, None))
        layout = AMASS_WIDTHS.get(poses.shape[1])
        if layout is None:
            raise FiteError("wrong shape", path=path, field="poses",
                            expected="[T,72] (SMPL), [T,156] (SMPL-H) or [T,165] (SMPL-X)",
                            found=str(list(poses.shape)))
    else:  # SMPL-X style split keys
        root = require_array(data, "root_orient", path, (None, 3))
        body = require_array(data, "pose_body", path, (None, 63))
        if len(root) != len(body):
            raise FiteError("frame counts differ", path=path, field="pose_body",
                            expected=f"[{len(root)},63] like 'root_orient'",
                            found=str(list(body.shape)))
        poses, layout = np.concatenate([root, body], 1), "smplx-split"
    if poses.shape[0] == 0:
        raise FiteError("empty sequence", path=path, field="poses", expected="at least 1 frame",
                        found=str(list(poses.shape)))
    if poses.shape[1] != 72:
        poses = np.concatenate([poses[:, :BODY_POSE_VALUES],
                                np.zeros((len(poses), 72 - BODY_POSE_VALUES), poses.dtype)], 1)
    return poses, layout


def read_amass_npz(path: str | Path) -> PoseSequence:
    """Read an AMASS ``.npz`` (SMPL-H ``poses [T,156]``, SMPL-X ``[T,165]`` or SMPL ``[T,72]``;
    or SMPL-X ``root_orient``/``pose_body``), ``trans [T,3]``, ``mocap_framerate`` /
    ``mocap_frame_rate``, optional ``betas``, ``gender``. Hands of SMPL-H/X are dropped (SMPL
    hand joints 22/23 = 0). The result is Z-up, as AMASS worlds are."""
    path = Path(path)
    data = _read_npz_keys(path, ("poses", "root_orient", "pose_body", "trans",
                                 "mocap_framerate", "mocap_frame_rate", "betas", "gender"))
    poses, layout = _amass_poses(data, path)
    t = poses.shape[0]
    trans = require_array(data, "trans", path, (None, 3))
    if trans.shape[0] != t:
        raise FiteError("frame counts differ", path=path, field="trans",
                        expected=f"[{t},3] like 'poses'", found=str(list(trans.shape)))
    if "mocap_framerate" in data:
        fps = _scalar(data, "mocap_framerate", path)
        fps_key = "mocap_framerate"
    elif "mocap_frame_rate" in data:
        fps = _scalar(data, "mocap_frame_rate", path)
        fps_key = "mocap_frame_rate"
    else:
        raise FiteError("missing key", path=path, field="mocap_framerate",
                        expected="'mocap_framerate' or 'mocap_frame_rate'",
                        found=f"keys {_keys_of(data)}")
    if not (math.isfinite(fps) and fps > 0):
        raise FiteError("bad frame rate", path=path, field=fps_key, expected="> 0",
                        found=str(fps))
    betas = None
    if "betas" in data:
        betas = require_array(data, "betas", path).reshape(-1)
    gender = _text(data["gender"]) if "gender" in data else None
    return PoseSequence(poses, trans, fps, "z", str(path), betas, gender, "amass")


def _subject_fps(folder: Path) -> float | None:
    for cand in (folder / "subject.toml", folder.parent / "subject.toml"):
        if cand.is_file():
            fps = read_toml(cand).get("fps")
            if isinstance(fps, int | float) and fps > 0:
                return float(fps)
    return None


def _frame_arrays(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``pose [72]`` and ``transl [3]`` of one FITE/POP/CAPE frame file."""
    data = _read_npz_keys(path, ("pose", "transl"))
    pose = require_array(data, "pose", path)
    transl = require_array(data, "transl", path)
    if pose.size != 72:
        raise FiteError("wrong shape", path=path, field="pose", expected="[72]",
                        found=str(list(pose.shape)))
    if transl.size != 3:
        raise FiteError("wrong shape", path=path, field="transl", expected="[3]",
                        found=str(list(transl.shape)))
    return pose.reshape(72), transl.reshape(3)


def read_frame_folder(folder: str | Path, fps: float | None = None) -> PoseSequence:
    """A folder of per-frame ``.npz`` (``pose [72]``, ``transl [3]``, Y-up), sorted by name.
    ``fps``: given, else ``subject.toml``'s ``fps`` beside or above the folder, else 30."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".npz" and p.is_file())
    if not files:
        raise FiteError("no frames in folder", path=folder, field="*.npz",
                        expected="per-frame .npz files with 'pose' and 'transl'",
                        found="0 files")
    poses, transl = zip(*(_frame_arrays(p) for p in files), strict=True)
    rate = fps if fps is not None else (_subject_fps(folder) or DEFAULT_FOLDER_FPS)
    return PoseSequence(np.stack(poses), np.stack(transl), rate, "y", str(folder), None, None,
                        "frames")


def load_motion(path: str | Path, fps: float | None = None, frames: int | None = None,
                seed: int = 0) -> PoseSequence:
    """Load a motion: an AMASS ``.npz``, a FITE frame ``.npz`` (``pose``/``transl``, one frame
    or ``[T,72]``), a folder of per-frame ``.npz``, or a built-in name (:data:`BUILTIN_MOTIONS`,
    optionally ``name:frames``).

    ``fps`` is the folder/frame frame rate (default 30) or the built-in's; ``frames`` and
    ``seed`` apply to built-ins (default 120 frames)."""
    spec = str(path)
    p = Path(spec)
    if not p.exists():
        name, _, count = spec.partition(":")
        if name in BUILTIN_MOTIONS:
            n = frames if frames is not None else DEFAULT_BUILTIN_FRAMES
            if count:
                if not count.isdigit() or int(count) < 1:
                    raise FiteError("bad built-in motion length", path=spec, field="frames",
                                    expected="a positive integer after ':'", found=count)
                n = int(count)
            return procedural_motion(name, n, fps if fps is not None else 30.0, seed)
        raise FiteError("motion not found", path=spec,
                        expected=f"a file, a folder or one of {list(BUILTIN_MOTIONS)}",
                        found="no such file")
    if p.is_dir():
        return read_frame_folder(p, fps)
    if p.suffix.lower() != ".npz":
        raise FiteError("unknown motion file type", path=p, expected=".npz or a folder",
                        found=p.suffix or "no extension")
    data = _read_npz_keys(p, ("pose", "transl"))
    keys = _keys_of(data)
    if "poses" in keys or "root_orient" in keys:
        return read_amass_npz(p)
    if "pose" in keys:
        pose = require_array(data, "pose", p)
        pose = pose.reshape(1, -1) if pose.ndim == 1 else pose
        if pose.ndim != 2 or pose.shape[1] != 72:
            raise FiteError("wrong shape", path=p, field="pose", expected="[72] or [T,72]",
                            found=str(list(data["pose"].shape)))
        transl = require_array(data, "transl", p) if "transl" in keys else \
            np.zeros((len(pose), 3), np.float32)
        if transl.size != 3 * len(pose):
            raise FiteError("wrong shape", path=p, field="transl",
                            expected=f"[{len(pose)},3]", found=str(list(transl.shape)))
        transl = transl.reshape(-1, 3)
        if len(pose) == 0:
            raise FiteError("empty sequence", path=p, field="pose",
                            expected="at least 1 frame", found="0 frames")
        return PoseSequence(pose, transl, fps or DEFAULT_FOLDER_FPS, "y", str(p), None, None,
                            "fite-frame")
    raise FiteError("not a motion file", path=p, field="poses",
                    expected="AMASS keys 'poses','trans' or FITE keys 'pose','transl'",
                    found=f"keys {keys}")


def save_amass_npz(path: str | Path, seq: PoseSequence, root_joint: np.ndarray | None = None,
                   layout: str = "smplh") -> None:
    """Write ``seq`` in the AMASS layout (Z-up): ``poses`` ``[T,156]`` (``layout="smplh"``),
    ``[T,165]`` (``"smplx"``) or ``[T,72]`` (``"smpl"``), ``trans``, ``mocap_framerate``,
    ``betas``, ``gender``. A Y-up sequence is converted with :meth:`PoseSequence.to_z_up`
    about ``root_joint`` (the body's rest pelvis; default the origin, exact only if the
    reader converts back about the same point). SMPL-H/X files keep joints 0..21 only."""
    if layout not in AMASS_LAYOUT_WIDTH:
        raise FiteError("unknown AMASS layout", field="layout",
                        expected=str(list(AMASS_LAYOUT_WIDTH)), found=repr(layout))
    z = seq.to_z_up(np.zeros(3) if root_joint is None else root_joint)
    width = AMASS_LAYOUT_WIDTH[layout]
    poses = np.zeros((z.num_frames, width), np.float32)
    keep = 72 if width == 72 else BODY_POSE_VALUES
    poses[:, :keep] = z.poses[:, :keep]
    betas = z.betas if z.betas is not None else np.zeros(16, np.float32)
    save_npz_atomic(path, poses=poses, trans=z.transl.astype(np.float32),
                    mocap_framerate=np.array(z.fps, np.float64),
                    betas=betas.astype(np.float32), gender=np.array(z.gender or "neutral"))


# ---------------------------------------------------------------- procedural motions


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Per-joint axis-angle component limits ``(low [24,3], high [24,3])`` in radians, the box
    the ``random`` motion stays inside."""
    lim = np.radians(np.asarray(_LIMITS_DEG, dtype=np.float64))
    return lim[..., 0].copy(), lim[..., 1].copy()


# (poses [T,24,3], translation eased in from the origin [T,3], progression [T,3] | None)
_Motion = tuple[np.ndarray, np.ndarray, np.ndarray | None]


def _qx(a: np.ndarray) -> np.ndarray:
    return axis_angle_to_quat(np.stack([a, 0 * a, 0 * a], -1))


def _qy(a: np.ndarray) -> np.ndarray:
    return axis_angle_to_quat(np.stack([0 * a, a, 0 * a], -1))


def _qz(a: np.ndarray) -> np.ndarray:
    return axis_angle_to_quat(np.stack([0 * a, 0 * a, a], -1))


def _arms(p: np.ndarray, lower: np.ndarray, swing: np.ndarray, elbow: np.ndarray) -> None:
    """Lower both arms from the T-pose by ``lower`` rad, then swing them about X (positive =
    backwards; the right arm swings opposite), elbows flexed forward by ``elbow``."""
    for j, side in ((16, 1.0), (17, -1.0)):
        q = quat_mul(_qx(side * swing), _qz(-side * lower))
        p[:, j] = quat_to_axis_angle(q)
    p[:, 18, 1] = -elbow
    p[:, 19, 1] = elbow


def _gait(t: np.ndarray, tau: np.ndarray, period: float, hip: float, hip_bias: float,
          knee_base: float, knee: float, arm_lower: float, arm_swing: float, elbow: float,
          lean: float,
          speed: float, bounce: float) -> _Motion:
    phi = 2 * np.pi * t / period
    p = np.zeros((len(t), 24, 3))
    for j_hip, j_knee, j_ankle, off in ((1, 4, 7, 0.0), (2, 5, 8, np.pi)):
        ph = phi + off
        p[:, j_hip, 0] = hip_bias - hip * np.sin(ph)
        p[:, j_knee, 0] = knee_base + knee * np.maximum(0.0, np.cos(ph + 0.3)) ** 2
        p[:, j_ankle, 0] = 0.15 * np.sin(ph) - 0.05
    p[:, 0, 1] = -0.08 * np.sin(phi)           # pelvis yaw follows the forward leg
    p[:, 3, 0] = lean
    p[:, 9, 1] = 0.1 * np.sin(phi)             # chest counter-rotates
    p[:, 12, 1] = -0.03 * np.sin(phi)
    _arms(p, np.full(len(t), arm_lower), arm_swing * np.sin(phi),
          elbow + 0.1 * elbow * np.sin(phi))
    tr = np.stack([0.01 * np.sin(phi), bounce * np.cos(2 * phi) - bounce, 0 * t], -1)
    prog = np.stack([0 * t, 0 * t, speed * tau], -1)
    return p, tr, prog


def _walk(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    return _gait(t, tau, 1.1, 0.42, -0.05, 0.08, 0.6, 1.25, 0.28, 0.25, 0.03, 1.2, 0.015)


def _run(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    return _gait(t, tau, 0.72, 0.62, -0.2, 0.3, 1.2, 1.3, 0.5, 1.3, 0.15, 3.0, 0.035)


def _arm_raise(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    a = np.sin(2 * np.pi * t / 3.0)
    p = np.zeros((len(t), 24, 3))
    p[:, 1, 2], p[:, 2, 2] = 0.12, -0.12
    p[:, 16, 2], p[:, 17, 2] = 1.15 * a, -1.15 * a
    p[:, 13, 2], p[:, 14, 2] = 0.15 * np.maximum(a, 0), -0.15 * np.maximum(a, 0)
    bend = 0.2 * (1 - np.cos(2 * np.pi * t / 3.0)) / 2
    p[:, 18, 1], p[:, 19, 1] = -bend, bend
    p[:, 15, 0] = -0.1 * np.maximum(a, 0)
    return p, np.zeros((len(t), 3)), None


def _squat(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    s = 0.5 - 0.5 * np.cos(2 * np.pi * t / 3.2)
    hip, shin = -1.45 * s, 0.55 * s            # thigh and shin angles about X
    p = np.zeros((len(t), 24, 3))
    for j_hip, j_knee, j_ankle, side in ((1, 4, 7, 1.0), (2, 5, 8, -1.0)):
        p[:, j_hip, 0] = hip
        p[:, j_hip, 2] = side * 0.2
        p[:, j_knee, 0] = shin - hip
        p[:, j_ankle, 0] = -shin
    p[:, 3, 0], p[:, 6, 0] = 0.35 * s, 0.1 * s
    p[:, 16, 1], p[:, 17, 1] = -1.3 * s, 1.3 * s  # arms reach forward
    thigh, shank = 0.40 * math.cos(0.2), 0.42 * math.cos(0.2)
    drop = thigh * (1 - np.cos(hip)) + shank * (1 - np.cos(shin))
    back = thigh * np.sin(hip) + shank * np.sin(shin)  # keep the feet under the body
    return p, np.stack([0 * s, -drop, back], -1), None


def _twist(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    a = np.sin(2 * np.pi * t / 2.5)
    p = np.zeros((len(t), 24, 3))
    p[:, 1, 2], p[:, 2, 2] = 0.2, -0.2
    p[:, 0, 1] = -0.12 * a
    for j in (3, 6, 9):
        p[:, j, 1] = 0.2 * a
    p[:, 12, 1] = 0.1 * a
    _arms(p, np.full(len(t), 1.0), 0.0 * a, np.full(len(t), 0.5))
    return p, np.zeros((len(t), 3)), None


def _random(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    """Smooth random trajectories: keys every ~0.8 s uniform in 55% of each joint's range,
    joined by monotone cubic (PCHIP) interpolation, which never leaves the keys' range."""
    from scipy.interpolate import PchipInterpolator

    lo, hi = joint_limits()
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    span = max(float(t[-1]), 1e-6)
    n_keys = max(2, int(math.ceil(span / 0.8)) + 1)
    key_t = np.linspace(0.0, span, n_keys)
    keys = mid + 0.55 * half * rng.uniform(-1.0, 1.0, size=(n_keys, 24, 3))
    if len(t) == 1:
        return keys[:1], np.zeros((1, 3)), None
    p = PchipInterpolator(key_t, keys, axis=0)(t)
    return np.clip(p, lo, hi), np.zeros((len(t), 3)), None


_MOTIONS = MappingProxyType({"walk": _walk, "run": _run, "arm_raise": _arm_raise,
                             "squat": _squat, "twist": _twist, "random": _random})


def procedural_motion(name: str, frames: int, fps: float = 30.0, seed: int = 0) -> PoseSequence:
    """A built-in motion, Y-up, facing +Z.

    ``walk`` (1.1 s gait cycle, 1.2 m/s), ``run`` (0.72 s, 3 m/s), ``arm_raise`` (arms up and
    down, 3 s), ``squat`` (3.2 s), ``twist`` (torso twist, 2.5 s), ``random`` (smooth random
    joint trajectories inside :func:`joint_limits`, seeded). Frame 0 is exactly FITE's
    canonical pose at the origin; the motion eases in over the first second (at most a third
    of the sequence), so a cloth simulation dressed in the canonical pose starts at rest.
    """
    if name not in _MOTIONS:
        raise FiteError("unknown built-in motion", field="name",
                        expected=f"one of {list(BUILTIN_MOTIONS)}", found=repr(name))
    if int(frames) < 1:
        raise FiteError("bad frame count", field="frames", expected=">= 1", found=str(frames))
    if not (math.isfinite(fps) and fps > 0):
        raise FiteError("bad frame rate", field="fps", expected="> 0", found=str(fps))
    from fite_core.lbs import canonical_pose

    frames = int(frames)
    t = np.arange(frames, dtype=np.float64) / fps
    rng = np.random.default_rng(seed)
    ramp = min(1.0, t[-1] / 3.0)
    s = _smoothstep(t / ramp) if ramp > 0 else np.zeros_like(t)
    # eased time: the integral of the ease-in s, so forward progression accelerates smoothly
    x = np.clip(t / ramp, 0.0, 1.0) if ramp > 0 else np.zeros_like(t)
    tau = ramp * (x**3 - x**4 / 2) + np.maximum(t - ramp, 0.0)
    aa, tr, prog = _MOTIONS[name](t, tau, rng)
    canon = np.broadcast_to(canonical_pose().numpy().astype(np.float64).reshape(24, 3),
                            aa.shape)
    aa = slerp_axis_angle(canon, aa, s[:, None])
    tr = tr * s[:, None] + (0.0 if prog is None else prog)
    if name == "random":
        aa = np.clip(aa, *joint_limits())
    return PoseSequence(aa.reshape(frames, 72), tr, fps, "y", f"builtin:{name}", None, None,
                        "builtin")
