"""The body fitted to posed vertices of its own mesh (docs/design.md §6.10).

Some datasets give, per frame, the posed minimal body as vertices (POP's packed
``body_verts``) but not its pose. With vertex-to-vertex correspondences the pose, the
translation and one shape for all frames follow by least squares, far more tightly than a
fit to a clothed scan (``fite_core.fitting``):

1. a start per frame: each joint's world rotation by a weighted Kabsch alignment of the
   vertices it dominates, taken relative to its parent's, and the translation that matches
   the centroids;
2. damped Gauss-Newton on the one shape and the poses and translations of a few frames
   spread over the sequence;
3. the shape fixed, Gauss-Newton on every frame's pose and translation, in chunks.

When the poses are known (``pose=``) only the shape and the translations are fitted, the
same way. Vertices that a folded body (an SMPL-H/SMPL-X file in SMPL's 24 joints) cannot bend,
those skinned mostly to its fingers, jaw and eyes (``BodyModel.folded_weight`` above a half),
are left out of the fit and of its residual.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch

from fite_core.body.lbs import joint_transforms, pose_corrective_offsets, skin_points
from fite_core.body.model import BodyModel
from fite_core.errors import FiteError
from fite_core.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle

SHAPE_FRAMES = 6
"""Frames (evenly spread) whose vertices fix the shape."""
CHUNK = 16
"""Frames per Gauss-Newton problem once the shape is fixed."""


@dataclasses.dataclass
class VertexFit:
    """The result of :func:`fit_body_to_vertices` for ``F`` frames.

    Attributes:
        body: the shaped rest body.
        shape: ``[S]`` shape values (empty for a body without a shape space).
        pose: ``[F, 72]`` axis-angle poses; transl: ``[F, 3]``.
        joints: ``[F, 24, 3]`` posed joints (translation included).
        residual: ``[F]`` mean vertex distance to the given vertices, metres (over the
            vertices the fit matches).
    """

    body: BodyModel
    shape: np.ndarray
    pose: np.ndarray
    transl: np.ndarray
    joints: np.ndarray
    residual: np.ndarray


class _Poser:
    """Posed vertices ``[B, V, 3]`` (pose correctives, LBS, translation) of a body whose
    shape is a parameter, in float64."""

    def __init__(self, body: BodyModel) -> None:
        def t64(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, dtype=np.float64))

        self.body = body
        self.space = body.shape_space
        self.v0, self.j0, self.weights = t64(body.vertices), t64(body.joints), t64(body.weights)
        self.posedirs = None if body.posedirs is None else t64(body.posedirs)
        # 1 for the vertices the fit matches, 0 for the rigid parts of a folded body
        self.used = torch.ones(len(self.v0), dtype=torch.float64) \
            if body.folded_weight is None else t64(body.folded_weight <= 0.5)
        if self.space is not None:
            self.off0 = t64(self.space.offsets(body.shape_values))
            self.reg = t64(self.space.regressor)
            self.lo, self.hi = t64(self.space.bounds[:, 0]), t64(self.space.bounds[:, 1])

    def mask(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, V, ...]`` with the rows of the vertices the fit leaves out zeroed."""
        return x * self.used.reshape(1, -1, *([1] * (x.ndim - 2)))

    def clamp(self, shape: torch.Tensor) -> torch.Tensor:
        """``shape [S]`` within the shape space's bounds."""
        return torch.maximum(torch.minimum(shape, self.hi), self.lo)

    def rest(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices ``[V, 3]`` and joints ``[24, 3]`` of ``shape [S]`` (bounded)."""
        if self.space is None:
            return self.v0, self.j0
        delta = self.space.offsets(self.clamp(shape)) - self.off0
        return self.v0 + delta, self.j0 + self.reg @ delta

    def corrected(self, shape: torch.Tensor, pose: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices with the pose correctives ``[B, V, 3]`` and rest joints ``[24, 3]``
        of ``shape [S]`` for ``pose [B, 72]``."""
        verts, joints = self.rest(shape)
        verts = verts[None].expand(pose.shape[0], -1, -1)
        if self.posedirs is not None:
            verts = verts + pose_corrective_offsets(self.posedirs, pose)
        return verts, joints

    def posed(self, shape: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(vertices [B, V, 3], joints [B, 24, 3])`` for ``pose [B, 72]``, ``transl [B, 3]``."""
        verts, joints = self.corrected(shape, pose)
        tfs, posed_joints = joint_transforms(pose, joints, self.body.parents)
        return skin_points(verts, self.weights, tfs, transl), posed_joints + transl[:, None]


def _kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The rotation ``R`` minimising ``sum w |R (a - a_mean) - (b - b_mean)|^2``."""
    w = w / w.sum()
    ca, cb = a - w @ a, b - w @ b
    u, _, vt = np.linalg.svd((ca * w[:, None]).T @ cb)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def initial_pose(rest: np.ndarray, weights: np.ndarray, parents: np.ndarray,
                 target: np.ndarray, used: np.ndarray | None = None) -> np.ndarray:
    """A starting pose ``[72]`` that takes the rest vertices ``rest [V, 3]`` close to
    ``target [V, 3]``: each joint's world rotation from the vertices it dominates among the
    ``used [V]`` ones (the parent's where fewer than 4), relative to its parent's."""
    dominant = weights.argmax(1)
    if used is not None:
        dominant[~used] = -1
    world = np.zeros((24, 3, 3))
    local = np.zeros((24, 3, 3))
    for k in range(24):
        idx = np.flatnonzero(dominant == k)
        parent = int(parents[k])
        if len(idx) >= 4:
            world[k] = _kabsch(rest[idx], target[idx], weights[idx, k])
        elif parent >= 0:
            world[k] = world[parent]
        else:
            world[k] = _kabsch(rest, target, np.ones(len(rest)))
        local[k] = world[k] if parent < 0 else world[parent].T @ world[k]
    return matrix_to_axis_angle(torch.as_tensor(local)).numpy().reshape(72)


def _subtrees(parents: np.ndarray) -> torch.Tensor:
    """``[24, 24]``: 1 where the second joint is the first or one of its descendants."""
    d = np.eye(24)
    for k in range(1, 24):
        j = int(parents[k])
        while j >= 0:
            d[j, k] = 1.0
            j = int(parents[j])
    return torch.as_tensor(d)


def _shape_jacobian(poser: _Poser, shape: torch.Tensor, pose: torch.Tensor,
                    transl: torch.Tensor) -> torch.Tensor:
    """``[B, 3V, S]``: posed vertices differentiated by the shape values (forward mode)."""
    import torch.autograd.forward_ad as fwd

    cols = []
    for i in range(shape.numel()):
        with fwd.dual_level():
            dual = fwd.make_dual(shape, torch.eye(shape.numel(), dtype=shape.dtype)[i])
            out = poser.mask(fwd.unpack_dual(poser.posed(dual, pose, transl)[0]).tangent)
        cols.append(out.reshape(pose.shape[0], -1))
    return torch.stack(cols, -1)


def _gauss_newton(poser: _Poser, shape: torch.Tensor, pose: torch.Tensor,
                  transl: torch.Tensor, target: torch.Tensor, iterations: int,
                  fit_shape: bool = False, fit_pose: bool = True
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Damped Gauss-Newton on the poses ``[B, 72]`` and translations ``[B, 3]`` of ``B``
    frames, and with ``fit_shape`` on their one shape ``[S]`` as well (else the frames are
    independent problems, each with its own damping); without ``fit_pose`` the poses stay
    as they are.

    Each joint's step is a small rotation of its subtree about the posed joint, in world
    axes: the vertex derivative is ``w x a_j(v)`` with ``a_j(v)`` the vertex's weighted
    offset from the joint under the subtree's transforms (pose correctives are left out of
    the derivative, not of the residual). The step is folded back into the local rotations.
    Returns ``(pose, transl, shape)``.
    """
    with torch.no_grad():
        weights, parents = poser.weights, poser.body.parents
        sub = _subtrees(parents)
        b, v = pose.shape[0], poser.v0.shape[0]
        damping = torch.full((1 if fit_shape else b, 1, 1), 1e-3, dtype=torch.float64)
        eye3 = torch.eye(3, dtype=torch.float64)
        par = torch.as_tensor(np.maximum(parents, 0))
        is_root = torch.as_tensor(np.asarray(parents) < 0)[None, :, None, None]
        k = b * 75 + shape.numel() if fit_shape else 75
        eye = torch.eye(k, dtype=torch.float64)

        def cost(s: torch.Tensor, p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            c = (poser.mask(poser.posed(s, p, t)[0] - target) ** 2).sum((1, 2))
            return c.sum(0, keepdim=True) if fit_shape else c

        current = cost(shape, pose, transl)
        # squared metres: 1 um rms, about where float32 vertices stop the cost falling
        floor = v * (b if fit_shape else 1) * 1e-12
        for _ in range(iterations):
            verts, joints = poser.corrected(shape, pose)
            tfs, pj = joint_transforms(pose, joints, parents)
            # x_k(v): the vertex moved by joint k's transform alone, [B, V, 24, 3]
            x = torch.einsum("bkxy,bvy->bvkx", tfs[..., :3, :3], verts) + tfs[:, None, :, :3, 3]
            wx = weights[None, :, :, None] * x
            posed = wx.sum(2) + transl[:, None]
            # a_j(v) = sum over j's subtree of w_k (x_k - joint j), [B, V, 3, 24]
            a = wx.transpose(2, 3) @ sub.T - pj.transpose(1, 2)[:, None] * (weights @ sub.T
                                                                            )[None, :, None]
            # d posed / d w_j = -skew(a_j): rows x, y, z of the vertex, 3 columns per joint
            jac = torch.zeros(b, v, 3, 25, 3, dtype=torch.float64)
            jac[:, :, 0, :24, 1], jac[:, :, 0, :24, 2] = a[:, :, 2], -a[:, :, 1]
            jac[:, :, 1, :24, 0], jac[:, :, 1, :24, 2] = -a[:, :, 2], a[:, :, 0]
            jac[:, :, 2, :24, 0], jac[:, :, 2, :24, 1] = a[:, :, 1], -a[:, :, 0]
            jac[:, :, :, 24] = eye3
            if not fit_pose:  # no derivative, so no step: the damping keeps it solvable
                jac[:, :, :, :24] = 0.0
            jac = poser.mask(jac).reshape(b, v * 3, 75)
            res = poser.mask(posed - target).reshape(b, v * 3, 1)
            jtj, jtr = jac.transpose(1, 2) @ jac, jac.transpose(1, 2) @ res
            if fit_shape:
                js = _shape_jacobian(poser, shape, pose, transl)
                h = torch.zeros(k, k, dtype=torch.float64)
                h[:b * 75, :b * 75] = torch.block_diag(*jtj)
                cross = (jac.transpose(1, 2) @ js).reshape(b * 75, -1)
                h[:b * 75, b * 75:] = cross
                h[b * 75:, :b * 75] = cross.T
                h[b * 75:, b * 75:] = (js.transpose(1, 2) @ js).sum(0)
                jtj = h[None]
                jtr = torch.cat([jtr.reshape(-1), (js.transpose(1, 2) @ res).sum(0)[:, 0]]
                                )[None, :, None]
            scale = jtj.diagonal(dim1=1, dim2=2).mean(1)[:, None, None]
            sol = -torch.linalg.solve(jtj + damping * scale * eye, jtr)[..., 0]
            step = sol.reshape(-1)[:b * 75].reshape(b, 75) if fit_shape else sol
            new_shape = shape
            if fit_shape:
                new_shape = poser.clamp(shape + sol[0, b * 75:])
            # world rotations w_j about joint j -> local: R_j <- G_p^T exp(w_j) G_p R_j (the
            # root's pivot is its own joint, so the translation needs no correction)
            g_par = torch.where(is_root, eye3, tfs[:, par, :3, :3])
            rot_w = axis_angle_to_matrix(step[:, :72].reshape(b, 24, 3))
            local = axis_angle_to_matrix(pose.reshape(b, 24, 3))
            new_pose = matrix_to_axis_angle(g_par.transpose(-1, -2) @ rot_w @ g_par @ local
                                            ).reshape(b, 72)
            new_transl = transl + step[:, 72:]
            new = cost(new_shape, new_pose, new_transl)
            better = new <= current
            damping = torch.where(better[:, None, None], damping / 3, damping * 4)
            frame_ok = better.expand(b) if fit_shape else better
            pose = torch.where(frame_ok[:, None], new_pose, pose)
            transl = torch.where(frame_ok[:, None], new_transl, transl)
            if fit_shape and bool(better.all()):
                shape = new_shape
            gain = (current - torch.minimum(new, current)) / current.clamp_min(1e-30)
            current = torch.minimum(new, current)
            converged = (gain < 1e-5) & better | (current < floor) | (damping[:, 0, 0] > 1e4)
            if bool(converged.all()):
                break
        return pose, transl, shape


def fit_body_to_vertices(body: BodyModel, vertices: np.ndarray, pose: np.ndarray | None = None,
                         iterations: int = 15, tick: Callable[[int], None] | None = None
                         ) -> VertexFit:
    """Fit ``body``'s shape, and per frame its pose and translation, to posed vertices of
    the same mesh.

    Args:
        body: the body model (its shape space is fitted when it has one).
        vertices: ``[F, V, 3]`` posed body vertices, V = ``body.num_vertices``.
        pose: optional known poses ``[F, 72]``: kept as given, only shape and translations
            are fitted.
        iterations: Gauss-Newton iterations per frame (it stops earlier once converged).
        tick: called with the number of frames finished so far after each chunk.
    """
    target_np = np.asarray(vertices)
    if target_np.ndim != 3 or target_np.shape[1:] != (body.num_vertices, 3):
        raise FiteError("body vertices do not match the body model", field="body_verts",
                        expected=f"[frames, {body.num_vertices}, 3] ({body.name})",
                        found=str(list(target_np.shape)))
    frames = len(target_np)
    known = pose is not None
    if known:
        pose = np.asarray(pose, dtype=np.float64).reshape(frames, 72)
    poser = _Poser(body)

    def target(idx: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(target_np[idx], dtype=torch.float64)

    shape = (torch.as_tensor(body.shape_values, dtype=torch.float64).clone()
             if body.shape_space is not None else torch.zeros(0, dtype=torch.float64))

    def fit_frames(idx: np.ndarray, shape: torch.Tensor, steps: int = iterations
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """Poses and translations of frames ``idx`` for a fixed shape (from a start)."""
        with torch.no_grad():
            rest, _ = poser.rest(shape)
            if known:
                p = torch.as_tensor(pose[idx])
            else:
                used = poser.used.numpy() > 0
                p = torch.as_tensor(np.stack([initial_pose(rest.numpy(), body.weights,
                                                           body.parents,
                                                           target_np[i].astype(np.float64),
                                                           used)
                                              for i in idx]))
            posed, _ = poser.posed(shape, p, torch.zeros(len(idx), 3, dtype=torch.float64))
            # the mean offset of the vertices fitted: exact for a known pose
            t = (poser.mask(target(idx) - posed).sum(1) / poser.used.sum())
        if not known:
            p, t, _ = _gauss_newton(poser, shape, p, t, target(idx), steps)
        return p, t

    if shape.numel():
        few = np.unique(np.linspace(0, frames - 1, min(SHAPE_FRAMES, frames)).round()
                        ).astype(int)
        p, t = fit_frames(few, shape, steps=3)
        _, _, shape = _gauss_newton(poser, shape, p, t, target(few), 4 * iterations,
                                    fit_shape=True, fit_pose=not known)
    poses, transls, joints, residual = [], [], [], []
    for start in range(0, frames, CHUNK):
        idx = np.arange(start, min(start + CHUNK, frames))
        p, t = fit_frames(idx, shape)
        with torch.no_grad():
            posed, j = poser.posed(shape, p, t)
        poses.append(p.numpy())
        transls.append(t.numpy())
        joints.append(j.numpy())
        dist = (posed - target(idx)).norm(dim=-1)
        residual.append(((dist * poser.used).sum(-1) / poser.used.sum()).numpy())
        if tick is not None:
            tick(int(idx[-1]) + 1)
    shaped = body.shaped(shape.numpy()) if shape.numel() else body
    return VertexFit(body=shaped, shape=shape.numpy(), pose=np.concatenate(poses),
                     transl=np.concatenate(transls), joints=np.concatenate(joints),
                     residual=np.concatenate(residual))
