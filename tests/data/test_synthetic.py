"""The synthetic-subject configuration: per-outfit defaults."""

from fite_core.data.synthetic import SynthConfig, synth_config


def test_outfit_defaults():
    assert synth_config("dress") == SynthConfig()
    tight = synth_config("tight", frames=5)
    assert tight.outfit == "tight" and tight.frames == 5
    assert tight.pin_stiffness > SynthConfig().pin_stiffness and tight.mass < SynthConfig().mass
    assert tight.collision_quality <= SynthConfig().collision_quality
