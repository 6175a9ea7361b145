"""PLY writer/reader: round trips, other writers' files, bad files."""

import numpy as np
import pytest
import trimesh

from fite_core.errors import FiteError
from fite_core.geometry.ply import read_ply, write_ply


def mesh(n: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3)).astype(np.float32)
    f = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    return v, f, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def test_round_trip_and_trimesh_agrees(tmp_path):
    v, f, n = mesh()
    write_ply(tmp_path / "a.ply", v, faces=f, normals=n)
    back = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(back.vertices, v)
    np.testing.assert_array_equal(back.faces, f)
    np.testing.assert_array_equal(back.normals, n)
    assert (tmp_path / "a.ply").read_bytes().startswith(b"ply\nformat binary_little_endian")
    tm = trimesh.load(tmp_path / "a.ply", process=False)
    np.testing.assert_allclose(tm.vertices, v)
    np.testing.assert_array_equal(tm.faces, f)
    # vertices that no face uses are kept
    write_ply(tmp_path / "part.ply", v, faces=f[:2], normals=n)
    part = read_ply(tmp_path / "part.ply")
    np.testing.assert_array_equal(part.vertices, v)
    np.testing.assert_array_equal(part.faces, f[:2])
    np.testing.assert_array_equal(part.normals, n)
    write_ply(tmp_path / "pts.ply", v)
    pts = read_ply(tmp_path / "pts.ply")
    assert pts.faces is None and pts.normals is None
    np.testing.assert_array_equal(pts.vertices, v)


def test_reads_ascii_big_endian_and_quads(tmp_path):
    v, f, _ = mesh(12)
    tm = trimesh.Trimesh(v, f, process=False)
    (tmp_path / "asc.ply").write_bytes(trimesh.exchange.ply.export_ply(tm, encoding="ascii"))
    back = read_ply(tmp_path / "asc.ply")
    np.testing.assert_allclose(back.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(back.faces, f)
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\n"
              "property double y\nproperty double z\nproperty uchar red\n"
              "element face 1\nproperty list uchar uint vertex_indices\nend_header\n")
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], ">f8")
    rows = b"".join(r.tobytes() + b"\x07" for r in quad)
    face = b"\x04" + np.array([0, 1, 2, 3], ">u4").tobytes()
    (tmp_path / "be.ply").write_bytes(header.encode() + rows + face)
    be = read_ply(tmp_path / "be.ply")
    np.testing.assert_array_equal(be.vertices, quad.astype(np.float32))
    np.testing.assert_array_equal(be.faces, [[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize("case", ["text", "truncated", "bad_index", "no_xyz"])
def test_bad_ply(tmp_path, case):
    path = tmp_path / "bad.ply"
    v, f, _ = mesh()
    if case == "text":
        path.write_text("solid cube\n")
        message = "not a PLY file"
    elif case == "truncated":
        write_ply(path, v, faces=f)
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) - 40])
        message = "PLY data ends early"
    elif case == "bad_index":
        write_ply(path, v, faces=f)
        raw = bytearray(path.read_bytes())
        raw[-4:] = np.array([99], "<i4").tobytes()
        path.write_bytes(bytes(raw))
        message = "face index out of range"
    else:
        path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float q\n"
                         b"end_header\n1\n")
        message = "no vertex positions"
    with pytest.raises(FiteError) as info:
        read_ply(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_write_checks_shapes(tmp_path):
    v, f, n = mesh()
    with pytest.raises(FiteError, match=r"field 'normals'.*expected \[30,3\]"):
        write_ply(tmp_path / "x.ply", v, normals=n[:5])
    with pytest.raises(FiteError, match="face index out of range"):
        write_ply(tmp_path / "x.ply", v, faces=f + 5)
    assert not (tmp_path / "x.ply").exists()
