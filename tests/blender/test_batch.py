"""``fite_blender.headless.batch``: a bad input gives one error line and exit status 2, run
as a module and as the script Blender runs."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.bpy

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("how", ["module", "script"])
def test_batch_errors_give_one_line(tmp_path, how, open_body):
    """``python -m fite_blender.headless.batch ...`` and the script form that
    ``blender -b -P fite_blender/headless/batch.py -- ...`` runs: no package, and (``-S``: no
    site-packages, so no installed project) the checkout put on sys.path by the script."""
    from fite_core.motion.builtin import procedural_motion
    from fite_core.motion.files import save_amass_npz

    motion = tmp_path / "walk_amass.npz"
    save_amass_npz(motion, procedural_motion("walk", 10, fps=30.0), root_joint=open_body.joints[0])
    batch = REPO / "fite_blender" / "headless" / "batch.py"
    entry = ["-m", "fite_blender.headless.batch"] if how == "module" else \
        ["-S", str(batch), "--"]
    r = subprocess.run([sys.executable, *entry, "--avatar", str(tmp_path / "nope"), "--motion",
                        str(motion), "--out", str(tmp_path / "x.blend")],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    err = [ln for ln in r.stderr.splitlines()
           if ln.startswith("fite_blender.headless.batch: error")]
    assert len(err) == 1 and "nope" in err[0], r.stderr
    assert not (tmp_path / "x.blend").exists()


BLOCKED_OPEN = r'''
import sys, json
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("fite_core", "fite_blender", "torch"):
            raise ImportError(f"blocked on the render node: {name}")
sys.meta_path.insert(0, Block())
import bpy, numpy as np
def vertices(obj, f):
    """(object-space, world-space) evaluated vertices of obj at frame f"""
    bpy.context.scene.frame_set(f)
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    m = np.array(ev.matrix_world, dtype=np.float64)
    ev.to_mesh_clear()
    co = co.reshape(-1, 3)
    return co.tolist(), (co @ m[:3, :3].T + m[:3, 3]).tolist()
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
obj = bpy.data.objects["FITE Avatar Baked"]
for m in obj.modifiers:  # the points modifier makes a point cloud: read the cached vertices
    m.show_viewport = m.type == "MESH_CACHE"
out = {}
for f in (1, 5):
    out[f], out[f"blend:{f}"] = vertices(obj, f)
fps = bpy.context.scene.render.fps
for path in sys.argv[2:]:  # the Alembic and USD caches, imported into an empty scene
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = fps  # Alembic samples are in seconds: the motion's rate
    if path.endswith(".abc"):
        bpy.ops.wm.alembic_import(filepath=path)
    else:
        bpy.ops.wm.usd_import(filepath=path)
    obj = next(o for o in bpy.data.objects if o.type == "MESH")
    for f in (1, 5):
        out[f"{path[-4:]}:{f}"] = vertices(obj, f)[1]
print(json.dumps(out))
'''


@pytest.mark.parametrize("mode", ["points", "splats"])
def test_batch_bakes_a_scene_that_plays_where_nothing_of_fite_is(tmp_path, open_body, mode):
    """The render-farm check: batch a motion, move the folder, open the .blend in a process
    where fite_core, fite_blender and torch cannot be imported: the avatar still moves, frame
    by frame as baked; Alembic and PLY caches are written beside it. Splats bake their
    discs, so they play there with their orientation."""
    import json
    import shutil

    from fite_core.geometry.pointcache import read_pc2
    from fite_core.motion.builtin import procedural_motion
    from fite_core.motion.files import save_amass_npz
    from tests.helpers import untrained_avatar_run

    motion = tmp_path / "walk.npz"
    save_amass_npz(motion, procedural_motion("walk", 6, fps=30.0), root_joint=open_body.joints[0])
    run = untrained_avatar_run(tmp_path)
    out = tmp_path / "farm" / "scene.blend"
    r = subprocess.run([sys.executable, "-m", "fite_blender.headless.batch", "--avatar",
                        str(run), "--motion", str(motion), "--out", str(out), "--format",
                        "abc,usd,ply", "--mode", mode], capture_output=True, text=True,
                       timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    info = json.loads(r.stdout.strip().splitlines()[-1])
    cache = out.parent / "scene_cache"
    assert info["baked"]["frames"] == 6 and (cache / "FITE_Avatar_Baked.pc2").is_file()
    assert (cache / "FITE_Avatar_Baked.abc").stat().st_size > 0
    assert (cache / "FITE_Avatar_Baked.usdc").stat().st_size > 0
    assert len(list((cache / "FITE_Avatar_Baked_ply").glob("*.ply"))) == 6
    moved = tmp_path / "elsewhere"
    shutil.move(str(out.parent), str(moved))
    caches = [str(moved / "scene_cache" / f"FITE_Avatar_Baked.{x}") for x in ("abc", "usdc")]
    r = subprocess.run([sys.executable, "-c", BLOCKED_OPEN, str(moved / "scene.blend"), *caches],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    got = {k: np.asarray(v).reshape(-1, 3) for k, v in
           json.loads(r.stdout.strip().splitlines()[-1]).items()}
    frames = {int(k): v for k, v in got.items() if ":" not in k}
    assert np.abs(frames[5] - frames[1]).max() > 1e-3  # it moves
    baked = read_pc2(moved / "scene_cache" / "FITE_Avatar_Baked.pc2")
    for f in (1, 5):
        np.testing.assert_allclose(frames[f], baked[f - 1], atol=1e-5)
    # the Alembic and USD files play the same vertices (in Blender's Z-up world: the baked
    # object sits under the armature, whose transform turns body Y-up into Z-up)
    world = {f: got[f"blend:{f}"] for f in (1, 5)}
    for ext in (".abc", "usdc"):
        for f in (1, 5):
            np.testing.assert_allclose(got[f"{ext}:{f}"], world[f], atol=1e-5)
        assert np.abs(got[f"{ext}:5"] - got[f"{ext}:1"]).max() > 1e-3


def test_batch_formats_always_bake_pc2_and_refuse_unknown_caches():
    import argparse

    from fite_blender.headless.batch import parse_formats

    assert parse_formats("abc,usd") == ("pc2", "abc", "usd")
    with pytest.raises(argparse.ArgumentTypeError, match="unknown"):
        parse_formats("fbx")
