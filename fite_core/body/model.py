"""The body model: a linear-blend-skinned template in SMPL's conventions.

24 joints in SMPL order, Y-up, metres, rest pose = SMPL's T-pose (every joint's rest
rotation is identity). Loading lives in :mod:`fite_core.body.files`, posing in
:mod:`fite_core.body.lbs`.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from fite_core.errors import FiteError

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "L_hip", "R_hip", "spine1", "L_knee", "R_knee", "spine2", "L_ankle",
    "R_ankle", "spine3", "L_foot", "R_foot", "neck", "L_collar", "R_collar", "head",
    "L_shoulder", "R_shoulder", "L_elbow", "R_elbow", "L_wrist", "R_wrist", "L_hand", "R_hand",
)

SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)

NUM_JOINTS = 24



@dataclasses.dataclass
class BodyModel:
    """A linear-blend-skinned body.

    Attributes:
        vertices: rest vertices ``[V, 3]`` float32 (T-pose, metres, Y-up).
        faces: triangles ``[F, 3]`` int64.
        weights: skinning weights ``[V, 24]`` float32, rows sum to 1.
        joints: rest joint positions ``[24, 3]`` float32.
        parents: kinematic parents ``[24]`` int64 (root has -1).
        joint_names: 24 names in SMPL order.
        name: short identifier (``open``, ``smpl_neutral``...).
        shapedirs: optional shape blend shapes ``[V, 3, S]``.
        posedirs: optional pose correctives ``[V, 3, 207]`` (SMPL layout).
        joint_regressor: optional dense regressor ``[24, V]`` (joints from shaped vertices).
        betas: the shape coefficients already applied to ``vertices`` ``[S]`` (or None).
    """

    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joints: np.ndarray
    parents: np.ndarray
    joint_names: tuple[str, ...] = SMPL_JOINT_NAMES
    name: str = "body"
    shapedirs: np.ndarray | None = None
    posedirs: np.ndarray | None = None
    joint_regressor: np.ndarray | None = None
    betas: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        self.weights = np.ascontiguousarray(self.weights, dtype=np.float32)
        self.joints = np.ascontiguousarray(self.joints, dtype=np.float32)
        self.parents = np.ascontiguousarray(self.parents, dtype=np.int64)
        self.joint_names = tuple(str(n) for n in self.joint_names)
        v = self.vertices.shape[0]
        checks = [
            ("vertices", self.vertices.shape, (v, 3)),
            ("weights", self.weights.shape, (v, NUM_JOINTS)),
            ("joints", self.joints.shape, (NUM_JOINTS, 3)),
            ("parents", self.parents.shape, (NUM_JOINTS,)),
        ]
        for field, got, want in checks:
            if tuple(got) != want:
                raise FiteError("wrong shape", path=self.name, field=field,
                                expected=str(list(want)), found=str(list(got)))
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise FiteError("wrong shape", path=self.name, field="faces", expected="[F,3]",
                            found=str(list(self.faces.shape)))
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= v):
            raise FiteError("face index out of range", path=self.name, field="faces",
                            expected=f"0..{v - 1}", found=f"{self.faces.min()}..{self.faces.max()}")

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def height(self) -> float:
        """Extent along Y in metres."""
        return float(self.vertices[:, 1].max() - self.vertices[:, 1].min())

    def weight_row_error(self) -> float:
        """Largest ``|sum_j w_ij - 1|`` over vertices."""
        return float(np.abs(self.weights.astype(np.float64).sum(1) - 1.0).max())

    def fingerprint(self) -> str:
        """A short hash of rest geometry, faces, weights and joints (identifies a body)."""
        h = hashlib.sha256()
        for a in (self.vertices, self.faces, self.weights, self.joints, self.parents):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def with_betas(self, betas: np.ndarray) -> BodyModel:
        """A copy with shape coefficients applied (needs ``shapedirs`` and ``joint_regressor``)."""
        betas = np.asarray(betas, dtype=np.float32).reshape(-1)
        if self.shapedirs is None or self.joint_regressor is None:
            if np.abs(betas).max(initial=0.0) == 0.0:
                return self
            raise FiteError("this body has no shape blend shapes", path=self.name, field="betas")
        n = min(betas.shape[0], self.shapedirs.shape[2])
        verts = self.vertices + np.einsum("vcs,s->vc", self.shapedirs[:, :, :n], betas[:n])
        joints = self.joint_regressor @ verts
        return dataclasses.replace(self, vertices=verts, joints=joints, betas=betas[:n].copy())

    def save_npz(self, path: str | Path) -> None:
        """Write the body as an ``.npz`` of plain arrays (the format :func:`load_body` reads)."""
        from fite_core.fileio import save_npz_atomic

        arrays = {
            "v_template": self.vertices, "f": self.faces, "weights": self.weights,
            "joints": self.joints, "parents": self.parents,
            "joint_names": np.array(self.joint_names), "name": np.array(self.name),
        }
        for key, val in (("shapedirs", self.shapedirs), ("posedirs", self.posedirs),
                         ("J_regressor", self.joint_regressor)):
            if val is not None:
                arrays[key] = val
        save_npz_atomic(path, **arrays)
