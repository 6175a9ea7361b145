"""Stage two's profiles: what ``cpu`` and ``draft`` train, and which stage-one profile goes
with each where one name trains both stages."""

import dataclasses

import numpy as np
import pytest

from fite_core.avatar.config import PROFILES, profile_config, stage_one_profile
from fite_core.errors import FiteError


def test_cpu_is_the_dense_profile_and_draft_the_small_one():
    cpu, draft = profile_config("cpu"), profile_config("draft")
    assert (cpu.num_points, cpu.resolution, cpu.unet_depth, cpu.steps) == (8000, 128, 7, 600)
    assert (draft.num_points, draft.resolution, draft.unet_depth, draft.steps) == \
        (2000, 64, 6, 300)
    # the same schedule shape: learning rates, tail, normal-loss switch
    for key in ("lr_net", "lr_feat", "lr_decay", "normal_start", "batch_size"):
        assert getattr(cpu, key) == getattr(draft, key)
    assert all(profile_config(name).profile == name for name in PROFILES)
    assert profile_config("cpu").resolution % 2 ** profile_config("cpu").unet_depth == 0


def test_draft_trains_stage_one_as_cpu():
    from fite_core.eval.variants import _template_config
    from fite_core.skinning.learned import ls_profile_config
    from fite_core.template.config import profile_config as template_profile

    assert stage_one_profile("draft") == "cpu"
    assert [stage_one_profile(n) for n in ("cpu", "paper", "tiny")] == ["cpu", "paper", "tiny"]
    tcfg = _template_config("draft")
    assert dataclasses.asdict(tcfg) == dataclasses.asdict(template_profile("cpu"))
    ls_profile_config(stage_one_profile("draft"))  # exists
    with pytest.raises(FiteError, match="unknown profile"):
        template_profile("draft")


def test_older_run_configs_load_with_their_pass_count_dropped(tmp_path):
    """Runs saved before the mesh smoothing became a length hold ``mesh_smooth`` (passes)."""
    from fite_core.avatar.config import MESH_SMOOTH_LENGTH, AvatarConfig, load_avatar_config
    from fite_core.fileio import save_config

    path = tmp_path / "config.toml"
    save_config(profile_config("tiny"), path)
    text = path.read_text().replace("mesh_smooth_length = ", "mesh_smooth = 10\nold_length = ")
    path.write_text(text)
    with pytest.raises(FiteError, match="old_length"):  # other unknown keys are still errors
        load_avatar_config(path)
    path.write_text(text.replace("old_length = 0.03\n", ""))
    cfg = load_avatar_config(path)
    assert isinstance(cfg, AvatarConfig) and cfg.mesh_smooth_length == MESH_SMOOTH_LENGTH
    assert cfg.profile == "tiny"


@pytest.mark.parametrize(("override", "field", "expected"), [
    ({"mesh_smooth_length": -0.03}, "mesh_smooth_length", ">= 0"),
    ({"steps": "300"}, "steps", "expected int"),
    ({"lambda_p": True}, "lambda_p", "expected float"),
    ({"resolution": 96}, "resolution", "multiple of 2\\*\\*unet_depth = 64"),
    ({"precision": "fp16"}, "precision", "one of"),
    ({"steps": 0, "epochs": 0}, "steps", "epochs = 0"),
    ({"lr_decay": 1.5}, "lr_decay", "0..1"),
    ({"batch_size": 0}, "batch_size", "> 0"),
])
def test_a_bad_stage_two_value_is_refused_by_name(override, field, expected):
    """A value the training or the mesh output would misread is an error naming the field;
    before, a negative smoothing length silently turned the smoothing off."""
    with pytest.raises(FiteError, match=f"field '{field}'.*{expected}"):
        profile_config("draft", **override)


def test_a_bad_value_in_a_run_config_names_the_file(tmp_path):
    from fite_core.avatar.config import load_avatar_config
    from fite_core.fileio import save_config

    path = tmp_path / "config.toml"
    save_config(profile_config("tiny"), path)
    assert load_avatar_config(path) == profile_config("tiny")
    path.write_text(path.read_text().replace("mesh_knn = 8", "mesh_knn = 0"))
    with pytest.raises(FiteError, match=f"{path}: field 'mesh_knn'.*> 0"):
        load_avatar_config(path)


def test_every_profile_and_the_mesh_mask_defaults_pass_their_own_checks():
    from fite_core.avatar.mesh_mask import MeshMaskConfig

    for name in PROFILES:
        profile_config(name)
    # numpy's numbers pass for Python's (counts computed with numpy)
    assert profile_config("draft", num_points=np.int64(100), lr_feat=np.float32(1e-3)).num_points \
        == 100
    MeshMaskConfig()
    with pytest.raises(FiteError, match="field 'min_hole_area'.*>= 0"):
        MeshMaskConfig(min_hole_area=-1e-3)
    with pytest.raises(FiteError, match="field 'frames'.*int"):
        MeshMaskConfig(frames=2.5)
