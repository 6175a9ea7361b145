"""The Scan panel in bpy background mode: a posed open body written as a PLY and imported with
Blender's own importer, Fit Body (``fite scan fit`` as a subprocess, waited for: modal timers
do not tick in background mode), the fitted body over the scan on its armature, the shape
sliders, Refit from an edited pose and shape, Write Subject, cancelling, bad input."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import SMALL_FIT_TOML

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.bpy


@pytest.fixture(scope="module")
def env(tmp_path_factory, open_body):
    """The registered extension (from the checkout) and the scan "person" imported from a
    PLY (metres, Z up) as the active object, with the small fit configuration set."""
    from fite_blender import addon
    from fite_core.body.lbs import pose_body
    from fite_core.geometry.axes import y_up_to_z_up
    from fite_core.geometry.ply import write_ply

    tmp = tmp_path_factory.mktemp("scan_panel")
    body = open_body.shaped({"height": 0.6})
    pose = np.zeros(72)
    pose[3 * 4] = 0.3  # L_knee bent
    pose[3 * 16 + 2], pose[3 * 17 + 2] = -0.6, 0.6  # arms lowered
    verts = pose_body(body, pose[None]).vertices[0].numpy()
    write_ply(tmp / "person.ply", y_up_to_z_up(verts).astype(np.float32), body.faces)
    (tmp / "fit.toml").write_text(SMALL_FIT_TOML)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    assert bpy.ops.wm.ply_import(filepath=str(tmp / "person.ply")) == {"FINISHED"}
    scan = bpy.context.active_object
    scan.name = "person"
    bpy.context.scene.fite_scan.config_path = str(tmp / "fit.toml")
    from fite_blender.addon import scan as scan_mod

    yield {"tmp": tmp, "scan": scan, "mod": scan_mod, "body": open_body}
    addon.unregister()


def _activate(obj):
    bpy.context.view_layer.objects.active = obj


def _world(obj) -> np.ndarray:
    """Evaluated vertices in Blender's world (Z up)."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    m = np.array(ev.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def _rig():
    mesh = bpy.data.objects["FITE Fitted Body"]
    return mesh.parent, mesh


def _fit_folders(env) -> list[Path]:
    root = env["mod"].session().root
    return sorted(root.glob("fit*")) if root is not None else []


def test_bad_input_is_reported_not_raised(env):
    s = bpy.context.scene.fite_scan
    _activate(None)
    with pytest.raises(RuntimeError, match="no active object: select the scan"):
        bpy.ops.fite.scan_fit()
    empty = bpy.data.objects.new("Marker", None)
    bpy.context.collection.objects.link(empty)
    _activate(empty)
    with pytest.raises(RuntimeError, match="'Marker' is an empty object, not a mesh"):
        bpy.ops.fite.scan_fit()
    # a standing flat plane passes the height check; fite refuses it, the UI says why
    bpy.ops.mesh.primitive_plane_add(size=1.7, rotation=(math.pi / 2, 0.0, 0.0))
    plane = bpy.context.active_object
    with pytest.raises(RuntimeError, match="'Plane': the scan is a single flat plane"):
        bpy.ops.fite.scan_fit()
    plane.scale = (100.0, 100.0, 100.0)  # centimetres in a metre scene
    with pytest.raises(RuntimeError, match="170 m tall along Z"):
        bpy.ops.fite.scan_fit()
    # the same failure on the UI's path (the modal operator's timer): an error report
    plane.scale = (1.0, 1.0, 1.0)
    op = _Modal(env["mod"], env["mod"].start_fit(bpy.context))
    deadline = time.time() + 60
    while (result := op.event("TIMER")) == {"RUNNING_MODAL"} and time.time() < deadline:
        time.sleep(0.1)
    assert result == {"CANCELLED"} and len(op.reports) == 1
    kind, text = op.reports[0]
    assert kind == {"ERROR"} and text.startswith("'Plane': the scan is a single flat plane")
    assert bpy.context.window_manager.fite_scan_status.message.startswith("failed: 'Plane'")
    for obj in (empty, plane):
        bpy.data.objects.remove(obj)
    assert s.result_dir == "" and "FITE Fitted Body" not in bpy.data.objects
    assert _fit_folders(env) == []  # the failed fit left nothing
    assert not bpy.context.window_manager.fite_scan_status.running


