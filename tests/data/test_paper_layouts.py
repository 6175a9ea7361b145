"""``fite data import --from fite``: the reference code's layout, written here from the
project's own synthetic subjects, back into subject folders."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from fite_core.cli.data import check_subject
from fite_core.data.paper_layouts import (
    FiteImportConfig,
    PopImportConfig,
    import_fite_layout,
    import_pop_packed,
    pick_body_file,
    read_gender_list,
    write_pop_packed,
)
from fite_core.data.subject import load_frame_arrays, open_subject
from fite_core.errors import FiteError
from fite_core.geometry.ply import write_ply
from tests.helpers import (
    cli_error,
    cli_json,
    lbs_reference,
    posed_frames,
    smplx_arrays,
    write_posed_subject,
    write_subject,
)

NAME = "rp_synth_posed_001"
SHAPE = {"height": 0.7, "weight": 0.35, "muscle": 0.6}
KEYS = ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n")


def write_fite_layout(root: Path, body, frames_from: Path, name: str = NAME,
                      gender: str = "female") -> Path:
    """ROOT/data_scans/NAME/{train,test}/*.npz (the subject's frames, renamed as the layout
    names them), ROOT/data_templates/NAME/NAME_minimal_tpose.ply (the shaped body at rest)
    and gender_list.yaml."""
    for split in ("train", "test"):
        dst = root / "data_scans" / name / split
        dst.mkdir(parents=True)
        for p in sorted((frames_from / split).glob("*.npz")):
            shutil.copy2(p, dst / f"{name}.{split}_motion.{p.stem}.npz")
    tpl = root / "data_templates" / name
    tpl.mkdir(parents=True)
    write_ply(tpl / f"{name}_minimal_tpose.ply", body.vertices.astype(np.float32), body.faces)
    (root / "data_templates" / "gender_list.yaml").write_text(
        f"# subjects\nrp_other_posed_002: male\n{name}: {gender}\n")
    return root


@pytest.fixture(scope="module")
def layout(tmp_path_factory, open_body):
    root = tmp_path_factory.mktemp("fite_layout")
    body = open_body.shaped(SHAPE)
    subject = write_posed_subject(root / "synthetic", body, 6, 2, points=400, offset=0.01)
    write_fite_layout(root / "ROOT", body, subject)
    return root / "ROOT", subject, body


def test_fite_layout_round_trip(layout, tmp_path, capsys):
    root, original, body = layout
    out = tmp_path / "imported"
    rep = cli_json(capsys, ["data", "import", str(root), "--from", "fite", "--subject", NAME,
                            "--body", "open", "--out", str(out), "--quiet", "--json"])
    assert rep["frames"] == {"train": 6, "test": 2} and rep["points"] == 400
    assert rep["gender"] == "female" and rep["body_residual_mm"] < 0.5
    assert rep["seconds_per_frame"] > 0
    for split in ("train", "test"):
        src = sorted((original / split).glob("*.npz"))
        dst = sorted((out / split).glob("*.npz"))
        assert len(src) == len(dst) and all(p.is_symlink() for p in dst)
        for a, b in zip(src, dst, strict=True):
            x, y = load_frame_arrays(a), load_frame_arrays(b)
            for key in KEYS:
                np.testing.assert_array_equal(x[key], y[key])
    # the subject's body is the shaped body: its shape is recovered from the T-pose
    got = open_subject(out).load_body()
    assert np.abs(got.vertices - body.vertices).max() < 1e-3
    for key, value in SHAPE.items():
        assert abs(got.shape_dict()[key] - value) < 0.02
    report = check_subject(out, points=200, max_frames=2, quiet=True)
    assert report["ok"], report
    assert (out / "import.toml").exists()


def test_paper_split_and_copies(layout, tmp_path):
    from fite_core.data.splits import frame_kinds

    root, _, _ = layout
    out = tmp_path / "paper"
    rep = import_fite_layout(FiteImportConfig(str(root), NAME, split="paper", copy=True), out,
                             progress=False)
    assert rep["frames"] == {"train": 3, "test": 5}
    train = sorted(p.name for p in (root / "data_scans" / NAME / "train").glob("*.npz"))
    assert sorted(p.name for p in (out / "train").glob("*.npz")) == train[::2]
    assert not any(p.is_symlink() for p in (out / "train").iterdir())
    kinds, _ = frame_kinds(open_subject(out), "test")
    assert sorted(k for k, v in kinds.items() if v == "interpolation") == \
        [Path(n).stem for n in train[1::2]]
    assert sum(v == "extrapolation" for v in kinds.values()) == 2


def _broken_copy(layout, tmp_path) -> Path:
    root = tmp_path / "ROOT"
    shutil.copytree(layout[0], root)
    return root


def _refused(root: Path, tmp_path: Path, body: str = "open") -> str:
    out = tmp_path / "out"
    with pytest.raises(FiteError) as exc:
        import_fite_layout(FiteImportConfig(str(root), NAME, body=body), out, progress=False)
    assert not out.exists()  # nothing half-written
    return str(exc.value)


def test_bad_layouts_are_refused_naming_file_and_field(layout, tmp_path):
    root = _broken_copy(layout, tmp_path)
    (root / "data_templates" / "gender_list.yaml").unlink()
    msg = _refused(root, tmp_path)
    assert "gender_list.yaml" in msg and "missing" in msg

    root = _broken_copy(layout, tmp_path / "b")
    frame = sorted((root / "data_scans" / NAME / "train").glob("*.npz"))[2]
    arrays = dict(np.load(frame))
    np.savez(frame, **{k: v for k, v in arrays.items() if k != "scan_v"})
    msg = _refused(root, tmp_path / "b")
    assert frame.name in msg and "scan_v" in msg

    root = _broken_copy(layout, tmp_path / "c")
    frame = sorted((root / "data_scans" / NAME / "test").glob("*.npz"))[0]
    arrays = dict(np.load(frame))
    np.savez(frame, **{**arrays, "scan_pc": arrays["scan_pc"][:300],
                       "scan_n": arrays["scan_n"][:300]})
    msg = _refused(root, tmp_path / "c")
    assert frame.name in msg and "scan_pc" in msg and "400" in msg

    root = _broken_copy(layout, tmp_path / "d")
    ply = root / "data_templates" / NAME / f"{NAME}_minimal_tpose.ply"
    body = layout[2]
    write_ply(ply, (body.vertices * 1.08).astype(np.float32), body.faces)
    msg = _refused(root, tmp_path / "d")
    assert ply.name in msg and "does not match" in msg and "mm" in msg

    root = _broken_copy(layout, tmp_path / "e")
    write_ply(ply.parent.parent.parent / "x.ply", body.vertices[:100], None)
    shutil.copy2(ply.parent.parent.parent / "x.ply",
                 root / "data_templates" / NAME / f"{NAME}_minimal_tpose.ply")
    msg = _refused(root, tmp_path / "e")
    assert "vertex count" in msg and "100" in msg


def test_paper_split_refuses_two_frames_of_one_name(layout, tmp_path):
    root = _broken_copy(layout, tmp_path)
    scans = root / "data_scans" / NAME
    odd = sorted((scans / "train").glob("*.npz"))[1]
    shutil.copy2(odd, scans / "test" / odd.name)
    out = tmp_path / "out"
    with pytest.raises(FiteError, match="two frames of the same name") as exc:
        import_fite_layout(FiteImportConfig(str(root), NAME, split="paper"), out,
                           progress=False)
    assert odd.name in str(exc.value) and not out.exists()


def test_gender_list_and_body_file_by_gender(tmp_path):
    (tmp_path / "g.yaml").write_text("a: female\n'b': male  # note\n\n")
    assert read_gender_list(tmp_path / "g.yaml") == {"a": "female", "b": "male"}
    (tmp_path / "bad.yaml").write_text("a: female\nb - male\n")
    with pytest.raises(FiteError, match="line 2"):
        read_gender_list(tmp_path / "bad.yaml")
    models = tmp_path / "smpl"
    models.mkdir()
    for n in ("SMPL_FEMALE.pkl", "SMPL_MALE.pkl", "SMPL_NEUTRAL.pkl", "readme.txt"):
        (models / n).write_bytes(b"")
    assert pick_body_file(models, "female").name == "SMPL_FEMALE.pkl"
    assert pick_body_file(models, "male").name == "SMPL_MALE.pkl"
    (models / "SMPL_MALE.pkl").unlink()
    with pytest.raises(FiteError, match="no single male body file"):
        pick_body_file(models, "male")


# ------------------------------------------------------------------ POP packed frames


@pytest.fixture(scope="module")
def packed(tmp_path_factory, open_body):
    """The synthetic subject (4 train + 2 test frames of 4000 points on the body) as packed frames,
    with its poses as a parameter folder."""
    root = tmp_path_factory.mktemp("pop_layout")
    body = open_body.shaped(SHAPE)
    subject = write_posed_subject(root / "synthetic", body, 4, 2, points=4000,
                                  pose_scale=0.3, shape=SHAPE)
    assert open_subject(subject).load_body().shape_dict()["height"] == SHAPE["height"]
    write_pop_packed(subject, root / "packed" / "outfit_a", params=root / "params")
    return root, subject, body


def _surface_gap_mm(original, imported) -> float:
    """Mean distance (mm) from samples of the imported surface to the original scan."""
    import igl

    from fite_core.geometry.mesh import sample_mesh_surface

    pts, _, _ = sample_mesh_surface(imported.scan_v, imported.scan_f, 20000, seed=0)
    d2, _, _ = igl.point_mesh_squared_distance(pts.astype(np.float64),
                                               original.scan_v.astype(np.float64),
                                               original.scan_f)
    return float(np.sqrt(d2).mean()) * 1e3


def test_pop_packed_round_trip(packed, tmp_path, capsys):
    from fite_core.body.lbs import pose_body

    root, original, body = packed
    orig = open_subject(original)
    by_params = tmp_path / "by_params"
    rep = cli_json(capsys, ["data", "import", str(root / "packed" / "outfit_a"), "--from",
                            "pop", "--params", str(root / "params"), "--out", str(by_params),
                            "--quiet", "--json"])
    assert rep["frames"] == {"train": 4, "test": 2, "val": 0} and rep["points"] == 4000
    assert rep["poses"] == "params" and rep["body_residual_mm"] < 0.1
    assert rep["surface_mm"] < 2.0 and rep["reconstruction_seconds_per_frame"] > 0
    fitted = import_pop_packed(PopImportConfig(str(root / "packed" / "outfit_a")),
                               tmp_path / "fitted", progress=False)
    assert fitted["poses"] == "fitted to body_verts" and fitted["body_residual_mm"] < 0.1
    for out, pose_tol in ((by_params, 1e-6), (tmp_path / "fitted", None)):
        sub = open_subject(out)
        got_body = sub.load_body()
        for key, value in SHAPE.items():
            assert abs(got_body.shape_dict()[key] - value) < 0.01
        for split in ("train", "test"):
            for a, b in zip(orig.frame_paths(split), sub.frame_paths(split), strict=True):
                x, y = orig.load_frame(a), sub.load_frame(b)
                assert x.name == y.name
                np.testing.assert_array_equal(x.scan_pc, y.scan_pc)
                np.testing.assert_allclose(x.scan_n, y.scan_n, atol=1e-6)
                assert _surface_gap_mm(x, y) < 2.0
                np.testing.assert_allclose(y.transl, x.transl, atol=1e-4)
                if pose_tol is not None:
                    np.testing.assert_allclose(y.pose, x.pose, atol=pose_tol)
                else:  # fitted: the posed joints agree (within 2 cm asked; far closer)
                    j0 = pose_body(body, x.pose[None], x.transl[None]).joints.numpy()
                    j1 = pose_body(got_body, y.pose[None], y.transl[None]).joints.numpy()
                    assert np.linalg.norm(j0 - j1, axis=-1).max() < 0.005
        assert check_subject(out, points=200, max_frames=2, quiet=True)["ok"]
        assert (out / "import.toml").exists()


def _packed_copy(packed, tmp_path) -> Path:
    dst = tmp_path / "outfit_a"
    shutil.copytree(packed[0] / "packed" / "outfit_a", dst)
    return dst


def _pop_refused(root: Path, tmp_path: Path, **cfg) -> str:
    out = tmp_path / "out"
    with pytest.raises(FiteError) as exc:
        import_pop_packed(PopImportConfig(str(root), **cfg), out, progress=False)
    assert not out.exists()
    return str(exc.value)


def _rewrite(path: Path, drop: str = "", **arrays) -> None:
    data = dict(np.load(path))
    data.update(arrays)
    np.savez(path, **{k: v for k, v in data.items() if k != drop})


def test_bad_packed_frames_are_refused_naming_file_and_field(packed, tmp_path):
    root = _packed_copy(packed, tmp_path / "a")
    frame = sorted((root / "train").glob("*.npz"))[1]
    _rewrite(frame, drop="vtransf")
    msg = _pop_refused(root, tmp_path / "a")
    assert frame.name in msg and "vtransf" in msg and "missing" in msg

    root = _packed_copy(packed, tmp_path / "b")
    frame = sorted((root / "test").glob("*.npz"))[0]
    data = np.load(frame)
    _rewrite(frame, scan_pc=data["scan_pc"][:1000], scan_n=data["scan_n"][:1000])
    msg = _pop_refused(root, tmp_path / "b")
    assert frame.name in msg and "scan_pc" in msg and "4000" in msg

    root = _packed_copy(packed, tmp_path / "c")
    frame = sorted((root / "train").glob("*.npz"))[0]
    _rewrite(frame, body_verts=np.zeros((10475, 3), np.float32))
    msg = _pop_refused(root, tmp_path / "c")
    assert frame.name in msg and "body_verts" in msg and "SMPL-X" in msg

    root = _packed_copy(packed, tmp_path / "d")
    _rewrite(sorted((root / "train").glob("*.npz"))[2], drop="scan_name")
    assert "scan_name" in _pop_refused(root, tmp_path / "d")

    root = _packed_copy(packed, tmp_path / "e")
    params = tmp_path / "e" / "params"
    shutil.copytree(packed[0] / "params", params)
    missing = sorted(params.glob("train/*.npz"))[0]
    missing.unlink()
    msg = _pop_refused(root, tmp_path / "e", params=str(params))
    assert "--params" in msg and missing.name in msg
    other = sorted(params.glob("*/*.npz"))[0]
    other.unlink()
    np.savez(missing, global_orient=np.zeros(3), body_pose=np.zeros(60))
    np.savez(other, global_orient=np.zeros(3), body_pose=np.zeros(60))
    msg = _pop_refused(root, tmp_path / "e", params=str(params))
    assert "body_pose" in msg and "[63] (SMPL-X)" in msg and "[60]" in msg

    # body vertices of a very different person: the fit cannot match them
    root = _packed_copy(packed, tmp_path / "f")
    for path in sorted(root.rglob("*.npz")):
        v = np.load(path)["body_verts"]
        _rewrite(path, body_verts=(v * np.array([1.0, 1.3, 1.0])).astype(np.float32))
    msg = _pop_refused(root, tmp_path / "f", params=str(packed[0] / "params"))
    assert "body_verts" in msg and "mm" in msg


