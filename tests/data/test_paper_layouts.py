"""``fite data import --from fite``: the reference code's layout, written here from the
project's own synthetic subjects, back into subject folders."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from fite_core.cli.data import check_subject
from fite_core.data.paper_layouts import (
    FiteImportConfig,
    import_fite_layout,
    pick_body_file,
    read_gender_list,
)
from fite_core.data.subject import load_frame_arrays, open_subject
from fite_core.errors import FiteError
from fite_core.geometry.ply import write_ply
from tests.helpers import cli_json, write_posed_subject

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
