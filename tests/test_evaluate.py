"""The comparison report: variants, split kinds, tables, JSON, plots, `fite eval` end to end."""

import json
import math

import numpy as np
import pytest

from fite_core.data.splits import frame_kinds
from fite_core.errors import FiteError
from fite_core.eval.report import results_tables, write_report
from fite_core.eval.variants import VARIANTS, lbs_pose_points, parse_variants
from fite_core.fileio import toml_text, write_text_atomic


def rows_fixture():
    rows = []
    for v_i, v in enumerate(("FITE", "POP+PPE", "LBS")):
        for o_i, o in enumerate(("dress", "skirt")):
            for kind in ("interpolation", "extrapolation"):
                if v == "LBS" and o == "skirt" and kind == "extrapolation":
                    continue  # a missing cell
                rows.append({"variant": v, "outfit": o, "split": kind,
                             "d_cham": 0.1 + v_i + 0.01 * o_i, "s_cos": 0.9 + 0.01 * v_i,
                             "uniformity_cv": 0.2 + 0.1 * v_i, "frames": 3})
    return rows


def test_results_tables_shape():
    md = results_tables(rows_fixture(), order=VARIANTS)
    lines = md.splitlines()
    heads = [i for i, line in enumerate(lines) if line.startswith("| Method")]
    assert len(heads) == 3  # interpolation, extrapolation, uniformity
    assert lines[heads[0] - 2].startswith("### Interpolation")
    assert lines[heads[1] - 2].startswith("### Extrapolation")
    head = lines[heads[0]].split("|")[1:-1]
    assert [h.strip() for h in head] == ["Method", "dress d_cham ↓", "dress S_cos ↑",
                                         "skirt d_cham ↓", "skirt S_cos ↑"]
    body = lines[heads[0] + 2: heads[0] + 5]
    # rows in Table S5's order: POP+PPE before FITE, LBS last
    assert [r.split("|")[1].strip() for r in body] == ["POP+PPE", "FITE", "LBS"]
    pop = [c.strip() for c in body[0].split("|")[1:-1]]
    assert pop == ["POP+PPE", "1.100", "0.910", "1.110", "0.910"]
    lbs_extra = [c.strip() for c in lines[heads[1] + 4].split("|")[1:-1]]
    assert lbs_extra[0] == "LBS" and lbs_extra[3:] == ["-", "-"]
    assert len(lines[heads[2]].split("|")[1:-1]) == 5  # 2 outfits x 2 kinds + method


def test_write_report_files_and_json(tmp_path):
    rows = rows_fixture()
    curve = tmp_path / "log.jsonl"
    curve.write_text("".join(json.dumps({"step": s, "total": 5, "loss": 1.0 / s, "time": s})
                             + "\n" for s in range(1, 6)) + '{"event": "done", "step": 5}\n')
    paths = write_report(tmp_path / "rep", rows, "fite eval --subjects a --out rep",
                         {"Stage one": {"dress FITE": curve}})
    md = paths["md"].read_text()
    assert md.splitlines()[0] == "# FITE evaluation"
    assert "fite eval --subjects a --out rep" in "\n".join(md.splitlines()[:8])
    doc = json.loads(paths["json"].read_text())
    assert doc["command"] == "fite eval --subjects a --out rep"
    assert len(doc["rows"]) == len(rows)
    for r in doc["rows"]:
        assert {"variant", "outfit", "split", "d_cham", "s_cos", "uniformity_cv"} <= set(r)
        assert r["split"] in ("interpolation", "extrapolation")
    for key in ("d_cham", "s_cos", "uniformity_cv", "curves_stage_one"):
        assert paths[key].exists() and paths[key].stat().st_size > 1000
        assert f"plots/{paths[key].name}" in md
    with pytest.raises(FiteError, match="s_cos"):
        write_report(tmp_path / "bad", [{"variant": "FITE", "outfit": "a", "split":
                                         "interpolation", "d_cham": 1.0}], "x")