def test_fit_body_overlays_the_scan(env):
    from fite_core.geometry.ply import read_ply

    _activate(env["scan"])
    t0 = time.perf_counter()
    assert bpy.ops.fite.scan_fit() == {"FINISHED"}
    env["fit_s"] = time.perf_counter() - t0
    s = bpy.context.scene.fite_scan
    info = json.loads(s.summary)
    assert info["scans"] == ["person"] and info["per_scan"][0]["start"] != "given"
    arm, mesh = _rig()
    assert arm.type == "ARMATURE" and len(arm.data.bones) == 24
    assert mesh.type == "MESH" and mesh.get("fite_fitted_body")
    assert [m.type for m in mesh.modifiers] == ["ARMATURE"] and mesh.modifiers[0].object == arm
    assert bpy.context.active_object == env["scan"]  # the scan stays selected
    shown, scan = _world(mesh), _world(env["scan"])
    assert np.abs(shown.min(0) - scan.min(0)).max() < 0.05
    assert np.abs(shown.max(0) - scan.max(0)).max() < 0.05
    # exactly the body fite wrote over the exported file (world space, metres)
    written = np.asarray(read_ply(Path(s.result_dir) / "fitted" / "person.ply").vertices)
    assert np.abs(shown - written).max() < 1e-4 and info["overlay_m"] < 1e-4
    # one slider per shape parameter, with the body's names, bounds and the fitted values
    space = env["body"].shape_space
    assert [i.name for i in s.shape] == list(space.names)
    np.testing.assert_allclose([(i.lo, i.hi) for i in s.shape], space.bounds)
    np.testing.assert_allclose([i.value for i in s.shape], [info["shape"][n] for n in space.names],
                               atol=1e-5)
    status = bpy.context.window_manager.fite_scan_status
    assert not status.running and "cm from the scan" in status.message


def test_posing_a_bone_moves_the_body(env):
    from mathutils import Quaternion

    arm, mesh = _rig()
    before = _world(mesh)
    bone = arm.pose.bones["L_elbow"]
    saved = bone.rotation_quaternion.copy()
    bone.rotation_quaternion = Quaternion((0.0, 0.0, 1.0), 0.8) @ saved
    bpy.context.view_layer.update()
    moved = np.linalg.norm(_world(mesh) - before, axis=1)
    assert moved.max() > 0.05  # the forearm followed
    assert np.median(moved) < 1e-6  # the rest did not
    bone.rotation_quaternion = saved
    bpy.context.view_layer.update()
    assert np.abs(_world(mesh) - before).max() < 1e-5


def test_slider_reshapes_live_and_keeps_the_pose(env):
    from fite_blender.addon.armature import read_pose

    s = bpy.context.scene.fite_scan
    arm, mesh = _rig()
    pose0, transl0 = read_pose(arm)
    height0 = np.ptp(_world(mesh)[:, 2])
    item = s.shape["height"]
    item.value = min(item.value + 0.1, item.hi)
    bpy.context.view_layer.update()
    assert np.ptp(_world(mesh)[:, 2]) > height0 + 0.03
    values = [i.value for i in s.shape]
    want = env["body"].shaped(values).scaled(s.scale)
    rest = np.empty(len(mesh.data.vertices) * 3, np.float32)
    mesh.data.vertices.foreach_get("co", rest)
    assert np.abs(rest.reshape(-1, 3) - want.vertices).max() < 1e-5
    heads = np.array([arm.data.bones[n].head_local for n in want.joint_names])
    assert np.abs(heads - want.joints).max() < 1e-5  # the bones moved with the shape
    pose1, transl1 = read_pose(arm)
    assert np.abs(pose1 - pose0).max() < 1e-4 and np.abs(transl1 - transl0).max() < 1e-5
    item.value = 10.0
    assert item.value == pytest.approx(item.hi)  # clamped to the body's range
    # while the armature is in Pose Mode (editing the pose), a slider keeps it there
    _activate(arm)
    bpy.ops.object.mode_set(mode="POSE")
    item.value = item.hi - 0.05
    assert bpy.context.mode == "POSE" and bpy.context.active_object == arm
    rest = np.empty(len(mesh.data.vertices) * 3, np.float32)
    mesh.data.vertices.foreach_get("co", rest)
    want = env["body"].shaped([i.value for i in s.shape]).scaled(s.scale)
    assert np.abs(rest.reshape(-1, 3) - want.vertices).max() < 1e-5
    bpy.ops.object.mode_set(mode="OBJECT")
    _activate(env["scan"])
    item.value = item.hi - 0.02
    assert s.shape["height"].value != s.shape["height"].fitted


