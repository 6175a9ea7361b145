"""Blender in production: the defects a new user met (issue 17), each checked where it bit.

Bakes that overwrite each other, an empty Alembic file, a bake folder relative to an unsaved
file, a cancelled bake, the preferences' environment path, the missing-dependency message,
AMASS motions off their path, the batch render's look, the training panel's stage line.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.bpy
FRAMES = 4


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A registered extension (from the checkout), an AMASS walk on an armature and a tiny
    untrained avatar run."""
    from fite_blender import addon
    from fite_core.body.files import load_body
    from fite_core.motion.builtin import procedural_motion
    from fite_core.motion.files import save_amass_npz
    from tests.helpers import untrained_avatar_run

    tmp = tmp_path_factory.mktemp("production")
    body = load_body("open")
    motion = tmp / "walk.npz"
    save_amass_npz(motion, procedural_motion("walk", FRAMES, fps=30.0), root_joint=body.joints[0])
    run = untrained_avatar_run(tmp)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    yield {"tmp": tmp, "motion": motion, "run": run}
    addon.unregister()


def _fresh(scene, mode="POINTS", run=None):
    """A new file with the motion imported and the avatar (of ``run``, default the
    module's) loaded; returns the avatar."""
    from fite_blender.addon import operators

    bpy.ops.wm.read_homefile(use_empty=True)
    arm = operators.import_motion(bpy.context, scene["motion"], "open")
    return operators.load_avatar_onto(bpy.context, run or scene["run"], arm, mode)


def _world_vertices(obj) -> np.ndarray:
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    m = np.asarray(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def test_second_bake_gets_its_own_cache(scene, tmp_path):
    from fite_blender.addon.bake import BakeJob, BakeSettings
    from fite_core.geometry.pointcache import read_pc2

    obj = _fresh(scene)
    bake = BakeSettings(1, FRAMES, str(tmp_path), "FITE Avatar Baked")
    first = BakeJob(bpy.context, obj, bake).finish()
    first_frames = read_pc2(first.pc2)
    second = BakeJob(bpy.context, obj, bake).finish()
    assert first.baked_object == "FITE Avatar Baked"
    assert second.baked_object == "FITE Avatar Baked.001"
    assert Path(second.pc2).name == "FITE_Avatar_Baked_001.pc2" and second.pc2 != first.pc2
    np.testing.assert_array_equal(read_pc2(first.pc2), first_frames)  # left as it was
    mods = [bpy.data.objects[n].modifiers["FITE Cache"] for n in (first.baked_object,
                                                                  second.baked_object)]
    assert {Path(bpy.path.abspath(m.filepath)) for m in mods} == {Path(first.pc2),
                                                                   Path(second.pc2)}


def test_alembic_bake_holds_the_vertices(scene, tmp_path):
    from fite_blender.addon.bake import BakeJob, BakeSettings
    from fite_core.geometry.pointcache import read_pc2

    obj = _fresh(scene)
    res = BakeJob(bpy.context, obj, BakeSettings(1, FRAMES, str(tmp_path), "abc",
                                                 alembic=True)).finish()
    frames = read_pc2(res.pc2)
    baked = bpy.data.objects[res.baked_object]
    bpy.context.scene.frame_set(3)
    m = np.asarray(baked.matrix_world, dtype=np.float64)
    want = frames[2].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    fps, fps_base = bpy.context.scene.render.fps, bpy.context.scene.render.fps_base
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = fps, fps_base  # the times
    bpy.ops.wm.alembic_import(filepath=res.alembic)
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(meshes) == 1 and len(meshes[0].data.vertices) == res.points > 0
    bpy.context.scene.frame_set(3)
    got = _world_vertices(meshes[0])
    np.testing.assert_allclose(got, want, atol=1e-5)
    bpy.context.scene.frame_set(1)
    assert np.abs(_world_vertices(meshes[0]) - got).max() > 1e-3  # it plays


def test_cancelled_bake_keeps_a_valid_cache(scene, tmp_path):
    from fite_blender.addon.bake import BakeJob, BakeSettings
    from fite_core.geometry.pointcache import read_pc2

    obj = _fresh(scene)
    job = BakeJob(bpy.context, obj, BakeSettings(1, FRAMES, str(tmp_path), "cut"))
    job.step()
    job.step()
    res = job.cancel()
    assert res is not None and res.cancelled and res.frames == 2
    assert read_pc2(res.pc2).shape == (2, res.points, 3)
    assert bpy.data.objects.get(res.baked_object) is not None
    assert not list(tmp_path.glob(".*partial"))
    empty = BakeJob(bpy.context, obj, BakeSettings(1, FRAMES, str(tmp_path), "none"))
    assert empty.cancel() is None and not (tmp_path / "none.pc2").exists()


def test_relative_bake_folder_on_an_unsaved_file_is_refused(scene, tmp_path, monkeypatch):
    obj = _fresh(scene)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RuntimeError, match="relative to the .blend file: save the file"):
        bpy.ops.fite.bake(object=obj.name, directory="//fite_bake/")
    assert not (tmp_path / "fite_bake").exists()