def test_parse_variants():
    assert parse_variants("all") == list(VARIANTS)
    assert parse_variants("lbs,FITE,fite_ns") == ["FITE-NS", "FITE", "LBS"]
    with pytest.raises(FiteError, match="unknown variant"):
        parse_variants("FITE,POP")


class _Info:
    def __init__(self, notes=""):
        self.notes = notes
        self.name = "s"


class _Subject:
    def __init__(self, root, notes=""):
        self.root = root
        self.info = _Info(notes)

    def frame_paths(self, split):
        return sorted((self.root / split).glob("*.npz"))


def test_frame_kinds_sources(tmp_path):
    (tmp_path / "test").mkdir()
    for n in ("walk_0005", "walk_0015", "twist_0000"):
        (tmp_path / "test" / f"{n}.npz").write_bytes(b"")
    subj = _Subject(tmp_path, notes="fite synth: motions walk,twist, held out twist")
    kinds, src = frame_kinds(subj)
    assert kinds == {"twist_0000": "extrapolation", "walk_0005": "interpolation",
                     "walk_0015": "interpolation"} and "notes" in src
    write_text_atomic(tmp_path / "splits.toml", toml_text(
        {"interpolation": ["walk_0005"], "extrapolation": ["walk_0015", "twist_0000"]}))
    kinds, src = frame_kinds(subj)
    assert kinds["walk_0015"] == "extrapolation" and src.endswith("splits.toml")
    write_text_atomic(tmp_path / "splits.toml", toml_text({"interpolation": ["walk_0005"]}))
    with pytest.raises(FiteError, match="splits.toml"):
        frame_kinds(subj)


def test_lbs_pose_points_matches_body_posing():
    import dataclasses

    import torch

    from fite_core.body.lbs import pose_body
    from fite_core.template.package import template_from_body
    from tests.helpers import procedural_body

    body = procedural_body(subdivisions=1)
    # one-hot weights: posing the canonical body equals posing the rest body exactly
    onehot = np.eye(24, dtype=np.float32)[body.weights.argmax(1)]
    body = dataclasses.replace(body, weights=onehot)
    tpl = template_from_body(body, 50)
    # the template's mesh vertices are the canonical body: pose them as "points"
    tpl.points, tpl.point_weights = tpl.mesh_vertices, tpl.mesh_weights
    tpl.normals = np.tile([[0.0, 1.0, 0.0]], (len(tpl.points), 1)).astype(np.float32)
    pose = np.random.default_rng(0).normal(0, 0.3, (2, 72)).astype(np.float32)
    transl = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, -0.1]], np.float32)
    pts, nrm = lbs_pose_points(tpl, np.arange(len(tpl.points)), pose, transl)
    ref = pose_body(body, torch.as_tensor(pose), torch.as_tensor(transl)).vertices.numpy()
    assert np.abs(pts - ref).max() < 1e-4
    assert np.allclose(np.linalg.norm(nrm, axis=-1), 1.0, atol=1e-5)


def make_subject(root):
    """A tiny synthetic subject: the procedural body posed, with noise, as the 'scans'."""
    from fite_core.body.lbs import pose_body
    from fite_core.data.subject import ScanFrame, SubjectInfo, write_frame, write_subject_info
    from fite_core.geometry.mesh import face_normals, sample_mesh_surface
    from tests.helpers import procedural_body

    body = procedural_body(subdivisions=1)
    body.save_npz(root / "body.npz")
    write_subject_info(root, SubjectInfo(name="toy", body="body.npz", outfit="toy",
                                         notes="held out twist"))
    rng = np.random.default_rng(0)
    specs = [("train", "walk_0000", 0.1), ("train", "walk_0001", 0.1),
             ("test", "walk_0100", 0.1), ("test", "twist_0000", 0.3)]
    for split, name, s in specs:
        pose = np.zeros(72, np.float32)
        pose[3:] = rng.normal(0, s, 69)
        transl = rng.normal(0, 0.05, 3).astype(np.float32)
        v = pose_body(body, pose[None], transl[None]).vertices[0].numpy()
        v = v + rng.normal(0, 0.002, v.shape).astype(np.float32)
        pc, fi, _ = sample_mesh_surface(v, body.faces, 400, seed=len(name))
        write_frame(root / split / f"{name}.npz",
                    ScanFrame(name, pose, transl, v, body.faces, pc,
                              face_normals(v, body.faces)[fi]))


