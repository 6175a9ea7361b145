"""``fite scan info``: the JSON report of a scan, the summary lines, and a bad scan's error."""

import numpy as np
import pytest
import trimesh

from fite_core.geometry.axes import y_up_to_z_up
from fite_core.geometry.ply import write_ply
from tests.helpers import SMALL_FIT_TOML, cli_error, cli_json, procedural_body


@pytest.fixture(scope="module")
def body_obj(tmp_path_factory):
    """The procedural body written as an OBJ in centimetres with Z up, and its body-space
    vertices."""
    body = procedural_body(subdivisions=1)
    v = body.vertices.astype(np.float64)
    path = tmp_path_factory.mktemp("scan") / "person.obj"
    trimesh.Trimesh(y_up_to_z_up(v) * 100.0, body.faces, process=False).export(path)
    return path, v, len(body.faces)


def test_scan_info_json(capsys, body_obj):
    path, v, n_faces = body_obj
    info = cli_json(capsys, ["scan", "info", str(path), "--json"])
    assert list(info) == ["path", "format", "vertices", "faces", "point_cloud", "unit", "up",
                          "height_m", "bbox_min", "bbox_max", "parts", "watertight",
                          "has_normals", "has_colors"]
    assert info["path"] == str(path) and info["format"] == "obj"
    assert (info["unit"], info["up"], info["point_cloud"]) == ("cm", "z", False)
    assert info["faces"] == n_faces and 0 < info["vertices"] <= len(v)
    assert info["height_m"] == pytest.approx(np.ptp(v[:, 1]), abs=1e-5)
    np.testing.assert_allclose(info["bbox_min"], v.min(0), atol=1e-5)
    np.testing.assert_allclose(info["bbox_max"], v.max(0), atol=1e-5)
    assert info["parts"] >= 1 and info["watertight"] is False
    assert info["has_normals"] is True and info["has_colors"] is False
    # explicit options: the same file read as millimetres, Y up
    other = cli_json(capsys, ["scan", "info", str(path), "--unit", "mm", "--up", "y",
                              "--json"])
    assert (other["unit"], other["up"]) == ("mm", "y")
    assert other["height_m"] == pytest.approx(np.ptp(v[:, 2]) / 10, abs=1e-6)


