"""A Blender armature (and skinned mesh) for a :class:`~fite_core.body.model.BodyModel`.

Frames: the armature's own (armature) space IS the body frame (Y-up, metres, SMPL rest =
T-pose with identity rest rotations). The armature object carries
:data:`fite_core.geometry.axes.Y_UP_TO_Z_UP_EULER`, so body ``(x, y, z)`` lands in Blender at
``(x, -z, y)``: the figure stands on the ground (Z-up) facing -Y. The skinned mesh is parented
to the armature with an identity transform, so its local coordinates are body coordinates
too.

Shapes: :func:`reshape_rig` moves the bones and the mesh's rest vertices to another shape of
the body, keeping the pose.

Poses: the rig arithmetic (bone tails, bone-name matching, pose-bone quaternions
``M_b^T R_b M_b`` and their inverse) is :mod:`fite_core.body.rig`; this module moves its
arrays in and out of Blender in bulk. The Armature modifier deforms by vertex groups only
(no envelopes, no preserve-volume), which is exactly linear blend skinning.

``bpy`` and ``fite_core`` are imported inside functions: importing this module needs
neither.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel

_INTERP_LINEAR = 1  # Blender's BEZT_IPO_LIN


# ------------------------------------------------------------------ rig construction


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

    from fite_core.body.rig import bone_tails
    from fite_core.geometry.axes import Y_UP_TO_Z_UP_EULER

    if bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    arm_data = bpy.data.armatures.new(name)
    arm_obj = bpy.data.objects.new(name, arm_data)
    arm_obj.rotation_mode = "XYZ"
    arm_obj.rotation_euler = Y_UP_TO_Z_UP_EULER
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
        for k, joint_name in enumerate(body.joint_names):  # one bone per joint (24)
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


def add_weight_groups(obj: Any, weights: np.ndarray, names: tuple[str, ...] | list[str],
                      threshold: float = 0.0) -> None:
    """One vertex group per column of ``weights [V, J]`` (named by ``names [J]``) holding
    the weights above ``threshold``.

    bpy has no bulk setter for group weights: this makes one ``VertexGroup.add`` call per
    distinct weight value of a group, never one per vertex.
    """
    weights = np.asarray(weights)
    for k, group_name in enumerate(names):
        group = obj.vertex_groups.new(name=group_name)
        idx = np.flatnonzero(weights[:, k] > threshold)
        if idx.size == 0:
            continue
        values, inverse = np.unique(weights[idx, k], return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        bounds = np.searchsorted(inverse[order], np.arange(values.size + 1))
        for u in range(values.size):
            members = idx[order[bounds[u]:bounds[u + 1]]]
            group.add(members.tolist(), float(values[u]), "REPLACE")


def _build_skinned_mesh(body: BodyModel, name: str, arm_obj: Any) -> Any:
    import bpy

    from fite_core.errors import FiteError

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
    add_weight_groups(mesh_obj, body.weights, body.joint_names)
    mod = mesh_obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm_obj
    mod.use_vertex_groups = True
    mod.use_bone_envelopes = False
    mod.use_deform_preserve_volume = False
    mod.use_multi_modifier = False
    return mesh_obj


# ------------------------------------------------------------------ posing


def _joint_bone_names(arm_obj: Any) -> list[str]:
    """Bone name for each of the 24 SMPL joints (exact names, or SMPL add-on spellings)."""
    from fite_core.body.rig import match_joint_bones

    return match_joint_bones([b.name for b in arm_obj.data.bones], rig=arm_obj.name)


def _pose_bone_order(arm_obj: Any, bone_names: list[str]) -> np.ndarray:
    """For each pose bone (collection order), the joint index it carries, or -1."""
    where = {n: k for k, n in enumerate(bone_names)}
    return np.array([where.get(pb.name, -1) for pb in arm_obj.pose.bones], dtype=np.int64)


def _bone_matrices(bones: Any, names: list[str], attr: str = "matrix_local") -> np.ndarray:
    """The 4x4 ``attr`` of the bones ``names`` as ``[len(names), 4, 4]`` float64 (armature
    space), read in one call: ``matrix_local`` of rest bones, ``matrix`` of pose bones."""
    flat = np.zeros(len(bones) * 16, dtype=np.float32)
    bones.foreach_get(attr, flat)
    mats = flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # column-major
    index = {b.name: k for k, b in enumerate(bones)}
    return mats[[index[n] for n in names]]


def _parents_from_armature(arm_obj: Any, bone_names: list[str]) -> list[int]:
    where = {n: k for k, n in enumerate(bone_names)}
    out = []
    for n in bone_names:
        parent = arm_obj.data.bones[n].parent
        out.append(where.get(parent.name, -1) if parent is not None else -1)
    return out


def apply_pose(arm_obj: Any, pose: np.ndarray, transl: np.ndarray | None = None) -> None:
    """Set the armature's pose from SMPL ``pose [72]`` and ``transl [3]`` (body frame).

    Writes pose-bone quaternions (rotation mode QUATERNION) and the root bone's location, then
    tags the object for re-evaluation (evaluate with ``view_layer.update()`` or a depsgraph).
    An assigned action overrides these values on the next frame change.
    """
    from fite_core.body.rig import check_frames, pose_bone_channels
    from fite_core.errors import FiteError

    pose_a = check_frames(pose, 72, "pose")
    transl_a = check_frames(np.zeros(3) if transl is None else transl, 3, "transl")
    if pose_a.shape[0] != 1 or transl_a.shape[0] != 1:
        raise FiteError("apply_pose takes one frame", field="pose", expected="[72]",
                        found=str(list(np.shape(pose))))
    names = _joint_bone_names(arm_obj)
    quats, loc = pose_bone_channels(_bone_matrices(arm_obj.data.bones, names), pose_a,
                                    transl_a)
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
    for pb in pbones:  # per bone (24), not per vertex
        if pb.rotation_mode != "QUATERNION":
            pb.rotation_mode = "QUATERNION"
    pbones.foreach_set("rotation_quaternion", q_flat.ravel())
    pbones.foreach_set("location", l_flat.ravel())
    arm_obj.update_tag()


def read_pose(arm_obj: Any, frame: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The armature's current evaluated pose as SMPL ``(pose [72], transl [3])`` (body frame).

    Reads the evaluated pose-bone matrices (so drivers, constraints and animation count) of an
    armature whose armature space is the body frame with a T-pose rest (as built by
    :func:`build_body_rig`); inverse of :func:`apply_pose`. ``frame`` (a rigid ``[4, 4]``),
    when given, carries the posed bones from armature space into another body frame first
    (e.g. the armature object moved away from where it was built: that move becomes part of
    the root's rotation and translation).
    """
    import bpy

    from fite_core.body.rig import pose_from_bone_matrices

    names = _joint_bone_names(arm_obj)
    rest = _bone_matrices(arm_obj.data.bones, names)
    parents = _parents_from_armature(arm_obj, names)
    evaluated = arm_obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    posed = _bone_matrices(evaluated.pose.bones, names, "matrix")
    if frame is not None:
        posed = np.asarray(frame, np.float64) @ posed
    return pose_from_bone_matrices(rest, posed, parents)


