"""``fite animate``: an avatar through a motion, as PLY, NPZ and PC2."""

import numpy as np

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
