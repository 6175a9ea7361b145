"""The Blender extension end to end, in bpy background mode (one Blender session).

Build the zip, check it with Blender's own validator, install and enable it with Blender's
own installer into a temporary user profile, import every zipped module under the package
name Blender gives it in a process that cannot see this checkout, import an AMASS motion,
load a tiny avatar and the shipped one from the installed wheel, step frames against
fite_core, bake to PC2, run the inspection operators, draw the panels into a recording
layout, render one frame with Cycles, disable the extension and check nothing of it remains
(and the baked object still plays).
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

from tests.helpers import untrained_avatar_run

pytestmark = pytest.mark.bpy

import bpy  # noqa: E402  (the bpy module, installed with the [blender] extra)

PKG = "bl_ext.user_default.fite"
FRAMES = 10
REPO = Path(__file__).resolve().parents[2]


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
def env(tmp_path_factory, open_body):
    from fite_blender.headless.extension_cli import build_extension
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
    body = open_body
    seq = procedural_motion("walk", FRAMES, fps=30.0)
    motion = tmp / "walk_amass.npz"
    save_amass_npz(motion, seq, root_joint=body.joints[0])
    info = {"tmp": tmp, "zip": zip_path, "install": res, "motion": motion, "seq": seq,
            "body": body, "run": untrained_avatar_run(tmp)}
    yield info
    if PKG in bpy.context.preferences.addons:
        bpy.ops.preferences.addon_disable(module=PKG)
    _set_user_resources(old)


def ext():
    return sys.modules[PKG]


def ext_site_packages() -> Path:
    """Where Blender unpacked the extension's wheels (the extensions' shared site-packages)."""
    site = Path(bpy.utils.user_resource("EXTENSIONS")) / ".local" / "lib"
    found = sorted(site.glob("python3.*/site-packages"))
    assert found, f"no site-packages under {site}"
    return found[0]


def test_zip_layout(env):
    addon = REPO / "fite_blender" / "addon"
    with zipfile.ZipFile(env["zip"]) as zf:
        names = set(zf.namelist())
        manifest = zf.read("blender_manifest.toml").decode()
    wheels = [n for n in names if n.startswith("wheels/") and n.endswith(".whl")]
    assert wheels == ["wheels/fite_core-0.1.0-py3-none-any.whl"]
    shipped = {p.relative_to(addon).as_posix() for p in addon.rglob("*")
               if p.is_file() and "__pycache__" not in p.parts}
    assert names == shipped | set(wheels) | {"blender_manifest.toml"}  # addon/ = the package
    assert {"__init__.py", "operators.py", "panels.py", "preferences.py", "avatar_object.py",
            "bake.py", "armature.py", "blender_manifest.toml"} <= names
    assert 'wheels = ["./wheels/fite_core-0.1.0-py3-none-any.whl"]' in manifest
    with zipfile.ZipFile(env["zip"]) as zf, zipfile.ZipFile(zf.open(wheels[0])) as whl:
        inner = set(whl.namelist())
    assert "fite_core/body/lbs.py" in inner and "fite_core-0.1.0.dist-info/RECORD" in inner
    assets = REPO / "fite_core" / "assets"
    want = {"fite_core/assets/" + p.relative_to(assets).as_posix() for p in assets.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}
    assert "fite_core/assets/demo_avatar/checkpoint.pt" in want
    assert "fite_core/assets/prior/checkpoint.pt" in want
    assert want <= inner, sorted(want - inner)  # every asset, both checkpoints included
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in inner)


def test_blender_validator_accepts_the_zip(env):
    """Blender's own ``blender_ext.py validate`` (shipped inside the bpy module)."""
    script = (Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli"
              / "blender_ext.py")
    assert script.is_file(), script
    r = subprocess.run([sys.executable, str(script), "validate", str(env["zip"])],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "FATAL" not in r.stdout + r.stderr, r.stdout + r.stderr
    assert "Success" in r.stdout


def test_builder_refuses_what_blender_refuses(tmp_path):
    """A permission reason over Blender's 64 characters stops the build, naming the key."""
    from fite_blender.headless.extension_cli import MANIFEST, read_manifest
    from fite_core.errors import FiteError

    source = REPO / MANIFEST
    text = source.read_text("utf-8")
    assert read_manifest(source)["permissions"]["files"]
    bad = tmp_path / MANIFEST
    bad.write_text(text.replace('files = "', 'files = "' + "x" * 60, 1), "utf-8")
    with pytest.raises(FiteError, match="permissions.files"):
        read_manifest(bad)
    network = read_manifest(source)["permissions"]["network"]
    bad.write_text(text.replace(f'"{network}"', '"pip installs the dependencies."'), "utf-8")
    with pytest.raises(FiteError, match="permissions.network.*punctuation"):
        read_manifest(bad)


# A process that sees only what Blender installed: this checkout's fite_blender cannot be
# imported and fite_core resolves to the copy unpacked from the extension's wheel.
INSTALLED_ONLY = r"""
import importlib, importlib.abc, importlib.machinery, json, sys

site, pkg, names = sys.argv[1], sys.argv[2], sys.argv[3:]

class InstalledOnly(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "fite_blender":
            raise ImportError(f"{name}: the checkout is blocked in this process")
        if name == "fite_core":
            return importlib.machinery.PathFinder.find_spec(name, [site])
        return None

sys.meta_path.insert(0, InstalledOnly())
import bpy

out = {"enable": sorted(bpy.ops.preferences.addon_enable(module=pkg))}
out["after_register"] = sorted(m for m in ("torch", "fite_core") if m in sys.modules)
out["files"] = {n: importlib.import_module(n).__file__ for n in names}
out["after_imports"] = sorted(m for m in ("torch", "fite_core") if m in sys.modules)
import fite_core
out["fite_core"] = fite_core.__file__
out["missing"] = importlib.import_module(pkg + ".preferences").missing_dependencies()
# no addon_disable: disabling the only extension that needs the wheel would uninstall it
print("RESULT" + json.dumps(out))
"""


def test_every_zipped_module_imports_under_bl_ext(env):
    with zipfile.ZipFile(env["zip"]) as zf:
        modules = sorted(n for n in zf.namelist() if n.endswith(".py"))
    assert len(modules) >= 7
    names = [f"{PKG}.{m[:-3].replace('/', '.')}".removesuffix(".__init__") for m in modules]
    site = ext_site_packages()
    assert os.environ["BLENDER_USER_RESOURCES"].startswith(str(env["tmp"]))  # inherited
    proc = subprocess.run([sys.executable, "-c", INSTALLED_ONLY, str(site), PKG, *names],
                          capture_output=True, text=True, timeout=120)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")), None)
    assert line is not None, proc.stdout[-3000:] + proc.stderr[-3000:]
    got = json.loads(line[len("RESULT"):])
    assert got["enable"] == ["FINISHED"]
    ext_dir = Path(bpy.utils.user_resource("EXTENSIONS")) / "user_default" / "fite"
    for name, path in got["files"].items():  # each from the installed extension
        assert Path(path).parent == ext_dir, (name, path)
    assert got["after_register"] == [] and got["after_imports"] == []  # lazy fite_core, torch
    assert Path(got["fite_core"]).is_relative_to(site)  # the wheel's copy works on its own
    assert got["missing"] == []


def test_addon_has_no_absolute_project_imports():
    """The extension imports itself relatively: absolute ``fite_blender`` imports cannot
    resolve under Blender's ``bl_ext.<repo>.fite`` package name."""
    import ast

    addon = REPO / "fite_blender" / "addon"
    files = sorted(addon.rglob("*.py"))
    assert len(files) >= 7
    bad = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text("utf-8"), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            bad += [f"{path.name}:{node.lineno}: {n}" for n in names
                    if n.partition(".")[0] == "fite_blender"]
    assert bad == []


def test_installed_enabled_with_dependencies(env):
    assert env["install"] == {"FINISHED"}
    assert PKG in bpy.context.preferences.addons
    ext_dir = Path(bpy.utils.user_resource("EXTENSIONS")) / "user_default" / "fite"
    assert (ext_dir / "blender_manifest.toml").exists()
    assert Path(ext().__file__).parent == ext_dir
    assert (ext_site_packages() / "fite_core" / "body" / "lbs.py").exists(), "wheel not unpacked"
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


def _pose_y(env):
    """The imported motion in body space: ``(poses [T,72], transl [T,3])``."""
    seq_y = env.get("seq_y")
    if seq_y is None:
        from fite_core.motion.files import load_motion

        seq_y = load_motion(env["motion"]).retarget(env["body"].joints[0])
        env["seq_y"] = seq_y
    return seq_y.poses, seq_y.transl


def _expected(env, frame, mode="POINTS"):
    from fite_core.avatar.model import Avatar

    poses, transl = _pose_y(env)
    if "avatar_ref" not in env:
        env["avatar_ref"] = Avatar.load(env["run"])
    av = env["avatar_ref"]
    p, t = poses[frame - 1:frame], transl[frame - 1:frame]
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
    # the points really render: the evaluated object yields a point cloud of the same points
    # (read through the depsgraph's instances, which Blender 4.2 and 5.0 both have)
    dg = bpy.context.evaluated_depsgraph_get()
    clouds = [len(inst.object.data.points) for inst in dg.object_instances
              if inst.object.original == obj and inst.object.type == "POINTCLOUD"]
    assert clouds == [len(pts)]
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
    smooth = np.zeros(len(obj.data.polygons), bool)
    obj.data.polygons.foreach_get("use_smooth", smooth)
    assert smooth.all()  # shaded from vertex normals, not faceted
    bpy.data.objects.remove(obj)


def test_shipped_avatar_loads_from_the_installed_wheel(env):
    """The demo avatar inside the extension's own fite_core (checkpoint included)."""
    from fite_core.avatar.model import Avatar

    shipped = ext_site_packages() / "fite_core" / "assets" / "demo_avatar"
    assert (shipped / "checkpoint.pt").is_file()
    scene = bpy.context.scene
    scene.frame_set(2)
    res = bpy.ops.fite.load_avatar(directory=str(shipped), armature=env["arm"], mode="POINTS")
    assert res == {"FINISHED"}
    obj = next(o for o in scene.objects if o.get("fite_run_dir") == str(shipped))
    pts, _ = Avatar.load(shipped).pose(*(a[1:2] for a in _pose_y(env)))
    assert len(obj.data.vertices) == len(pts[0]) > 1000
    assert np.abs(_mesh_co(obj) - pts[0]).max() < 2e-4
    bpy.data.objects.remove(obj)


def test_inspection_operators(env):
    """Template weights, the current posmaps and the features as pictures (fite_core's
    pictures module through the operators)."""
    from fite_core.avatar.posmap import posmap_image
    from fite_core.eval.pictures import weight_colors

    scene = bpy.context.scene
    avatar = scene.objects[env["avatar_obj"]]
    bpy.context.view_layer.objects.active = avatar
    scene.frame_set(3)
    live = sys.modules[PKG + ".avatar_object"].live_avatar(avatar)
    made = []
    try:
        assert bpy.ops.fite.template_show() == {"FINISHED"}
        tpl_obj = next(o for o in scene.objects if o.get("fite_template"))
        made.append(tpl_obj)
        joint = scene.fite.joint
        col = np.empty(len(tpl_obj.data.vertices) * 4, np.float32)
        tpl_obj.data.color_attributes["fite_weight"].data.foreach_get("color", col)
        j = list(ops_joint_names()).index(joint)
        want = weight_colors(live.avatar.template.mesh_weights[:, j])
        assert np.abs(col.reshape(-1, 4) - want).max() < 1e-6 and np.ptp(want[:, 0]) > 0.5

        bpy.context.view_layer.objects.active = avatar
        assert bpy.ops.fite.posmaps() == {"FINISHED"}
        pose, _ = sys.modules[PKG + ".avatar_object"].current_pose(avatar.parent)
        strip = posmap_image(live.avatar.posmaps(pose))  # [H, 4W, 3]
        h, w4 = strip.shape[:2]
        for k in range(4):
            img = bpy.data.images[f"FITE Posmap {k}"]
            assert tuple(img.size) == (w4 // 4, h)
            px = np.empty(h * (w4 // 4) * 4, np.float32)
            img.pixels.foreach_get(px)
            px = px.reshape(h, w4 // 4, 4)[::-1]  # Blender's row 0 is the bottom
            assert np.abs(px[..., :3] - strip[:, k * w4 // 4:(k + 1) * w4 // 4]).max() < 1e-6

        assert bpy.ops.fite.features_pca() == {"FINISHED"}
        feat = scene.objects["FITE Features"]
        made.append(feat)
        rgba = np.empty(len(feat.data.vertices) * 4, np.float32)
        feat.data.color_attributes["fite_pca"].data.foreach_get("color", rgba)
        rgba = rgba.reshape(-1, 4)
        assert len(rgba) == live.avatar.state.num_points and np.all((rgba >= 0) & (rgba <= 1))
        assert rgba[:, :3].std(0).min() > 0.05  # three components, spread out
    finally:
        for obj in made:
            bpy.data.objects.remove(obj)


def ops_joint_names() -> tuple[str, ...]:
    """The Joint menu of the extension, which must be SMPL's joints in SMPL order."""
    from fite_core.body.model import SMPL_JOINT_NAMES

    names = tuple(n for n, _, _ in sys.modules[PKG + ".operators"].JOINT_ITEMS)
    assert names == SMPL_JOINT_NAMES
    return names


def test_bake_pc2(env):
    from fite_core.geometry.pointcache import read_pc2

    bake_dir = env["tmp"] / "bake"
    live = sys.modules[PKG + ".avatar_object"].live_avatar(
        bpy.context.scene.objects[env["avatar_obj"]])
    live.clear()
    cap = live.max_cache_bytes
    res = bpy.ops.fite.bake(object=env["avatar_obj"], directory=str(bake_dir), frame_start=2,
                            frame_end=6, name="Baked", ply=True, alembic=True)
    assert res == {"FINISHED"}
    # the bake streams: the live cache kept at most a frame or two, and has its cap back
    assert len(live.cache) <= 2 and live.max_cache_bytes == cap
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
    from fite_blender.headless.batch import setup_render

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
