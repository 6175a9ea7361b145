"""Linear blend skinning in torch, batched, and FITE's canonical pose.

Conventions (SMPL): pose is axis-angle ``[B, 72]`` (24 joints x 3, root first), each joint's
rotation is applied about its rest position in its parent's posed frame, rest rotations are
identity. The canonical pose of FITE is the T-pose with the legs opened 15 degrees each.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from fite_core.body.model import NUM_JOINTS, BodyModel
from fite_core.errors import FiteError
from fite_core.geometry.rotations import axis_angle_to_matrix, rotate

CANONICAL_HIP_DEG = 15.0



def canonical_pose(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """FITE's canonical pose ``[72]``: value 5 (L_hip z) = +15 deg, value 8 (R_hip z) = -15 deg."""
    pose = torch.zeros(72, dtype=dtype)
    pose[5] = math.radians(CANONICAL_HIP_DEG)
    pose[8] = -math.radians(CANONICAL_HIP_DEG)
    return pose



def as_batch(x: torch.Tensor | np.ndarray, width: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(x)
    if t.ndim == 1:
        t = t[None]
    if t.ndim != 2 or t.shape[1] != width:
        raise FiteError("wrong shape", field=name, expected=f"[B,{width}]",
                        found=str(list(t.shape)))
    if t.is_floating_point() and not torch.isfinite(t).all():
        raise FiteError("non-finite values", field=name, expected="finite numbers",
                        found="NaN/inf")
    return t



def joint_transforms(
    pose: torch.Tensor, joints: torch.Tensor, parents: torch.Tensor | np.ndarray
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics.

    Args:
        pose: axis-angle ``[B, 72]``.
        joints: rest joint positions ``[24, 3]`` or ``[B, 24, 3]``.
        parents: ``[24]`` parent indices (root -1), topologically ordered.

    Returns:
        ``(transforms [B, 24, 4, 4], posed_joints [B, 24, 3])`` where ``transforms[k]`` maps a
        rest-space point rigidly attached to joint k to its posed position (root translation
        not included).
    """
    pose = as_batch(pose, 72, "pose")
    b = pose.shape[0]
    joints = torch.as_tensor(joints, dtype=pose.dtype, device=pose.device)
    if joints.ndim == 2:
        joints = joints[None].expand(b, -1, -1)
    par = [int(p) for p in np.asarray(parents).reshape(-1)]
    rots = axis_angle_to_matrix(pose.reshape(b, 24, 3))
    rel = joints.clone()
    rel[:, 1:] = joints[:, 1:] - joints[:, par[1:]]
    local = torch.zeros(b, 24, 4, 4, dtype=pose.dtype, device=pose.device)
    local[..., :3, :3] = rots
    local[..., :3, 3] = rel
    local[..., 3, 3] = 1.0
    chain = [local[:, 0]]
    for k in range(1, 24):
        chain.append(chain[par[k]] @ local[:, k])
    world = torch.stack(chain, 1)
    posed_joints = world[..., :3, 3].clone()
    # remove the rest offset: T_k = G_k * translate(-j_k)
    offset = (world[..., :3, :3] @ joints[..., None])[..., 0]
    transforms = world.clone()
    transforms[..., :3, 3] = world[..., :3, 3] - offset
    return transforms, posed_joints



def blend_transforms(weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Per-point blended transforms. ``weights [N,24]`` or ``[B,N,24]``, ``transforms
    [B,24,4,4]`` -> ``[B, N, 4, 4]``."""
    if weights.ndim == 2:
        return torch.einsum("nj,bjxy->bnxy", weights.to(transforms.dtype), transforms)
    return torch.einsum("bnj,bjxy->bnxy", weights.to(transforms.dtype), transforms)



def skin_points(
    points: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    transl: torch.Tensor | None = None,
    inverse: bool = False,
) -> torch.Tensor:
    """Pose (or, with ``inverse``, unpose) points by LBS.

    Args:
        points: ``[N, 3]`` or ``[B, N, 3]``.
        weights: ``[N, 24]`` or ``[B, N, 24]``.
        transforms: ``[B, 24, 4, 4]`` from :func:`joint_transforms` (or relative ones).
        transl: optional ``[B, 3]`` global translation (added after posing; removed first
            when unposing).

    Returns: ``[B, N, 3]``.
    """
    b = transforms.shape[0]
    pts = points.to(transforms.dtype)
    if pts.ndim == 2:
        pts = pts[None].expand(b, -1, -1)
    t = blend_transforms(weights, transforms)
    rot, trn = t[..., :3, :3], t[..., :3, 3]
    if inverse:
        if transl is not None:
            pts = pts - transl.to(pts.dtype)[:, None]
        return torch.linalg.solve(rot, (pts - trn)[..., None])[..., 0]
    out = rotate(rot, pts) + trn
    if transl is not None:
        out = out + transl.to(out.dtype)[:, None]
    return out



def pose_points(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor,
                transl: torch.Tensor | None = None, normals: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """LBS of points by their own weights (a template's points, a mesh's vertices).

    Args:
        points: canonical points ``[N, 3]``; weights: ``[N, 24]``.
        transforms: per-joint transforms ``[B, 24, 4, 4]`` from the points' pose (e.g.
            :func:`relative_transforms` from the canonical pose).
        transl: ``[B, 3]`` added after posing; normals: ``[N, 3]`` rotated with the points.

    Returns: ``(points [B, N, 3], unit normals [B, N, 3] or None)``.
    """
    b, n = transforms.shape[0], points.shape[0]
    blend = (weights.to(transforms.dtype) @ transforms.reshape(b, NUM_JOINTS, 16)
             ).reshape(b, n, 4, 4)
    rot, trn = blend[..., :3, :3], blend[..., :3, 3]
    out = rotate(rot, points.to(rot.dtype)[None]) + trn
    if transl is not None:
        out = out + transl.to(out.dtype)[:, None]
    if normals is None:
        return out, None
    nrm = rotate(rot, normals.to(rot.dtype)[None])
    return out, nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-8)


def relative_transforms(
    pose: torch.Tensor, source_pose: torch.Tensor, joints: torch.Tensor, parents: np.ndarray
) -> torch.Tensor:
    """Transforms ``[B,24,4,4]`` that take points from ``source_pose`` (e.g. the canonical pose)
    to ``pose``: ``T(pose) @ inv(T(source))``."""
    t_dst, _ = joint_transforms(pose, joints, parents)
    t_src, _ = joint_transforms(as_batch(source_pose, 72, "source_pose").to(t_dst.dtype),
                                joints, parents)
    return t_dst @ torch.linalg.inv(t_src)



def pose_corrective_offsets(posedirs: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """SMPL's pose-dependent vertex offsets ``[B, V, 3]``: ``posedirs [V, 3, 207]`` applied to
    the rotation matrices of joints 1..23, less the identity, of ``pose [B, 72]``."""
    b = pose.shape[0]
    rots = axis_angle_to_matrix(pose.reshape(b, 24, 3))[:, 1:]
    feat = (rots - torch.eye(3, dtype=rots.dtype)).reshape(b, -1)
    return (feat @ posedirs.reshape(-1, feat.shape[1]).T).reshape(b, -1, 3)


@dataclasses.dataclass
class PosedBody:
    """Output of :func:`pose_body`: ``vertices [B,V,3]``, ``joints [B,24,3]``,
    ``transforms [B,V,4,4]`` (per-vertex, translation included)."""

    vertices: torch.Tensor
    joints: torch.Tensor
    transforms: torch.Tensor



def pose_body(
    body: BodyModel,
    pose: torch.Tensor | np.ndarray,
    transl: torch.Tensor | np.ndarray | None = None,
    pose_correctives: bool = True,
) -> PosedBody:
    """Pose a body. ``pose [B,72]`` (or ``[72]``), ``transl [B,3]`` -> :class:`PosedBody`."""
    pose_t = as_batch(torch.as_tensor(pose, dtype=torch.float32), 72, "pose")
    b = pose_t.shape[0]
    if transl is None:
        transl_t = torch.zeros(b, 3, dtype=pose_t.dtype)
    else:
        transl_t = as_batch(torch.as_tensor(transl, dtype=torch.float32), 3, "transl")
        if transl_t.shape[0] != b:
            raise FiteError("pose and transl disagree on frames", field="transl",
                            expected=f"[{b},3]", found=str(list(transl_t.shape)))
    verts = torch.as_tensor(body.vertices)[None].expand(b, -1, -1)
    if pose_correctives and body.posedirs is not None:
        verts = verts + pose_corrective_offsets(
            torch.as_tensor(body.posedirs, dtype=torch.float32), pose_t)
    transforms, posed_joints = joint_transforms(pose_t, torch.as_tensor(body.joints),
                                                body.parents)
    w = torch.as_tensor(body.weights)
    per_vertex = blend_transforms(w, transforms)
    per_vertex[..., :3, 3] += transl_t[:, None]
    out = (per_vertex[..., :3, :3] @ verts[..., None])[..., 0] + per_vertex[..., :3, 3]
    return PosedBody(out, posed_joints + transl_t[:, None], per_vertex)



def body_in_canonical_pose(body: BodyModel) -> np.ndarray:
    """The body's vertices ``[V,3]`` posed into FITE's canonical pose."""
    t, _ = joint_transforms(canonical_pose(), torch.as_tensor(body.joints), body.parents)
    return skin_points(torch.as_tensor(body.vertices), torch.as_tensor(body.weights), t)[0].numpy()



def canonical_joints(body: BodyModel) -> np.ndarray:
    """The body's joints ``[24, 3]`` posed into the canonical pose."""
    _, j = joint_transforms(canonical_pose(), torch.as_tensor(body.joints), body.parents)
    return j[0].numpy()



# ----------------------------------------------------------------------------- deformer


def canonical_to_posed_transforms(body: BodyModel, pose: torch.Tensor | np.ndarray
                                  ) -> torch.Tensor:
    """RELATIVE transforms ``[B, 24, 4, 4]`` from FITE's canonical pose to ``pose [B, 72]``."""
    p = torch.as_tensor(pose, dtype=torch.float32)
    if p.ndim == 1:
        p = p[None]
    return relative_transforms(p, canonical_pose(), torch.as_tensor(body.joints), body.parents)


def turned_about_up(body: BodyModel, pose: np.ndarray, transl: np.ndarray, yaw_deg: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pose [72]`` and ``transl [3]`` of ``body`` turned by ``yaw_deg`` about the up axis
    through the origin, and that rotation ``[3, 3]``: the posed body turns as one piece."""
    from fite_core.geometry.rotations import (
        axis_angle_to_matrix_np,
        matrix_to_axis_angle_np,
        rotation_y,
    )

    rot = rotation_y(yaw_deg)
    pose = np.asarray(pose, np.float64).copy()
    pose[:3] = matrix_to_axis_angle_np(rot @ axis_angle_to_matrix_np(pose[:3]))
    j0 = np.asarray(body.joints[0], np.float64)
    return pose, rot @ (j0 + np.asarray(transl, np.float64)) - j0, rot