def test_scan_info_point_cloud_and_text_summary(tmp_path, capsys, body_obj):
    _, v, _ = body_obj
    path = tmp_path / "cloud.ply"
    write_ply(path, v * 1000.0)
    info = cli_json(capsys, ["scan", "info", str(path), "--json"])
    assert info["point_cloud"] is True and info["faces"] == 0 and info["parts"] is None
    assert (info["unit"], info["up"], info["has_normals"]) == ("mm", "y", False)
    from fite_core.cli import main

    assert main(["scan", "info", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "unit: mm" in lines and "point_cloud: True" in lines


def test_scan_info_bad_scan(tmp_path, capsys):
    path = tmp_path / "broken.glb"
    path.write_bytes(b"glTF\x02\0\0\0" + (5000).to_bytes(4, "little") + b"\0" * 100)
    line = cli_error(capsys, ["scan", "info", str(path), "--json"])
    assert str(path) in line and "truncated" in line
    line = cli_error(capsys, ["scan", "info", str(tmp_path / "gone.ply")])
    assert "gone.ply: file not found" in line


# ---------------------------------------------------------------- fite scan fit

@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """``fite scan fit`` of two scans (the shaped open body, posed, in centimetres with Z
    up) with a small configuration; returns (out, scans, the JSON line)."""
    import json
    import subprocess
    import sys

    from fite_core.body.files import load_body
    from fite_core.body.lbs import pose_body

    root = tmp_path_factory.mktemp("fit")
    body = load_body("open").shaped({"height": 0.6})
    scans = []
    for i, knee in enumerate((0.3, 0.9)):
        pose = np.zeros(72)
        pose[3 * 4] = knee
        v = pose_body(body, pose[None]).vertices[0].numpy().astype(np.float64)
        scans.append(root / f"scan{i}.obj")
        trimesh.Trimesh(y_up_to_z_up(v) * 100.0, body.faces, process=False).export(scans[-1])
    (root / "fit.toml").write_text(SMALL_FIT_TOML)
    out = root / "me"
    res = subprocess.run([sys.executable, "-m", "fite_core.cli", "scan", "fit", *map(str, scans),
                          "--out", str(out), "--config", str(root / "fit.toml"), "--json"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "fitting" in res.stderr  # the progress bar
    return out, scans, json.loads(res.stdout)


def test_scan_fit_writes_a_subject_and_overlays(fitted):
    from fite_core.data.subject import open_subject
    from fite_core.geometry.ply import read_ply

    out, scans, info = fitted
    assert info["scans"] == ["scan0", "scan1"] and len(info["per_scan"]) == 2
    assert set(info["shape"]) >= {"height", "weight"} and 1.3 < info["height_m"] < 2.1
    for row in info["per_scan"]:
        assert len(row["pose"]) == 72 and row["mean_scan_to_body_m"] < 0.1
        assert 0.0 <= row["inside_fraction"] <= 1.0
    assert info["fit_s"] > 0 and info["out"] == str(out)
    sub = open_subject(out)
    assert sub.info.shape == info["shape"] and sub.info.scale == info["scale"]
    body = sub.load_body()
    frames = [sub.load_frame(p) for p in sub.frame_paths("train")]
    assert [f.name for f in frames] == ["scan0", "scan1"]
    np.testing.assert_allclose(frames[0].pose, info["per_scan"][0]["pose"], atol=1e-4)
    assert frames[0].scan_pc.shape == (1500, 3)
    # the fitted body lies over the user's file: the same centimetres, Z up
    for i, scan in enumerate(scans):
        fitted_v = np.asarray(read_ply(out / "fitted" / f"scan{i}.ply").vertices)
        file_v = trimesh.load(scan, process=False).vertices
        assert fitted_v.shape == (body.num_vertices, 3)
        assert np.abs(np.median(fitted_v, 0) - np.median(file_v, 0)).max() < 10.0  # cm
        assert np.ptp(fitted_v[:, 2]) == pytest.approx(np.ptp(file_v[:, 2]), rel=0.1)


def test_scan_fit_refit_from_its_own_fit_with_a_new_shape(fitted, capsys, tmp_path):
    out, scans, _ = fitted
    other = tmp_path / "refit"
    info = cli_json(capsys, ["scan", "fit", *map(str, scans), "--out", str(other), "--init",
                             str(out), "--shape", "weight=0.9", "--config",
                             str(out.parent / "fit.toml"), "--json", "--quiet"])
    assert all(row["start"] == "given" for row in info["per_scan"])
    assert info["shape"]["weight"] > 0.6  # started at 0.9, a few steps from it


def test_scan_fit_errors(fitted, capsys, tmp_path):
    out, scans, _ = fitted
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    msg = cli_error(capsys, ["scan", "fit", str(scans[0]), "--out", str(tmp_path / "busy"),
                             "--quiet"])
    assert "something else than a fit" in msg and (tmp_path / "busy" / "notes.txt").exists()
    msg = cli_error(capsys, ["scan", "fit", str(scans[0]), "--out", str(tmp_path / "x"),
                             "--shape", "weight=0.9"])
    assert "--shape needs --init" in msg
    msg = cli_error(capsys, ["scan", "fit", str(tmp_path / "nope.obj"), "--out",
                             str(tmp_path / "x")])
    assert "nope.obj" in msg and "not found" in msg
    pts = tmp_path / "cloud.ply"
    write_ply(pts, np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32))
    msg = cli_error(capsys, ["scan", "fit", str(pts), "--out", str(tmp_path / "x"),
                             "--unit", "m", "--quiet"])
    assert "cloud.ply" in msg and "normals" in msg
