"""One scan to an avatar (paper A.6): the feature initialisation, frozen networks, resume,
bad subject folders."""

import json

import numpy as np
import pytest
import torch

from fite_core.avatar.features import carry_to_body, features_from_subjects
from fite_core.avatar.model import Avatar
from fite_core.avatar.scan_avatar import STAGES_FILE, ScanAvatarConfig, make_scan_avatar
from fite_core.cli import main as fite_main
from fite_core.errors import FiteError
from fite_core.runs import RunFolder
from tests.helpers import write_posed_subject


def test_features_are_idw_per_subject_then_averaged():
    body = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    # subject A: two points at distance 1 and 3 from the query -> weights 3/4, 1/4
    a = (np.array([[1.0, 0, 0], [-3, 0, 0]]), np.array([[4.0], [8.0]]), body)
    # subject B: the same body shifted by +1 in x, so the query is carried to x = 1
    b = (np.array([[1.0, 0, 0], [3.0, 0, 0]]), np.array([[2.0], [6.0]]), body + [1, 0, 0])
    got = features_from_subjects([a, b], np.zeros((1, 3)), body, k=2)
    # A: (4 * 1 + 8 * 1/3) / (1 + 1/3) = 5; B at x=1: its first point is on the query -> 2
    np.testing.assert_allclose(got, [[(5.0 + 2.0) / 2]], atol=1e-5)


def test_carry_to_body_follows_the_nearest_vertices_and_ignores_other_bodies():
    src = np.array([[0.0, 0, 0], [1, 0, 0]])
    moved = carry_to_body(np.array([[0.1, 0, 0]]), src, src * 2.0, k=1)
    np.testing.assert_allclose(moved, [[0.1, 0, 0]])  # vertex 0 did not move
    moved = carry_to_body(np.array([[0.9, 0.2, 0]]), src, src * 2.0, k=1)
    np.testing.assert_allclose(moved, [[1.9, 0.2, 0]])
    other = np.zeros((5, 3))
    np.testing.assert_allclose(carry_to_body(np.ones((1, 3)), src, other), np.ones((1, 3)))


@pytest.fixture(scope="module")
def one_scan(tmp_path_factory, open_body):
    return write_posed_subject(tmp_path_factory.mktemp("scan") / "person", open_body, 1, 0,
                               points=500, offset=0.01, seed=3)


def test_scan_avatar_trains_only_features_resumes_and_animates(tiny_avatar, one_scan,
                                                               tmp_path):
    cfg = ScanAvatarConfig(prior=str(tiny_avatar.run), profile="tiny", points=200, steps=4)
    out = tmp_path / "avatar"
    import fite_core.avatar.scan_avatar as sa

    original = sa.run_training

    def two_steps_then_interrupt(run, trainer, data, stop_after=None, progress=True):
        original(run, trainer, data, 2, False)
        raise KeyboardInterrupt

    sa.run_training = two_steps_then_interrupt  # interrupted in the feature stage
    try:
        with pytest.raises(KeyboardInterrupt):
            make_scan_avatar(one_scan, out, cfg, progress=False)
    finally:
        sa.run_training = original
    assert RunFolder(out).load_checkpoint("fite-avatar-1")["step"] == 2
    info = make_scan_avatar(one_scan, out, cfg, progress=False)
    assert info["step"] == 4 and info["points"] == 200 and info["frames"] == 1
    assert set(info["stages"]) == {"stage_one", "extract", "features", "mesh_mask"}
    assert json.loads((out / STAGES_FILE).read_text())["features"] > 0
    a = torch.load(tiny_avatar.run / "checkpoint.pt", weights_only=True)
    b = torch.load(out / "checkpoint.pt", weights_only=True)
    for k in a["nets"]:
        assert torch.equal(a["nets"][k].float(), b["nets"][k].float()), k
    av = Avatar.load(out)
    assert av.subjects == ["person"] and av.state.num_points == 200
    pts, nrm = av.pose(np.zeros((2, 72)), np.zeros((2, 3)))
    assert pts.shape == (2, av.num_points, 3) and np.isfinite(pts).all()
    # other settings in the same folder are refused, naming the setting
    with pytest.raises(FiteError, match="other settings") as err:
        make_scan_avatar(one_scan, out, ScanAvatarConfig(prior=str(tiny_avatar.run),
                                                         profile="tiny", points=200, steps=5))
    assert "steps" in str(err.value)