def test_refit_starts_from_the_edited_state(env):
    from fite_blender.addon.armature import read_pose
    from fite_core.fileio import load_npz

    s = bpy.context.scene.fite_scan
    arm, mesh = _rig()
    arm.pose.bones["R_knee"].rotation_quaternion = (math.cos(0.2), math.sin(0.2), 0.0, 0.0)
    bpy.context.view_layer.update()
    pose, transl = read_pose(arm)
    shape = [i.value for i in s.shape]
    first = Path(s.result_dir)
    _activate(arm)  # editing the pose: the scan fitted last is used
    assert bpy.ops.fite.scan_refit() == {"FINISHED"}
    info = json.loads(s.summary)
    assert info["per_scan"][0]["start"] == "given"
    start = load_npz(Path(s.result_dir).parent / "start.npz")
    assert [str(n) for n in start["names"]] == ["person"]
    np.testing.assert_allclose(start["pose"][0], pose, atol=1e-5)
    np.testing.assert_allclose(start["transl"][0], transl, atol=1e-5)
    np.testing.assert_allclose(start["shape"], shape, atol=1e-6)
    assert not first.exists() and Path(s.result_dir).is_dir()  # the older fit is dropped
    assert _rig() == (arm, mesh)  # updated in place, no second body
    assert sorted(o.name for o in bpy.data.objects if o.name.startswith("FITE Fitted")) == \
        ["FITE Fitted Body", "FITE Fitted Body Rig"]
    assert np.abs(_world(mesh).min(0) - _world(env["scan"]).min(0)).max() < 0.05
    _activate(env["scan"])


def test_write_subject(env):
    from fite_core.data.subject import open_subject

    s = bpy.context.scene.fite_scan
    dest = env["tmp"] / "me"
    s.subject_out = str(dest)
    assert bpy.ops.fite.scan_write_subject() == {"FINISHED"}
    sub = open_subject(dest)
    assert sub.info.name == "me" and sub.info.body == "open"
    frames = [sub.load_frame(p) for p in sub.frame_paths("train")]
    assert [f.name for f in frames] == ["person"]
    arm, mesh = _rig()
    rest = np.empty(len(mesh.data.vertices) * 3, np.float32)
    mesh.data.vertices.foreach_get("co", rest)
    assert np.abs(sub.load_body().vertices - rest.reshape(-1, 3)).max() < 1e-4
    assert bpy.context.scene.fite.subject_dir == str(dest)  # ready for the Training panel
    assert bpy.ops.fite.scan_write_subject() == {"FINISHED"}  # an earlier fit: replaced
    assert open_subject(dest).info.name == "me"
    other = env["tmp"] / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError, match="holds something else than a fit"):
        bpy.ops.fite.scan_write_subject(directory=str(other))
    assert (other / "notes.txt").read_text() == "mine"
    with pytest.raises(RuntimeError, match="relative to the .blend file: save the file first"):
        bpy.ops.fite.scan_write_subject(directory="//subject/")


class _Modal:
    """The UI path of Fit Body without a window: the operator's own ``modal`` and helpers on
    a stand-in instance, fed timer and key events by hand (background mode has no event
    loop)."""

    def __init__(self, mod, job):
        self._job, self._timer, self.refit, self.reports = job, None, False, []
        self.what, self.cancelled_note = mod._FitOperator.what, mod._FitOperator.cancelled_note
        for name in ("modal", "_stop", "stop_job", "job_update", "job_cancel", "job_finish",
                     "job_status"):
            setattr(self, name, getattr(mod._FitOperator, name).__get__(self))

    def report(self, kind, text):
        self.reports.append((set(kind), text))

    def event(self, kind):
        return self.modal(bpy.context, type("Event", (), {"type": kind, "value": "PRESS"})())


