"""A body's skeleton as an animation rig: bone tails, bone names, pose-bone channels.

The arithmetic behind an armature that carries a :class:`~fite_core.body.model.BodyModel`
(Blender's, in ``fite_blender.addon.armature``, which only moves these arrays in and out
of Blender). Conventions:

- The rig's own space is the body frame (Y-up, metres, SMPL rest = T-pose, identity rest
  rotations); a bone's head is its joint.
- A pose bone's rotation lives in the bone's rest frame ``M_b`` (columns = bone axes, the
  rotation part of the bone's rest matrix), so an SMPL joint rotation ``R_b`` (body frame,
  about the joint) is the pose-bone rotation ``M_b^T R_b M_b``; the root translation goes on
  the root bone's location as ``M_0^T transl``.
- Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import numpy as np

from fite_core.body.model import SMPL_JOINT_NAMES, BodyModel
from fite_core.errors import FiteError
from fite_core.geometry.rotations import (
    axis_angle_to_matrix_np,
    matrix_to_axis_angle_np,
    matrix_to_quat,
)

#: Where the bone of a joint with several children points (SMPL names).
PRIMARY_CHILD: dict[str, str] = {"pelvis": "spine1", "spine3": "neck"}
#: Other spellings of SMPL joint names used by SMPL add-ons (lower-case -> SMPL name).
JOINT_ALIASES: dict[str, str] = {
    **{f"left_{n}": f"L_{n}" for n in ("hip", "knee", "ankle", "foot", "collar", "shoulder",
                                       "elbow", "wrist", "hand")},
    **{f"right_{n}": f"R_{n}" for n in ("hip", "knee", "ankle", "foot", "collar", "shoulder",
                                        "elbow", "wrist", "hand")},
}
#: Name prefixes of the SMPL add-on's bones (``m_avg_L_Hip``), dropped before matching.
BONE_PREFIXES: tuple[str, ...] = ("m_avg_", "f_avg_")


def bone_tails(body: BodyModel) -> np.ndarray:
    """Tail positions ``[J, 3]`` (body frame, float64) for bones whose heads are
    ``body.joints [J, 3]``.

    A bone points at its (primary) child joint; a leaf continues its parent's direction with
    half the parent's length (at least 5 cm); a bone shorter than 1 mm points up 5 cm.
    """
    joints = body.joints.astype(np.float64)
    names = list(body.joint_names)
    parents = [int(p) for p in body.parents]
    children: dict[int, list[int]] = {k: [] for k in range(len(names))}
    for k, p in enumerate(parents):
        if p >= 0:
            children[p].append(k)
    tails = np.zeros_like(joints)
    for k, name in enumerate(names):
        kids = children[k]
        if name in PRIMARY_CHILD and PRIMARY_CHILD[name] in names:
            tail = joints[names.index(PRIMARY_CHILD[name])]
        elif len(kids) >= 1:
            tail = joints[kids[0]]
        elif parents[k] >= 0:
            d = joints[k] - joints[parents[k]]
            length = max(0.5 * float(np.linalg.norm(d)), 0.05)
            tail = joints[k] + d / max(float(np.linalg.norm(d)), 1e-9) * length
        else:
            tail = joints[k] + np.array([0.0, 0.1, 0.0])
        if np.linalg.norm(tail - joints[k]) < 1e-3:
            tail = joints[k] + np.array([0.0, 0.05, 0.0])
        tails[k] = tail
    return tails


def match_joint_bones(bone_names: list[str], wanted: tuple[str, ...] | None = None,
                      rig: str = "armature") -> list[str]:
    """The bone name (from ``bone_names``) for each joint of ``wanted`` (default: SMPL's 24).

    A bone matches by its exact name, or case-insensitively after dropping an SMPL add-on
    prefix (``m_avg_``, ``f_avg_``) and mapping ``left_hip`` style names to ``L_hip``. A
    joint without a bone is a :class:`FiteError` naming it (``rig`` names the armature).
    """
    wanted = wanted or SMPL_JOINT_NAMES
    exact = set(bone_names)
    lower: dict[str, str] = {}
    for name in bone_names:
        key = name.lower()
        for prefix in BONE_PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix):]
        lower[JOINT_ALIASES.get(key, key).lower()] = name
    out = []
    for joint in wanted:
        if joint in exact:
            out.append(joint)
        elif joint.lower() in lower:
            out.append(lower[joint.lower()])
        else:
            raise FiteError("armature lacks a bone for an SMPL joint", path=rig, field=joint,
                            expected="a bone named after each SMPL joint",
                            found=f"{len(bone_names)} bones")
    return out


def check_frames(array: object, width: int, field: str) -> np.ndarray:
    """``array`` as float64 ``[T, width]`` (a single ``[width]`` row becomes ``T = 1``); a
    wrong shape or a non-finite value is a :class:`FiteError` naming ``field``."""
    a = np.asarray(array, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != width:
        raise FiteError("wrong shape", field=field, expected=f"[{width}] or [T,{width}]",
                        found=str(list(np.shape(array))))
    if not np.isfinite(a).all():
        raise FiteError("non-finite values", field=field, expected="finite numbers",
                        found="NaN/inf")
    return a


def pose_bone_channels(
    rest: np.ndarray, poses: np.ndarray, transl: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pose-bone channels for SMPL poses.

    Args:
        rest: bone rest matrices ``[24, 4, 4]`` in the body frame (joint order).
        poses: ``[T, 72]`` axis-angle.
        transl: ``[T, 3]``.

    Returns:
        ``(quaternions [T, 24, 4] (w, x, y, z), root_location [T, 3])`` with
        ``q_b = quat(M_b^T R_b M_b)`` and ``loc_0 = M_0^T transl``; quaternion signs are made
        continuous over time (for interpolation).
    """
    m = rest[:, :3, :3]
    rots = axis_angle_to_matrix_np(np.asarray(poses, np.float64).reshape(-1, 24, 3))
    local = np.einsum("jba,tjbc,jcd->tjad", m, rots, m)
    quats = matrix_to_quat(local)
    for t in range(1, quats.shape[0]):
        flip = (quats[t] * quats[t - 1]).sum(-1) < 0
        quats[t, flip] *= -1.0
    loc = np.asarray(transl, np.float64) @ m[0]  # (M_0^T transl) per frame, as row vectors
    return quats, loc


def pose_from_bone_matrices(
    rest: np.ndarray, posed: np.ndarray, parents: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_bone_channels` from evaluated bone matrices.

    Args:
        rest: bone rest matrices ``[24, 4, 4]`` (rig space = body frame, joint order).
        posed: the posed bone matrices ``[24, 4, 4]`` in the same space.
        parents: the parent joint of each joint (-1 for the root).

    Returns:
        ``(pose [72], transl [3])`` float32: per joint the rotation relative to its parent as
        axis-angle, and the root translation with SMPL's rotation about the root joint.
    """
    deform = np.asarray(posed, np.float64) @ np.linalg.inv(rest)  # rest -> posed, [24, 4, 4]
    world_rot = deform[:, :3, :3]
    parent_rot = world_rot[np.maximum(np.asarray(parents), 0)]
    local = np.where((np.asarray(parents) < 0)[:, None, None], world_rot,
                     parent_rot.transpose(0, 2, 1) @ world_rot)
    pose = matrix_to_axis_angle_np(local).reshape(72)
    root = rest[0, :3, 3]
    transl = deform[0, :3, 3] - (root - world_rot[0] @ root)
    return pose.astype(np.float32), transl.astype(np.float32)
