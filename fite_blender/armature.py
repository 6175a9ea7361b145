"""A Blender armature (and skinned mesh) for a :class:`~fite_core.body.BodyModel`.

Frames: the armature's own (armature) space IS the body frame (Y-up, metres, SMPL rest =
T-pose with identity rest rotations). The armature object carries a +90 degree rotation about
X, so body ``(x, y, z)`` lands in Blender at ``(x, -z, y)``: the figure stands on the ground
(Z-up) facing -Y. The skinned mesh is parented to the armature with an identity transform,
so its local coordinates are body coordinates too.

Poses: SMPL axis-angle ``[72]`` is, per joint, a rotation in the body frame about the joint,
composed down the kinematic tree. A Blender pose bone's rotation lives in the bone's rest
frame ``M_b`` (columns = bone axes, from ``bone.matrix_local``), so the pose-bone quaternion
is ``M_b^T R_b M_b``; the root translation goes on the root pose bone's location,
``M_0^T transl``. The Armature modifier deforms by vertex groups only (no envelopes, no
preserve-volume), which is exactly linear blend skinning.

``bpy`` is imported inside functions so that importing this module outside Blender is safe.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from fite_core.body.model import BodyModel
from fite_core.errors import FiteError

#: Euler rotation (XYZ, radians) of the armature object: body Y-up -> Blender Z-up.
BODY_TO_BLENDER_EULER: tuple[float, float, float] = (math.pi / 2.0, 0.0, 0.0)
#: Rotation matrix of the same, acting on column vectors: blender = C @ body.
BODY_TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: Where the bone of a joint with several children points (SMPL names).
PRIMARY_CHILD: dict[str, str] = {"pelvis": "spine1", "spine3": "neck"}
#: Other spellings of SMPL joint names used by SMPL add-ons, lower-case.
_ALIASES: dict[str, str] = {
    **{f"left_{n}": f"L_{n}" for n in ("hip", "knee", "ankle", "foot", "collar", "shoulder",
                                       "elbow", "wrist", "hand")},
    **{f"right_{n}": f"R_{n}" for n in ("hip", "knee", "ankle", "foot", "collar", "shoulder",
                                        "elbow", "wrist", "hand")},
}
_INTERP_LINEAR = 1  # Blender's BEZT_IPO_LIN


# ------------------------------------------------------------------ numpy rotation helpers


def axis_angle_to_matrix_np(aa: np.ndarray) -> np.ndarray:
    """Rodrigues in float64. ``aa [..., 3]`` -> ``[..., 3, 3]``."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.maximum(theta, 1e-12)
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*aa.shape[:-1], 3, 3)
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def matrix_to_axis_angle_np(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`axis_angle_to_matrix_np` (via quaternions, stable near pi)."""
    q = matrix_to_quaternion_np(rot)
    w = np.clip(q[..., 0], -1.0, 1.0)
    vec = q[..., 1:]
    s = np.linalg.norm(vec, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return vec * scale[..., None]


def matrix_to_quaternion_np(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` (w, x, y, z), w >= 0."""
    r = np.asarray(rot, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cands = np.stack([
        np.stack([1 + m00 + m11 + m22, r[..., 2, 1] - r[..., 1, 2],
                  r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22,
                  r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0],
                  1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
        np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                  r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], -2)  # [..., 4, 4]: row i is 4*q*q_i for the candidate with the largest q_i
    diag = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                     1 - m00 - m11 + m22], -1)
    best = diag.argmax(-1)
    q = np.take_along_axis(cands, best[..., None, None].repeat(4, -1), -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


# ------------------------------------------------------------------ rig construction


def bone_tails(body: BodyModel) -> np.ndarray:
    """Tail positions ``[24, 3]`` (body frame) for bones whose heads are ``body.joints``.

    A bone points at its (primary) child joint; a leaf continues its parent's direction with
    half the parent's length (at least 5 cm).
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


def _link(obj: Any) -> None:
    import bpy

    collection = getattr(bpy.context, "collection", None) or bpy.context.scene.collection
    collection.objects.link(obj)


def build_body_rig(
    body: BodyModel, name: str = "FITE_Body", with_mesh: bool = True
) -> tuple[Any, Any | None]:
    """Create an armature (bones named by ``body.joint_names``) and optionally the skinned body.

    Returns ``(armature_obj, mesh_obj or None)``. The mesh has one vertex group per joint with
    the body's weights and an Armature modifier (vertex groups only, no preserve volume).
    Both are linked to the active collection; the armature object converts Y-up to Z-up.
    """
    import bpy

    if bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    arm_data = bpy.data.armatures.new(name)
    arm_obj = bpy.data.objects.new(name, arm_data)
    arm_obj.rotation_mode = "XYZ"
    arm_obj.rotation_euler = BODY_TO_BLENDER_EULER
    _link(arm_obj)
    arm_obj["fite_body"] = body.name
    arm_obj["fite_body_fingerprint"] = body.fingerprint()

    view_layer = bpy.context.view_layer
    previous_active = view_layer.objects.active
    view_layer.objects.active = arm_obj
    heads = body.joints.astype(np.float64)
    tails = bone_tails(body)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        edit_bones = []
        for k, joint_name in enumerate(body.joint_names):
            eb = arm_data.edit_bones.new(joint_name)
            eb.head = tuple(heads[k])
            eb.tail = tuple(tails[k])
            eb.roll = 0.0
            eb.use_connect = False
            eb.use_deform = True
            eb.use_local_location = True
            eb.use_inherit_rotation = True
            eb.inherit_scale = "FULL"
            edit_bones.append(eb)
        for k, p in enumerate(body.parents):
            if p >= 0:
                edit_bones[k].parent = edit_bones[int(p)]
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    for pb in arm_obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    if previous_active is not None:
        view_layer.objects.active = previous_active

    mesh_obj = None
    if with_mesh:
        mesh_obj = _build_skinned_mesh(body, f"{name}_Mesh", arm_obj)
    return arm_obj, mesh_obj


def _build_skinned_mesh(body: BodyModel, name: str, arm_obj: Any) -> Any:
    import bpy

    verts = body.vertices.astype(np.float32)
    faces = body.faces.astype(np.int32)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(verts.shape[0])
    mesh.vertices.foreach_set("co", verts.ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.ravel())
    mesh.polygons.add(faces.shape[0])
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(faces.shape[0], dtype=bool))
    mesh.update()
    if mesh.validate(verbose=False):
        raise FiteError("the body mesh is not valid Blender geometry", path=body.name,
                        field="faces")
    mesh_obj = bpy.data.objects.new(name, mesh)
    _link(mesh_obj)
    mesh_obj.parent = arm_obj  # identity local transform: mesh space = body frame

    weights = body.weights
    for k, joint_name in enumerate(body.joint_names):
        group = mesh_obj.vertex_groups.new(name=joint_name)
        idx = np.flatnonzero(weights[:, k] > 0.0)
        if idx.size == 0:
            continue
        # one call per distinct weight value (bpy has no bulk setter for group weights)
        values, inverse = np.unique(weights[idx, k], return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        bounds = np.searchsorted(inverse[order], np.arange(values.size + 1))
        for u in range(values.size):
            members = idx[order[bounds[u]:bounds[u + 1]]]
            group.add(members.tolist(), float(values[u]), "REPLACE")

    mod = mesh_obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm_obj
    mod.use_vertex_groups = True
    mod.use_bone_envelopes = False
    mod.use_deform_preserve_volume = False
    mod.use_multi_modifier = False
    return mesh_obj


# ------------------------------------------------------------------ posing


def _joint_bone_names(arm_obj: Any, joint_names: tuple[str, ...] | None = None) -> list[str]:
    """Bone name for each of the 24 SMPL joints (exact names, or SMPL add-on spellings)."""
    from fite_core.body.model import SMPL_JOINT_NAMES

    wanted = joint_names or SMPL_JOINT_NAMES
    bones = arm_obj.data.bones
    lower = {}
    for b in bones:
        key = b.name.lower()
        for prefix in ("m_avg_", "f_avg_"):
            if key.startswith(prefix):
                key = key[len(prefix):]
        lower[_ALIASES.get(key, key).lower()] = b.name
    out = []
    for j in wanted:
        if j in bones:
            out.append(j)
        elif j.lower() in lower:
            out.append(lower[j.lower()])
        else:
            raise FiteError("armature lacks a bone for an SMPL joint", path=arm_obj.name,
                            field=j, expected="a bone named after each SMPL joint",
                            found=f"{len(bones)} bones")
    return out


def _pose_bone_order(arm_obj: Any, bone_names: list[str]) -> np.ndarray:
    """For each pose bone (collection order), the joint index it carries, or -1."""
    where = {n: k for k, n in enumerate(bone_names)}
    return np.array([where.get(pb.name, -1) for pb in arm_obj.pose.bones], dtype=np.int64)


def _rest_frames(arm_obj: Any, bone_names: list[str]) -> np.ndarray:
    """Rest matrices ``[24, 4, 4]`` (armature space) of the joints' bones."""
    bones = arm_obj.data.bones
    flat = np.zeros(len(bones) * 16, dtype=np.float32)
    bones.foreach_get("matrix_local", flat)
    mats = flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # column-major
    index = {b.name: k for k, b in enumerate(bones)}
    return mats[[index[n] for n in bone_names]]


def _parents_from_armature(arm_obj: Any, bone_names: list[str]) -> list[int]:
    where = {n: k for k, n in enumerate(bone_names)}
    out = []
    for n in bone_names:
        parent = arm_obj.data.bones[n].parent
        out.append(where.get(parent.name, -1) if parent is not None else -1)
    return out


def _check(array: Any, width: int, field: str) -> np.ndarray:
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
    """Blender pose-bone channels for SMPL poses.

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
    rots = axis_angle_to_matrix_np(poses.reshape(-1, 24, 3))
    local = np.einsum("jba,tjbc,jcd->tjad", m, rots, m)
    quats = matrix_to_quaternion_np(local)
    for t in range(1, quats.shape[0]):
        flip = (quats[t] * quats[t - 1]).sum(-1) < 0
        quats[t, flip] *= -1.0
    loc = transl @ m[0]  # (M_0^T transl) per frame, as row vectors
    return quats, loc


def apply_pose(arm_obj: Any, pose: np.ndarray, transl: np.ndarray | None = None) -> None:
    """Set the armature's pose from SMPL ``pose [72]`` and ``transl [3]`` (body frame).

    Writes pose-bone quaternions (rotation mode QUATERNION) and the root bone's location, then
    tags the object for re-evaluation (evaluate with ``view_layer.update()`` or a depsgraph).
    An assigned action overrides these values on the next frame change.
    """
    pose_a = _check(pose, 72, "pose")
    transl_a = _check(np.zeros(3) if transl is None else transl, 3, "transl")
    if pose_a.shape[0] != 1 or transl_a.shape[0] != 1:
        raise FiteError("apply_pose takes one frame", field="pose", expected="[72]",
                        found=str(list(np.shape(pose))))
    names = _joint_bone_names(arm_obj)
    quats, loc = pose_bone_channels(_rest_frames(arm_obj, names), pose_a, transl_a)
    order = _pose_bone_order(arm_obj, names)
    pbones = arm_obj.pose.bones
    q_flat = np.zeros((len(pbones), 4), dtype=np.float32)
    q_flat[:, 0] = 1.0
    l_flat = np.zeros((len(pbones), 3), dtype=np.float32)
    pbones.foreach_get("rotation_quaternion", q_flat.ravel())
    pbones.foreach_get("location", l_flat.ravel())
    known = order >= 0
    q_flat[known] = quats[0, order[known]]
    l_flat[known] = 0.0
    l_flat[order == 0] = loc[0]
    for pb in pbones:
        if pb.rotation_mode != "QUATERNION":
            pb.rotation_mode = "QUATERNION"
    pbones.foreach_set("rotation_quaternion", q_flat.ravel())
    pbones.foreach_set("location", l_flat.ravel())
    arm_obj.update_tag()


def read_pose(arm_obj: Any) -> tuple[np.ndarray, np.ndarray]:
    """The armature's current evaluated pose as SMPL ``(pose [72], transl [3])`` (body frame).

    Reads the evaluated pose-bone matrices (so drivers, constraints and animation count) of an
    armature whose armature space is the body frame with a T-pose rest (as built by
    :func:`build_body_rig`); inverse of :func:`apply_pose`.
    """
    import bpy

    names = _joint_bone_names(arm_obj)
    rest = _rest_frames(arm_obj, names)
    parents = _parents_from_armature(arm_obj, names)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = arm_obj.evaluated_get(depsgraph)
    pbones = evaluated.pose.bones
    flat = np.zeros(len(pbones) * 16, dtype=np.float32)
    pbones.foreach_get("matrix", flat)
    mats = flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)
    index = {pb.name: k for k, pb in enumerate(pbones)}
    posed = mats[[index[n] for n in names]]
    deform = posed @ np.linalg.inv(rest)  # [24, 4, 4]: rest armature space -> posed
    world_rot = deform[:, :3, :3]
    local = np.empty_like(world_rot)
    for k, p in enumerate(parents):
        local[k] = world_rot[k] if p < 0 else world_rot[p].T @ world_rot[k]
    pose = matrix_to_axis_angle_np(local).reshape(72)
    root = rest[0, :3, 3]
    transl = deform[0, :3, 3] - (root - world_rot[0] @ root)
    return pose.astype(np.float32), transl.astype(np.float32)


def _fcurve(action: Any, arm_obj: Any, data_path: str, index: int, group: str) -> Any:
    """An F-curve of ``action`` for ``arm_obj`` (Blender 5 slotted actions; 4.x fallback)."""
    if hasattr(action, "fcurve_ensure_for_datablock"):
        return action.fcurve_ensure_for_datablock(arm_obj, data_path, index=index,
                                                  group_name=group)
    fcurves = action.fcurves  # Blender < 4.4
    found = fcurves.find(data_path, index=index)
    return found or fcurves.new(data_path, index=index, action_group=group)


def keyframe_sequence(
    arm_obj: Any, poses: np.ndarray, transl: np.ndarray, frame_start: int = 1
) -> Any:
    """Key a whole SMPL sequence ``poses [T, 72]``, ``transl [T, 3]`` on frames
    ``frame_start .. frame_start + T - 1`` (linear interpolation). Existing keys on the same
    channels are replaced. Returns the action."""
    import bpy

    poses_a = _check(poses, 72, "poses")
    transl_a = _check(transl, 3, "transl")
    if poses_a.shape[0] == 0:
        raise FiteError("no frames to key", field="poses", expected="[T,72] with T >= 1",
                        found=str(list(poses_a.shape)))
    if poses_a.shape[0] != transl_a.shape[0]:
        raise FiteError("poses and transl disagree on frames", field="transl",
                        expected=f"[{poses_a.shape[0]},3]", found=str(list(transl_a.shape)))
    names = _joint_bone_names(arm_obj)
    quats, loc = pose_bone_channels(_rest_frames(arm_obj, names), poses_a, transl_a)
    frames = frame_start + np.arange(poses_a.shape[0], dtype=np.float64)

    anim = arm_obj.animation_data or arm_obj.animation_data_create()
    if anim.action is None:
        anim.action = bpy.data.actions.new(f"{arm_obj.name}_FITE")
    action = anim.action
    for pb in arm_obj.pose.bones:
        if pb.name in names and pb.rotation_mode != "QUATERNION":
            pb.rotation_mode = "QUATERNION"

    def key(data_path: str, index: int, group: str, values: np.ndarray) -> None:
        fc = _fcurve(action, arm_obj, data_path, index, group)
        points = fc.keyframe_points
        points.clear()
        points.add(values.shape[0])
        points.foreach_set("co", np.stack([frames, values], 1).astype(np.float32).ravel())
        points.foreach_set("interpolation", np.full(values.shape[0], _INTERP_LINEAR,
                                                    dtype=np.int32))
        fc.update()

    for k, bone in enumerate(names):
        path = f'pose.bones["{bpy.utils.escape_identifier(bone)}"]'
        for i in range(4):
            key(f"{path}.rotation_quaternion", i, bone, quats[:, k, i])
        if k == 0:
            for i in range(3):
                key(f"{path}.location", i, bone, loc[:, i])
    arm_obj.update_tag()
    return action
