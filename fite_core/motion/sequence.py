"""The pose sequence: SMPL axis-angle poses ``[T, 72]`` and root translations ``[T, 3]`` at a
frame rate, in a Y-up (body space, FITE/POP data, built-in motions) or Z-up (AMASS) world.

Rotations are interpolated on the unit quaternion sphere (slerp, shortest arc);
translations linearly.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fite_core.errors import FiteError
from fite_core.geometry.axes import Z_UP_TO_Y_UP
from fite_core.geometry.rotations import (
    axis_angle_to_quat,
    matrix_to_quat,
    quat_mul,
    quat_to_axis_angle,
    slerp_axis_angle,
)

SMPL_REST_PELVIS: np.ndarray = np.array([0.0, -0.22, 0.03])
"""SMPL's rest pelvis relative to its origin (metres, model frame; a centimetre or two more or
less with the shape). AMASS's ``trans`` moves this point: the pelvis in the AMASS world is
``SMPL_REST_PELVIS + trans``. A body whose rest pelvis sits elsewhere (the open body's is
0.91 m above its feet) must put its pelvis there too (:meth:`PoseSequence.retarget`)."""
SMPL_REST_PELVIS.setflags(write=False)


def smoothstep(x: np.ndarray) -> np.ndarray:
    """The cubic ease ``3x^2 - 2x^3`` of ``x`` clipped to [0, 1]."""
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
        pelvis: the rest pelvis ``[3]`` of the body ``transl`` was made for (SMPL's,
            :data:`SMPL_REST_PELVIS`, for AMASS; the subject's body for a subject's frames),
            or None when ``transl`` is meant for whichever body poses it (built-in motions).
    """

    poses: np.ndarray
    transl: np.ndarray
    fps: float = 30.0
    up_axis: str = "y"
    source: str = ""
    betas: np.ndarray | None = None
    gender: str | None = None
    source_format: str = ""
    pelvis: np.ndarray | None = None

    def __post_init__(self) -> None:
        where = self.source or "pose sequence"
        if self.pelvis is not None:
            self.pelvis = np.asarray(self.pelvis, dtype=np.float64).reshape(3)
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
        q_c = matrix_to_quat(rot)
        root = quat_to_axis_angle(quat_mul(q_c[None], axis_angle_to_quat(self.poses[:, :3])))
        poses = self.poses.copy()
        poses[:, :3] = root
        transl = (self.transl.astype(np.float64) + j) @ rot.T - j
        return poses, transl

    def retarget(self, pelvis: np.ndarray) -> PoseSequence:
        """The motion for a body whose rest pelvis is ``pelvis [3]`` (``body.joints[0]``), in
        the Y-up body world.

        The body's pelvis follows the path of the source body's pelvis (:attr:`pelvis`; for
        AMASS, ``SMPL_REST_PELVIS + trans`` turned Y-up), whatever the two bodies' proportions:
        ``transl' = C (pelvis_src + transl) - pelvis`` with ``C`` the up-axis rotation (identity
        for a Y-up motion), and the root orientation turned by ``C``. The result's
        :attr:`pelvis` is ``pelvis``, so retargeting again to the same body changes nothing.
        """
        target = np.asarray(pelvis, dtype=np.float64).reshape(3)
        source = target if self.pelvis is None else np.asarray(self.pelvis, np.float64)
        rot = Z_UP_TO_Y_UP if self.up_axis == "z" else np.eye(3)
        poses, transl = self._moved(rot, source, target)
        return self._with(poses=poses, transl=transl, up_axis="y", pelvis=target)

    def to_amass(self, pelvis: np.ndarray | None = None) -> PoseSequence:
        """The inverse of :meth:`retarget` for AMASS files: Z-up, ``transl`` moving SMPL's rest
        pelvis along this motion's pelvis path. ``pelvis`` is the rest pelvis of the body this
        (Y-up) motion poses when :attr:`pelvis` is not set."""
        if self.up_axis == "z":
            return self._with(poses=self.poses.copy(), transl=self.transl.copy())
        own = self.pelvis if self.pelvis is not None else pelvis
        if own is None:
            raise FiteError("the motion does not say which body its translation is for",
                            path=self.source or None, field="pelvis",
                            expected="the rest pelvis of the body it poses", found="none")
        poses, transl = self._moved(Z_UP_TO_Y_UP.T, np.asarray(own, np.float64),
                                    np.asarray(SMPL_REST_PELVIS, np.float64))
        return self._with(poses=poses, transl=transl, up_axis="z",
                          pelvis=np.array(SMPL_REST_PELVIS))

    def _moved(self, rot: np.ndarray, source: np.ndarray, target: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Poses with the root turned by ``rot [3,3]`` and translations that carry the pelvis
        of a body with rest pelvis ``target`` along ``rot (source + transl)``."""
        poses = self.poses.copy()
        if not np.allclose(rot, np.eye(3)):
            q_c = matrix_to_quat(rot)
            poses[:, :3] = quat_to_axis_angle(quat_mul(q_c[None],
                                                       axis_angle_to_quat(self.poses[:, :3])))
        transl = (self.transl.astype(np.float64) + source) @ rot.T - target
        return poses, transl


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




def warmup(sequence: PoseSequence, frames: int, start_transl: np.ndarray | None = None
           ) -> PoseSequence:
    """Prepend ``frames`` frames that ease (smoothstep + slerp) from FITE's canonical pose at
    ``start_transl`` (default the origin) into the sequence's first frame; a Y-up sequence is
    required (the canonical pose stands in Y-up body space)."""
    if frames <= 0:
        return sequence
    if sequence.up_axis != "y":
        raise FiteError("warm-up needs a Y-up sequence; retarget it first",
                        path=sequence.source or None, field="up_axis", expected="'y'",
                        found=repr(sequence.up_axis))
    from fite_core.body.lbs import canonical_pose

    canon = canonical_pose().numpy().astype(np.float64).reshape(24, 3)
    first = sequence.poses[0].astype(np.float64).reshape(24, 3)
    s = smoothstep(np.arange(frames) / frames)
    rot = slerp_axis_angle(np.broadcast_to(canon, (frames, 24, 3)),
                           np.broadcast_to(first, (frames, 24, 3)), s[:, None])
    t0 = np.zeros(3) if start_transl is None else np.asarray(start_transl, np.float64)
    tr = t0[None] * (1.0 - s[:, None]) + sequence.transl[0].astype(np.float64)[None] * s[:, None]
    return sequence._with(poses=np.concatenate([rot.reshape(frames, 72), sequence.poses]),
                          transl=np.concatenate([tr, sequence.transl]))
