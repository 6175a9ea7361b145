"""Motion files: AMASS ``.npz`` (SMPL, SMPL-H, SMPL-X layouts) and FITE/POP/CAPE per-frame
``.npz`` folders, read with checks that name the file and field; and the AMASS writer.
"""

from __future__ import annotations

import math
import zipfile
import zlib
from pathlib import Path

import numpy as np

from fite_core.errors import FiteError
from fite_core.fileio import NpzArrays, read_toml, require_array, require_zip, save_npz_atomic
from fite_core.motion.builtin import BUILTIN_MOTIONS, DEFAULT_BUILTIN_FRAMES, procedural_motion
from fite_core.motion.sequence import SMPL_REST_PELVIS, PoseSequence

DEFAULT_FOLDER_FPS = 30.0

AMASS_WIDTHS = {72: "smpl", 156: "smplh", 165: "smplx"}

AMASS_LAYOUT_WIDTH = {"smpl": 72, "smplh": 156, "smplx": 165}

BODY_POSE_VALUES = 66  # root + 21 body joints shared by SMPL, SMPL-H and SMPL-X



def _read_npz_keys(path: Path, keys: tuple[str, ...]) -> NpzArrays:
    """Read only ``keys`` (those present) from an ``.npz``, without pickles; every failure is
    a :class:`FiteError` naming the file (and the key when one member is bad)."""
    require_zip(path)
    out = NpzArrays()
    key = None
    try:
        with np.load(path, allow_pickle=False) as data:
            out.file_keys = sorted(data.files)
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



def _keys_of(data: NpzArrays) -> list[str]:
    return list(data.file_keys)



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
    return PoseSequence(poses, trans, fps, "z", str(path), betas, gender, "amass",
                        np.array(SMPL_REST_PELVIS))



def _subject_toml(folder: Path) -> Path | None:
    """``subject.toml`` beside or above a folder of frames, if any."""
    for cand in (folder / "subject.toml", folder.parent / "subject.toml"):
        if cand.is_file():
            return cand
    return None


def _subject_fps(folder: Path) -> float | None:
    cand = _subject_toml(folder)
    if cand is not None:
        fps = read_toml(cand).get("fps")
        if isinstance(fps, int | float) and fps > 0:
            return float(fps)
    return None


def frames_pelvis(folder: Path) -> np.ndarray:
    """The rest pelvis ``[3]`` of the body a folder of frames was made for: its subject's
    body (``subject.toml`` beside or above, with its shape) when there is one and it loads,
    else SMPL's (FITE, POP and CAPE frames are fitted to SMPL)."""
    from fite_core.body.files import load_body

    cand = _subject_toml(folder)
    if cand is None:
        return np.array(SMPL_REST_PELVIS)
    info = read_toml(cand)
    spec = str(info.get("body", "open"))
    if spec != "open":
        path = Path(spec).expanduser()
        spec = str(path if path.is_absolute() else cand.parent / path)
    try:
        body = load_body(spec)
        body = body.shaped(dict(info.get("shape") or {}), field="shape").scaled(
            float(info.get("scale", 1.0)))
    except (FiteError, TypeError, ValueError):
        return np.array(SMPL_REST_PELVIS)
    return body.joints[0].astype(np.float64)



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
                        "frames", frames_pelvis(folder))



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
                            "fite-frame", frames_pelvis(p.parent))
    raise FiteError("not a motion file", path=p, field="poses",
                    expected="AMASS keys 'poses','trans' or FITE keys 'pose','transl'",
                    found=f"keys {keys}")



def save_amass_npz(path: str | Path, seq: PoseSequence, root_joint: np.ndarray | None = None,
                   layout: str = "smplh") -> None:
    """Write ``seq`` in the AMASS layout (Z-up): ``poses`` ``[T,156]`` (``layout="smplh"``),
    ``[T,165]`` (``"smplx"``) or ``[T,72]`` (``"smpl"``), ``trans``, ``mocap_framerate``,
    ``betas``, ``gender``. A Y-up sequence is converted with :meth:`PoseSequence.to_amass`
    (``root_joint``: the rest pelvis of the body it poses, when the sequence does not say),
    so ``trans`` moves SMPL's rest pelvis as AMASS's does and reading the file back
    (:meth:`PoseSequence.retarget`) gives the same motion. SMPL-H/X files keep joints 0..21
    only."""
    if layout not in AMASS_LAYOUT_WIDTH:
        raise FiteError("unknown AMASS layout", field="layout",
                        expected=str(list(AMASS_LAYOUT_WIDTH)), found=repr(layout))
    z = seq.to_amass(root_joint)
    width = AMASS_LAYOUT_WIDTH[layout]
    poses = np.zeros((z.num_frames, width), np.float32)
    keep = 72 if width == 72 else BODY_POSE_VALUES
    poses[:, :keep] = z.poses[:, :keep]
    betas = z.betas if z.betas is not None else np.zeros(16, np.float32)
    save_npz_atomic(path, poses=poses, trans=z.transl.astype(np.float32),
                    mocap_framerate=np.array(z.fps, np.float64),
                    betas=betas.astype(np.float32), gender=np.array(z.gender or "neutral"))
