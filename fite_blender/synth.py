"""The synthetic clothed-human benchmark: Blender's cloth solver on procedural garments.

Runs inside the ``bpy`` module (headless). The open body is rigged (24 SMPL-named bones) and
made a collider; a garment from :mod:`fite_core.garments` is skinned to the same armature
(an Armature modifier BEFORE the Cloth modifier, so pinned vertices follow the body) and
simulated. Each motion starts from FITE's canonical pose: ``settle_frames`` frames held
there, then ``blend_frames`` easing into the motion's first frame, then the motion itself.
Only the motion's frames are exported, in the scan format of :mod:`fite_core.scans` (world
space, Y-up, metres): scan = posed body + simulated garment, ``scan_pc``/``scan_n`` sampled
on the outer surface.

Splits: extrapolation = every frame of the held-out motions; interpolation = every
``interp_every``-th frame of the training motions. Both go to ``test/``; ``splits.toml`` lists
which is which. ``garment.npz`` holds the per-frame garment vertices for the physical stats.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path

import bpy
import numpy as np
import torch

from fite_blender.synth_cli import CONFIG_FILE, GARMENT_FILE, SPLITS_FILE, TIMING_FILE
from fite_core.body.files import load_body
from fite_core.body.lbs import canonical_pose, joint_transforms, pose_body, skin_points
from fite_core.body.model import BodyModel
from fite_core.data.garments import Garment, GarmentConfig, make_garment
from fite_core.data.occupancy import outer_surface_samples
from fite_core.data.subject import ScanFrame, SubjectInfo, write_frame
from fite_core.errors import FiteError
from fite_core.fileio import save_config, save_npz_atomic, toml_text, write_text_atomic
from fite_core.motion.builtin import procedural_motion
from fite_core.motion.files import load_motion
from fite_core.motion.sequence import PoseSequence, warmup


@dataclasses.dataclass
class SynthConfig:
    """How a synthetic subject is made (saved as ``synth.toml`` in the subject folder).

    Attributes:
        outfit: a :data:`fite_core.garments.OUTFITS` name.
        motions: built-in motion names (:data:`fite_core.motion.BUILTIN_MOTIONS`).
        motion_file: an extra AMASS/FITE motion file ("" for none), one more motion.
        frames: frames per motion after the warm-up (a motion file is cut to this).
        fps: simulation and export frame rate.
        points: ``scan_pc`` samples per frame.
        seed: seed of the motions and the samples.
        resolution: garment edge length, metres.
        holdout_motions: the extrapolation split (default: the last motion).
        interp_every: every n-th frame of a training motion is an interpolation test frame.
        settle_frames: frames held in the canonical pose before a motion.
        blend_frames: frames easing from the canonical pose into the motion.
        lead_frames: frames of a built-in motion simulated but not exported, so the exported
            frames start after the motion's ease-in (its acceleration) is over.
        quality: cloth solver steps per frame.
        collision_quality: collision steps per solver step.
        collision_distance: cloth-body collision distance, metres.
        mass: cloth vertex mass, kg.
        stiffness: tension/compression stiffness.
        bending: bending stiffness.
        air_damping: air viscosity (Blender's default is 1).
        pin_stiffness: stiffness of the springs pulling pinned vertices to the skinned ones.
        body_collision: whether the cloth collides with the body (without it, pin springs
            alone keep the garment near the skinned one and parts may sink into the body).
    """

    outfit: str = "dress"
    motions: tuple = ("walk", "run", "squat", "twist")
    motion_file: str = ""
    frames: int = 36
    fps: float = 30.0
    points: int = 20000
    seed: int = 0
    resolution: float = 0.025
    holdout_motions: tuple = ()
    interp_every: int = 10
    settle_frames: int = 12
    blend_frames: int = 15
    lead_frames: int = 45
    quality: int = 5
    collision_quality: int = 2
    collision_distance: float = 0.006
    mass: float = 0.1
    stiffness: float = 40.0
    bending: float = 4.0
    air_damping: float = 0.3
    pin_stiffness: float = 1.0
    body_collision: bool = True


def outfit_defaults(outfit: str) -> dict:
    """Simulation settings that differ from :class:`SynthConfig`'s defaults for ``outfit``.

    The close-fitting suit is light and held near the skinned body by stiff pin springs
    (CAPE-like: it follows the body, with small pose-dependent deviations).
    """
    if outfit == "tight":
        return {"mass": 0.05, "pin_stiffness": 5.0, "collision_quality": 1}
    return {}


def synth_config(outfit: str = "dress", **overrides: object) -> SynthConfig:
    """A :class:`SynthConfig` for ``outfit`` with its :func:`outfit_defaults`, then
    ``overrides`` (field names of :class:`SynthConfig`)."""
    return SynthConfig(**{"outfit": outfit, **outfit_defaults(outfit), **overrides})


# ------------------------------------------------------------------ coordinates

# body (x, y, z) Y-up -> Blender (x, -z, y) Z-up: a +90 degree rotation about X
_BODY_TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def blender_to_body(points: np.ndarray) -> np.ndarray:
    """Blender world ``[N,3]`` (Z-up) -> body world ``[N,3]`` (Y-up)."""
    return points @ _BODY_TO_BLENDER  # row vectors: p_body = R^T p_blender


def body_to_blender(points: np.ndarray) -> np.ndarray:
    """Body world ``[N,3]`` (Y-up) -> Blender world ``[N,3]`` (Z-up)."""
    return points @ _BODY_TO_BLENDER.T


# ------------------------------------------------------------------ rig (fallback)


def _aa_to_quat(aa: np.ndarray) -> np.ndarray:
    """Axis-angle ``[..., 3]`` -> quaternion ``[..., 4]`` (w, x, y, z)."""
    ang = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.maximum(ang, 1e-12)
    return np.concatenate([np.cos(ang / 2), axis * np.sin(ang / 2)], -1)


def _fallback_rig(body: BodyModel, name: str) -> tuple[bpy.types.Object, bpy.types.Object]:
    """A rig with the conventions of ``fite_blender.armature`` (used only if it is absent):
    bones with identity rest orientation at the joints, mesh child with 24 vertex groups."""
    scene = bpy.context.scene
    arm_data = bpy.data.armatures.new(name)
    arm = bpy.data.objects.new(name, arm_data)
    scene.collection.objects.link(arm)
    arm.rotation_euler = (math.pi / 2, 0.0, 0.0)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    bones = []
    for i, jn in enumerate(body.joint_names):
        eb = arm_data.edit_bones.new(jn)
        eb.head = tuple(float(x) for x in body.joints[i])
        eb.tail = tuple(float(x) for x in body.joints[i] + np.array([0.0, 0.05, 0.0]))
        eb.roll = 0.0
        bones.append(eb)
    for i, p in enumerate(body.parents):
        if p >= 0:
            bones[i].parent = bones[int(p)]
    bpy.ops.object.mode_set(mode="OBJECT")
    for pb in arm.pose.bones:
        pb.rotation_mode = "QUATERNION"
    mesh = bpy.data.meshes.new(name + "_mesh")
    mesh.from_pydata(body.vertices.tolist(), [], body.faces.tolist())
    mesh.update()
    obj = bpy.data.objects.new(name + "_mesh", mesh)
    scene.collection.objects.link(obj)
    obj.parent = arm
    _add_weight_groups(obj, body.weights, body.joint_names)
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    return arm, obj


def _fallback_keyframes(arm: bpy.types.Object, poses: np.ndarray, transl: np.ndarray,
                        frame_start: int = 1) -> None:
    arm.animation_data_clear()
    quats = _aa_to_quat(poses.reshape(len(poses), 24, 3).astype(np.float64))
    names = [pb.name for pb in arm.pose.bones]
    from fite_core.body.model import SMPL_JOINT_NAMES

    order = [SMPL_JOINT_NAMES.index(n) for n in names]
    loc = body_to_blender(transl.astype(np.float64))
    for t in range(len(poses)):
        f = frame_start + t
        for pb, j in zip(arm.pose.bones, order, strict=True):
            pb.rotation_quaternion = tuple(quats[t, j])
            pb.keyframe_insert("rotation_quaternion", frame=f)
        arm.location = tuple(loc[t])
        arm.keyframe_insert("location", frame=f)


def _add_weight_groups(obj: bpy.types.Object, weights: np.ndarray, names: tuple[str, ...],
                       threshold: float = 1e-3) -> None:
    for j, jn in enumerate(names):
        vg = obj.vertex_groups.new(name=jn)
        idx = np.nonzero(weights[:, j] > threshold)[0]
        for i in idx:
            vg.add([int(i)], float(weights[i, j]), "REPLACE")


def build_rig(body: BodyModel) -> tuple[bpy.types.Object, bpy.types.Object,
                                        Callable[[np.ndarray, np.ndarray], None]]:
    """``(armature, body mesh, keyframe(poses [T,72], transl [T,3]))``, from
    ``fite_blender.armature`` when it is there."""
    try:
        from fite_blender import armature as rig
    except ImportError:
        rig = None
    if rig is not None and hasattr(rig, "build_body_rig"):
        arm, mesh = rig.build_body_rig(body, name="FITE_Body", with_mesh=True)

        def keyframe(poses: np.ndarray, transl: np.ndarray) -> None:
            arm.animation_data_clear()
            rig.keyframe_sequence(arm, poses, transl, frame_start=1)

        return arm, mesh, keyframe
    arm, mesh = _fallback_rig(body, "FITE_Body")
    return arm, mesh, lambda p, t: _fallback_keyframes(arm, p, t, 1)


# ------------------------------------------------------------------ scene


def reset_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def garment_rest_vertices(garment: Garment, body: BodyModel) -> np.ndarray:
    """The garment unposed from FITE's canonical pose into the body's rest pose ``[V,3]``.

    Blender's Armature modifier deforms from the armature's rest pose (the body's rest,
    legs straight), while garments are made in the canonical pose (legs opened 15 degrees):
    inverse LBS with the garment's own weights makes a canonical-pose frame reproduce the
    garment exactly.
    """
    t, _ = joint_transforms(canonical_pose(), torch.as_tensor(body.joints), body.parents)
    rest = skin_points(torch.as_tensor(garment.vertices), torch.as_tensor(garment.weights), t,
                       inverse=True)[0]
    return rest.numpy().astype(np.float32)


def _garment_object(garment: Garment, body_mesh: bpy.types.Object, arm: bpy.types.Object,
                    body: BodyModel) -> bpy.types.Object:
    mesh = bpy.data.meshes.new("Garment")
    mesh.from_pydata(garment_rest_vertices(garment, body).tolist(), [], garment.polygons())
    mesh.update()
    obj = bpy.data.objects.new("Garment", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.parent = body_mesh.parent
    obj.matrix_parent_inverse = body_mesh.matrix_parent_inverse.copy()
    obj.matrix_basis = body_mesh.matrix_basis.copy()
    from fite_core.body.model import SMPL_JOINT_NAMES

    _add_weight_groups(obj, garment.weights, SMPL_JOINT_NAMES)
    pin = obj.vertex_groups.new(name="pin")
    for val in np.unique(garment.pin[garment.pin > 0]):
        idx = np.nonzero(garment.pin == val)[0].tolist()
        pin.add(idx, float(val), "REPLACE")
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    return obj


def _add_cloth(obj: bpy.types.Object, cfg: SynthConfig, frame_end: int) -> bpy.types.Modifier:
    for m in list(obj.modifiers):
        if m.type == "CLOTH":
            obj.modifiers.remove(m)
    cloth = obj.modifiers.new("Cloth", "CLOTH")
    s = cloth.settings
    s.quality = int(cfg.quality)
    s.mass = float(cfg.mass)
    s.tension_stiffness = float(cfg.stiffness)
    s.compression_stiffness = float(cfg.stiffness)
    s.shear_stiffness = float(cfg.stiffness) / 3
    s.bending_stiffness = float(cfg.bending)
    s.air_damping = float(cfg.air_damping)
    s.vertex_group_mass = "pin"
    s.pin_stiffness = float(cfg.pin_stiffness)
    c = cloth.collision_settings
    c.use_collision = bool(cfg.body_collision)
    c.use_self_collision = False
    c.distance_min = float(cfg.collision_distance)
    c.collision_quality = int(cfg.collision_quality)
    cloth.point_cache.frame_start = 1
    cloth.point_cache.frame_end = int(frame_end)
    return cloth


def _make_collider(body_mesh: bpy.types.Object, cfg: SynthConfig) -> None:
    body_mesh.modifiers.new("Collision", "COLLISION")
    col = body_mesh.collision
    col.thickness_outer = float(cfg.collision_distance)
    col.thickness_inner = 0.02
    col.cloth_friction = 5.0
    col.damping = 0.1


def _evaluated_vertices(obj: bpy.types.Object) -> np.ndarray:
    """The evaluated mesh of ``obj`` in body world coordinates (Y-up) ``[V,3]``."""
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    me = ev.to_mesh()
    try:
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
    finally:
        ev.to_mesh_clear()
    co = co.reshape(-1, 3).astype(np.float64)
    mw = np.array(ev.matrix_world)
    world = co @ mw[:3, :3].T + mw[:3, 3]
    return blender_to_body(world).astype(np.float32)


# ------------------------------------------------------------------ motions and splits


def resolve_motions(cfg: SynthConfig, body: BodyModel) -> list[tuple[str, PoseSequence, int]]:
    """``[(name, Y-up sequence at cfg.fps, lead)]`` for the config's motions: the sequence's
    first ``lead`` frames are simulated, not exported; ``cfg.frames`` frames follow them.

    Built-in motions ease in from the canonical pose over up to a second; their lead is
    ``cfg.lead_frames``, so the exported frames show the motion at its own speed. A motion
    file starts where it starts (lead 0) and is cut to ``cfg.frames``.
    """
    out: list[tuple[str, PoseSequence, int]] = []
    lead = max(0, int(cfg.lead_frames))
    for k, name in enumerate(cfg.motions):
        out.append((str(name), procedural_motion(str(name), cfg.frames + lead, cfg.fps,
                                                 cfg.seed + k), lead))
    if cfg.motion_file:
        seq = load_motion(cfg.motion_file)
        if seq.up_axis != "y":
            seq = seq.to_y_up(body.joints[0])
        if abs(seq.fps - cfg.fps) > 1e-6:
            seq = seq.resample(cfg.fps)
        seq = seq.slice(0, min(cfg.frames, seq.num_frames))
        base = Path(cfg.motion_file).stem or "motion"
        name = base
        i = 1
        while name in {n for n, _, _ in out}:
            name = f"{base}{i}"
            i += 1
        out.append((name, seq, 0))
    if not out:
        raise FiteError("no motions given", field="motions", expected="at least one motion")
    names = [n for n, _, _ in out]
    if len(set(names)) != len(names):
        raise FiteError("a motion is given twice", field="motions", expected="distinct names",
                        found=str(names))
    return out


def split_of(motion: str, index: int, holdout: set[str], every: int) -> tuple[str, str]:
    """``(folder, kind)``: ("test", "extrapolation"), ("test", "interpolation") or
    ("train", "train") for frame ``index`` of ``motion``."""
    if motion in holdout:
        return "test", "extrapolation"
    if every > 0 and index % every == every // 2:
        return "test", "interpolation"
    return "train", "train"


# ------------------------------------------------------------------ the generator


def generate_subject(out: str | Path, cfg: SynthConfig, progress: Callable | None = None,
                     body: BodyModel | None = None) -> dict:
    """Simulate ``cfg`` and write one subject folder ``out``; returns timing figures.

    ``progress(iterable, desc, total)`` wraps the frame loop (a tqdm bar), or None.
    ``body``: the body to dress (default the open body; a subject.toml then says "open").
    """
    out = Path(out)
    body_spec = "open"
    if body is None:
        body = load_body("open")
    else:
        body_spec = "body.npz"
    motions = resolve_motions(cfg, body)
    names = [n for n, _, _ in motions]
    holdout = set(cfg.holdout_motions) if cfg.holdout_motions else {names[-1]}
    unknown = sorted(holdout - set(names))
    if unknown:
        raise FiteError("held-out motion is not among the motions", field="holdout_motions",
                        expected=f"names from {names}", found=str(unknown))
    if len(holdout) >= len(names) and len(names) > 1:
        raise FiteError("every motion is held out", field="holdout_motions",
                        expected="at least one training motion", found=str(sorted(holdout)))

    t0 = time.perf_counter()
    garment = make_garment(body, GarmentConfig(outfit=cfg.outfit, resolution=cfg.resolution))
    t_garment = time.perf_counter() - t0

    reset_scene()
    scene = bpy.context.scene
    scene.render.fps = int(round(cfg.fps))
    scene.render.fps_base = scene.render.fps / cfg.fps
    arm, body_mesh, keyframe = build_rig(body)
    _make_collider(body_mesh, cfg)
    gobj = _garment_object(garment, body_mesh, arm, body)

    out.mkdir(parents=True, exist_ok=True)
    for split in ("train", "test"):
        (out / split).mkdir(exist_ok=True)
    if body_spec != "open":
        body.save_npz(out / body_spec)
    info = SubjectInfo(name=out.name, body=body_spec, outfit=cfg.outfit, fps=cfg.fps,
                       notes=f"fite synth: Blender {bpy.app.version_string} cloth, "
                             f"motions {','.join(names)}, held out {','.join(sorted(holdout))}")
    from fite_core.data.subject import write_subject_info

    write_subject_info(out, info)
    save_config(cfg, out / CONFIG_FILE)

    canon = canonical_pose().numpy()
    total = sum(s.num_frames - lead for _, s, lead in motions)
    frame_names: list[str] = []
    frame_motion: list[str] = []
    frame_split: list[str] = []
    gverts: list[np.ndarray] = []
    splits: dict[str, list[str]] = {"train": [], "interpolation": [], "extrapolation": []}
    t_sim = t_export = 0.0
    t_warm = 0.0
    bar = progress(range(total), "simulate", total) if progress else None
    bar_it = iter(bar) if bar is not None else None
    body_faces = body.faces
    nb = body.num_vertices
    n_warm = 0
    for m_idx, (mname, seq, lead) in enumerate(motions):
        pre = cfg.settle_frames + cfg.blend_frames + lead
        n_warm += pre
        seq_w = warmup(seq, cfg.blend_frames, start_transl=seq.transl[0])
        settle_p = np.broadcast_to(canon, (cfg.settle_frames, 72))
        settle_t = np.broadcast_to(seq.transl[0], (cfg.settle_frames, 3))
        poses = np.concatenate([settle_p, seq_w.poses]).astype(np.float32)
        transl = np.concatenate([settle_t, seq_w.transl]).astype(np.float32)
        n_all = len(poses)
        keyframe(poses, transl)
        _add_cloth(gobj, cfg, n_all)
        scene.frame_start, scene.frame_end = 1, n_all
        tw = time.perf_counter()
        for f in range(1, pre + 1):
            scene.frame_set(f)
        t_warm += time.perf_counter() - tw
        seq = seq.slice(lead)
        posed = pose_body(body, torch.as_tensor(seq.poses), torch.as_tensor(seq.transl))
        body_v = posed.vertices.numpy()
        for i in range(seq.num_frames):
            ts = time.perf_counter()
            scene.frame_set(pre + 1 + i)
            gv = _evaluated_vertices(gobj)
            t_sim += time.perf_counter() - ts
            te = time.perf_counter()
            if not np.isfinite(gv).all():
                raise FiteError("the cloth simulation diverged (NaN)", field=f"{mname}[{i}]")
            scan_v = np.concatenate([body_v[i], gv], 0)
            scan_f = np.concatenate([body_faces, garment.faces + nb], 0)
            pc, pn = outer_surface_samples(scan_v, scan_f, cfg.points,
                                           seed=cfg.seed * 100003 + m_idx * 1009 + i)
            folder, kind = split_of(mname, i, holdout, cfg.interp_every)
            name = f"{mname}_{i:04d}"
            write_frame(out / folder / f"{name}.npz",
                        ScanFrame(name, seq.poses[i], seq.transl[i], scan_v, scan_f, pc, pn))
            t_export += time.perf_counter() - te
            frame_names.append(name)
            frame_motion.append(mname)
            frame_split.append(kind)
            splits[kind].append(name)
            gverts.append(gv)
            if bar_it is not None:
                next(bar_it, None)
    n_frames = len(frame_names)
    save_npz_atomic(
        out / GARMENT_FILE, garment_vertices=np.stack(gverts).astype(np.float32),
        garment_faces=garment.faces, garment_rest=garment.vertices,
        garment_weights=garment.weights, garment_pin=garment.pin, garment_hem=garment.hem,
        frame_names=np.array(frame_names), frame_motion=np.array(frame_motion),
        frame_split=np.array(frame_split), body_vertex_count=np.array(nb),
        body_face_count=np.array(len(body_faces)))
    write_text_atomic(out / SPLITS_FILE, toml_text(
        {"holdout_motions": sorted(holdout), "interp_every": cfg.interp_every,
         **{k: v for k, v in splits.items()}}))
    timing = {
        "outfit": cfg.outfit, "frames": n_frames, "garment_vertices": garment.num_vertices,
        "body_vertices": nb, "garment_build_s": round(t_garment, 3),
        "warmup_s": round(t_warm, 3),
        "warmup_frames": n_warm,
        "sim_s_per_frame": round(t_sim / max(n_frames, 1), 4),
        "export_s_per_frame": round(t_export / max(n_frames, 1), 4),
        "warmup_s_per_frame": round(t_warm / max(n_warm, 1), 4),
        "total_s": round(time.perf_counter() - t0, 2),
    }
    write_text_atomic(out / TIMING_FILE, toml_text(timing))
    return timing


# ------------------------------------------------------------------ preview rendering


def _material(name: str, rgb: tuple[float, float, float]) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
        bsdf.inputs["Roughness"].default_value = 0.8
    return mat


def render_preview(root: str | Path, frames: list[int], out_png: str | Path,
                   samples: int = 8, size: tuple[int, int] = (240, 360)) -> Path:
    """Render frames (indices in generation order, see ``garment.npz``) side by side into one
    PNG: body grey, garment coloured, Cycles on the CPU."""
    from PIL import Image

    from fite_core.data.subject import open_subject
    from fite_core.fileio import load_npz

    root = Path(root)
    subj = open_subject(root)
    g = load_npz(root / GARMENT_FILE)
    names = [str(n) for n in g["frame_names"]]
    fb = int(g["body_face_count"])
    paths = {p.stem: p for s in ("train", "test") for p in subj.frame_paths(s)}
    images = []
    tmpdir = Path(out_png).parent
    tmpdir.mkdir(parents=True, exist_ok=True)
    for k in frames:
        if not 0 <= k < len(names):
            raise FiteError("frame index out of range", path=root, field="frames",
                            expected=f"0..{len(names) - 1}", found=str(k))
        fr = subj.load_frame(paths[names[k]])
        reset_scene()
        scene = bpy.context.scene
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = int(samples)
        scene.cycles.use_denoising = False
        scene.render.resolution_x, scene.render.resolution_y = size
        scene.render.resolution_percentage = 100
        scene.render.film_transparent = False
        world = bpy.data.worlds.new("World")
        world.use_nodes = True
        bg = world.node_tree.nodes.get("Background")
        if bg is not None:
            bg.inputs["Color"].default_value = (0.8, 0.82, 0.85, 1.0)
            bg.inputs["Strength"].default_value = 0.6
        scene.world = world
        v = body_to_blender(fr.scan_v.astype(np.float64))
        for nm, faces, rgb in (("body", fr.scan_f[:fb], (0.6, 0.6, 0.6)),
                               ("garment", fr.scan_f[fb:], (0.75, 0.15, 0.2))):
            used = np.unique(faces)
            remap = np.full(len(v), -1, np.int64)
            remap[used] = np.arange(len(used))
            me = bpy.data.meshes.new(nm)
            me.from_pydata(v[used].tolist(), [], remap[faces].tolist())
            me.update()
            for p in me.polygons:
                p.use_smooth = True
            ob = bpy.data.objects.new(nm, me)
            ob.data.materials.append(_material(nm, rgb))
            scene.collection.objects.link(ob)
        center = body_to_blender(fr.transl[None].astype(np.float64))[0]
        cam_data = bpy.data.cameras.new("cam")
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = 2.0
        cam = bpy.data.objects.new("cam", cam_data)
        cam.location = (center[0] + 1.8, center[1] - 3.2, center[2] + 0.9)
        cam.rotation_euler = (math.radians(90), 0.0, math.radians(30))
        scene.collection.objects.link(cam)
        scene.camera = cam
        sun_data = bpy.data.lights.new("sun", "SUN")
        sun_data.energy = 3.0
        sun = bpy.data.objects.new("sun", sun_data)
        sun.rotation_euler = (math.radians(50), 0.0, math.radians(20))
        scene.collection.objects.link(sun)
        tmp = tmpdir / f".preview_{k}.png"
        scene.render.filepath = str(tmp)
        bpy.ops.render.render(write_still=True)
        images.append(Image.open(tmp).convert("RGB"))
        tmp.unlink()
    w, h = size
    sheet = Image.new("RGB", (w * len(images), h), (255, 255, 255))
    for i, im in enumerate(images):
        sheet.paste(im, (i * w, 0))
    sheet.save(out_png)
    return Path(out_png)
