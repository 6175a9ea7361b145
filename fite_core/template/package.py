"""The clothed template package: what stage one hands to stage two and to Blender.

Everything lives in the canonical pose (FITE's T-pose with legs opened 15 degrees, body
space: metres, Y-up). One ``.npz`` plus a ``.toml`` beside it saying how it was made.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.body.lbs import body_in_canonical_pose, canonical_pose
from fite_core.body.model import NUM_JOINTS, BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import (
    load_npz_format,
    read_toml,
    require_array,
    save_npz_atomic,
    toml_text,
    write_text_atomic,
)
from fite_core.geometry.mesh import face_normals, sample_mesh_surface

TEMPLATE_FORMAT = "fite-template-1"



@dataclasses.dataclass
class ClothedTemplate:
    """A canonical clothed template.

    Attributes:
        mesh_vertices: ``[Vm, 3]`` canonical-pose mesh vertices.
        mesh_faces: ``[Fm, 3]`` int64.
        mesh_weights: ``[Vm, 24]`` skinning weights (from the skinning field).
        points: ``[n, 3]`` canonical points sampled on the (high-res) surface.
        normals: ``[n, 3]`` unit normals at ``points``.
        point_weights: ``[n, 24]`` skinning weights at ``points``.
        body_vertices: ``[V, 3]`` the minimal body in the canonical pose.
        body_faces: ``[F, 3]``.
        body_joints: ``[24, 3]`` the body's REST (zero-pose) joint positions.
        parents: ``[24]``.
        canonical_pose: ``[72]`` the pose the template is expressed in.
        body_id: fingerprint of the minimal body (:meth:`BodyModel.fingerprint`).
        field_id: identity of the skinning field the weights came from ("" if none).
        meta: free-form provenance (written to the TOML beside the file).
    """

    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    mesh_weights: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    point_weights: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    body_joints: np.ndarray
    parents: np.ndarray
    canonical_pose: np.ndarray
    body_id: str = ""
    field_id: str = ""
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    ARRAY_FIELDS = (
        ("mesh_vertices", (None, 3), "f"), ("mesh_faces", (None, 3), "iu"),
        ("mesh_weights", (None, NUM_JOINTS), "f"), ("points", (None, 3), "f"),
        ("normals", (None, 3), "f"), ("point_weights", (None, NUM_JOINTS), "f"),
        ("body_vertices", (None, 3), "f"), ("body_faces", (None, 3), "iu"),
        ("body_joints", (NUM_JOINTS, 3), "f"), ("parents", (NUM_JOINTS,), "iu"),
        ("canonical_pose", (72,), "f"),
    )

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def save(self, path: str | Path) -> None:
        """Write ``path`` (.npz) and ``path.with_suffix('.toml')`` atomically."""
        path = Path(path)
        arrays = {name: getattr(self, name) for name, _, _ in self.ARRAY_FIELDS}
        arrays["format"] = np.array(TEMPLATE_FORMAT)
        arrays["body_id"] = np.array(self.body_id)
        arrays["field_id"] = np.array(self.field_id)
        save_npz_atomic(path, **arrays)
        info = {"format": TEMPLATE_FORMAT, "body_id": self.body_id, "field_id": self.field_id,
                "points": self.num_points, "mesh_vertices": int(len(self.mesh_vertices)),
                "mesh_faces": int(len(self.mesh_faces)), "meta": self.meta}
        write_text_atomic(path.with_suffix(".toml"), toml_text(info))

    @classmethod
    def load(cls, path: str | Path) -> ClothedTemplate:
        path = Path(path)
        data = load_npz_format(path, TEMPLATE_FORMAT, "clothed template package")
        kwargs: dict[str, Any] = {}
        for name, shape, kind in cls.ARRAY_FIELDS:
            kwargs[name] = require_array(data, name, path, shape, dtype_kind=kind)
        for name, n in (("mesh_weights", "mesh_vertices"), ("normals", "points"),
                        ("point_weights", "points")):
            if len(kwargs[name]) != len(kwargs[n]):
                raise FiteError("row count differs", path=path, field=name,
                                expected=f"{len(kwargs[n])} rows like '{n}'",
                                found=str(len(kwargs[name])))
        toml_path = path.with_suffix(".toml")
        meta = read_toml(toml_path).get("meta", {}) if toml_path.exists() else {}
        return cls(**kwargs, body_id=str(data["body_id"]), field_id=str(data["field_id"]),
                   meta=meta)



def template_from_body(body: BodyModel, n_points: int, seed: int = 0) -> ClothedTemplate:
    """The minimal body itself as a template (POP+PPE's template; also used in tests).

    Weights are the body's own, interpolated barycentrically at sampled points.
    """
    canon = body_in_canonical_pose(body)
    pts, fidx, bary = sample_mesh_surface(canon, body.faces, n_points, seed)
    tri_w = body.weights[body.faces[fidx]]
    pw = (tri_w * bary[:, :, None]).sum(1)
    return ClothedTemplate(
        mesh_vertices=canon, mesh_faces=body.faces.copy(), mesh_weights=body.weights.copy(),
        points=pts, normals=face_normals(canon, body.faces)[fidx], point_weights=pw,
        body_vertices=canon, body_faces=body.faces.copy(), body_joints=body.joints.copy(),
        parents=body.parents.copy(), canonical_pose=canonical_pose().numpy(),
        body_id=body.fingerprint(), field_id="", meta={"source": "minimal body"},
    )
