"""The main job on the built-in default: the shipped dress avatar, posed in headless Blender.

``run_demo`` loads the default avatar (``fite_core/assets/demo_avatar``), poses it with the
motion held out of its training (the synthetic subject's extrapolation split), bakes it in
Blender to a PC2 cache driving a Mesh Cache modifier, saves ``fite_demo.blend`` (plays
without fite_core), writes PLY frames, renders a frame strip ``preview.png`` with Cycles on
the CPU, and scores the avatar against the simulated ground truth (``metrics.json``).

``retrain`` rebuilds that avatar from nothing with the project's own commands: cloth
simulation, skinning field, stage one, extraction, stage two, export.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fite_blender.headless.steps import Step, run_steps
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, require_array, save_config, save_npz_atomic

HOLDOUT_FILE = "holdout.npz"
RECIPE_FILE = "recipe.toml"


@dataclasses.dataclass
class DemoRecipe:
    """How the shipped avatar is made (``fite demo --retrain``); saved beside it."""

    outfit: str = "dress"
    motions: tuple[str, ...] = ("walk", "run", "squat", "twist")
    holdout: str = "twist"
    frames: int = 36
    points: int = 20000
    seed: int = 0
    template_profile: str = "cpu"
    template_points: int = 20000
    avatar_profile: str = "cpu"
    precision: str = "auto"
    holdout_points: int = 5000


def default_avatar_dir() -> Path:
    """Where the shipped default avatar lives (inside the installed fite_core)."""
    from fite_core.avatar.model import shipped_avatar_dir

    return shipped_avatar_dir()


# ------------------------------------------------------------------ retraining


def export_avatar(run_dir: Path, subject_dir: Path, out_dir: Path, recipe: DemoRecipe) -> None:
    """Export a stage-two run for inference (:func:`fite_core.avatar.export.export_run`) plus
    the held-out ground truth (subsampled, float16) into ``out_dir``, atomically replacing
    it."""
    from fite_core.avatar.export import export_run
    from fite_core.data.subject import open_subject

    # the held-out motion's simulated frames, as ground truth for the demo's metrics
    subject = open_subject(subject_dir)
    names = set(_split_names(subject_dir, "extrapolation"))
    frames = [subject.load_frame(p) for p in subject.frame_paths("test") if p.stem in names]
    if not frames:
        raise FiteError("no extrapolation frames to keep as ground truth", path=subject_dir)
    rng = np.random.default_rng(recipe.seed)
    m = min(recipe.holdout_points, frames[0].scan_pc.shape[0])
    idx = np.sort(rng.choice(frames[0].scan_pc.shape[0], m, replace=False))

    def add_holdout(folder: Path) -> None:
        save_npz_atomic(
            folder / HOLDOUT_FILE, motion=np.array(recipe.holdout),
            poses=np.stack([f.pose for f in frames]).astype(np.float32),
            transl=np.stack([f.transl for f in frames]).astype(np.float32),
            points=np.stack([f.scan_pc[idx] for f in frames]).astype(np.float16),
            normals=np.stack([f.scan_n[idx] for f in frames]).astype(np.float16),
        )
        save_config(recipe, folder / RECIPE_FILE)

    export_run(run_dir, out_dir, add_holdout)


def _split_names(subject_dir: Path, kind: str) -> list[str]:
    from fite_core.data.splits import SPLITS_FILE
    from fite_core.fileio import read_toml

    splits = read_toml(subject_dir / SPLITS_FILE)
    if kind not in splits:
        raise FiteError("missing split list", path=subject_dir / SPLITS_FILE, field=kind)
    return [str(n) for n in splits[kind]]


def retrain(work: Path, out_dir: Path, recipe: DemoRecipe | None = None) -> dict[str, float]:
    """Rebuild the default avatar under ``work`` and export it to ``out_dir``.

    Every step is a ``fite`` command, so each can also be run (and resumed) by hand; a step
    whose output already exists is skipped. Returns seconds per step.
    """
    recipe = recipe or DemoRecipe()
    work.mkdir(parents=True, exist_ok=True)
    subject = work / recipe.outfit
    field = work / "field.npz"
    t_run, template = work / "template_run", work / "template.npz"
    a_run = work / "avatar_run"
    steps: list[Step] = [
        ("synth", subject / "splits.toml",
         ["synth", "--outfit", recipe.outfit, "--motions", ",".join(recipe.motions),
          "--holdout-motions", recipe.holdout, "--frames", str(recipe.frames),
          "--points", str(recipe.points), "--seed", str(recipe.seed), "--out", str(subject)]),
        ("skinning", field, ["skinning", "build", "--body", "open", "--out", str(field)]),
        ("template_train", t_run / "done",
         ["template", "train", "--subject", str(subject), "--profile", recipe.template_profile,
          "--field", str(field), "--out", str(t_run)]),
        ("template_extract", template,
         ["template", "extract", str(t_run), "--out", str(template),
          "--points", str(recipe.template_points)]),
        ("avatar_train", a_run / "done",
         ["avatar", "train", "--subjects", str(subject), "--template", str(template),
          "--profile", recipe.avatar_profile, "--precision", recipe.precision,
          "--out", str(a_run)]),
    ]
    timings = run_steps(steps)
    export_avatar(a_run, subject, out_dir, recipe)
    timings["total"] = sum(timings.values())
    return timings


# ------------------------------------------------------------------ the demo


@dataclasses.dataclass
class Holdout:
    """The held-out motion and its simulated ground truth: ``poses [T,72]``, ``transl
    [T,3]``, ``points``/``normals [T,M,3]``."""

    motion: str
    poses: np.ndarray
    transl: np.ndarray
    points: np.ndarray
    normals: np.ndarray

    @classmethod
    def load(cls, path: Path) -> Holdout:
        data = load_npz(path)
        poses = require_array(data, "poses", path, (None, 72))
        t = poses.shape[0]
        return cls(
            str(data.get("motion", "holdout")), poses.astype(np.float32),
            require_array(data, "transl", path, (t, 3)).astype(np.float32),
            require_array(data, "points", path, (t, None, 3)).astype(np.float32),
            require_array(data, "normals", path, (t, None, 3)).astype(np.float32))


def score(avatar: Any, holdout: Holdout) -> dict[str, Any]:
    """Point d_cham (x1e5) and S_cos of the avatar and of the LBS-posed template alone,
    averaged over the held-out frames."""
    from fite_core.eval.metrics import point_metrics

    pts, nrm = avatar.pose(holdout.poses, holdout.transl)
    lbs_pts, lbs_nrm = avatar.pose_template(holdout.poses, holdout.transl)
    rows = {"fite": [], "lbs_template": []}
    for i in range(len(holdout.poses)):
        gt_p, gt_n = holdout.points[i], holdout.normals[i]
        rows["fite"].append(point_metrics(pts[i], nrm[i], gt_p, gt_n))
        rows["lbs_template"].append(point_metrics(lbs_pts[i], lbs_nrm[i], gt_p, gt_n))
    out: dict[str, Any] = {"motion": holdout.motion, "frames": len(holdout.poses),
                           "gt_points": int(holdout.points.shape[1])}
    for key, ms in rows.items():
        out[key] = {"d_cham_x1e5": float(np.mean([m["d_cham"] for m in ms]) * 1e5),
                    "s_cos": float(np.mean([m["s_cos"] for m in ms]))}
    return out


def _stitch(pngs: list[Path], out: Path) -> None:
    """Put rendered frames side by side into one PNG."""
    import matplotlib.image as mpimg

    imgs = [mpimg.imread(str(p)) for p in pngs]
    h = min(i.shape[0] for i in imgs)
    strip = np.concatenate([i[:h, :, :3] for i in imgs], axis=1)
    tmp = out.with_name(out.stem + ".tmp.png")
    mpimg.imsave(str(tmp), np.clip(strip, 0, 1))
    tmp.replace(out)


def point_radius(obj: Any, coverage: float = 0.7) -> float:
    """A splat radius that closes the surface: ``coverage`` x the mean point spacing,
    estimated from the points' bounding box area over their count."""
    n = max(1, len(obj.data.vertices))
    co = np.empty(n * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    ext = np.ptp(co.reshape(-1, 3), axis=0)
    area = 2.0 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])
    return float(coverage * np.sqrt(area / n) / 2.0)