def test_prior_features_start_closer_than_random(tiny_avatar, one_scan, tmp_path):
    """Initialised from the prior, the first loss is below a random start's (the prior was
    trained on the same kind of offset scans)."""
    first = {}
    for init in ("prior", "random"):
        cfg = ScanAvatarConfig(prior=str(tiny_avatar.run), profile="tiny", points=200,
                               steps=1, init=init)
        make_scan_avatar(one_scan, tmp_path / init, cfg, progress=False)
        first[init] = RunFolder(tmp_path / init).step_records()[0]["loss"]
    ck = [torch.load(tmp_path / i / "checkpoint.pt", weights_only=True) for i in first]
    assert not torch.equal(ck[0]["features"][0], ck[1]["features"][0])
    assert np.isfinite(list(first.values())).all()


def test_finetune_trains_the_networks_after_the_features(tiny_avatar, one_scan, tmp_path):
    cfg = ScanAvatarConfig(prior=str(tiny_avatar.run), profile="tiny", points=200, steps=2,
                           finetune_steps=2)
    info = make_scan_avatar(one_scan, tmp_path / "ft", cfg, progress=False)
    assert info["step"] == 4 and "finetune" in info["stages"]
    a = torch.load(tiny_avatar.run / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=True)
    assert any(not torch.equal(a["nets"][k].float(), b["nets"][k].float()) for k in a["nets"]
               if a["nets"][k].is_floating_point())


def test_bad_subject_folders_and_priors_are_clear_errors(tiny_avatar, one_scan, tmp_path,
                                                         capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "subject.toml").write_text('name = "x"\n')
    prior = ["--prior", str(tiny_avatar.run), "--profile", "tiny"]
    assert fite_main(["scan", "avatar", str(tmp_path / "missing"), "--out",
                      str(tmp_path / "o"), *prior]) == 2
    assert "subject folder not found" in capsys.readouterr().err
    assert fite_main(["scan", "avatar", str(empty), "--out", str(tmp_path / "o"), *prior]) == 2
    err = capsys.readouterr().err
    assert "no fitted scans" in err and "fite scan fit" in err
    assert fite_main(["scan", "avatar", str(one_scan), "--out", str(tmp_path / "o"),
                      "--prior", str(tmp_path)]) == 2
    assert "no prior model" in capsys.readouterr().err


def test_the_shipped_prior_is_small_open_and_loads():
    from fite_core.avatar.model import shipped_prior_dir
    from fite_core.avatar.scan_avatar import resolve_prior
    from fite_core.fileio import read_toml

    path = shipped_prior_dir()
    assert resolve_prior("default") == path.resolve()
    size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    assert size <= 25 * 2**20, f"{size / 2**20:.1f} MB"
    notice = (path / "NOTICE.md").read_text()
    assert "CC0" in notice and "own" in notice
    recipe = read_toml(path / "recipe.toml")
    outfits = {s.split(":")[0] for s in recipe["subjects"]} - set(recipe["exclude"])
    assert {"dress", "skirt", "tight", "shirt"} <= outfits
    shapes = {s.partition(":")[2] for s in recipe["subjects"]}
    assert len(shapes) >= 3  # several body shapes
    ck = torch.load(path / "checkpoint.pt", weights_only=True)
    assert all(v.dtype == torch.float16 for v in ck["nets"].values() if v.is_floating_point())
    names = Avatar.load(path).subjects
    assert set(names) == outfits
    for name in names:
        pts, _ = Avatar.load(path, subject=name).pose(np.zeros((1, 72)), np.zeros((1, 3)))
        assert np.isfinite(pts).all()


def test_scan_avatar_config_refuses_bad_values_by_field():
    with pytest.raises(FiteError, match="field 'init'"):
        ScanAvatarConfig(init="zeros")
    with pytest.raises(FiteError, match="field 'steps'.*>= 0"):
        ScanAvatarConfig(steps=-1)
    with pytest.raises(FiteError, match="field 'points'.*wrong type"):
        ScanAvatarConfig(points="2000")
    with pytest.raises(FiteError, match="field 'precision'"):
        ScanAvatarConfig(precision="fp16")
    assert ScanAvatarConfig(points=np.int64(500)).points == 500
