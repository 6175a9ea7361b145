"""The cloth-simulated benchmark: tiny simulations in the bpy module (stand-in body, and the
open body shaped by ``fite synth --shape``)."""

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
    # without a shape, subject.toml is what it always was, with an empty [shape] table
    import bpy

    from fite_core.data.subject import SUBJECT_FILE, SubjectInfo
    from fite_core.fileio import toml_text

    notes = (f"fite synth: Blender {bpy.app.version_string} cloth, motions walk,squat, "
             "held out squat")
    want = toml_text(SubjectInfo(name="subj", body="body.npz", outfit="skirt", fps=30.0,
                                 notes=notes))
    assert (tmp_path / "subj" / SUBJECT_FILE).read_text("utf-8") == want
    assert subj.info.shape == {} and read_toml(tmp_path / "subj" / SUBJECT_FILE)["shape"] == {}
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


def test_shaped_subject_from_the_command_line(tmp_path, capsys, open_body):
    """``fite synth --tiny --shape ...``: the garment, the simulation and every frame are on
    the shaped open body, which the subject records and loads back."""
    import igl
    import torch

    from fite_core.body.lbs import pose_body
    from fite_core.data.subject import open_subject
    from fite_core.data.synthetic import subject_stats
    from fite_core.fileio import load_npz, read_toml
    from fite_core.geometry.mesh import winding_numbers
    from tests.helpers import cli_json

    root = tmp_path / "short_heavy"
    out = cli_json(capsys, ["synth", "--tiny", "--quiet", "--outfit", "tight",
                            "--shape", "height=0.3,weight=0.8", "--motions", "walk,arms_down",
                            "--frames", "2", "--points", "500", "--out", str(root)])
    want = open_body.shaped({"height": 0.3, "weight": 0.8})
    full = dict(zip(open_body.shape_space.names, want.shape_values.tolist(), strict=True))
    assert out["shape"] == full and out["frames"] == 4
    subj = open_subject(root)
    assert subj.info.body == "open" and subj.info.shape == full
    assert read_toml(root / "synth.toml")["shape"] == full
    body = subj.load_body()
    assert body.fingerprint() == want.fingerprint() != open_body.fingerprint()
    nb = int(load_npz(root / "garment.npz")["body_vertex_count"])
    assert nb == want.num_vertices
    frames = [subj.load_frame(p) for s in ("train", "test") for p in subj.frame_paths(s)]
    assert len(frames) == 4
    for fr in frames:
        pose, transl = torch.as_tensor(fr.pose)[None], torch.as_tensor(fr.transl)[None]
        shaped = pose_body(want, pose, transl)
        default = pose_body(open_body, pose, transl)
        assert np.allclose(fr.scan_v[:nb], shaped.vertices[0].numpy(), atol=1e-4)
        # the suit lies 1 cm off the shaped body; on the default body it would not fit
        suit = fr.scan_v[nb:].astype(np.float64)
        fit = {}
        for key, posed, faces in (("shaped", shaped, want.faces),
                                  ("default", default, open_body.faces)):
            bv = posed.vertices[0].numpy().astype(np.float64)
            d = np.sqrt(igl.point_mesh_squared_distance(suit, bv, faces)[0])
            fit[key] = (d.mean(), (winding_numbers(bv, faces, suit) > 0.5).mean())
        assert fit["shaped"][0] < 0.02 and fit["shaped"][1] < 0.05, fit
        assert fit["default"][0] > 1.5 * fit["shaped"][0], fit
        assert fit["default"][1] > 0.1, fit  # ...and the default body cuts through it
        # the suit's collar sits at the shaped body's neck, 14 cm under the default one's
        top = suit[:, 1].max()
        neck_shaped = float(shaped.joints[0, 12, 1])
        neck_default = float(default.joints[0, 12, 1])
        assert abs(top - neck_shaped) < 0.06 and neck_default - top > 0.08
    st = subject_stats(root)
    assert st["max_distance_ok"] and st["inside_ok"] and st["snug_ok"]


def test_shape_is_checked_before_blender_starts(tmp_path, capsys):
    from tests.helpers import cli_error

    for text, field in (("height=0.9", "'--shape.height'"), ("size=0.5", "'--shape.size'"),
                        ("0.5,0.5", "'--shape'")):
        err = cli_error(capsys, ["synth", "--tiny", "--shape", text,
                                 "--out", str(tmp_path / "x")])
        assert f"field {field}" in err, err
    assert "outside its range" in cli_error(
        capsys, ["synth", "--shape", "height=0.05", "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()
