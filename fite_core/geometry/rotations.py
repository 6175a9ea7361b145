"""Rotations in numpy (float64) and torch: axis-angle, matrices, quaternions (w, x, y, z).

SMPL's axis-angle ``[..., 3]`` is the pose format everywhere; quaternions serve
interpolation (slerp) and Blender pose bones; matrices serve skinning. The torch functions
are differentiable and batch over any leading shape.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. ``aa [..., 3]`` -> rotation matrices ``[..., 3, 3]`` (smooth at 0)."""
    theta2 = (aa * aa).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-16)
    small = theta2 < 1e-8
    # sin(t)/t and (1-cos(t))/t^2 with Taylor fall-backs near zero
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta2 + 1e-30))
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)



def matrix_to_axis_angle(rot: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`axis_angle_to_matrix` for ``[..., 3, 3]`` (angles in [0, pi])."""
    r = rot.double()
    cos = ((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    angle = torch.acos(cos)
    vec = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                       r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = torch.sin(angle)
    axis = vec / (2.0 * sin.clamp_min(1e-12))[..., None]
    # near pi the antisymmetric part vanishes: take the axis from the symmetric part
    near_pi = angle > math.pi - 1e-3
    if near_pi.any():
        sym = (r + r.transpose(-1, -2)) / 2.0 - cos[..., None, None] * torch.eye(3, dtype=r.dtype)
        col = sym.norm(dim=-2).argmax(-1)
        ax_pi = torch.gather(sym, -1, col[..., None, None].expand(*col.shape, 3, 1))[..., 0]
        ax_pi = ax_pi / ax_pi.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sign = torch.sign((ax_pi * vec).sum(-1, keepdim=True))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        axis = torch.where(near_pi[..., None], ax_pi * sign, axis)
    out = axis * angle[..., None]
    out = torch.where((angle < 1e-7)[..., None], torch.zeros_like(out), out)
    return out.to(rot.dtype)



def rotate(rot: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Per-point ``rot [..., 3, 3] @ v [..., 3]`` as an elementwise product (many batched 3x3
    matmuls are several times slower on CPU)."""
    return (rot * v[..., None, :]).sum(-1)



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



def rotation_x(deg: float) -> np.ndarray:
    """The rotation ``[3, 3]`` by ``deg`` degrees about X (float64)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(deg: float) -> np.ndarray:
    """The rotation ``[3, 3]`` by ``deg`` degrees about Y (float64)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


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
    return quat_to_axis_angle(matrix_to_quat(rot))


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` (w, x, y, z), w >= 0.

    Each matrix uses the candidate formula with the largest diagonal term (stable for every
    rotation, including those near pi)."""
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