def test_amass_pelvis_follows_trans_in_blender(scene):
    """Imported without grounding, the pelvis bone sits where AMASS's trans puts SMPL's rest
    pelvis (Blender's world is Z-up like AMASS's), not 0.91 m to the side."""
    from fite_blender.addon import operators
    from fite_core.motion.files import load_motion
    from fite_core.motion.sequence import SMPL_REST_PELVIS

    bpy.ops.wm.read_homefile(use_empty=True)
    arm = operators.import_motion(bpy.context, scene["motion"], "open", ground=False,
                                  with_mesh=False)
    seq = load_motion(scene["motion"])
    for k in range(FRAMES):
        bpy.context.scene.frame_set(bpy.context.scene.frame_start + k)
        head = np.asarray(arm.matrix_world @ arm.pose.bones["pelvis"].head)
        np.testing.assert_allclose(head, np.asarray(SMPL_REST_PELVIS) + seq.transl[k],
                                   atol=1e-4)


def test_render_look_of_a_loaded_avatar(scene):
    """The body under the avatar leaves the renders, points are splats sized from their
    spacing (not 4 mm dots), the mesh mode has a material, the camera frames the figure."""
    from bpy_extras.object_utils import world_to_camera_view

    from fite_blender.addon.avatar_object import points_radius
    from fite_blender.headless.batch import frame_camera, setup_render
    from fite_core.geometry.sampling import point_spacing

    obj = _fresh(scene)
    body_meshes = [c for c in obj.parent.children if c.type == "MESH" and c != obj]
    assert body_meshes and all(m.hide_render for m in body_meshes)
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    spacing = point_spacing(co.reshape(-1, 3))
    assert points_radius(obj) == pytest.approx(0.6 * spacing) and points_radius(obj) > 0.01
    sc = bpy.context.scene
    setup_render(sc, 64, 1)
    frame_camera(sc, obj, (sc.frame_start, sc.frame_end))
    ys = [world_to_camera_view(sc, sc.camera, bpy.context.scene.objects[obj.name].matrix_world
                               @ v.co).y for v in obj.data.vertices]
    assert max(ys) - min(ys) > 0.6 and min(ys) > 0.0 and max(ys) < 1.0
    mesh = _fresh(scene, "MESH")
    assert mesh.active_material is not None


def test_training_panel_shows_the_stage(tmp_path):
    from fite_blender.addon.operators import last_progress_line

    log = tmp_path / "run.console.log"
    log.write_text("+ fite template train\rtemplate: samples + correspondences:  20%|##   "
                   "| 1/5 [00:01<00:04]\rtemplate: samples + correspondences:  40%|####  "
                   "| 2/5 [00:02<00:03]")
    line = last_progress_line(log)
    assert line.startswith("template: samples + correspondences:  40%") and "2/5" in line
    assert "####" not in line
    assert last_progress_line(tmp_path / "missing.log") == ""


def _installed_profile_script(body: str) -> str:
    return textwrap.dedent("""
        import os, sys, tempfile
        os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp()
        import bpy
        from fite_blender.headless.extension_cli import build_extension
        zip_path = build_extension(tempfile.mkdtemp())
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.extensions.package_install_files(repo="user_default", filepath=str(zip_path),
                                                 enable_on_install=True)
        prefs = bpy.context.preferences.addons["bl_ext.user_default.fite"].preferences
        """) + textwrap.dedent(body)