def test_esc_and_cancel_keep_the_previous_result(env):
    mod = env["mod"]
    s = bpy.context.scene.fite_scan
    before = s.result_dir
    status = bpy.context.window_manager.fite_scan_status
    _activate(env["scan"])
    op = _Modal(mod, mod.start_fit(bpy.context))
    job = op._job
    assert mod.fit_running() and not bpy.ops.fite.scan_fit.poll()
    deadline = time.time() + 60
    while job.running() and time.time() < deadline:  # timer ticks until the bar shows
        assert op.event("TIMER") == {"RUNNING_MODAL"}
        if status.message.startswith("fitting"):
            break
        time.sleep(0.1)
    assert job.running() and status.running and status.total > 0, status.message
    assert op.event("MOUSEMOVE") == {"PASS_THROUGH"}  # Blender stays usable meanwhile
    assert op.event("ESC") == {"CANCELLED"}
    assert not job.running() and not job.folder.exists() and not mod.fit_running()
    assert op.reports == [({"WARNING"}, "fit cancelled; the previous result is kept")]
    assert s.result_dir == before and Path(before).is_dir()
    assert status.message == "cancelled" and not status.running
    # the Cancel Fit button does the same
    job = mod.start_fit(bpy.context)
    assert bpy.ops.fite.scan_cancel() == {"FINISHED"}
    assert not job.running() and not job.folder.exists() and s.result_dir == before
    assert bpy.ops.fite.scan_cancel() == {"CANCELLED"}  # a warning: no fit is running


class Recorder:
    """A stand-in for ``UILayout`` that records what a panel draws, as text lines."""

    def __init__(self, lines, depth=0):
        self.lines, self.depth, self.enabled = lines, depth, True

    def _child(self, kind):
        self.lines.append("  " * self.depth + f"[{kind}]")
        return Recorder(self.lines, self.depth + 1)

    def row(self, **_):
        return self._child("row")

    def column(self, **_):
        return self._child("column")

    def box(self):
        return self._child("box")

    def label(self, text="", icon="NONE"):
        self.lines.append("  " * self.depth + f"label: {text}")

    def prop(self, data, name, text="", **_):
        self.lines.append("  " * self.depth + f"prop: {text or name} = {getattr(data, name)!r}")

    def operator(self, idname, text="", icon="NONE"):
        self.lines.append("  " * self.depth + f"button: {idname}")
        return type("Props", (), {})()


def _draw(env) -> str:
    from fite_blender.addon import panels

    lines: list[str] = []
    panels.FITE_PT_scan.draw(type("P", (), {"layout": Recorder(lines)})(), bpy.context)
    return "\n".join(lines)


def test_panel_draws(env, capsys):
    _activate(env["scan"])
    text = _draw(env)
    with capsys.disabled():
        print(f"\n== FITE > Scan (fit {env.get('fit_s', 0):.1f} s)\n{text}")
    assert "label: Scan: person (" in text and "button: fite.scan_fit" in text
    assert "button: fite.scan_refit" in text and "button: fite.scan_write_subject" in text
    for name in env["body"].shape_space.names:
        assert f"prop: {name} = " in text
    empty = bpy.data.objects.new("Marker", None)
    bpy.context.collection.objects.link(empty)
    _activate(empty)
    assert "label: Select the scan: a mesh object" in _draw(env)
    bpy.data.objects.remove(empty)
    _activate(env["scan"])


