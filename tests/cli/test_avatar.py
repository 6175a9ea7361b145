"""``fite avatar eval``, ``fite avatar mesh-mask`` and ``fite avatar train``'s refusals."""

import shutil

import numpy as np

from fite_core.avatar.mesh_mask import load_mesh_mask
from fite_core.template.package import ClothedTemplate
from tests.helpers import cli_error, cli_json


def test_avatar_eval_scores_points_and_mesh(tiny_avatar, capsys):
    rep = cli_json(capsys, ["avatar", "eval", str(tiny_avatar.run), "--subject",
                            str(tiny_avatar.subject), "--json"])
    assert rep["frames"] == 2 and rep["fite"]["d_cham"] > 0 and 0 <= rep["fite"]["s_cos"] <= 1
    assert rep["mesh"]["d_cham"] > 0 and 0 <= rep["mesh"]["s_cos"] <= 1
    assert 0 <= rep["mesh_flipped"] <= 1


def test_avatar_train_refuses_zero_steps(tiny_avatar, tmp_path, capsys):
    cli_error(capsys, ["avatar", "train", "--subjects", str(tiny_avatar.subject), "--template",
                       str(tiny_avatar.template), "--out", str(tmp_path / "r"), "--profile",
                       "tiny", "--steps", "0"])
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_mesh_mask_refit(tiny_avatar, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_avatar.run, run)
    faces = len(ClothedTemplate.load(tiny_avatar.template).mesh_faces)
    # loose bounds keep every face, so does a bound nothing meets (a fit that would drop
    # most of the surface keeps it all)
    for bound in ("1.0", "1e-6"):
        rep = cli_json(capsys, ["avatar", "mesh-mask", str(run), "--subjects",
                                str(tiny_avatar.subject), "--max-distance", bound, "--json"])
        assert rep["subjects"][0]["kept"] == faces
        assert load_mesh_mask(run, 0, faces).all()
    cli_error(capsys, ["avatar", "mesh-mask", str(run), "--subjects",
                       f"{tiny_avatar.subject},{tiny_avatar.subject}"])
    assert np.array_equal(load_mesh_mask(run, 0, faces), np.ones(faces, bool))
