"""Readers for body files: the project's body ``.npz`` and SMPL ``.npz`` (same keys).

SMPL ``.pkl`` support (restricted unpickler) lives here too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fite_core.body import NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, require_array


def body_from_arrays(data: dict, path: str | Path) -> BodyModel:
    """Build a :class:`BodyModel` from SMPL-style keys (``v_template``, ``f``, ``weights``,
    ``J_regressor`` or ``joints``, ``kintree_table`` or ``parents``, optional ``shapedirs``,
    ``posedirs``), checking each field."""
    verts = require_array(data, "v_template", path, (None, 3))
    v = verts.shape[0]
    faces = require_array(data, "f", path, (None, 3), dtype_kind="iu")
    weights = require_array(data, "weights", path, (v, NUM_JOINTS))
    regressor = None
    if "joints" in data:
        joints = require_array(data, "joints", path, (NUM_JOINTS, 3))
    elif "J_regressor" in data:
        regressor = np.asarray(data["J_regressor"], dtype=np.float32)
        if regressor.shape != (NUM_JOINTS, v):
            raise FiteError("wrong shape", path=path, field="J_regressor",
                            expected=f"[{NUM_JOINTS},{v}]", found=str(list(regressor.shape)))
        joints = regressor @ verts
    else:
        raise FiteError("missing key", path=path, field="J_regressor",
                        expected="'J_regressor' or 'joints'", found=f"keys {sorted(data)}")
    if "parents" in data:
        parents = require_array(data, "parents", path, (NUM_JOINTS,), dtype_kind="iu")
    elif "kintree_table" in data:
        kt = require_array(data, "kintree_table", path, (2, NUM_JOINTS), dtype_kind="iu")
        parents = kt[0].astype(np.int64)
        parents[0] = -1
    else:
        parents = np.array(SMPL_PARENTS)
    parents = np.where(parents > NUM_JOINTS, -1, parents)
    if list(parents) != list(SMPL_PARENTS):
        raise FiteError("kinematic tree is not SMPL's", path=path, field="parents",
                        expected=str(list(SMPL_PARENTS)), found=str(list(parents)))
    shapedirs = posedirs = None
    if "shapedirs" in data:
        shapedirs = require_array(data, "shapedirs", path, (v, 3, None)).astype(np.float32)
    if "posedirs" in data:
        posedirs = require_array(data, "posedirs", path, (v, 3, 207)).astype(np.float32)
    names = SMPL_JOINT_NAMES
    if "joint_names" in data:
        names = tuple(str(n) for n in np.asarray(data["joint_names"]).tolist())
    name = str(np.asarray(data["name"])) if "name" in data else Path(path).stem
    return BodyModel(verts, faces, weights, joints, parents, names, name, shapedirs, posedirs,
                     regressor)


def load_body_npz(path: str | Path) -> BodyModel:
    """Read a body ``.npz`` (the project's own or SMPL's ``.npz`` variant)."""
    return body_from_arrays(load_npz(path), path)


def load_smpl_pkl(path: str | Path) -> BodyModel:
    """Read an official SMPL ``.pkl`` through a restricted unpickler."""
    raise FiteError("SMPL .pkl reading is not available yet", path=path)
