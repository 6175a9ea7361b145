"""Body files: the shipped open body, the project's body ``.npz``, SMPL ``.npz`` (same keys)
and official SMPL ``.pkl`` files through a restricted unpickler (no chumpy needed; nothing
the pickle names is run unless it is one of numpy's array reconstructors).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from fite_core.body.model import NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel
from fite_core.body.shape import ShapeSpace
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, require_array

OPEN_BODY_ASSET = "open_body.npz"



def open_body_path() -> Path:
    """Path of the committed open default body asset."""
    return Path(str(resources.files("fite_core") / "assets" / OPEN_BODY_ASSET))



def load_body(spec: str | Path = "open") -> BodyModel:
    """Load a body: ``"open"`` (the shipped CC0 body), an SMPL ``.pkl`` or an ``.npz``."""
    if str(spec) == "open":
        path = open_body_path()
        if not path.exists():
            raise FiteError("the open body asset is missing; build it with "
                            "`python tools/build_open_body.py`", path=path)

        body = load_body_npz(path)
        body.name = "open"
        return body
    path = Path(spec)
    if not path.exists():
        raise FiteError("body file not found", path=path)

    if path.suffix.lower() == ".pkl":
        return load_smpl_pkl(path)
    if path.suffix.lower() == ".npz":
        return load_body_npz(path)
    raise FiteError("unknown body file type", path=path, expected=".pkl or .npz",
                    found=path.suffix or "no extension")



SMPLX_BETAS = 10
"""Shape blend shapes kept from an SMPL-X file (its first ``shapedirs`` columns; the
expression ones that follow are left out)."""


def _file_parents(data: dict, path: str | Path) -> np.ndarray | None:
    """The kinematic parents a body file gives (``parents`` or ``kintree_table``; root -1)."""
    if "parents" in data:
        parents = require_array(data, "parents", path, (None,), dtype_kind="iu")
    elif "kintree_table" in data:
        parents = require_array(data, "kintree_table", path, (2, None), dtype_kind="iu")[0]
    else:
        return None
    parents = parents.astype(np.int64).copy()
    parents[0] = -1
    return np.where(parents >= len(parents), -1, parents)


def fold_to_smpl_joints(data: dict, path: str | Path) -> dict:
    """An SMPL-H (52 joints) or SMPL-X (55 joints) file's arrays folded into SMPL's 24.

    Their first 22 joints are SMPL's. Every further joint is folded into one of SMPL's: a
    finger joint below a wrist into that side's hand joint (22 or 23), the jaw and the eyes
    into their ancestor (the head). Skinning weights add up; each hand joint sits at the mean
    of the finger roots (regressor rows averaged likewise); the pose correctives of joints
    1..21 are kept and those of the hand joints are 0; an SMPL-X file keeps its first
    :data:`SMPLX_BETAS` shape blend shapes. Exact for any pose whose fingers, jaw and eyes are
    at rest. ``folded_weight [V]`` records each vertex's share of weight that came from the
    folded joints. A file of 24 joints is returned as it is.
    """
    parents = _file_parents(data, path)
    if parents is None or len(parents) == NUM_JOINTS:
        return data
    j = len(parents)
    if list(parents[:22]) != list(SMPL_PARENTS[:22]) or j not in (52, 55):
        raise FiteError("kinematic tree is neither SMPL's, SMPL-H's nor SMPL-X's", path=path,
                        field="kintree_table", expected="24, 52 or 55 joints, the first 22 "
                                                        "as SMPL's",
                        found=f"{j} joints, parents {list(parents[:24])}...")
    verts = require_array(data, "v_template", path, (None, 3))
    v = len(verts)
    weights = require_array(data, "weights", path, (v, j)).astype(np.float64)
    into = np.arange(j)  # the SMPL joint each file joint folds into
    for k in range(22, j):
        a = k
        while a >= 22:
            a = int(parents[a])
        into[k] = {20: 22, 21: 23}.get(a, a)
    fold = np.zeros((j, NUM_JOINTS))
    fold[np.arange(j), into] = 1.0
    roots = np.zeros((NUM_JOINTS, j))  # SMPL joint = mean of these file joints
    roots[np.arange(22), np.arange(22)] = 1.0
    for hand, wrist in ((22, 20), (23, 21)):
        kids = [k for k in range(22, j) if parents[k] == wrist]
        if not kids:
            raise FiteError("a hand without fingers", path=path, field="kintree_table",
                            expected=f"joints whose parent is joint {wrist}", found="none")
        roots[hand, kids] = 1.0 / len(kids)
    out = dict(data)
    out.pop("kintree_table", None)
    out["parents"] = np.array(SMPL_PARENTS)
    out["weights"] = weights @ fold
    out["folded_weight"] = weights[:, 22:].sum(1)
    if "J_regressor" in data:
        out["J_regressor"] = roots @ np.asarray(data["J_regressor"], dtype=np.float64)
    if "joints" in data:
        out["joints"] = roots @ require_array(data, "joints", path, (j, 3))
    if "posedirs" in data:
        pd = require_array(data, "posedirs", path, (v, 3, (j - 1) * 9))
        out["posedirs"] = np.concatenate([pd[..., :21 * 9], np.zeros((v, 3, 18))], 2)
    if "shapedirs" in data and j == 55:
        out["shapedirs"] = np.asarray(data["shapedirs"])[..., :SMPLX_BETAS]
    return out


def body_from_arrays(data: dict, path: str | Path) -> BodyModel:
    """Build a :class:`BodyModel` from SMPL-style keys (``v_template``, ``f``, ``weights``,
    ``J_regressor`` or ``joints``, ``kintree_table`` or ``parents``, optional ``shapedirs``,
    ``posedirs``), checking each field. SMPL-H and SMPL-X files are folded into SMPL's 24
    joints first (:func:`fold_to_smpl_joints`)."""
    data = fold_to_smpl_joints(data, path)
    verts = require_array(data, "v_template", path, (None, 3))
    v = verts.shape[0]
    faces = require_array(data, "f", path, (None, 3), dtype_kind="iu")
    weights = require_array(data, "weights", path, (v, NUM_JOINTS))
    regressor = None
    if "J_regressor" in data:
        regressor = np.asarray(data["J_regressor"], dtype=np.float32)
        if regressor.shape != (NUM_JOINTS, v):
            raise FiteError("wrong shape", path=path, field="J_regressor",
                            expected=f"[{NUM_JOINTS},{v}]", found=str(list(regressor.shape)))
    if "joints" in data:
        joints = require_array(data, "joints", path, (NUM_JOINTS, 3))
    elif regressor is not None:
        joints = regressor @ verts
    else:
        raise FiteError("missing key", path=path, field="J_regressor",
                        expected="'J_regressor' or 'joints'", found=f"keys {sorted(data)}")
    parents = _file_parents(data, path)
    if parents is None:
        parents = np.array(SMPL_PARENTS)
    if list(parents) != list(SMPL_PARENTS):
        raise FiteError("kinematic tree is not SMPL's", path=path, field="parents",
                        expected=str(list(SMPL_PARENTS)), found=str(list(parents)))
    space, shape = shape_space_from_arrays(data, path, v, regressor)
    posedirs = None
    if "posedirs" in data:
        posedirs = require_array(data, "posedirs", path, (v, 3, 207)).astype(np.float32)
    names = SMPL_JOINT_NAMES
    if "joint_names" in data:
        names = tuple(str(n) for n in np.asarray(data["joint_names"]).tolist())
    name = str(np.asarray(data["name"])) if "name" in data else Path(path).stem
    folded = require_array(data, "folded_weight", path, (v,)) if "folded_weight" in data \
        else None
    return BodyModel(verts, faces, weights, joints, parents, names, name, space, posedirs,
                     shape, folded)


def shape_space_from_arrays(data: dict, path: str | Path, v: int, regressor: np.ndarray | None
                            ) -> tuple[ShapeSpace | None, np.ndarray | None]:
    """The shape space of a body file (``shapedirs`` + ``J_regressor``, named by
    ``shape_names``/``shape_default``/``shape_range``/``shape_basis`` when the file is the
    project's own, SMPL betas otherwise) and the file's shape values (key ``shape``)."""
    if "shapedirs" not in data:
        return None, None
    dirs = require_array(data, "shapedirs", path, (v, 3, None)).astype(np.float32)
    if regressor is None:
        raise FiteError("shape blend shapes without a joint regressor", path=path,
                        field="J_regressor", expected="[24,V] beside 'shapedirs'",
                        found=f"keys {sorted(data)}")
    if "shape_names" not in data:
        return ShapeSpace.smpl(dirs, regressor), None
    try:
        space = ShapeSpace(tuple(np.asarray(data["shape_names"]).tolist()),
                           np.asarray(data.get("shape_default")),
                           np.asarray(data.get("shape_range")), str(np.asarray(data.get(
                               "shape_basis", "phenotype"))), dirs, regressor)
        shape = space.check(data["shape"], "shape") if "shape" in data else None
    except FiteError as exc:
        raise FiteError(exc.message, path=path, field=exc.field, expected=exc.expected,
                        found=exc.found) from exc
    return space, shape



def load_body_npz(path: str | Path) -> BodyModel:
    """Read a body ``.npz`` (the project's own or SMPL's ``.npz`` variant)."""
    from fite_core.fileio import require_zip

    require_zip(Path(path))  # a text file renamed .npz is reported as such
    return body_from_arrays(load_npz(path), path)





# ------------------------------------------------------------------ SMPL .pkl

# Official SMPL pickles (v1.0 written by Python 2, v1.1 re-saved) hold numpy arrays, a scipy
# sparse J_regressor and, in many files, chumpy ``Ch`` objects wrapping arrays. Nothing is
# imported or called on the pickle's say: every global it names is looked up in the table
# below, which maps it to numpy's own array reconstructors or to inert stand-ins.

_SPARSE_MODULES = frozenset({
    "scipy.sparse", "scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.csr",
    "scipy.sparse._csr", "scipy.sparse.coo", "scipy.sparse._coo",
})

_SPARSE_CLASSES = frozenset({
    "csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array",
})

_NUMPY_MODULES = frozenset({
    "numpy", "numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric",
    "numpy._core.numeric",
})

_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}

_SMPL_PKL_KEYS = ("v_template", "f", "weights", "J_regressor", "kintree_table", "shapedirs",
                  "posedirs")



class _ChumpyStandIn:
    """Inert replacement for any chumpy class: keeps the pickled state (a Ch's ``x``)."""

    chumpy_name = "chumpy.?"
    state: object = None

    def __init__(self, *args: object, **kwargs: object) -> None:
        self.state: object = args[0] if len(args) == 1 else None

    def __setstate__(self, state: object) -> None:
        self.state = state



class _SparseStandIn:
    """Inert replacement for a scipy sparse matrix: keeps its pickled ``__dict__``."""

    sparse_format = "csc"
    state: object = None

    def __init__(self, *args: object, **kwargs: object) -> None:
        self.state: object = None

    def __setstate__(self, state: object) -> None:
        self.state = state



def _chumpy_class(module: str, name: str) -> type:
    return type(f"chumpy_{name}", (_ChumpyStandIn,), {"chumpy_name": f"{module}.{name}"})



def _sparse_class(name: str) -> type:
    return type(f"sparse_{name}", (_SparseStandIn,), {"sparse_format": name[:3]})



def _numpy_global(name: str) -> object | None:
    """numpy's array/dtype/scalar reconstructors, from whichever module this numpy has."""
    import importlib

    table = {"ndarray": np.ndarray, "dtype": np.dtype}
    if name in table:
        return table[name]
    if name not in ("_reconstruct", "scalar", "_frombuffer"):
        return None
    sub = "numeric" if name == "_frombuffer" else "multiarray"
    for mod in (f"numpy._core.{sub}", f"numpy.core.{sub}"):
        try:
            obj = getattr(importlib.import_module(mod), name, None)
        except ImportError:
            continue
        if obj is not None:
            return obj
    return None



def _safe_reconstructor(cls: object, base: object, state: object) -> object:
    """``copyreg._reconstructor`` limited to the stand-ins above (protocol 0/1 pickles)."""
    import pickle

    if (isinstance(cls, type) and issubclass(cls, _ChumpyStandIn | _SparseStandIn)
            and base is object and state is None):
        return cls()
    raise pickle.UnpicklingError(f"refused copyreg._reconstructor({cls!r}, {base!r})")



def _latin1_encode(text: object, encoding: str = "latin1") -> bytes:
    """``_codecs.encode`` as Python 3 writes bytes in protocol 2 pickles (latin-1 only)."""
    import pickle

    if not isinstance(text, str) or encoding.lower().replace("-", "") not in ("latin1",
                                                                              "iso88591"):
        raise pickle.UnpicklingError(f"refused _codecs.encode(..., {encoding!r})")
    return text.encode("latin1")



class _RefusedGlobal(Exception):
    def __init__(self, qualname: str) -> None:
        super().__init__(qualname)
        self.qualname = qualname



def _smpl_unpickler(file: object) -> object:
    import pickle

    class SmplUnpickler(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> object:
            mod = _PY2_MODULES.get(module, module)
            found: object | None = None
            if mod in _NUMPY_MODULES:
                found = _numpy_global(name)
            elif mod == "chumpy" or mod.startswith("chumpy."):
                found = _chumpy_class(mod, name)
            elif mod in _SPARSE_MODULES and name in _SPARSE_CLASSES:
                found = _sparse_class(name)
            elif mod == "copyreg" and name == "_reconstructor":
                found = _safe_reconstructor
            elif mod == "_codecs" and name == "encode":
                found = _latin1_encode
            elif mod == "builtins" and name in ("object", "set", "frozenset", "complex"):
                found = {"object": object, "set": set, "frozenset": frozenset,
                         "complex": complex}[name]
            if found is None:
                raise _RefusedGlobal(f"{module}.{name}")
            return found

        def persistent_load(self, pid: object) -> object:
            raise pickle.UnpicklingError("persistent ids are not supported")

    return SmplUnpickler(file, encoding="latin1")



def _sparse_to_dense(obj: _SparseStandIn, path: Path, field: str) -> np.ndarray:
    """Densify a pickled sparse matrix with index checks (no scipy code on untrusted data)."""
    state = obj.state if isinstance(obj.state, dict) else {}
    shape = state.get("_shape", state.get("shape"))
    fmt = obj.sparse_format
    try:
        nrow, ncol = (int(s) for s in shape)  # type: ignore[union-attr]
        data = np.asarray(state["data"], dtype=np.float64).reshape(-1)
        if fmt == "coo":
            rows = np.asarray(state["row"], dtype=np.int64).reshape(-1)
            cols = np.asarray(state["col"], dtype=np.int64).reshape(-1)
        else:
            indices = np.asarray(state["indices"], dtype=np.int64).reshape(-1)
            indptr = np.asarray(state["indptr"], dtype=np.int64).reshape(-1)
            outer = ncol if fmt == "csc" else nrow
            if (indptr.shape != (outer + 1,) or indptr[0] != 0 or np.any(np.diff(indptr) < 0)
                    or indptr[-1] != indices.shape[0]):
                raise ValueError("inconsistent indptr")
            major = np.repeat(np.arange(outer), np.diff(indptr))
            rows, cols = (indices, major) if fmt == "csc" else (major, indices)
    except (KeyError, TypeError, ValueError) as exc:
        raise FiteError("malformed sparse matrix", path=path, field=field,
                        expected=f"scipy {fmt}_matrix state (data, indices, indptr, shape)",
                        found=f"{type(exc).__name__}: {exc}") from exc
    if not (rows.shape == cols.shape == data.shape) or nrow <= 0 or ncol <= 0:
        raise FiteError("malformed sparse matrix", path=path, field=field,
                        expected="index and data arrays of one length",
                        found=f"{rows.shape}, {cols.shape}, {data.shape}")
    if rows.size and (rows.min() < 0 or rows.max() >= nrow or cols.min() < 0
                      or cols.max() >= ncol):
        raise FiteError("sparse index out of range", path=path, field=field,
                        expected=f"rows < {nrow}, columns < {ncol}",
                        found=f"rows {rows.min()}..{rows.max()}, cols {cols.min()}..{cols.max()}")
    dense = np.zeros((nrow, ncol), dtype=np.float64)
    np.add.at(dense, (rows, cols), data)
    return dense



def _pkl_value(value: object, path: Path, field: str, depth: int = 0) -> np.ndarray:
    """A pickled SMPL field as a plain array (unwrapping chumpy, densifying sparse)."""
    if isinstance(value, _ChumpyStandIn):
        state = value.state
        if isinstance(state, dict) and "x" in state and depth < 8:
            return _pkl_value(state["x"], path, field, depth + 1)
        keys = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise FiteError("chumpy object is not a plain array", path=path, field=field,
                        expected="a chumpy Ch holding its array in 'x'",
                        found=f"{value.chumpy_name} with state {keys}")
    if isinstance(value, _SparseStandIn):
        return _sparse_to_dense(value, path, field)
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "O":
            raise FiteError("object array", path=path, field=field, expected="numeric array",
                            found="dtype object")
        return value
    if isinstance(value, list | tuple | int | float):
        try:
            return np.asarray(value)
        except ValueError as exc:
            raise FiteError("not an array", path=path, field=field, expected="numeric array",
                            found=str(exc)) from exc
    raise FiteError("not an array", path=path, field=field, expected="numeric array",
                    found=type(value).__name__)



def _smpl_name(path: Path) -> str:
    stem = path.stem.lower()
    for gender, tags in (("female", ("female", "_f_")), ("male", ("male", "_m_")),
                         ("neutral", ("neutral", "_n_"))):
        if any(t in f"_{stem}_" for t in tags):
            return f"smpl_{gender}"
    return path.stem



def read_smpl_pkl_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Unpickle an SMPL ``.pkl`` safely and return its model arrays as plain numpy.

    Only numpy's array reconstructors, inert stand-ins for chumpy and scipy sparse classes,
    and a latin-1 bytes helper are admitted; any other global the pickle names (``os.system``,
    ``builtins.eval``...) is refused before anything runs, with a :class:`FiteError` naming
    the file and the global.

    Returns the keys of :data:`_SMPL_PKL_KEYS` that are present, e.g. ``v_template [V,3]``,
    ``f [F,3]``, ``weights [V,24]``, ``J_regressor [24,V]`` (dense), ``kintree_table [2,24]``,
    ``shapedirs [V,3,S]``, ``posedirs [V,3,207]``.
    """
    import pickle

    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    try:
        with open(path, "rb") as fh:
            obj = _smpl_unpickler(fh).load()  # type: ignore[attr-defined]
    except _RefusedGlobal as exc:
        raise FiteError("refused global in pickle", path=path, field=exc.qualname,
                        expected="only numpy, scipy.sparse and chumpy array classes",
                        found=f"global '{exc.qualname}'") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            IndexError, KeyError, OverflowError, MemoryError, UnicodeDecodeError,
            RecursionError) as exc:
        raise FiteError("not a readable SMPL pickle", path=path,
                        expected="an SMPL .pkl (pickled dict of arrays)",
                        found=f"{type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise FiteError("not an SMPL model pickle", path=path, expected="a pickled dict",
                        found=type(obj).__name__)
    return {k: _pkl_value(obj[k], path, k) for k in _SMPL_PKL_KEYS if k in obj}



def load_smpl_pkl(path: str | Path) -> BodyModel:
    """Read an official SMPL ``.pkl`` (v1.0 / v1.1, with or without chumpy objects) through a
    restricted unpickler; chumpy need not be installed. See :func:`read_smpl_pkl_arrays`."""
    path = Path(path)
    data = read_smpl_pkl_arrays(path)
    if "f" in data and data["f"].dtype.kind in "iu":
        data["f"] = data["f"].astype(np.int64)
    body = body_from_arrays(data, path)
    body.name = _smpl_name(path)
    return body
