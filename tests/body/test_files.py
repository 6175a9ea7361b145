"""SMPL .pkl reading through the restricted unpickler, and bad body files."""

import os
import pickle
import struct
import subprocess
import sys
import types

import numpy as np
import pytest
import scipy.sparse

from fite_core.body.files import load_body, load_body_npz, load_smpl_pkl, read_smpl_pkl_arrays
from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.errors import FiteError
from tests.helpers import toy_body, write_body_npz

V = 40


def smpl_arrays(seed: int = 0) -> dict:
    """Arrays shaped like an official SMPL model, on a tiny mesh."""
    rng = np.random.default_rng(seed)
    w = rng.random((V, 24)) ** 4
    w /= w.sum(1, keepdims=True)
    reg = np.zeros((24, V))
    for j in range(24):  # each joint = mean of two vertices, as a sparse regressor
        reg[j, [j % V, (j + 7) % V]] = 0.5
    kt = np.array([list(SMPL_PARENTS), list(range(24))], dtype=np.int64)
    kt[0, 0] = 4294967295
    return {
        "v_template": rng.normal(size=(V, 3)),
        "f": np.stack([np.arange(V - 2), np.arange(1, V - 1), np.arange(2, V)], 1)
        .astype(np.uint32),
        "weights": w,
        "J_regressor": scipy.sparse.csc_matrix(reg),
        "kintree_table": kt,
        "shapedirs": rng.normal(size=(V, 3, 10)) * 0.01,
        "posedirs": rng.normal(size=(V, 3, 207)) * 0.001,
        "J": reg @ np.zeros((V, 3)),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def check_body(body: BodyModel, arrays: dict) -> None:
    reg = arrays["J_regressor"]
    reg = reg.toarray() if scipy.sparse.issparse(reg) else reg
    v = np.asarray(arrays["v_template"])
    assert body.num_vertices == V
    np.testing.assert_allclose(body.vertices, v, atol=1e-6)
    np.testing.assert_allclose(body.joints, reg @ v, atol=1e-6)
    np.testing.assert_allclose(body.shape_space.regressor, reg, atol=1e-7)
    assert list(body.parents) == list(SMPL_PARENTS)
    assert body.shape_space.dirs.shape == (V, 3, 10)
    assert body.shape_space.names[:2] == ("beta0", "beta1")
    assert body.shape_space.basis == "betas"
    assert body.posedirs.shape == (V, 3, 207)
    assert body.weight_row_error() < 1e-5
    assert body.faces.dtype == np.int64


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_plain_numpy_and_sparse_pickle(tmp_path, protocol):
    arrays = smpl_arrays()
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(pickle.dumps(arrays, protocol=protocol))
    body = load_smpl_pkl(path)
    check_body(body, arrays)
    assert body.name == "smpl_neutral"
    assert load_body(path).fingerprint() == body.fingerprint()  # dispatch by suffix
    shaped = body.shaped(np.ones(10))
    assert not np.allclose(shaped.vertices, body.vertices)


def test_old_scipy_module_name_and_csr(tmp_path):
    """v1.0 files name ``scipy.sparse.csc``; protocol 2 GLOBALs are text, so rename them."""
    arrays = smpl_arrays()
    raw = pickle.dumps(arrays, protocol=2)
    assert b"scipy.sparse._csc\ncsc_matrix" in raw
    path = tmp_path / "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    path.write_bytes(raw.replace(b"scipy.sparse._csc\n", b"scipy.sparse.csc\n"))
    body = load_smpl_pkl(path)
    check_body(body, arrays)
    assert body.name == "smpl_female"
    arrays["J_regressor"] = scipy.sparse.csr_matrix(arrays["J_regressor"].toarray())
    path2 = tmp_path / "csr.pkl"
    path2.write_bytes(pickle.dumps(arrays, protocol=2))
    check_body(load_smpl_pkl(path2), arrays)


def _fake_chumpy(monkeypatch) -> type:
    """A class that pickles as ``chumpy.ch.Ch`` with chumpy's state layout (``x`` + caches)."""
    ch_mod = types.ModuleType("chumpy.ch")
    top = types.ModuleType("chumpy")

    class Ch:
        def __init__(self, x):
            self.x = x if isinstance(x, Ch) else np.asarray(x)
            self._dirty_vars = set()
            self.label = None

        def __getstate__(self):
            return dict(self.__dict__)

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    ch_mod.Ch = Ch
    top.ch = ch_mod
    monkeypatch.setitem(sys.modules, "chumpy", top)
    monkeypatch.setitem(sys.modules, "chumpy.ch", ch_mod)
    return Ch


@pytest.mark.parametrize("protocol", [0, 2])
def test_chumpy_objects_without_chumpy(tmp_path, monkeypatch, protocol):
    arrays = smpl_arrays(1)
    path = tmp_path / "SMPL_MALE.pkl"
    with monkeypatch.context() as m:
        ch = _fake_chumpy(m)
        wrapped = dict(arrays)
        for key in ("v_template", "shapedirs", "weights", "J"):
            wrapped[key] = ch(arrays[key])
        wrapped["posedirs"] = ch(ch(arrays["posedirs"]))  # nested Ch(x=Ch)
        raw = pickle.dumps(wrapped, protocol=protocol)
    assert "chumpy" not in sys.modules
    assert b"chumpy.ch" in raw
    path.write_bytes(raw)
    body = load_smpl_pkl(path)
    check_body(body, arrays)
    assert "chumpy" not in sys.modules  # nothing was imported on the pickle's say
    assert body.name == "smpl_male"


def _py2_str(b: bytes) -> bytes:
    return (b"U" + bytes([len(b)]) + b) if len(b) < 256 else (b"T" + struct.pack("<i", len(b)) + b)


def _py2_int(n: int) -> bytes:
    return b"J" + struct.pack("<i", n)


def _py2_array(a: np.ndarray) -> bytes:
    """The opcodes Python 2 + numpy 1.x write for an ndarray (protocol 2, str payloads)."""
    a = np.ascontiguousarray(a)
    order = "|" if a.dtype.itemsize == 1 else "<"
    out = b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n"
    out += b"K\x00\x85" + _py2_str(b"b") + b"\x87R"
    out += b"(K\x01(" + b"".join(_py2_int(s) for s in a.shape) + b"t"
    out += b"cnumpy\ndtype\n" + _py2_str(a.dtype.str[1:].encode()) + b"K\x00K\x01\x87R"
    out += b"(K\x03" + _py2_str(order.encode()) + b"NNN" + _py2_int(-1) + _py2_int(-1)
    out += b"K\x00tb\x89" + _py2_str(a.tobytes()) + b"tb"
    return out


def py2_pickle(d: dict) -> bytes:
    out = b"\x80\x02}("
    for k, v in d.items():
        out += _py2_str(k.encode())
        out += _py2_array(v) if isinstance(v, np.ndarray) else _py2_str(v.encode())
    return out + b"u."


def test_python2_pickle_latin1(tmp_path):
    arrays = smpl_arrays(2)
    arrays["J_regressor"] = arrays["J_regressor"].toarray()
    arrays = {k: v for k, v in arrays.items() if k != "J"}
    raw = py2_pickle(arrays)
    with pytest.raises(UnicodeDecodeError):  # what a plain Python 3 load does with it
        pickle.loads(raw)
    path = tmp_path / "basicmodel_m_lbs_10_207_0_v1.0.0.pkl"
    path.write_bytes(raw)
    check_body(load_smpl_pkl(path), arrays)


class _Evil:
    def __init__(self, func, arg):
        self.func, self.arg = func, arg

    def __reduce__(self):
        return (self.func, (self.arg,))


@pytest.mark.parametrize("kind", ["os.system", "builtins.eval", "subprocess.Popen",
                                  "nested", "protocol0"])
def test_malicious_pickle_refused_and_nothing_runs(tmp_path, kind):
    marker = tmp_path / f"PWNED_{kind}"
    cmd = f"touch {marker}"
    evil = {
        "os.system": _Evil(os.system, cmd),
        "builtins.eval": _Evil(eval, f"open({str(marker)!r}, 'w').close()"),
        "subprocess.Popen": _Evil(subprocess.Popen, ["touch", str(marker)]),
        "nested": _Evil(os.system, cmd),
        "protocol0": _Evil(os.system, cmd),
    }[kind]
    payload = dict(smpl_arrays())
    if kind == "nested":
        payload["pose_training_info"] = {"deep": [1, (2, evil)]}
    else:
        payload["f"] = evil
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(pickle.dumps(payload, protocol=0 if kind == "protocol0" else 2))
    with pytest.raises(FiteError) as info:
        load_smpl_pkl(path)
    msg = str(info.value)
    refused = {"os.system": "system", "nested": "system", "protocol0": "system",
               "builtins.eval": "eval", "subprocess.Popen": "Popen"}[kind]
    assert str(path) in msg and "refused global" in msg and refused in msg
    assert "expected only numpy" in msg
    assert not marker.exists()


def test_reconstructor_limited_to_stand_ins(tmp_path):
    """Protocol 0 instances come through copyreg._reconstructor; a non-allowed class is refused
    at lookup, and _reconstructor with a builtin base other than object is refused too."""
    raw = (b"(dp0\nVf\np1\nccopy_reg\n_reconstructor\np2\n(c__builtin__\nset\n"
           b"c__builtin__\nset\n(ltRp3\ns.")
    path = tmp_path / "recon.pkl"
    path.write_bytes(raw)
    with pytest.raises(FiteError, match="not a readable SMPL pickle"):
        load_smpl_pkl(path)


@pytest.mark.parametrize("case", ["truncated", "text", "list", "missing", "shape", "nan",
                                  "bad_tree", "chumpy_expr", "sparse_bad"])
def test_bad_pickles(tmp_path, case, monkeypatch):
    arrays = smpl_arrays()
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    parts = {"truncated": ("not a readable SMPL pickle", None, "truncated"),
             "text": ("not a readable SMPL pickle", None, "UnpicklingError"),
             "list": ("not an SMPL model pickle", None, "found list"),
             "missing": ("missing key", "weights", "keys ["),
             "shape": ("wrong shape", "weights", "[40, 23]"),
             "nan": ("non-finite", "v_template", "3 NaN/inf"),
             "bad_tree": ("neither SMPL's", "kintree_table", "52 joints"),
             "chumpy_expr": ("chumpy object is not a plain array", "shapedirs", "'a', 'b'"),
             "sparse_bad": ("sparse index out of range", "J_regressor", "rows 0..99")}
    if case == "truncated":
        raw = pickle.dumps(arrays, protocol=2)
        raw = raw[: len(raw) // 2]
    elif case == "text":
        raw = b"v_template: [1, 2, 3]\nthis is not a pickle\n"
    elif case == "list":
        raw = pickle.dumps([1, 2, 3], protocol=2)
    else:
        if case == "missing":
            del arrays["weights"]
        elif case == "shape":
            arrays["weights"] = arrays["weights"][:, :23]
        elif case == "nan":
            arrays["v_template"][[1, 2, 5], 0] = np.nan
        elif case == "bad_tree":
            arrays["kintree_table"] = np.zeros((2, 52), np.int64)
        elif case == "sparse_bad":
            m = arrays["J_regressor"]
            arrays["J_regressor"] = m.copy()
            arrays["J_regressor"].indices[0] = 99
        if case == "chumpy_expr":
            with monkeypatch.context() as m:
                ch = _fake_chumpy(m)
                expr = ch(0)
                del expr.x
                expr.a, expr.b = 1, 2
                arrays["shapedirs"] = expr
                raw = pickle.dumps(arrays, protocol=2)
        else:
            raw = pickle.dumps(arrays, protocol=2)
    path.write_bytes(raw)
    message, field, found = parts[case]
    with pytest.raises(FiteError) as info:
        load_body(path)
    msg = str(info.value)
    assert str(path) in msg and message in msg and found in msg, msg
    if field is not None:
        assert f"field '{field}'" in msg
    assert "expected" in msg


def test_read_arrays_only_model_keys(tmp_path):
    path = tmp_path / "m.pkl"
    path.write_bytes(pickle.dumps(smpl_arrays(), protocol=2))
    data = read_smpl_pkl_arrays(path)
    assert set(data) == {"v_template", "f", "weights", "J_regressor", "kintree_table",
                         "shapedirs", "posedirs"}
    assert all(isinstance(v, np.ndarray) for v in data.values())
    assert data["J_regressor"].shape == (24, V)


@pytest.mark.parametrize("case", ["missing", "shape", "nan", "inf", "text", "truncated",
                                  "pickled", "faces_range"])
def test_bad_body_npz(tmp_path, case):
    path = tmp_path / "body.npz"
    expect = {"missing": ("missing key", "weights", "keys ["),
              "shape": ("wrong shape", "joints", "[23, 3]"),
              "nan": ("non-finite", "v_template", "NaN/inf"),
              "inf": ("non-finite", "weights", "1 NaN/inf"),
              "text": ("not an .npz archive", None, "bytes b'hello wo'"),
              "truncated": ("not a readable .npz archive", None, "zip"),
              "pickled": ("object arrays", None, "allow_pickle"),
              "faces_range": ("face index out of range", "faces", "..40")}[case]
    if case == "missing":
        write_body_npz(path, toy_body(V), weights=None)
    elif case == "shape":
        write_body_npz(path, toy_body(V), joints=np.zeros((23, 3), np.float32))
    elif case == "nan":
        v = np.zeros((V, 3), np.float32)
        v[3, 1] = np.nan
        write_body_npz(path, toy_body(V), v_template=v)
    elif case == "inf":
        w = np.full((V, 24), 1 / 24, np.float32)
        w[0, 0] = np.inf
        write_body_npz(path, toy_body(V), weights=w)
    elif case == "text":
        path.write_text("hello world, I am not an npz\n")
    elif case == "truncated":
        write_body_npz(path, toy_body(V))
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
    elif case == "pickled":
        write_body_npz(path, toy_body(V), name=np.array([{"a": 1}], dtype=object))
    elif case == "faces_range":
        f = np.stack([np.arange(V - 2), np.arange(1, V - 1), np.arange(2, V)], 1)
        f[0, 0] = 40
        write_body_npz(path, toy_body(V), f=f)
    message, field, found = expect
    with pytest.raises(FiteError) as info:
        load_body_npz(path)
    msg = str(info.value)
    assert message in msg and found in msg, msg
    if case != "faces_range":  # BodyModel checks name the body, not the file
        assert str(path) in msg
    if field is not None:
        assert f"field '{field}'" in msg
