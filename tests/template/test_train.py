"""Stage one's training: resuming repeats the loss curve, the run extracts to a closed
template, bad subjects and other configurations are refused."""

import dataclasses

import numpy as np
import pytest
import torch

from fite_core.cli import main as fite_main
from fite_core.errors import FiteError
from fite_core.runs import RunFolder
from fite_core.template.config import profile_config
from fite_core.template.extract import extract_run, template_info
from fite_core.template.package import ClothedTemplate
from fite_core.template.train import train_template
from tests.helpers import write_posed_subject


def losses(run) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in RunFolder(run).step_records()]


def tiny(**over):
    return profile_config("tiny", **over)


def test_resume_after_interrupt_repeats_the_loss_curve(tmp_path, open_body, gaussian_field):
    subj = write_posed_subject(tmp_path / "subj", open_body)
    cfg = tiny(steps=8, checkpoint_every=4, threads=1)
    threads = torch.get_num_threads()
    straight = train_template(subj, tmp_path / "a", cfg, field=gaussian_field, progress=False)
    assert straight.step == 8 and straight.iou is not None
    assert torch.get_num_threads() == threads  # the run's own thread count is given back
    # the condition is kept to the 3 training poses' subspace: 2 directions about their mean
    model = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["model"]
    poses = np.stack([np.load(f)["pose"] for f in sorted((subj / "train").glob("*.npz"))])
    assert torch.allclose(model["cond_mean"], torch.as_tensor(poses[:, 3:] / np.pi).mean(0),
                          atol=1e-6)
    assert straight.stats["cond_directions"] == 2

    def stop(step, loss):
        if step == 6:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_template(subj, tmp_path / "b", cfg, field=gaussian_field, progress=False,
                       callback=stop)
    ck = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 4
    resumed = train_template(subj, tmp_path / "b", cfg, field=gaussian_field, progress=False)
    assert resumed.step == 8
    la, lb = losses(tmp_path / "a"), losses(tmp_path / "b")
    assert [s for s, _ in la] == list(range(1, 9)) == [s for s, _ in lb]
    assert la == lb
    assert RunFolder(tmp_path / "b").records()[-1]["event"] == "done"

    # extraction of the tiny run: a closed one-component template package
    tpl, stats = extract_run(tmp_path / "a", tmp_path / "t.npz", n_points=300,
                             field=gaussian_field)
    back = ClothedTemplate.load(tmp_path / "t.npz")
    info = template_info(back)
    assert info["watertight"] and info["components"] == 1 and info["points"] == 300
    assert back.point_weights.shape == (300, 24) and back.body_id == open_body.fingerprint()
    assert np.allclose(back.point_weights.sum(1), 1, atol=1e-4)
    assert stats["evaluated"][-1] < stats["dense"][-1]
    assert fite_main(["template", "info", str(tmp_path / "t.npz"), "--json"]) == 0


def test_subject_errors_are_clear(tmp_path, open_body, gaussian_field):
    subj = write_posed_subject(tmp_path / "empty", open_body, n_train=0)
    with pytest.raises(FiteError, match="no training frames"):
        train_template(subj, tmp_path / "r1", tiny(), field=gaussian_field, progress=False)
    other = dataclasses.replace(open_body, vertices=open_body.vertices * 1.1,
                                joints=open_body.joints * 1.1, name="bigger")
    subj2 = write_posed_subject(tmp_path / "mismatch", other, 1, 0, save_body=True)
    with pytest.raises(FiteError, match="another body"):
        train_template(subj2, tmp_path / "r2", tiny(), field=gaussian_field, progress=False)
    # a run folder of another configuration is refused, not silently mixed
    subj3 = write_posed_subject(tmp_path / "ok", open_body, 1, 0)
    train_template(subj3, tmp_path / "r3", tiny(steps=2, eval_frames=0), field=gaussian_field,
                   progress=False)
    with pytest.raises(FiteError, match="another configuration"):
        train_template(subj3, tmp_path / "r3", tiny(steps=2, network={"width": 16},
                                                    eval_frames=0),
                       field=gaussian_field, progress=False)


def test_tiny_profile_builds_a_coarse_field_of_its_own(tmp_path, open_body):
    """The ``tiny`` profile is for seconds: the diffused field a run builds for itself is
    16^3 (the cpu profile's 96^3 took 39 s to 2.5 min), and the run says so in its config."""
    from fite_core.skinning.diffused import SkinningField
    from fite_core.template.config import load_run_config

    subj = write_posed_subject(tmp_path / "subj", open_body, 2, 0, points=500)
    run = tmp_path / "run"
    train_template(subj, run, tiny(eval_frames=0), progress=False)
    assert load_run_config(run).field_resolution == 16
    field = SkinningField.load(run / "field.npz", body=open_body)
    assert field.resolution == 16
    assert profile_config("cpu").field_resolution == 96