def test_pop_paper_split_and_val_frames_kept(packed, tmp_path, capsys):
    from fite_core.data.splits import frame_kinds
    from fite_core.fileio import read_toml

    root = _packed_copy(packed, tmp_path)
    (root / "val").mkdir()
    moved = sorted((root / "test").glob("*.npz"))[1]
    moved.rename(root / "val" / moved.name)
    params = tmp_path / "params"
    shutil.copytree(packed[0] / "params", params)
    (params / "val").mkdir()
    (params / "test" / moved.name).rename(params / "val" / moved.name)
    out = tmp_path / "paper"
    rep = import_pop_packed(PopImportConfig(str(root), params=str(params), split="paper",
                                            name="a"), out, progress=False)
    assert rep["frames"] == {"train": 2, "test": 3, "val": 1} and rep["name"] == "a"
    kinds, _ = frame_kinds(open_subject(out), "test")
    assert sorted(kinds.values()) == ["extrapolation", "interpolation", "interpolation"]
    assert read_toml(out / "splits.toml")["val"] == [moved.name]
    assert (out / "val" / moved.name).exists()
    msg = cli_error(capsys, ["data", "import", str(root), "--from", "pop", "--copy",
                             "--out", str(tmp_path / "x")])
    assert "--copy" in msg


def test_pop_packed_with_an_smplx_body(open_body, tmp_path, capsys):
    """ReSynth's case: SMPL-X body vertices (fingers curled, which SMPL's 24 joints cannot
    follow) and SMPL-X parameters (``body_pose [63]``), read with ``--body SMPLX_FILE``."""
    from fite_core.body.files import SMPLX_BETAS, load_body
    from fite_core.body.lbs import pose_body

    arrays = smplx_arrays(open_body)
    model = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(model, **arrays)
    betas = np.linspace(-1.0, 1.0, SMPLX_BETAS)
    body = load_body(model).shaped(betas)
    rng = np.random.default_rng(3)
    poses = np.zeros((4, 72), np.float32)
    poses[:, 3:66] = rng.normal(0, 0.3, (4, 63))  # SMPL-X's 21 body joints
    transl = rng.normal(0, 0.05, (4, 3)).astype(np.float32)
    frames = posed_frames(body, poses, transl, points=3000)
    subject = write_subject(tmp_path / "synthetic", {"train": frames[:3], "test": frames[3:]},
                            body=body)
    packed, params = tmp_path / "packed" / "outfit", tmp_path / "params"
    write_pop_packed(subject, packed)
    curled = np.zeros(99)
    curled[9:] = 0.4  # every finger joint bent, jaw and eyes at rest
    for i, path in enumerate(sorted(packed.rglob("*.npz"), key=lambda p: p.stem)):
        full = np.concatenate([poses[i, :66], curled])
        _rewrite(path, body_verts=lbs_reference(arrays, full, betas, transl[i])
                 .astype(np.float32))
        (params / path.parent.name).mkdir(parents=True, exist_ok=True)
        np.savez(params / path.parent.name / path.name, global_orient=poses[i, :3],
                 body_pose=poses[i, 3:66], transl=transl[i], betas=betas)
    for extra in (["--params", str(params)], []):
        out = tmp_path / f"imported{len(extra)}"
        rep = cli_json(capsys, ["data", "import", str(packed), "--from", "pop", "--body",
                                str(model), *extra, "--out", str(out), "--quiet", "--json"])
        assert rep["body_residual_mm"] < 1.0 and rep["frames"]["train"] == 3
        sub = open_subject(out)
        got = sub.load_body()
        np.testing.assert_allclose(got.shape_values, betas, atol=0.02)
        for i, path in enumerate(sub.frame_paths("train") + sub.frame_paths("test")):
            frame = sub.load_frame(path)
            if extra:
                np.testing.assert_allclose(frame.pose, poses[i], atol=1e-6)
            want = pose_body(body, poses[i:i + 1], transl[i:i + 1]).joints.numpy()[0, :22]
            have = pose_body(got, frame.pose[None], frame.transl[None]).joints.numpy()[0, :22]
            assert np.linalg.norm(want - have, axis=-1).max() < 0.005