def test_fite_eval_tiny_end_to_end(tmp_path, capsys):
    from fite_core.cli import main

    subj = tmp_path / "toy"
    make_subject(subj)
    out = tmp_path / "report"
    argv = ["eval", "--subjects", str(subj), "--variants", "FITE,LBS", "--profile", "tiny",
            "--out", str(out), "--quiet", "--json"]
    assert main(argv) == 0
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    doc = json.loads((out / "results.json").read_text())
    assert doc["rows"] == printed
    got = {(r["variant"], r["split"]) for r in doc["rows"]}
    assert got == {(v, k) for v in ("FITE", "LBS") for k in ("interpolation", "extrapolation")}
    for r in doc["rows"]:
        assert r["outfit"] == "toy" and r["frames"] == 1
        assert math.isfinite(r["d_cham"]) and r["d_cham"] > 0
        assert 0.0 <= r["s_cos"] <= 1.0 and r["uniformity_cv"] > 0
    md = (out / "results.md").read_text()
    assert "fite eval --subjects" in md and "--profile tiny" in md
    for name in ("d_cham.png", "s_cos.png", "uniformity_cv.png",
                 "curves_stage_one_implicit_template.png", "curves_stage_two_point_avatar.png"):
        assert (out / "plots" / name).exists()
    run = out / "runs" / "toy" / "fite"
    assert (run / "template.npz").exists() and (run / "avatar_run" / "checkpoint.pt").exists()
    # a second call reuses the runs: nothing is trained again
    stamp = (run / "avatar_run" / "checkpoint.pt").stat().st_mtime_ns
    tstamp = (run / "template_run" / "checkpoint.pt").stat().st_mtime_ns
    assert main(argv) == 0
    assert (run / "avatar_run" / "checkpoint.pt").stat().st_mtime_ns == stamp
    assert (run / "template_run" / "checkpoint.pt").stat().st_mtime_ns == tstamp
    again = json.loads((out / "results.json").read_text())
    assert [r["d_cham"] for r in again["rows"]] == [r["d_cham"] for r in doc["rows"]]


def test_pop_ppe_template_is_the_body(tmp_path):
    from fite_core.body.lbs import body_in_canonical_pose
    from fite_core.data.subject import open_subject
    from fite_core.eval.variants import EvalConfig, prepare_template, variant_run
    from fite_core.template.package import ClothedTemplate

    subj = tmp_path / "toy"
    make_subject(subj)
    path = prepare_template(subj, "POP+PPE", tmp_path / "rep", EvalConfig(profile="tiny"),
                            progress=False)
    assert path == variant_run(tmp_path / "rep", "toy", "POP+PPE").template
    tpl = ClothedTemplate.load(path)
    body = open_subject(subj).load_body()
    assert tpl.field_id == "" and tpl.body_id == body.fingerprint()
    assert np.allclose(tpl.mesh_vertices, body_in_canonical_pose(body), atol=1e-6)
    assert tpl.num_points == 500  # the tiny stage-one profile's n_points


def test_report_folder_refuses_other_profile(tmp_path):
    from fite_core.eval.variants import EvalConfig, check_report_config
    from fite_core.fileio import save_config

    save_config(EvalConfig(profile="tiny"), tmp_path / "eval.toml")
    check_report_config(tmp_path, EvalConfig(profile="tiny", max_frames=3))
    with pytest.raises(FiteError, match="profile"):
        check_report_config(tmp_path, EvalConfig(profile="cpu"))