def test_environment_path_takes_effect_when_set(tmp_path):
    """Setting the preferences' environment path puts its site-packages on sys.path at once
    (it raised NameError from the property's update callback)."""
    env = tmp_path / "venv"
    site = env / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    site.mkdir(parents=True)
    script = _installed_profile_script(f"""
        prefs.python_path = {str(env)!r}
        print("ON_PATH", {str(site)!r} in sys.path)
        """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "PYTHONPATH": str(Path.cwd())})
    assert "NameError" not in out.stderr, out.stderr
    assert "ON_PATH True" in out.stdout, (out.stdout, out.stderr)


def test_missing_dependency_is_named(tmp_path):
    """With torch missing, importing a motion says which package is missing and where to get
    it (it said only "No module named 'torch'")."""
    script = textwrap.dedent(f"""
        import importlib.abc, sys
        class NoTorch(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch."):
                    raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        sys.meta_path.insert(0, NoTorch())
        import bpy
        from fite_blender import addon
        addon.register()
        try:
            bpy.ops.fite.import_motion(filepath={str(tmp_path / "walk.npz")!r})
        except RuntimeError as exc:
            print("REPORT", exc)
        """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300)
    assert "REPORT Error: missing Python packages: torch" in out.stdout, (out.stdout,
                                                                          out.stderr)
    assert "preferences" in out.stdout


def test_shipped_avatar_button_fills_the_run_folder(scene):
    """An artist finds an avatar without knowing where the extension unpacked it."""
    from fite_core.avatar.model import shipped_avatar_dir

    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.fite.use_shipped_avatar() == {"FINISHED"}
    run_dir = Path(bpy.context.scene.fite.run_dir)
    assert run_dir == shipped_avatar_dir() and (run_dir / "checkpoint.pt").is_file()


def test_splats_are_discs_that_bake_and_export_as_a_mesh(scene, tmp_path):
    """Splats: a disc per point, normal to its normal; the bake caches the discs (so they
    keep their orientation from a position cache), PLY gets the points, Alembic the discs."""
    from fite_blender.addon.avatar_object import SPLAT_RADIUS_PROP
    from fite_blender.addon.bake import BakeJob, BakeSettings
    from fite_core.geometry.ply import read_ply
    from fite_core.geometry.pointcache import read_pc2
    from fite_core.geometry.splats import SPLAT_SIDES, splat_centres

    points = _fresh(scene, "POINTS")
    bpy.context.scene.frame_set(2)
    n = len(points.data.vertices)
    pts = np.empty(n * 3, np.float32)
    points.data.vertices.foreach_get("co", pts)
    obj = _fresh(scene, "SPLATS")
    bpy.context.scene.frame_set(2)
    mesh = obj.data
    assert len(mesh.vertices) == n * SPLAT_SIDES and len(mesh.polygons) == n
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    centres, normals = splat_centres(co.reshape(-1, 3))
    np.testing.assert_allclose(centres, pts.reshape(-1, 3), atol=1e-5)
    face_n = np.empty(n * 3, np.float32)
    mesh.polygons.foreach_get("normal", face_n)
    assert (face_n.reshape(-1, 3) * normals).sum(1).min() > 0.999  # faces along the normals
    assert 0 < obj[SPLAT_RADIUS_PROP] < 0.1 and obj.active_material is not None

    res = BakeJob(bpy.context, obj, BakeSettings(1, FRAMES, str(tmp_path), "splats", ply=True,
                                                 alembic=True)).finish()
    frames = read_pc2(res.pc2)
    assert frames.shape == (FRAMES, n * SPLAT_SIDES, 3)
    ply = read_ply(Path(res.ply_dir) / "000002.ply")
    np.testing.assert_allclose(ply.vertices, pts.reshape(-1, 3), atol=1e-5)
    assert ply.normals is not None and len(ply.normals) == n
    baked = bpy.data.objects[res.baked_object]
    assert len(baked.data.polygons) == n and baked.active_material is not None
    bpy.context.scene.frame_set(3)
    m = np.asarray(baked.matrix_world, dtype=np.float64)
    want = frames[2].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(_world_vertices(baked), want, atol=1e-5)
    fps, fps_base = bpy.context.scene.render.fps, bpy.context.scene.render.fps_base
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = fps, fps_base
    bpy.ops.wm.alembic_import(filepath=res.alembic)
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(meshes) == 1 and len(meshes[0].data.polygons) == n
    bpy.context.scene.frame_set(3)
    np.testing.assert_allclose(_world_vertices(meshes[0]), want, atol=1e-5)


