"""The cloth-simulated benchmark: a tiny simulation in the bpy module (stand-in body)."""

import numpy as np
import pytest

pytestmark = pytest.mark.bpy


def test_tiny_simulation_writes_valid_frames(tmp_path):
    from fite_blender.headless.synth import generate_subject
    from fite_core.data.subject import open_subject
    from fite_core.data.synthetic import SynthConfig, subject_stats
    from fite_core.fileio import load_npz, read_toml
    from tests.helpers import stand_in_body

    body = stand_in_body(0.035)
    cfg = SynthConfig(outfit="skirt", motions=("walk", "squat"), frames=3, points=500,
                      resolution=0.07, settle_frames=2, blend_frames=2, lead_frames=2,
                      quality=3, interp_every=3)
    timing = generate_subject(tmp_path / "subj", cfg, body=body)
    assert timing["frames"] == 6 and timing["sim_s_per_frame"] > 0
    subj = open_subject(tmp_path / "subj")
    train, test = subj.frame_paths("train"), subj.frame_paths("test")
    # squat is held out (extrapolation); frame 1 of walk is the interpolation frame
    assert [p.stem for p in test] == ["squat_0000", "squat_0001", "squat_0002", "walk_0001"]
    assert [p.stem for p in train] == ["walk_0000", "walk_0002"]
    splits = read_toml(tmp_path / "subj" / "splits.toml")
    assert splits["interpolation"] == ["walk_0001"] and splits["extrapolation"][0] == "squat_0000"
    g = load_npz(tmp_path / "subj" / "garment.npz")
    nb = int(g["body_vertex_count"])
    for p in train + test:
        fr = subj.load_frame(p)
        assert fr.scan_pc.shape == (500, 3)
        # the garment part of the scan is the simulated garment of that frame
        k = [str(n) for n in g["frame_names"]].index(p.stem)
        assert np.allclose(fr.scan_v[nb:], g["garment_vertices"][k])
    assert subj.info.outfit == "skirt"
    st = subject_stats(tmp_path / "subj")
    assert st["frames"] == 6 and st["max_garment_body_distance"] < 0.3
    assert set(st["max_distance_by_motion"]) == {"walk", "squat"}
    assert max(st["max_distance_by_motion"].values()) == st["max_garment_body_distance"]
    assert "hem_walk_ok" not in st and "snug_ok" not in st  # dress / tight only
    timing_frames = read_toml(tmp_path / "subj" / "synth_timing.toml")["warmup_frames"]
    assert timing_frames == 2 * (2 + 2 + 2)  # settle + blend + lead per motion
    assert st["garment_samples"] > 0 and st["inside_fraction"] < 0.02
    assert set(st["hem_motion"]) == {"walk", "squat"}


def test_garment_follows_the_rig_from_the_canonical_pose():
    """The Blender garment (Armature modifier only) matches the garment skinned by fite_core:
    it is unposed from the canonical pose into the rig's rest pose (legs included)."""
    import bpy
    import torch

    from fite_blender.headless import synth
    from fite_core.body.lbs import canonical_pose, relative_transforms, skin_points
    from fite_core.data.garments import GarmentConfig, make_garment
    from tests.helpers import evaluated_vertices, stand_in_body

    body = stand_in_body(0.04)
    g = make_garment(body, GarmentConfig(outfit="tight", resolution=0.06))
    synth.reset_scene()
    arm, body_mesh, keyframe = synth.build_rig(body)
    obj = synth._garment_object(g, body_mesh, arm, body)
    pose = np.tile(canonical_pose().numpy().reshape(1, 72), (2, 1))
    pose[1, 3:6] = [-0.6, 0.0, 0.0]  # L_hip flexed, the canonical spread gone
    pose[1, 12] = 0.8  # L_knee
    transl = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.2]], np.float32)
    keyframe(pose, transl)
    for f, (p, t) in enumerate(zip(pose, transl, strict=True)):
        bpy.context.scene.frame_set(f + 1)
        got = evaluated_vertices(obj)
        rel = relative_transforms(torch.as_tensor(p)[None], canonical_pose(),
                                  torch.as_tensor(body.joints), body.parents)
        want = skin_points(torch.as_tensor(g.vertices), torch.as_tensor(g.weights), rel,
                           torch.as_tensor(t)[None])[0].numpy()
        err = np.linalg.norm(got - want, axis=1)
        # weights under 1e-3 are not written as vertex groups: millimetres at most
        assert err.max() < 0.01 and err.mean() < 1e-3
