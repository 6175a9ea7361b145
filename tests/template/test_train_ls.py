"""FITE-LS's stage one: the learned field trains through the correspondences, resumes and
checks both its configurations."""

import dataclasses

import numpy as np
import pytest
import torch

from fite_core.errors import FiteError
from fite_core.runs import RunFolder
from fite_core.skinning.learned import learned_field_for_body, load_learned_field, ls_profile_config
from fite_core.template.config import profile_config
from fite_core.template.extract import extract_run
from fite_core.template.train_ls import train_template_ls
from tests.helpers import procedural_body, write_posed_subject


@pytest.fixture(scope="module")
def toy_subject(tmp_path_factory):
    """``(subject, body)``: two training frames of the procedural body, stored with it."""
    body = procedural_body(subdivisions=1)
    root = tmp_path_factory.mktemp("ls") / "subj"
    return write_posed_subject(root, body, 2, 0, points=300, pose_scale=0.1,
                               save_body=True), body


def test_train_template_ls_updates_the_field_through_correspondences(tmp_path, toy_subject):
    subj, body = toy_subject
    cfg = profile_config("tiny", steps=3, points_per_frame=48,
                         samples={"n_surface": 80, "n_focus": 0}, eval_frames=0,
                         extract={"low_res": 32, "high_res": 32, "n_points": 200})
    # no pretraining and no body term: any change of the field comes from the occupancy loss
    # through the implicit correspondence gradient
    ls = ls_profile_config("tiny", pretrain_steps=0, lambda_body=0.0, lr=1e-2)
    run = tmp_path / "run"
    res = train_template_ls(subj, run, cfg, ls, progress=False)
    assert res["step"] == 3
    lines = RunFolder(run).records()
    assert lines[-1]["event"] == "done" and lines[-1]["step"] == 3
    assert all(np.isfinite(r["loss"]) for r in lines if "bce" in r)
    field = load_learned_field(run, body=body)
    fresh = learned_field_for_body(body, ls)
    moved = max(float((a - b).abs().max()) for a, b in
                zip(field.state_dict().values(), fresh.state_dict().values(), strict=True))
    assert moved > 1e-4
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert set(ckpt) >= {"model", "skinning", "optimizer", "step"} and ckpt["step"] == 3
    tpl, _ = extract_run(run, tmp_path / "tpl.npz", field=field)
    assert tpl.point_weights.shape == (200, 24)
    assert np.allclose(tpl.point_weights.sum(1), 1.0, atol=1e-5)
    # resuming a finished run trains nothing more
    again = train_template_ls(subj, run, None, None, progress=False)
    assert again["step"] == 3


def test_train_template_ls_resumes_and_checks_both_configs(tmp_path, toy_subject):
    subj, _ = toy_subject
    cfg = profile_config("tiny", steps=4, points_per_frame=48, checkpoint_every=2,
                         samples={"n_surface": 80, "n_focus": 0}, eval_frames=0)
    ls = ls_profile_config("tiny", pretrain_steps=5)
    train_template_ls(subj, tmp_path / "straight", cfg, ls, progress=False)

    def stop(step, metrics):
        if step == 3:
            raise KeyboardInterrupt

    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train_template_ls(subj, run, cfg, ls, progress=False, callback=stop)
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 2
    res = train_template_ls(subj, run, None, None, progress=False)
    assert res["step"] == 4
    a, b = RunFolder(tmp_path / "straight"), RunFolder(run)
    assert [(r["step"], r["loss"]) for r in a.step_records()] == \
        [(r["step"], r["loss"]) for r in b.step_records()]
    assert [r.get("event") for r in b.records() if "event" in r] == ["start", "resume", "done"]
    sa = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)
    sb = torch.load(run / "checkpoint.pt", weights_only=True)
    for k in sa["skinning"]:
        assert torch.equal(sa["skinning"][k], sb["skinning"][k]), k
    # another skinning config, or another stage-one config, in the same folder is refused
    with pytest.raises(FiteError, match="field 'skinning_config.lr'"):
        train_template_ls(subj, run, cfg, dataclasses.replace(ls, lr=1e-2), progress=False)
    with pytest.raises(FiteError, match="field 'seed'"):
        train_template_ls(subj, run, dataclasses.replace(cfg, seed=5), ls, progress=False)
