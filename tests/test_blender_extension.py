"""The Blender extension end to end, in bpy background mode (one Blender session).

Build the zip, install and enable it with Blender's own installer into a temporary user
profile, import an AMASS motion, load a tiny avatar, step frames against fite_core, bake to
PC2, draw the panels into a recording layout, render one frame with Cycles, disable the
extension and check nothing of it remains (and the baked object still plays).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.bpy

import bpy  # noqa: E402  (the bpy module, installed with the [blender] extra)

PKG = "bl_ext.user_default.fite"
FRAMES = 10


def make_tiny_run(root: Path) -> Path:
    """An untrained tiny-profile stage-two run, built through fite_core.avatar_train."""
    import torch

    from fite_core.avatar.config import profile_config
    from fite_core.avatar.train import Trainer, save_checkpoint
    from fite_core.body.files import load_body
    from fite_core.fileio import save_config
    from fite_core.template.package import template_from_body

    run = root / "run"
    (run / "templates").mkdir(parents=True)
    tpl = template_from_body(load_body("open"), 400, seed=0)
    tpl.save(run / "templates" / "s.npz")
    cfg = profile_config("tiny")
    save_config(cfg, run / "config.toml")
    trainer = Trainer(cfg, run, [{"name": "s", "template": "templates/s.npz"}], [tpl],
                      torch.device("cpu"))
    save_checkpoint(run / "checkpoint.pt", trainer.state_dict())
    return run


def _set_user_resources(value: str | None) -> None:
    """Point Blender's user profile at ``value`` and run Blender's own repository-update
    handlers around the change (as a change of repository directory in the preferences
    does), so the ``bl_ext`` modules and the extension cache follow."""
    import addon_utils

    for fn in list(bpy.app.handlers._extension_repos_update_pre):
        fn()
    if value is None:
        os.environ.pop("BLENDER_USER_RESOURCES", None)
    else:
        os.environ["BLENDER_USER_RESOURCES"] = value
    for fn in list(bpy.app.handlers._extension_repos_update_post):
        fn()
    addon_utils._initialize_extensions_site_packages(
        extensions_directory=bpy.utils.user_resource("EXTENSIONS"), create=True)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from fite_blender.extension_cli import build_extension
    from fite_core.body.files import load_body
    from fite_core.motion.builtin import procedural_motion
    from fite_core.motion.files import save_amass_npz

    tmp = tmp_path_factory.mktemp("blext")
    old = os.environ.get("BLENDER_USER_RESOURCES")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    # A temporary user profile. Blender reads the variable on each lookup; its repository
    # modules (bl_ext.user_default) and the wheels' site-packages were set up at import, so
    # re-run Blender's own repository update around the change (what a preferences change of
    # a repository directory triggers).
    _set_user_resources(str(tmp / "profile"))
    assert bpy.utils.user_resource("EXTENSIONS").startswith(str(tmp))
    zip_path = build_extension(tmp / "dist")
    res = bpy.ops.extensions.package_install_files(repo="user_default", filepath=str(zip_path),
                                                   enable_on_install=True)
    body = load_body("open")
    seq = procedural_motion("walk", FRAMES, fps=30.0)
    motion = tmp / "walk_amass.npz"
    save_amass_npz(motion, seq, root_joint=body.joints[0])
    info = {"tmp": tmp, "zip": zip_path, "install": res, "motion": motion, "seq": seq,
            "body": body, "run": make_tiny_run(tmp)}
    yield info
    if PKG in bpy.context.preferences.addons:
        bpy.ops.preferences.addon_disable(module=PKG)
    _set_user_resources(old)


def ext():
    return sys.modules[PKG]


def test_zip_layout(env):
    with zipfile.ZipFile(env["zip"]) as zf:
        names = set(zf.namelist())
        manifest = zf.read("blender_manifest.toml").decode()
    assert {"blender_manifest.toml", "__init__.py", "operators.py", "panels.py",
            "preferences.py", "avatar_object.py", "bake.py", "armature.py"} <= names
    assert "commands.py" not in names and not any("__pycache__" in n for n in names)
    wheels = [n for n in names if n.startswith("wheels/") and n.endswith(".whl")]
    assert wheels == ["wheels/fite_core-0.1.0-py3-none-any.whl"]
    assert 'wheels = ["./wheels/fite_core-0.1.0-py3-none-any.whl"]' in manifest
    with zipfile.ZipFile(env["zip"]) as zf, zipfile.ZipFile(zf.open(wheels[0])) as whl:
        inner = set(whl.namelist())
    assert "fite_core/body/lbs.py" in inner and "fite_core/assets/open_body.npz" in inner
    assert "fite_core-0.1.0.dist-info/RECORD" in inner


def test_installed_enabled_with_dependencies(env):
    assert env["install"] == {"FINISHED"}
    assert PKG in bpy.context.preferences.addons
    ext_dir = Path(bpy.utils.user_resource("EXTENSIONS")) / "user_default" / "fite"
    assert (ext_dir / "blender_manifest.toml").exists()
    assert Path(ext().__file__).parent == ext_dir
    site = Path(bpy.utils.user_resource("EXTENSIONS")) / ".local" / "lib"
    assert list(site.glob("python3.*/site-packages/fite_core/body/lbs.py")), "wheel not unpacked"
    status = {d.module: d for d in sys.modules[PKG + ".preferences"].dependency_status()}
    assert set(status) >= {"torch", "numpy", "scipy", "trimesh", "fite_core"}
    assert all(d.found and d.version for d in status.values()), status
    own = sys.modules[PKG + ".preferences"].site_packages_dir()
    assert str(own).startswith(str(env["tmp"])) and own.name == "site-packages"
    for op in ("import_motion", "load_avatar", "bake", "train_start", "train_cancel"):
        assert hasattr(bpy.types, f"FITE_OT_{op}"), op


def _bone_z(arm, name):
    return (arm.matrix_world @ arm.pose.bones[name].head).copy()


def test_import_amass_motion(env):
    res = bpy.ops.fite.import_motion(filepath=str(env["motion"]))
    assert res == {"FINISHED"}
    scene = bpy.context.scene
    arm = scene.fite.armature
    assert arm is not None and arm.type == "ARMATURE"
    assert len(arm.data.bones) == 24
    assert (scene.frame_start, scene.frame_end) == (1, FRAMES)
    assert scene.render.fps == 30
    for f in (1, FRAMES // 2):
        scene.frame_set(f)
        head, ankle = _bone_z(arm, "head"), _bone_z(arm, "L_ankle")
        assert head.z > ankle.z + 1.0
        # faces -Y: toes ahead of the ankles, the body's left on +X
        assert _bone_z(arm, "L_foot").y < ankle.y
        assert _bone_z(arm, "L_hip").x > _bone_z(arm, "R_hip").x
    scene.frame_set(1)
    mesh_obj = next(o for o in scene.objects if o.type == "MESH" and o.parent == arm)
    dg = bpy.context.evaluated_depsgraph_get()
    me = mesh_obj.evaluated_get(dg).to_mesh()
    zs = np.array([(mesh_obj.matrix_world @ v.co).z for v in me.vertices])
    mesh_obj.evaluated_get(dg).to_mesh_clear()
    assert abs(zs.min()) < 1e-3  # stands on the ground plane
    env["arm"] = arm.name


def _expected(env, frame, mode="POINTS"):
    from fite_core.avatar.model import Avatar

    seq_y = env.setdefault("seq_y", None)
    if seq_y is None:
        from fite_core.motion.files import load_motion

        seq_y = load_motion(env["motion"]).to_y_up(env["body"].joints[0])
        env["seq_y"] = seq_y
    av = env.setdefault("avatar_ref", Avatar.load(env["run"]))
    p, t = seq_y.poses[frame - 1:frame], seq_y.transl[frame - 1:frame]
    if mode == "MESH":
        return av.pose_mesh(p, t)[0], None
    pts, nrm = av.pose(p, t)
    return pts[0], nrm[0]


def _mesh_co(obj):
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def test_live_avatar_follows_pose_and_caches(env):
    scene = bpy.context.scene
    res = bpy.ops.fite.load_avatar(directory=str(env["run"]), armature=env["arm"],
                                   mode="POINTS")
    assert res == {"FINISHED"}
    obj = bpy.context.scene.objects["FITE Avatar"]
    assert obj.parent.name == env["arm"] and obj.modifiers[0].type == "NODES"
    live = sys.modules[PKG + ".avatar_object"].live_avatar(obj)
    for f in (3, 7):
        scene.frame_set(f)
        pts, nrm = _expected(env, f)
        assert np.abs(_mesh_co(obj) - pts).max() < 2e-4
        got_n = np.empty(pts.size, np.float32)
        obj.data.attributes["fite_normal"].data.foreach_get("vector", got_n)
        assert np.abs(got_n.reshape(-1, 3) - nrm).max() < 2e-3
    # the points really render: the evaluated object is a point cloud of the same points
    dg = bpy.context.evaluated_depsgraph_get()
    geo = obj.evaluated_get(dg).evaluated_geometry()
    assert geo.pointcloud is not None and len(geo.pointcloud.points) == len(pts)
    misses = live.misses
    scene.frame_set(3)
    assert live.misses == misses and live.hits >= 1  # scrubbing back: from the cache
    assert np.abs(_mesh_co(obj) - _expected(env, 3)[0]).max() < 2e-4
    env["avatar_obj"] = obj.name


def test_mesh_mode_matches_pose_mesh(env):
    scene = bpy.context.scene
    assert bpy.ops.fite.load_avatar(directory=str(env["run"]), armature=env["arm"],
                                    mode="MESH") == {"FINISHED"}
    obj = bpy.context.active_object if bpy.context.active_object else None
    obj = next(o for o in scene.objects if o.get("fite_mode") == "MESH")
    scene.frame_set(5)
    verts, _ = _expected(env, 5, "MESH")
    assert len(obj.data.polygons) == len(env["avatar_ref"].mesh_faces)
    assert np.abs(_mesh_co(obj) - verts).max() < 2e-4
    bpy.data.objects.remove(obj)


def test_bake_pc2(env):
    from fite_core.geometry.pointcache import read_pc2

    bake_dir = env["tmp"] / "bake"
    res = bpy.ops.fite.bake(object=env["avatar_obj"], directory=str(bake_dir), frame_start=2,
                            frame_end=6, name="Baked", ply=True, alembic=True)
    assert res == {"FINISHED"}
    frames = read_pc2(bake_dir / "Baked.pc2")
    assert frames.shape[0] == 5
    for i, f in enumerate(range(2, 7)):
        assert np.abs(frames[i] - _expected(env, f)[0]).max() < 2e-4
    assert len(list((bake_dir / "Baked_ply").glob("*.ply"))) == 5
    assert (bake_dir / "Baked.abc").stat().st_size > 0
    baked = bpy.data.objects["Baked"]
    assert baked.modifiers[0].type == "MESH_CACHE" and "fite_uid" not in baked
    env["pc2"] = frames


class Recorder:
    """A stand-in for ``UILayout`` that records what a panel draws, as text lines."""

    def __init__(self, lines, depth=0):
        self.lines, self.depth = lines, depth
        self.enabled = True

    def _add(self, text):
        self.lines.append("  " * self.depth + text)

    def _child(self, kind):
        self._add(f"[{kind}]")
        return Recorder(self.lines, self.depth + 1)

    def row(self, **_):
        return self._child("row")

    def column(self, **_):
        return self._child("column")

    def box(self):
        return self._child("box")

    def grid_flow(self, **_):
        return self._child("grid")

    def label(self, text="", icon="NONE"):
        self._add(f"label: {text}" + (f" ({icon})" if icon != "NONE" else ""))

    def prop(self, data, name, **_):
        self._add(f"prop: {name} = {getattr(data, name)!r}")

    def operator(self, idname, text="", icon="NONE"):
        self._add(f"button: {idname}" + (f" '{text}'" if text else ""))
        return type("Props", (), {})()

    def template_icon(self, icon_value=0, scale=1.0):
        self._add(f"image: icon {icon_value}")


def test_panels_draw(env, capsys):
    scene = bpy.context.scene
    bpy.context.view_layer.objects.active = scene.objects[env["avatar_obj"]]
    panels = sys.modules[PKG + ".panels"]
    text = {}
    for cls in panels.CLASSES:
        lines = []
        cls.draw(type("P", (), {"layout": Recorder(lines)})(), bpy.context)
        text[cls.bl_label] = lines
        assert cls.bl_category == "FITE" and cls.bl_region_type == "UI"
    with capsys.disabled():
        for label, lines in text.items():
            print(f"\n== FITE > {label}\n" + "\n".join(lines))
    joined = {k: "\n".join(v) for k, v in text.items()}
    assert "button: fite.import_motion" in joined["Motion"]
    assert "button: fite.load_avatar" in joined["Avatar"] and "cache" in joined["Avatar"]
    assert "button: fite.bake" in joined["Bake"]
    assert "button: fite.train_start" in joined["Training"]
    assert "button: fite.posmaps" in joined["Template Inspection"]
    assert "Missing" not in "".join(joined.values())


def test_training_log_timer_and_cancel(env):
    ops = sys.modules[PKG + ".operators"]
    prefs = sys.modules[PKG + ".preferences"]
    run = env["tmp"] / "fake_run"
    run.mkdir()
    lines = [{"step": s, "total": 4, "loss": 1.0 / s, "time": 0.1 * s} for s in (1, 2, 3, 4)]
    lines.append({"event": "done"})
    script = ("import json,sys,time\nfrom pathlib import Path\n"
              f"recs = json.loads({json.dumps(json.dumps(lines))})\n"
              f"p = Path({str(run / 'log.jsonl')!r})\n"
              "for r in recs:\n    open(p, 'a').write(json.dumps(r) + '\\n')\n")
    proc = subprocess.Popen([sys.executable, "-c", script])
    proc.wait(timeout=30)
    prefs.runtime().training = ops.TrainingJob(proc, run, run / "console.log", 0.0)
    assert ops.poll_training() is None  # finished: the timer stops
    st = bpy.context.window_manager.fite_train
    assert (st.step, st.total, st.running) == (4, 4, False)
    assert abs(st.loss - 0.25) < 1e-6 and st.message.startswith("done")
    assert bpy.data.images["FITE Loss"].size[:] == (256, 128)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    prefs.runtime().training = ops.TrainingJob(sleeper, run, run / "console.log", 0.0)
    assert bpy.ops.fite.train_cancel() == {"FINISHED"}
    assert sleeper.poll() is not None


def test_render_one_frame(env):
    from fite_blender.batch import setup_render

    scene = bpy.context.scene
    setup_render(scene, 64, 4)
    scene.render.film_transparent = True
    scene.frame_set(4)
    out = env["tmp"] / "render.png"
    scene.render.filepath = str(out)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(out))
    px = np.array(img.pixels[:], np.float32).reshape(img.size[1], img.size[0], 4)
    covered = px[..., 3] > 0.5
    assert 0.01 < covered.mean() < 0.6  # the figure is there, not everywhere
    keep = Path(os.environ.get("FITE_TEST_ARTIFACTS", env["tmp"]))
    keep.mkdir(parents=True, exist_ok=True)
    (keep / "fite_render_frame4.png").write_bytes(out.read_bytes())


def test_disable_leaves_nothing_and_bake_plays(env):
    handlers = bpy.app.handlers
    bpy.ops.preferences.addon_disable(module=PKG)
    assert PKG not in bpy.context.preferences.addons
    for lst in (handlers.frame_change_post, handlers.load_post, handlers.depsgraph_update_post):
        assert not [h for h in lst if getattr(h, "__module__", "").startswith(PKG)]
    for mod in ("operators", "preferences"):
        m = sys.modules.get(f"{PKG}.{mod}")
        for fn in ("poll_training", "_poll_installer"):
            if m is not None and hasattr(m, fn):
                assert not bpy.app.timers.is_registered(getattr(m, fn))
    leftovers = [n for n in dir(bpy.types) if n.startswith(("FITE_OT_", "FITE_PT_", "Fite"))]
    assert leftovers == []
    assert not hasattr(bpy.types.Scene, "fite")
    # the baked copy plays back without the extension
    scene = bpy.context.scene
    baked = bpy.data.objects["Baked"]
    baked.modifiers["FITE Points"].show_viewport = False
    scene.frame_set(4)
    dg = bpy.context.evaluated_depsgraph_get()
    me = baked.evaluated_get(dg).to_mesh()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    baked.evaluated_get(dg).to_mesh_clear()
    assert np.abs(co.reshape(-1, 3) - env["pc2"][2]).max() < 1e-5


def test_batch_errors_give_one_line(env, tmp_path):
    r = subprocess.run([sys.executable, "-m", "fite_blender.batch", "--avatar",
                        str(tmp_path / "nope"), "--motion", str(env["motion"]), "--out",
                        str(tmp_path / "x.blend")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("fite_blender.batch: error")]
    assert len(err) == 1 and "nope" in err[0]
