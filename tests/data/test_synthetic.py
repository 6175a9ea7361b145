"""The synthetic-subject configuration: per-outfit defaults, the shaped body."""

import dataclasses

import pytest

from fite_core.data.subject import SubjectInfo, open_subject, write_subject_info
from fite_core.data.synthetic import SynthConfig, subject_shape, synth_body, synth_config
from fite_core.errors import FiteError
from fite_core.fileio import config_from_dict, read_toml, save_config
from tests.helpers import stand_in_body


def test_outfit_defaults():
    assert synth_config("dress") == SynthConfig()
    tight = synth_config("tight", frames=5)
    assert tight.outfit == "tight" and tight.frames == 5
    assert tight.pin_stiffness > SynthConfig().pin_stiffness and tight.mass < SynthConfig().mass
    assert tight.collision_quality <= SynthConfig().collision_quality


def test_shaped_synth_body_is_what_the_subject_loads(tmp_path, open_body):
    plain = SynthConfig()
    assert plain.shape == {} and synth_body(plain, open_body) is open_body
    assert subject_shape(plain, open_body) == {}
    cfg = synth_config("tight", shape={"height": 0.3, "weight": 0.8})
    body = synth_body(cfg, open_body)
    assert body.fingerprint() == open_body.shaped({"height": 0.3, "weight": 0.8}).fingerprint()
    assert body.height() < open_body.height() - 0.1
    table = subject_shape(cfg, body)
    assert list(table) == list(open_body.shape_space.names)
    assert table["height"] == 0.3 and table["weight"] == 0.8 and table["age"] == 0.5
    # subject.toml's [shape] table rebuilds the very same body
    write_subject_info(tmp_path, SubjectInfo(name="s", shape=table, outfit="tight"))
    assert open_subject(tmp_path).load_body().fingerprint() == body.fingerprint()
    # synth.toml keeps the shape as a table
    save_config(cfg, tmp_path / "synth.toml")
    back = config_from_dict(SynthConfig, read_toml(tmp_path / "synth.toml"))
    assert back.shape == cfg.shape and dataclasses.asdict(back) == dataclasses.asdict(cfg)
    with pytest.raises(FiteError) as e:
        synth_body(SynthConfig(shape={"height": 0.9}), open_body)
    assert e.value.field == "shape.height"
    with pytest.raises(FiteError) as e:
        synth_body(SynthConfig(shape={"size": 0.5}), open_body)
    assert e.value.field == "shape.size"
    with pytest.raises(FiteError) as e:
        synth_body(cfg, stand_in_body(0.05))
    assert e.value.field == "shape"