@contextlib.contextmanager
def _edit_mode(arm_obj: Any) -> Iterator[Any]:
    """Edit mode on ``arm_obj`` (its ``edit_bones``), then the previous active object and
    mode back."""
    import bpy

    view_layer = bpy.context.view_layer
    previous = view_layer.objects.active
    previous_mode = previous.mode if previous is not None else "OBJECT"
    if bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = arm_obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        yield arm_obj.data.edit_bones
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        view_layer.objects.active = previous
        if previous is not None and previous_mode != "OBJECT":
            bpy.ops.object.mode_set(mode=previous_mode)


def reshape_rig(arm_obj: Any, mesh_obj: Any | None, body: BodyModel,
                keep_pose: bool = True) -> None:
    """Give a rig made by :func:`build_body_rig` another shape (or scale) of its body.

    The bones move to ``body.joints`` (tails from :func:`fite_core.body.rig.bone_tails`), the
    skinned mesh's rest vertices become ``body.vertices`` (one ``foreach_set``); with
    ``keep_pose`` the SMPL pose is read before and set again after, so the figure keeps its
    pose on the new skeleton (the pose-bone channels depend on the bones' rest frames).
    """
    from fite_core.body.rig import bone_tails
    from fite_core.errors import FiteError

    if mesh_obj is not None and len(mesh_obj.data.vertices) != body.num_vertices:
        raise FiteError("the mesh is not this body's", path=mesh_obj.name, field="vertices",
                        expected=str(body.num_vertices), found=str(len(mesh_obj.data.vertices)))
    pose = read_pose(arm_obj) if keep_pose else None
    names = _joint_bone_names(arm_obj)
    heads = body.joints.astype(np.float64)
    tails = bone_tails(body)
    with _edit_mode(arm_obj) as edit_bones:
        for k, name in enumerate(names):  # per bone (24), not per vertex
            eb = edit_bones[name]
            eb.head = tuple(heads[k])
            eb.tail = tuple(tails[k])
            eb.roll = 0.0
    if mesh_obj is not None:
        mesh = mesh_obj.data
        mesh.vertices.foreach_set("co", body.vertices.astype(np.float32).ravel())
        mesh.update()
    arm_obj["fite_body_fingerprint"] = body.fingerprint()
    if pose is not None:
        apply_pose(arm_obj, *pose)
    arm_obj.update_tag()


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

    from fite_core.body.rig import check_frames, pose_bone_channels
    from fite_core.errors import FiteError

    poses_a = check_frames(poses, 72, "poses")
    transl_a = check_frames(transl, 3, "transl")
    if poses_a.shape[0] == 0:
        raise FiteError("no frames to key", field="poses", expected="[T,72] with T >= 1",
                        found=str(list(poses_a.shape)))
    if poses_a.shape[0] != transl_a.shape[0]:
        raise FiteError("poses and transl disagree on frames", field="transl",
                        expected=f"[{poses_a.shape[0]},3]", found=str(list(transl_a.shape)))
    names = _joint_bone_names(arm_obj)
    quats, loc = pose_bone_channels(_bone_matrices(arm_obj.data.bones, names), poses_a,
                                    transl_a)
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
