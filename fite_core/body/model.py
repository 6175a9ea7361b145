"""The body model: a linear-blend-skinned template in SMPL's conventions.

24 joints in SMPL order, Y-up, metres, rest pose = SMPL's T-pose (every joint's rest
rotation is identity). Loading lives in :mod:`fite_core.body.files`, posing in
:mod:`fite_core.body.lbs`.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from fite_core.body.shape import ShapeSpace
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

LIMB_ENDS: dict[str, tuple[int, int]] = {
    "L_hand": (20, 22), "R_hand": (21, 23), "L_foot": (7, 10), "R_foot": (8, 11),
}
"""The hands and feet, each by the two joints that dominate its vertices: the bone that ends
there (a wrist and its hand joint, an ankle and its foot joint)."""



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
        shape_space: optional named shape parameters and their blend shapes
            (:class:`~fite_core.body.shape.ShapeSpace`).
        posedirs: optional pose correctives ``[V, 3, 207]`` (SMPL layout).
        shape: the shape values ``[S]`` of ``vertices`` (None: the space's default).
        folded_weight: optional ``[V]``, each vertex's share of skinning weight that came
            from joints folded into SMPL's 24 (an SMPL-H/SMPL-X file's fingers, jaw, eyes:
            :func:`fite_core.body.files.fold_to_smpl_joints`); those parts move rigidly.
    """

    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joints: np.ndarray
    parents: np.ndarray
    joint_names: tuple[str, ...] = SMPL_JOINT_NAMES
    name: str = "body"
    shape_space: ShapeSpace | None = None
    posedirs: np.ndarray | None = None
    shape: np.ndarray | None = None
    folded_weight: np.ndarray | None = None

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

    @property
    def shape_values(self) -> np.ndarray:
        """The shape values ``[S]`` of this body's vertices (``[0]``-sized without a space)."""
        if self.shape_space is None:
            return np.zeros(0)
        return self.shape_space.default if self.shape is None else self.shape

    def shape_dict(self) -> dict[str, float]:
        """``{name: value}`` of this body's shape (empty without a shape space)."""
        names = () if self.shape_space is None else self.shape_space.names
        return {n: round(float(v), 6) for n, v in zip(names, self.shape_values, strict=True)}

    def shaped(self, values: np.ndarray | list[float] | Mapping[str, float],
               field: str = "shape") -> BodyModel:
        """A copy of this body with shape ``values [S]`` or ``{name: value}`` (checked against
        the space's names and bounds, errors name ``field``); joints follow through the
        space's regressor."""
        space = self.shape_space
        if space is None:
            if isinstance(values, Mapping):
                values = list(values.values())
            if np.abs(np.asarray(values, dtype=np.float64)).max(initial=0.0) == 0.0:
                return self
            raise FiteError("this body has no shape space", path=self.name, field=field)
        if isinstance(values, Mapping):
            new = space.from_names(values, field)
        else:
            new = space.check(values, field)
        delta = space.offsets(new) - space.offsets(self.shape_values)  # [V, 3]
        verts = self.vertices.astype(np.float64) + delta
        joints = self.joints.astype(np.float64) + space.regressor.astype(np.float64) @ delta
        return dataclasses.replace(self, vertices=verts, joints=joints, shape=new)

    def scaled(self, factor: float, field: str = "scale") -> BodyModel:
        """A copy uniformly scaled about the origin (the floor stays at y = 0); its shape
        space's blend shapes scale along, so :meth:`shaped` keeps working."""
        factor = float(factor)
        if not 0.25 <= factor <= 4.0:
            raise FiteError("bad scale", path=self.name, field=field, expected="0.25..4",
                            found=f"{factor:g}")
        if factor == 1.0:
            return self
        space = self.shape_space
        if space is not None:
            space = dataclasses.replace(space, dirs=space.dirs * factor)
        return dataclasses.replace(self, vertices=self.vertices * factor,
                                   joints=self.joints * factor, shape_space=space,
                                   posedirs=None if self.posedirs is None
                                   else self.posedirs * factor)

    def with_smpl_betas(self, betas: np.ndarray | None) -> BodyModel:
        """This body shaped by a motion file's SMPL ``betas`` when its shape space is SMPL's
        betas; otherwise unchanged (an AMASS file's betas describe an SMPL body)."""
        if betas is None or self.shape_space is None or self.shape_space.basis != "betas":
            return self
        return self.shaped(betas, field="betas")

    def save_npz(self, path: str | Path) -> None:
        """Write the body as an ``.npz`` of plain arrays (the format :func:`load_body` reads)."""
        from fite_core.fileio import save_npz_atomic

        arrays = {
            "v_template": self.vertices, "f": self.faces, "weights": self.weights,
            "joints": self.joints, "parents": self.parents,
            "joint_names": np.array(self.joint_names), "name": np.array(self.name),
        }
        if self.posedirs is not None:
            arrays["posedirs"] = self.posedirs
        if self.folded_weight is not None:
            arrays["folded_weight"] = self.folded_weight
        space = self.shape_space
        if space is not None:
            arrays.update(shapedirs=space.dirs, J_regressor=space.regressor,
                          shape_names=np.array(space.names), shape_basis=np.array(space.basis),
                          shape_range=space.bounds, shape_default=space.default,
                          shape=self.shape_values)
        save_npz_atomic(path, **arrays)
