"""The synthetic clothed-human benchmark: Blender's cloth solver on procedural garments.

Runs inside the ``bpy`` module (headless). The open body, shaped by ``SynthConfig.shape``, is
rigged (24 SMPL-named bones, by the extension's :mod:`fite_blender.addon.armature`) and made
a collider; a garment from :mod:`fite_core.data.garments`, made around that body, is skinned
to the same armature (an Armature modifier BEFORE the Cloth modifier, so pinned vertices
follow the body) and simulated. Each motion starts from FITE's canonical pose:
``settle_frames`` frames held there, then ``blend_frames`` easing into the motion's first
frame, then the motion itself. Only the motion's frames are exported, in the scan format of
:mod:`fite_core.data.subject` (world space, Y-up, metres): scan = posed body + simulated
garment, ``scan_pc``/``scan_n`` sampled on the outer surface.

Splits: extrapolation = every frame of the held-out motions; interpolation = every
``interp_every``-th frame of the training motions. Both go to ``test/``; ``splits.toml`` lists
which is which. ``garment.npz`` holds the per-frame garment vertices for the physical stats.
Everything that needs no ``bpy`` (the config, the motions, the splits, the garment's rest
pose, the physical checks) is :mod:`fite_core.data.synthetic`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import bpy
import numpy as np
import torch

from fite_blender.addon.armature import add_weight_groups, build_body_rig, keyframe_sequence
from fite_blender.addon.avatar_object import new_faces_mesh
from fite_core.body.files import load_body
from fite_core.body.lbs import canonical_pose, pose_body
from fite_core.body.model import SMPL_JOINT_NAMES, BodyModel
from fite_core.data.garments import Garment, GarmentConfig, make_garment
from fite_core.data.occupancy import outer_surface_samples
from fite_core.data.splits import SPLITS_FILE
from fite_core.data.subject import ScanFrame, SubjectInfo, write_frame, write_subject_info
from fite_core.data.synthetic import (
    CONFIG_FILE,
    GARMENT_FILE,
    TIMING_FILE,
    SynthConfig,
    garment_rest_vertices,
    resolve_motions,
    split_of,
    subject_shape,
    synth_body,
)
from fite_core.errors import FiteError
from fite_core.fileio import save_config, save_npz_atomic, toml_text, write_text_atomic
from fite_core.geometry.axes import y_up_to_z_up, z_up_to_y_up
from fite_core.motion.sequence import warmup

WEIGHT_THRESHOLD = 1e-3  # garment skinning weights at or below this get no vertex group entry


# ------------------------------------------------------------------ scene


def build_rig(body: BodyModel) -> tuple[bpy.types.Object, bpy.types.Object,
                                        Callable[[np.ndarray, np.ndarray], None]]:
    """``(armature, body mesh, keyframe(poses [T,72], transl [T,3]))``: the extension's rig
    of ``body``; ``keyframe`` replaces the armature's animation with the sequence from
    frame 1."""
    arm, mesh = build_body_rig(body, name="FITE_Body", with_mesh=True)

    def keyframe(poses: np.ndarray, transl: np.ndarray) -> None:
        arm.animation_data_clear()
        keyframe_sequence(arm, poses, transl, frame_start=1)

    return arm, mesh, keyframe


def reset_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _garment_object(garment: Garment, body_mesh: bpy.types.Object, arm: bpy.types.Object,
                    body: BodyModel) -> bpy.types.Object:
    polygons = garment.quads if len(garment.quads) else garment.faces
    mesh = new_faces_mesh("Garment", garment_rest_vertices(garment, body), polygons)
    obj = bpy.data.objects.new("Garment", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.parent = body_mesh.parent
    obj.matrix_parent_inverse = body_mesh.matrix_parent_inverse.copy()
    obj.matrix_basis = body_mesh.matrix_basis.copy()
    add_weight_groups(obj, garment.weights, SMPL_JOINT_NAMES, threshold=WEIGHT_THRESHOLD)
    add_weight_groups(obj, np.asarray(garment.pin)[:, None], ("pin",))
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
    return z_up_to_y_up(world).astype(np.float32)


# ------------------------------------------------------------------ the generator


def generate_subject(out: str | Path, cfg: SynthConfig, progress: Callable | None = None,
                     body: BodyModel | None = None) -> dict:
    """Simulate ``cfg`` and write one subject folder ``out``; returns timing figures.

    ``progress(iterable, desc, total)`` wraps the frame loop (a tqdm bar), or None.
    ``body``: the body to dress (default the open body; a subject.toml then says "open").
    ``cfg.shape`` shapes it (:func:`~fite_core.data.synthetic.synth_body`): the garment, the
    rig, the collider and every frame use the shaped body, and subject.toml's ``[shape]``
    records it, so the subject's ``load_body()`` gives the same body back.
    """
    out = Path(out)
    body_spec = "open"
    if body is None:
        base = load_body("open")
    else:
        base, body_spec = body, "body.npz"
    body = synth_body(cfg, base)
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
        base.save_npz(out / body_spec)
    info = SubjectInfo(name=out.name, body=body_spec, shape=subject_shape(cfg, body),
                       outfit=cfg.outfit, fps=cfg.fps,
                       notes=f"fite synth: Blender {bpy.app.version_string} cloth, "
                             f"motions {','.join(names)}, held out {','.join(sorted(holdout))}")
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
        v = y_up_to_z_up(fr.scan_v.astype(np.float64))
        for nm, faces, rgb in (("body", fr.scan_f[:fb], (0.6, 0.6, 0.6)),
                               ("garment", fr.scan_f[fb:], (0.75, 0.15, 0.2))):
            used = np.unique(faces)
            remap = np.full(len(v), -1, np.int64)
            remap[used] = np.arange(len(used))
            me = new_faces_mesh(nm, v[used], remap[faces], smooth=True)
            ob = bpy.data.objects.new(nm, me)
            ob.data.materials.append(_material(nm, rgb))
            scene.collection.objects.link(ob)
        center = y_up_to_z_up(fr.transl.astype(np.float64))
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