def set_point_radius(radius: float) -> None:
    """Set the Radius default of the extension's Mesh-to-Points node group."""
    import bpy

    from fite_blender.addon.avatar_object import NODE_GROUP

    group = bpy.data.node_groups.get(NODE_GROUP)
    if group is not None:
        group.interface.items_tree["Radius"].default_value = radius
        for obj in bpy.data.objects:
            for mod in obj.modifiers:
                if mod.type == "NODES" and mod.node_group == group:
                    mod[group.interface.items_tree["Radius"].identifier] = radius


def run_demo(avatar_dir: Path, out_dir: Path, strip_frames: int = 4, samples: int = 8,
             height: int = 360, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Pose the avatar with its held-out motion in headless Blender and write the outputs."""
    import bpy

    from fite_blender import addon
    from fite_blender.addon import operators
    from fite_blender.headless import batch
    from fite_core.avatar.model import Avatar
    from fite_core.body.files import load_body
    from fite_core.motion.files import save_amass_npz
    from fite_core.motion.sequence import PoseSequence
    from fite_core.progress import progress

    t_start = time.perf_counter()
    avatar_dir, out_dir = Path(avatar_dir), Path(out_dir).resolve()
    holdout_path = avatar_dir / HOLDOUT_FILE
    if not holdout_path.exists():
        raise FiteError("the avatar folder has no held-out ground truth; run "
                        "`fite demo --retrain`", path=holdout_path)
    holdout = Holdout.load(holdout_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    body = load_body("open")
    motion_path = out_dir / f"{holdout.motion}.npz"
    seq = PoseSequence(holdout.poses, holdout.transl, 30.0, "y", f"holdout:{holdout.motion}",
                       None, None)
    save_amass_npz(motion_path, seq, root_joint=body.joints[0])

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    try:
        context = bpy.context
        scene = context.scene
        arm = operators.import_motion(context, motion_path, "open", ground=False,
                                      with_mesh=False)
        obj = operators.load_avatar_onto(context, avatar_dir, arm, "POINTS", 0)
        set_point_radius(point_radius(obj))
        log(f"avatar: {len(obj.data.vertices)} points, frames {scene.frame_start}.."
            f"{scene.frame_end}")
        # the live avatar needs fite_core; the saved file keeps only the baked copy
        baked = batch.bake_avatar(context, obj, out_dir, "fite_demo", ("pc2", "ply"))
        batch.setup_render(scene, height, samples)
        scene.camera.data.lens = 60  # frame the figure, not the room
        scene.camera.location = (0.0, -4.2, 0.92)
        n = scene.frame_end - scene.frame_start + 1
        picks = sorted({scene.frame_start + round(i * (n - 1) / max(1, strip_frames - 1))
                        for i in range(strip_frames)})
        render_dir = out_dir / "render"
        pngs = []
        for f in progress(picks, "render"):
            pngs.extend(Path(p) for p in batch.render_frames(scene, render_dir, (f, f)))
        _stitch(pngs, out_dir / "preview.png")
        blend = out_dir / "fite_demo.blend"
        batch.save_blend(blend)  # relative cache paths keep demo_out movable
    finally:
        addon.unregister()
    metrics = score(Avatar.load(avatar_dir), holdout)
    metrics_path = out_dir / "metrics.json"
    metrics_path.write_text(json.dumps(metrics, indent=2) + "\n")
    return {"blend": str(blend), "pc2": baked.pc2, "ply_dir": baked.ply_dir,
            "preview": str(out_dir / "preview.png"), "metrics": str(metrics_path),
            "frames": baked.frames, "points": baked.points,
            "seconds": time.perf_counter() - t_start, **{"scores": metrics}}
