"""The main job end to end on a tiny avatar: export, pose in Blender, bake, render, score;
then the saved .blend plays in a fresh process that cannot import fite_core."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import posed_frames, untrained_avatar_run, write_subject

pytestmark = pytest.mark.bpy

PLAYBACK = r"""
import importlib.abc, json, sys

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("fite_core", "fite_blender"):
            raise ImportError(f"{name} is blocked in this process")
        return None

sys.meta_path.insert(0, Block())
import bpy

bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
scene = bpy.context.scene
obj = next(o for o in scene.objects if o.get("fite_baked"))
for mod in obj.modifiers:  # read the cached vertices, before Mesh to Points
    if mod.type == "NODES":
        mod.show_viewport = False
out = {}
for f in (scene.frame_start, scene.frame_end):
    scene.frame_set(f)
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = ev.to_mesh()
    out[str(f)] = [list(v.co) for v in mesh.vertices][:50]
    ev.to_mesh_clear()
try:
    import fite_core  # noqa: F401
    out["fite_core_importable"] = True
except ImportError:
    out["fite_core_importable"] = False
print("RESULT" + json.dumps(out))
"""


def twist_subject(root: Path, body, frames: int = 4) -> Path:
    """A subject whose test frames are ``body`` through the built-in twist, all held out."""
    from fite_core.motion.builtin import procedural_motion

    seq = procedural_motion("twist", frames, seed=0)
    names = [f"twist_{i:04d}" for i in range(frames)]
    return write_subject(root / "subject", {"test": posed_frames(body, seq.poses, seq.transl,
                                                                 names)},
                         splits={"interpolation": [], "extrapolation": names}, name="tiny",
                         outfit="none")


def test_demo_end_to_end_and_blend_plays_without_fite_core(tmp_path, open_body):
    from fite_blender.headless.demo import HOLDOUT_FILE, DemoRecipe, export_avatar, run_demo

    run = untrained_avatar_run(tmp_path)
    subject = twist_subject(tmp_path, open_body)
    avatar_dir = tmp_path / "avatar"
    export_avatar(run, subject, avatar_dir, DemoRecipe(holdout="twist", holdout_points=300))
    assert (avatar_dir / HOLDOUT_FILE).exists() and (avatar_dir / "recipe.toml").exists()
    assert not (avatar_dir.with_name("avatar.tmp")).exists()
    from fite_core.avatar.model import Avatar

    exported, original = Avatar.load(avatar_dir), Avatar.load(run)
    assert exported.template.num_points == exported.state.num_points == original.state.num_points
    poses, transl = np.zeros((1, 72), np.float32), np.zeros((1, 3), np.float32)
    assert np.abs(exported.pose(poses, transl)[0] - original.pose(poses, transl)[0]).max() < 2e-3

    out = tmp_path / "demo_out"
    result = run_demo(avatar_dir, out, strip_frames=2, samples=1, height=48)
    for key in ("blend", "pc2", "preview", "metrics"):
        assert Path(result[key]).is_file(), key
    assert result["frames"] == 4 and len(list(Path(result["ply_dir"]).glob("*.ply"))) == 4
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 4
    for variant in ("fite", "lbs_template"):
        assert np.isfinite(metrics[variant]["d_cham_x1e5"]) and 0 <= metrics[variant]["s_cos"] <= 1

    proc = subprocess.run([sys.executable, "-c", PLAYBACK, result["blend"]],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")), None)
    assert line is not None, proc.stdout + proc.stderr
    played = json.loads(line[len("RESULT"):])
    assert played["fite_core_importable"] is False
    first, last = np.array(played["1"]), np.array(played["4"])
    assert first.shape == last.shape and np.abs(first - last).max() > 1e-3
