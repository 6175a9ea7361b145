"""``fite avatar eval``, ``fite avatar mesh-mask`` and ``fite avatar train``'s refusals."""

import dataclasses
import shutil

import numpy as np

from fite_core.avatar.mesh_mask import load_mesh_mask
from fite_core.avatar.model import Avatar
from fite_core.data.subject import read_frame, write_frame
from fite_core.eval.avatar import frames_for_avatar, subject_pelvis
from fite_core.template.package import ClothedTemplate
from tests.helpers import cli_error, cli_json


def test_avatar_eval_scores_points_and_mesh(tiny_avatar, capsys):
    rep = cli_json(capsys, ["avatar", "eval", str(tiny_avatar.run), "--subject",
                            str(tiny_avatar.subject), "--json"])
    assert rep["frames"] == 2 and rep["fite"]["d_cham"] > 0 and 0 <= rep["fite"]["s_cos"] <= 1
    assert rep["mesh"]["d_cham"] > 0 and 0 <= rep["mesh"]["s_cos"] <= 1
    assert 0 <= rep["mesh_flipped"] <= 1


def test_avatar_eval_drives_the_avatar_retargeted_to_its_own_body(tiny_avatar, tmp_path,
                                                                   capsys):
    """A subject whose body's rest pelvis sits 0.2 m from the avatar's, its frames' transl
    made for that body (0.2 m less): evaluated, the avatar is retargeted as ``fite animate``
    drives it, so it scores as on its own subject; driven by the raw transl it would be 0.2 m
    off in every frame."""
    delta = np.array([0.0, 0.2, 0.05])
    other = tmp_path / "other"
    shutil.copytree(tiny_avatar.subject, other)
    body = tiny_avatar.body
    dataclasses.replace(body, vertices=body.vertices + delta.astype(np.float32),
                        joints=body.joints + delta.astype(np.float32)).save_npz(
        other / "body.npz")
    for path in (other / "test").glob("*.npz"):
        frame = read_frame(path)
        write_frame(path, dataclasses.replace(frame, transl=frame.transl - delta))
    np.testing.assert_allclose(subject_pelvis(other), body.joints[0] + delta, atol=1e-6)
    av = Avatar.load(tiny_avatar.run)
    pose, transl = np.zeros((1, 72)), np.array([[0.1, 0.0, -0.1]])
    got_pose, got_transl = frames_for_avatar(av, pose, transl, subject_pelvis(other))
    np.testing.assert_allclose(got_transl, transl + delta, atol=1e-6)
    np.testing.assert_allclose(got_pose, pose, atol=1e-6)
    reps = [cli_json(capsys, ["avatar", "eval", str(tiny_avatar.run), "--subject",
                              str(subj), "--json"]) for subj in (tiny_avatar.subject, other)]
    for key in ("fite", "lbs_template", "mesh"):
        np.testing.assert_allclose(reps[1][key]["d_cham"], reps[0][key]["d_cham"], rtol=1e-4)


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