@pytest.mark.parametrize("mode", ["POINTS", "SPLATS", "MESH"])
def test_colours_from_a_scan_survive_bake_ply_and_alembic(scene, tmp_path, mode):
    from fite_blender.addon import operators
    from fite_blender.addon.avatar_object import COLOR_ATTR, avatar_colours, avatar_points
    from fite_blender.addon.bake import BakeJob, BakeSettings
    from fite_core.geometry.ply import read_ply

    run = tmp_path / "run"  # the colours are kept in the run: not in the module's
    shutil.copytree(scene["run"], run)
    obj = _fresh(scene, mode, run)
    bpy.context.scene.frame_set(1)
    m = np.asarray(obj.matrix_world, dtype=np.float64)
    world = avatar_points(obj).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    # a "scan" whose vertices sit on the avatar's points: upper half red, lower half blue
    upper = world[:, 2] > np.median(world[:, 2])
    want = np.where(upper[:, None], [[0.9, 0.1, 0.1, 1.0]], [[0.1, 0.2, 0.8, 1.0]])
    mesh = bpy.data.meshes.new("scan")
    mesh.vertices.add(len(world))
    mesh.vertices.foreach_set("co", world.astype(np.float32).reshape(-1))
    attr = mesh.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", want.astype(np.float32).reshape(-1))
    scan = bpy.data.objects.new("scan", mesh)
    bpy.context.collection.objects.link(scan)
    assert operators.colours_from_scan(obj, scan) == len(world)
    tol = 1e-4 if mode == "POINTS" else 6e-3  # faces: 8-bit corner colours, for Alembic
    np.testing.assert_allclose(avatar_colours(obj), want, atol=tol)
    assert obj.active_material is not None or obj.modifiers["FITE Points"].node_group.name \
        .endswith("(colour)")
    bpy.context.scene.frame_set(3)  # the colours stay with the points
    np.testing.assert_allclose(avatar_colours(obj), want, atol=tol)
    again = operators.load_avatar_onto(bpy.context, run, obj.parent, mode)
    np.testing.assert_allclose(avatar_colours(again), want, atol=tol)  # kept in the run
    bpy.data.objects.remove(again)

    res = BakeJob(bpy.context, obj, BakeSettings(1, FRAMES, str(tmp_path), "col", ply=True,
                                                 alembic=True, usd=True)).finish()
    baked = bpy.data.objects[res.baked_object]
    assert baked.data.color_attributes.get(COLOR_ATTR) is not None
    ply = read_ply(Path(res.ply_dir) / "000003.ply")
    assert ply.colors is not None
    np.testing.assert_allclose(ply.colors / 255.0, want, atol=1 / 255 + tol)
    if mode == "MESH":  # the frames are meshes, with vertex normals for smooth shading
        loops = np.empty(len(obj.data.loops), np.int32)
        obj.data.loops.foreach_get("vertex_index", loops)
        assert ply.faces is not None and np.array_equal(ply.faces, loops.reshape(-1, 3))
        assert ply.normals is not None and len(ply.normals) == len(ply.vertices)
    if mode == "POINTS":  # Blender's Alembic and USD exporters write no loose-vertex colours
        return
    step = 6 if mode == "SPLATS" else 1  # the corners of a splat's hexagon
    for path, load in ((res.alembic, bpy.ops.wm.alembic_import),
                       (res.usd, bpy.ops.wm.usd_import)):
        bpy.ops.wm.read_homefile(use_empty=True)
        load(filepath=path)
        imported = next(o for o in bpy.context.scene.objects if o.type == "MESH")
        attrs = list(imported.data.color_attributes)
        assert attrs, f"{path} lost the colours"
        got = np.empty(len(attrs[0].data) * 4, np.float32)
        attrs[0].data.foreach_get("color", got)
        got = got.reshape(-1, 4)
        if attrs[0].domain == "CORNER":  # back to one colour per vertex
            loops = np.empty(len(imported.data.loops), np.int32)
            imported.data.loops.foreach_get("vertex_index", loops)
            per_vertex = np.zeros((len(imported.data.vertices), 4), np.float32)
            per_vertex[loops] = got
            got = per_vertex
        np.testing.assert_allclose(got[::step, :3], want[:, :3], atol=tol)
