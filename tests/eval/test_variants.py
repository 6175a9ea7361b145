"""The compared variants: names, the LBS baseline, POP+PPE's template, the report folder's
configuration."""

import dataclasses

import numpy as np
import pytest
import torch

from fite_core.body.lbs import body_in_canonical_pose, pose_body
from fite_core.data.subject import open_subject
from fite_core.errors import FiteError
from fite_core.eval.variants import (
    VARIANTS,
    EvalConfig,
    check_report_config,
    lbs_pose_points,
    parse_variants,
    prepare_template,
    variant_run,
)
from fite_core.fileio import save_config
from fite_core.template.package import ClothedTemplate, template_from_body
from tests.helpers import procedural_body, write_two_kind_subject


def test_parse_variants():
    assert parse_variants("all") == list(VARIANTS)
    assert parse_variants("lbs,FITE,fite_ns") == ["FITE-NS", "FITE", "LBS"]
    with pytest.raises(FiteError, match="unknown variant"):
        parse_variants("FITE,POP")


def test_lbs_pose_points_matches_body_posing():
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


def test_pop_ppe_template_is_the_body(tmp_path):
    subj = tmp_path / "toy"
    write_two_kind_subject(subj)
    path = prepare_template(subj, "POP+PPE", tmp_path / "rep", EvalConfig(profile="tiny"),
                            progress=False)
    assert path == variant_run(tmp_path / "rep", "toy", "POP+PPE").template
    tpl = ClothedTemplate.load(path)
    body = open_subject(subj).load_body()
    assert tpl.field_id == "" and tpl.body_id == body.fingerprint()
    assert np.allclose(tpl.mesh_vertices, body_in_canonical_pose(body), atol=1e-6)
    assert tpl.num_points == 500  # the tiny stage-one profile's n_points


def test_report_folder_refuses_other_profile(tmp_path):
    save_config(EvalConfig(profile="tiny"), tmp_path / "eval.toml")
    check_report_config(tmp_path, EvalConfig(profile="tiny", max_frames=3))
    with pytest.raises(FiteError, match="profile"):
        check_report_config(tmp_path, EvalConfig(profile="cpu"))


def test_eval_config_refuses_bad_values_by_field():
    assert EvalConfig(protocols=("paper",)).protocols == ("point", "paper")
    with pytest.raises(FiteError, match="field 'protocols'.*poisson"):
        EvalConfig(protocols=("poisson",))
    with pytest.raises(FiteError, match="field 'seeds'.*at least one seed"):
        EvalConfig(seeds=0)
    with pytest.raises(FiteError, match="field 'profile'"):
        EvalConfig(profile="fast")
    with pytest.raises(FiteError, match="field 'max_frames'.*wrong type"):
        EvalConfig(max_frames="3")
    with pytest.raises(FiteError, match="field 'split'"):
        EvalConfig(split="val")