def test_make_avatar_loads_on_the_fitted_armature_and_bakes(env, tiny_avatar, tmp_path):
    """Make Avatar on the fitted scan (tiny profile, the tiny avatar as the prior): the avatar
    appears on the fitted armature, becomes the Avatar panel's run, and an imported motion
    drives it through Load Avatar and Bake (PC2)."""
    from fite_blender.addon import operators
    from fite_core.avatar.model import Avatar
    from fite_core.geometry.pointcache import read_pc2
    from fite_core.motion.builtin import procedural_motion
    from fite_core.motion.files import save_amass_npz

    s = bpy.context.scene.fite_scan
    assert s.result_dir, "needs the fit of the earlier tests"
    s.prior_dir, s.avatar_profile = str(tiny_avatar.run), "tiny"
    out = tmp_path / "avatar"
    # the scan has vertex colours: red above its middle height, blue below
    from fite_blender.addon.avatar_object import avatar_colours, avatar_points

    scan_mesh = env["scan"].data
    co = np.empty(len(scan_mesh.vertices) * 3, np.float32)
    scan_mesh.vertices.foreach_get("co", co)
    world = np.asarray(env["scan"].matrix_world, dtype=np.float64)
    z = (co.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3])[:, 2]
    middle = float(np.median(z))
    red = (z > middle)[:, None]
    col = scan_mesh.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
    col.data.foreach_set("color", np.where(red, [[1.0, 0, 0, 1]], [[0, 0, 1.0, 1]])
                         .astype(np.float32).reshape(-1))
    t0 = time.perf_counter()
    assert bpy.ops.fite.scan_avatar(directory=str(out)) == {"FINISHED"}
    env["avatar_s"] = time.perf_counter() - t0
    obj = bpy.data.objects["FITE Scan Avatar"]
    arm, _ = _rig()
    assert obj.parent == arm and obj["fite_run_dir"] == str(out)
    rgba = avatar_colours(obj)
    assert rgba is not None and "coloured from the scan" in \
        bpy.context.window_manager.fite_scan_avatar_status.message
    m = np.asarray(obj.matrix_world, dtype=np.float64)
    az = (avatar_points(obj) @ m[:3, :3].T + m[:3, 3])[:, 2]
    top, bottom = az > middle + 0.1, az < middle - 0.1
    assert rgba[top, 0].mean() > 0.9 and rgba[bottom, 2].mean() > 0.9
    assert bpy.context.scene.fite.run_dir == str(out)
    assert (out / "subject" / "subject.toml").is_file() and (out / "checkpoint.pt").is_file()
    assert Avatar.load(out).subjects == ["subject"]
    # an imported motion drives it: Load Avatar on the motion's armature, then Bake
    motion = tmp_path / "walk.npz"
    save_amass_npz(motion, procedural_motion("walk", 6, fps=30.0),
                   root_joint=env["body"].joints[0])
    walker = operators.import_motion(bpy.context, motion, "open")
    moved = operators.load_avatar_onto(bpy.context, out, walker, "POINTS")
    np.testing.assert_allclose(avatar_colours(moved), rgba, atol=1e-6)  # kept in the run
    assert bpy.ops.fite.bake(object=moved.name, directory=str(tmp_path / "bake"),
                             frame_start=1, frame_end=4, name="Walk") == {"FINISHED"}
    frames = read_pc2(tmp_path / "bake" / "Walk.pc2")
    assert frames.shape[0] == 4 and np.abs(frames[3] - frames[0]).max() > 1e-3


def test_make_avatar_refuses_another_fits_folder(env, tmp_path):
    other = tmp_path / "taken"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError, match="holds other files"):
        bpy.ops.fite.scan_avatar(directory=str(other))
    assert (other / "notes.txt").read_text() == "mine"


def test_avatar_folder_of_another_fit_is_refused(env, tmp_path):
    from fite_blender.addon.scan_avatar import prepare_folder

    fits = []
    for i in range(2):
        fit = tmp_path / f"fit{i}"
        fit.mkdir()
        (fit / "fit.npz").write_bytes(bytes([i]) * 8)
        fits.append(fit)
    out = tmp_path / "avatar"
    assert prepare_folder(fits[0], out) == out / "subject"
    assert prepare_folder(fits[0], out) == out / "subject"  # the same fit: resumed
    with pytest.raises(ValueError, match="the avatar of another fit"):
        prepare_folder(fits[1], out)
    assert (out / "subject" / "fit.npz").read_bytes() == bytes([0]) * 8
