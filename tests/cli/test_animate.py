"""``fite animate``: an avatar through a motion, as PLY, NPZ and PC2."""

import numpy as np

from fite_core.geometry.mesh import face_normals
from fite_core.geometry.ply import read_ply
from fite_core.geometry.pointcache import read_pc2
from tests.helpers import cli_json


def test_animate_writes_every_format(tiny_avatar, tmp_path, capsys):
    out = tmp_path / "anim"
    rep = cli_json(capsys, ["animate", "--avatar", str(tiny_avatar.run), "--motion", "walk:3",
                            "--out", str(out), "--format", "ply,npz,pc2", "--mesh", "--quiet",
                            "--json"])
    assert rep["frames"] == 3
    data = np.load(out / "animation.npz")
    assert np.array_equal(read_pc2(out / "points.pc2"), data["points"])
    assert np.array_equal(read_pc2(out / "mesh.pc2"), data["mesh_vertices"])
    assert len(list(out.glob("points_*.ply"))) == 3
    # the mesh PLYs carry vertex normals (smooth shading in other tools), facing outward
    for ply in (out / "mesh_00002.ply", out / "rest_mesh.ply"):
        mesh = read_ply(ply)
        assert mesh.normals is not None and len(mesh.normals) == len(mesh.vertices)
        np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-4)
        fn = face_normals(mesh.vertices, mesh.faces)
        assert ((mesh.normals[mesh.faces].mean(1) * fn).sum(1) > 0).mean() > 0.95
    np.testing.assert_allclose(read_ply(out / "mesh_00002.ply").vertices,
                               data["mesh_vertices"][2], atol=1e-6)
