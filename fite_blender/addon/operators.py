"""Operators of the extension and the settings they share.

Ids (scripts and tests call them): ``fite.import_motion``, ``fite.load_avatar``,
``fite.bake``, ``fite.train_start``, ``fite.train_cancel``, plus the template-inspection
operators ``fite.template_show``, ``fite.template_weights``, ``fite.field_slice``,
``fite.posmaps``, ``fite.features_pca``.

The work is done by plain functions (:func:`import_motion`, :func:`load_avatar_onto`,
:func:`start_training`, ...) that the batch entry calls as well; the operators only read
their properties, call them and report a :class:`FiteError` as one line.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, IntProperty, PointerProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from . import avatar_object
from .preferences import missing_dependencies, runtime

# fite_core.body.model.SMPL_JOINT_NAMES, spelled out: registration never imports fite_core
JOINT_ITEMS = [(n, n, f"SMPL joint {i}") for i, n in enumerate((
    "pelvis", "L_hip", "R_hip", "spine1", "L_knee", "R_knee", "spine2", "L_ankle", "R_ankle",
    "spine3", "L_foot", "R_foot", "neck", "L_collar", "R_collar", "head", "L_shoulder",
    "R_shoulder", "L_elbow", "R_elbow", "L_wrist", "R_wrist", "L_hand", "R_hand"))]
PROFILE_ITEMS = [("tiny", "Tiny", "seconds; smoke tests"),
                 ("draft", "Draft", "2 000 points in a few minutes on a CPU"),
                 ("cpu", "CPU", "the best result in about half an hour on a CPU"),
                 ("paper", "Paper", "the published settings (GPU)")]
MODE_ITEMS = [("POINTS", "Points", "the avatar's point cloud, rendered as small spheres"),
              ("SPLATS", "Splats", "a disc per point along its predicted normal: a closed "
                                   "surface that bakes and exports as a plain mesh"),
              ("MESH", "Mesh", "the template-topology mesh")]
PRECISION_ITEMS = [
    ("fp32", "Float32", "full precision"),
    ("auto", "Auto", "bfloat16 where the CPU (AMX, AVX-512 BF16) or the GPU has it natively, "
                     "else float32: several times faster, points within a few millimetres"),
    ("bf16", "BFloat16", "bfloat16 always (slow where the hardware lacks it)")]
# paths that may be relative to the .blend ("//..."): Blender 4.5+ warns about a "//" default
# unless the property says it supports them
PATH_OPTIONS = {"PATH_SUPPORTS_BLEND_RELATIVE"} if bpy.app.version >= (4, 5, 0) else set()


# ---------------------------------------------------------------- settings


class FiteSceneSettings(bpy.types.PropertyGroup):
    """Panel inputs, saved with the .blend (``scene.fite``)."""

    body: StringProperty(name="Body", default="open",
                         description="'open' (the shipped body) or an SMPL or SMPL-X "
                                     ".pkl/.npz file")
    run_dir: StringProperty(name="Avatar Run", subtype="DIR_PATH", options=PATH_OPTIONS,
                            description="a stage-two run folder (config.toml, checkpoint.pt)")
    armature: PointerProperty(name="Armature", type=bpy.types.Object,
                              poll=lambda self, obj: obj.type == "ARMATURE")
    mode: EnumProperty(name="Show As", items=MODE_ITEMS, default="POINTS")
    points: IntProperty(name="Points", default=0, min=0, max=200_000,
                        description="points of the avatar: 0 = the model's own; fewer = a "
                                    "preview subset; more = new points sampled on the "
                                    "template, features carried over from the model's")
    precision: EnumProperty(name="Precision", items=PRECISION_ITEMS, default="fp32",
                            description="the networks' arithmetic")
    bake_dir: StringProperty(name="Bake Folder", subtype="DIR_PATH", default="//fite_bake/",
                             options=PATH_OPTIONS)
    bake_ply: BoolProperty(name="PLY per Frame", default=False)
    bake_alembic: BoolProperty(name="Alembic", default=False)
    bake_usd: BoolProperty(name="USD", default=False)
    train_kind: EnumProperty(name="Stage", default="AVATAR", items=[
        ("TEMPLATE", "Template", "stage one: the implicit template (fite template train)"),
        ("AVATAR", "Avatar", "stage two: the point avatar (fite avatar train)")])
    subject_dir: StringProperty(name="Subject", subtype="DIR_PATH", options=PATH_OPTIONS,
                                description="a subject folder (subject.toml, train/, test/)")
    template_path: StringProperty(name="Template", subtype="FILE_PATH", options=PATH_OPTIONS,
                                  description="the clothed template .npz (stage two input)")
    profile: EnumProperty(name="Profile", items=PROFILE_ITEMS, default="cpu")
    train_out: StringProperty(name="Run Folder", subtype="DIR_PATH", default="//fite_run/",
                              options=PATH_OPTIONS)
    joint: EnumProperty(name="Joint", items=JOINT_ITEMS, default="L_shoulder")
    field_path: StringProperty(name="Skinning Field", subtype="FILE_PATH", options=PATH_OPTIONS)
    slice_axis: EnumProperty(name="Slice Normal", default="Z", items=[
        ("X", "X", "a sagittal slice"), ("Y", "Y", "a horizontal slice"),
        ("Z", "Z", "a frontal slice")])
    slice_offset: bpy.props.FloatProperty(name="Offset", default=0.0, unit="LENGTH",
                                          description="slice position from the body centre")


class FiteTrainingStatus(bpy.types.PropertyGroup):
    """Live training progress (``window_manager.fite_train``; not saved)."""

    running: BoolProperty(default=False)
    step: IntProperty(default=0)
    total: IntProperty(default=0)
    loss: bpy.props.FloatProperty(default=0.0)
    elapsed: bpy.props.FloatProperty(default=0.0)
    message: StringProperty(default="")
    run_dir: StringProperty(default="")


def _settings(context: Any) -> FiteSceneSettings:
    return context.scene.fite


def require_packages(modules: list[str]) -> None:
    """Stop with one line naming the missing packages (an ImportError: FiteError itself may
    be among what is missing)."""
    missing = [m for m in modules if m in missing_dependencies()]
    if missing:
        raise ImportError(f"missing Python packages: {', '.join(missing)} (install them in "
                          "the FITE extension's preferences)")


def fite_error_class() -> type[Exception]:
    try:
        from fite_core.errors import FiteError
    except ImportError:
        return RuntimeError
    return FiteError


class Reporting:
    """Mixin: check the Python packages ``requires`` names, run ``self._run(context)``;
    FiteError / missing modules -> one-line report."""

    requires: tuple[str, ...] = ("numpy", "torch", "fite_core")

    def execute(self, context):
        try:
            require_packages(list(self.requires))
            return self._run(context)
        except ModuleNotFoundError as exc:  # a package the list did not foresee
            missing = missing_dependencies() or [str(exc.name)]
            self.report({"ERROR"}, f"missing Python packages: {', '.join(missing)} (install "
                                   "them in the FITE extension's preferences)")
            return {"CANCELLED"}
        except (fite_error_class(), ImportError, ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}


class ModalJob:
    """Mixin of the operators that run a job from ``invoke`` under a window timer:
    :meth:`start_job` makes the job (``make()``), reports bad input, and starts the
    progress bar (to ``total(job)``) and a timer every ``interval`` seconds;
    :meth:`stop_job` ends both."""

    _timer: Any = None

    def start_job(self, context, make: Any, total: Any, interval: float) -> set:
        try:
            require_packages(list(self.requires))
            self._job = make()
        except (fite_error_class(), ImportError, ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, total(self._job))
        self._timer = wm.event_timer_add(interval, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def stop_job(self, context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()


# ---------------------------------------------------------------- motion


def import_motion(context: Any, path: str | Path, body_spec: str = "open", frame_start: int = 1,
                  fps_mode: str = "SCENE_FROM_MOTION", ground: bool = True,
                  with_mesh: bool = True, name: str = "") -> Any:
    """Import a motion onto a new SMPL-named armature; returns the armature object.

    The motion is retargeted to the body (``PoseSequence.retarget``: Y-up, the body's pelvis
    on the path of the motion's pelvis, AMASS files included); the armature's object
    transform then maps body Y-up to Blender Z-up (figure on the ground facing -Y).
    ``fps_mode``: ``SCENE_FROM_MOTION`` sets the scene fps to the motion's; ``RESAMPLE``
    resamples the motion to the scene's fps. The scene frame range is set to the motion.
    """
    from fite_core.body.files import load_body
    from fite_core.body.lbs import pose_body
    from fite_core.motion.files import load_motion
    from fite_core.motion.source import find_frame_folder

    from .armature import build_body_rig, keyframe_sequence

    scene = context.scene
    body = load_body(body_spec)
    seq = load_motion(find_frame_folder(Path(bpy.path.abspath(str(path)))))
    body = body.with_smpl_betas(seq.betas)
    seq = seq.retarget(body.joints[0])  # Y-up, the body's pelvis on the motion's path
    if fps_mode == "RESAMPLE":
        seq = seq.resample(scene.render.fps / scene.render.fps_base)
    else:
        fps = float(seq.fps)
        scene.render.fps = max(1, int(round(fps)))
        scene.render.fps_base = scene.render.fps / fps
    rig_name = name or Path(str(seq.source)).stem or "FITE_Body"
    arm, _mesh = build_body_rig(body, name=rig_name, with_mesh=with_mesh)
    keyframe_sequence(arm, seq.poses, seq.transl, frame_start=frame_start)
    if ground:
        lowest = float(pose_body(body, seq.poses[:1], seq.transl[:1]).vertices[0, :, 1].min())
        arm.location.z -= lowest  # body y is Blender z
    arm["fite_motion"] = str(seq.source)
    scene.frame_start = frame_start
    scene.frame_end = frame_start + seq.num_frames - 1
    scene.frame_set(frame_start)
    return arm


class FITE_OT_import_motion(Reporting, bpy.types.Operator, ImportHelper):
    """Import an AMASS .npz or a FITE/POP folder of frames as an SMPL armature"""

    bl_idname = "fite.import_motion"
    bl_label = "SMPL Motion (.npz)"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})
    body: StringProperty(name="Body", default="open",
                         description="'open' or an SMPL or SMPL-X .pkl/.npz file")
    frame_start: IntProperty(name="Start Frame", default=1)
    fps_mode: EnumProperty(name="Frame Rate", default="SCENE_FROM_MOTION", items=[
        ("SCENE_FROM_MOTION", "Set Scene FPS", "set the scene frame rate to the motion's"),
        ("RESAMPLE", "Resample", "resample the motion to the scene frame rate")])
    ground: BoolProperty(name="Stand on Ground", default=True,
                         description="move the armature so the first frame's feet touch z=0")
    with_mesh: BoolProperty(name="Body Mesh", default=True)

    def _run(self, context):
        arm = import_motion(context, self.filepath, self.body, self.frame_start, self.fps_mode,
                            self.ground, self.with_mesh)
        _settings(context).armature = arm
        self.report({"INFO"}, f"imported {arm.name}: frames {context.scene.frame_start}.."
                              f"{context.scene.frame_end}")
        return {"FINISHED"}


def menu_import(self, context):
    self.layout.operator(FITE_OT_import_motion.bl_idname, text="SMPL motion (.npz)")


# ---------------------------------------------------------------- avatar


def load_avatar_onto(context: Any, run_dir: str | Path, armature: Any, mode: str = "POINTS",
                     points: int = 0, name: str = "FITE Avatar", precision: str = "fp32"
                     ) -> Any:
    """Load a stage-two run and create its live avatar object on ``armature``."""
    run_dir = str(Path(bpy.path.abspath(str(run_dir))))
    avatar = avatar_object.load_avatar(run_dir, precision)
    return avatar_object.create_avatar_object(context, avatar, armature, run_dir=run_dir,
                                              mode=mode, points=points or None, name=name,
                                              precision=precision)


def _pick_armature(context: Any, name: str) -> Any:
    if name:
        obj = bpy.data.objects.get(name)
        if obj is None or obj.type != "ARMATURE":
            raise ValueError(f"{name!r} is not an armature object")
        return obj
    obj = _settings(context).armature or context.active_object
    if obj is None or obj.type != "ARMATURE":
        raise ValueError("choose a target armature (import a motion first)")
    return obj


class FITE_OT_load_avatar(Reporting, bpy.types.Operator):
    """Load a trained avatar (a stage-two run folder) onto an armature"""

    bl_idname = "fite.load_avatar"
    bl_label = "Load Avatar"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(name="Run Folder", subtype="DIR_PATH", options=PATH_OPTIONS)
    armature: StringProperty(name="Armature", description="armature object name "
                             "(default: the panel's armature or the active object)")
    mode: EnumProperty(name="Show As", items=MODE_ITEMS, default="POINTS")
    points: IntProperty(name="Points", default=0, min=0, max=200_000,
                        description="0 = the model's own points; fewer = a preview subset; "
                                    "more are sampled on the template")
    precision: EnumProperty(name="Precision", items=PRECISION_ITEMS, default="fp32")

    def invoke(self, context, event):
        s = _settings(context)
        if not self.directory and s.run_dir:
            self.directory, self.mode, self.points = s.run_dir, s.mode, s.points
            self.precision = s.precision
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def _run(self, context):
        if not self.directory:
            raise ValueError("choose a run folder")
        arm = _pick_armature(context, self.armature)
        obj = load_avatar_onto(context, self.directory, arm, self.mode, self.points,
                               precision=self.precision)
        self.report({"INFO"}, f"{obj.name}: {len(obj.data.vertices)} vertices on {arm.name}")
        return {"FINISHED"}


class FITE_OT_use_shipped_avatar(Reporting, bpy.types.Operator):
    """Fill in the folder of the avatar shipped with the extension (a dress on the open body)"""

    bl_idname = "fite.use_shipped_avatar"
    bl_label = "Shipped Avatar"

    def _run(self, context):
        from fite_core.avatar.model import shipped_avatar_dir

        path = shipped_avatar_dir()
        if not (path / "checkpoint.pt").exists():
            raise ValueError(f"{path}: the shipped avatar is missing from this installation")
        _settings(context).run_dir = str(path)
        self.report({"INFO"}, f"avatar run: {path}")
        return {"FINISHED"}


# ---------------------------------------------------------------- bake


def _active_avatar(context: Any, name: str = "") -> Any:
    obj = bpy.data.objects.get(name) if name else context.active_object
    if not avatar_object.is_avatar_object(obj) or (obj is not None and obj.get("fite_baked")):
        cands = avatar_object.avatar_objects(context.scene)
        obj = cands[0] if len(cands) == 1 and not name else None
    if obj is None:
        raise ValueError(f"{name or 'the active object'}: not a live FITE avatar object")
    return obj


def scan_colours(obj: Any) -> tuple[np.ndarray, np.ndarray]:
    """World-space vertices ``[V, 3]`` and their RGBA ``[V, 4]`` (linear) of a mesh object's
    active colour attribute (corner colours averaged per vertex)."""
    mesh = obj.data
    attr = mesh.color_attributes.active_color
    if attr is None and len(mesh.color_attributes):
        attr = mesh.color_attributes[0]
    if attr is None:
        raise ValueError(f"{obj.name}: the mesh has no colour attribute (import the scan "
                         "with its vertex colours)")
    n = len(mesh.vertices)
    co = np.empty(n * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    values = np.empty(len(attr.data) * 4, np.float32)
    attr.data.foreach_get("color", values)
    values = values.reshape(-1, 4)
    if attr.domain == "CORNER":
        loops = avatar_object.corner_vertices(mesh)
        total = np.zeros((n, 4))
        np.add.at(total, loops, values)
        count = np.bincount(loops, minlength=n)[:, None]
        values = (total / np.maximum(count, 1)).astype(np.float32)
    elif attr.domain != "POINT":
        raise ValueError(f"{obj.name}: colour attribute {attr.name!r} is on the "
                         f"{attr.domain.lower()} domain (expected point or corner)")
    m = np.asarray(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3], values


def colours_from_scan(avatar: Any, scan: Any) -> int:
    """Colour ``avatar``'s points from ``scan``'s vertex colours, where they lie now (pose
    the avatar like the scan first: a scan avatar on its fitted armature at the fitted
    frame), and keep the colours in its run folder for the run's next avatar objects.
    Returns the number of points coloured."""
    from fite_core.geometry.colors import transfer_colors

    bpy.context.view_layer.update()  # world matrices of objects made just now
    scan_pts, scan_rgba = scan_colours(scan)
    m = np.asarray(avatar.matrix_world, dtype=np.float64)
    pts = avatar_object.avatar_points(avatar).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    colours = transfer_colors(pts, scan_pts, scan_rgba)
    avatar_object.set_avatar_colours(avatar, colours)
    try:
        avatar_object.save_run_colours(avatar, colours)
    except OSError as exc:  # a read-only run (an installed package): the object keeps them
        print(f"FITE: colours of {avatar.name!r} not kept in its run folder: {exc}")
    return len(pts)


class FITE_OT_colors_from_scan(Reporting, bpy.types.Operator):
    """Colour the avatar's points from a scan's vertex colours (the avatar posed like the
    scan)"""

    bl_idname = "fite.colors_from_scan"
    bl_label = "Colours from Scan"
    bl_options = {"REGISTER", "UNDO"}
    requires = ("numpy", "scipy", "fite_core")

    object: StringProperty(name="Avatar", description="avatar object (default: the active "
                                                      "or only one)")
    scan: StringProperty(name="Scan", description="mesh object with vertex colours "
                                                  "(default: the selected one)")

    def _run(self, context):
        avatar = _active_avatar(context, self.object)
        scan = bpy.data.objects.get(self.scan) if self.scan else next(
            (o for o in context.selected_objects if o.type == "MESH" and o is not avatar
             and not avatar_object.is_avatar_object(o)), None)
        if scan is None or scan.type != "MESH":
            raise ValueError("choose a scan: a mesh object with vertex colours")
        n = colours_from_scan(avatar, scan)
        self.report({"INFO"}, f"{avatar.name}: {n} points coloured from {scan.name}")
        return {"FINISHED"}


class FITE_OT_bake(Reporting, ModalJob, bpy.types.Operator):
    """Bake the avatar over the scene frame range to a PC2 cache (Esc cancels)"""

    bl_idname = "fite.bake"
    bl_label = "Bake Avatar"
    bl_options = {"REGISTER"}

    object: StringProperty(name="Avatar Object")
    directory: StringProperty(name="Folder", subtype="DIR_PATH", options=PATH_OPTIONS)
    frame_start: IntProperty(name="Start", default=-1, description="-1 = scene start")
    frame_end: IntProperty(name="End", default=-1, description="-1 = scene end")
    name: StringProperty(name="Name", default="")
    ply: BoolProperty(name="PLY per Frame", default=False)
    alembic: BoolProperty(name="Alembic", default=False)
    usd: BoolProperty(name="USD", default=False)

    _job = None

    def _make_job(self, context):
        from .bake import BakeJob, BakeSettings

        s = _settings(context)
        obj = _active_avatar(context, self.object)
        scene = context.scene
        start = self.frame_start if self.frame_start >= 0 else scene.frame_start
        end = self.frame_end if self.frame_end >= 0 else scene.frame_end
        settings = BakeSettings(start, end, self.directory or s.bake_dir,
                                self.name or f"{obj.name} Baked", self.ply, self.alembic,
                                self.usd)
        return BakeJob(context, obj, settings)

    def _done(self, context, job):
        res = job.finish()
        self.report({"INFO"}, f"baked {res.frames} frames of {res.points} points to {res.pc2}")
        context.window_manager.fite_last_bake = json.dumps(dataclasses.asdict(res))
        return {"FINISHED"}

    def _run(self, context):
        job = self._make_job(context)
        wm = context.window_manager
        wm.progress_begin(0, job.total)
        try:
            while not job.step():
                wm.progress_update(job.done)
        finally:
            wm.progress_end()
        return self._done(context, job)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        return self.start_job(context, lambda: self._make_job(context),
                              lambda job: job.total, 0.001)

    def _stop(self, context):
        self.stop_job(context)

    def modal(self, context, event):
        if event.type == "ESC":
            res = self._job.cancel()
            self._stop(context)
            if res is None:
                self.report({"WARNING"}, "bake cancelled before its first frame")
            else:
                self.report({"WARNING"}, f"bake cancelled: {res.frames} frames kept in "
                                         f"{res.pc2}")
                context.window_manager.fite_last_bake = json.dumps(dataclasses.asdict(res))
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            finished = self._job.step()
        except Exception as exc:
            self._stop(context)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        context.window_manager.progress_update(self._job.done)
        if not finished:
            return {"RUNNING_MODAL"}
        self._stop(context)
        return self._done(context, self._job)


# ---------------------------------------------------------------- training


@dataclasses.dataclass
class TrainingJob:
    """A ``fite ... train`` subprocess and what its ``log.jsonl`` said so far."""

    process: subprocess.Popen
    run_dir: Path
    console_log: Path
    started: float
    offset: int = 0
    steps: list[int] = dataclasses.field(default_factory=list)
    losses: list[float] = dataclasses.field(default_factory=list)
    total: int = 0
    done: bool = False


def training_command(kind: str, subject: str, profile: str, out: str, template: str = ""
                     ) -> list[str]:
    """The ``fite`` command line of a training run, as this Python runs it."""
    base = [sys.executable, "-m", "fite_core.cli"]
    if kind == "TEMPLATE":
        return base + ["template", "train", "--subject", subject, "--profile", profile,
                       "--out", out]
    if not template:
        raise ValueError("stage two needs a template .npz (fite template extract)")
    return base + ["avatar", "train", "--subjects", subject, "--template", template,
                   "--profile", profile, "--out", out]


def subprocess_env() -> dict[str, str]:
    """The environment of a ``fite`` subprocess: this one's, with this Python's ``sys.path``
    (Blender's packages, the extension's wheels and site-packages) as ``PYTHONPATH``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p and os.path.isdir(p))
    return env


def start_training(kind: str, subject: str, profile: str, out: str, template: str = ""
                   ) -> TrainingJob:
    """Start training as a subprocess (Blender stays responsive); poll with a timer."""
    rt = runtime()
    if rt.training is not None and rt.training.process.poll() is None:
        raise ValueError("a training run is already going; cancel it first")
    from .bake import absolute_folder

    out_p = absolute_folder(out, "run folder")
    cmd = training_command(kind, str(Path(bpy.path.abspath(subject))), profile, str(out_p),
                           str(Path(bpy.path.abspath(template))) if template else "")
    out_p.parent.mkdir(parents=True, exist_ok=True)
    console = out_p.parent / f"{out_p.name}.console.log"
    with open(console, "w", encoding="utf-8") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                env=subprocess_env())
    job = TrainingJob(proc, out_p, console, time.time())
    rt.training = job
    if not bpy.app.timers.is_registered(poll_training):
        bpy.app.timers.register(poll_training, first_interval=0.5)
    return job


def read_log(job: TrainingJob) -> None:
    """Read the new complete lines of the run's ``log.jsonl`` (interface 7)."""
    path = job.run_dir / "log.jsonl"
    if not path.exists():
        return
    with open(path, "rb") as fh:
        fh.seek(job.offset)
        chunk = fh.read()
    end = chunk.rfind(b"\n")
    if end < 0:
        return
    job.offset += end + 1
    for line in chunk[:end].splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("event") == "done":
            job.done = True
        elif "step" in rec and "loss" in rec:
            job.steps.append(int(rec["step"]))
            job.losses.append(float(rec["loss"]))
            job.total = int(rec.get("total", job.total))


def set_image(name: str, rgba: np.ndarray) -> Any:
    """Create or update a generated image from ``rgba [H,W,4]`` (row 0 = top)."""
    h, w = rgba.shape[:2]
    img = bpy.data.images.get(name)
    if img is None or tuple(img.size) != (w, h):
        if img is not None:
            bpy.data.images.remove(img)
        img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], np.float32).reshape(-1))
    img.update()
    img.preview_ensure()
    return img


def failure_message(console: Path, returncode: int | None, command: str) -> str:
    """Why a ``fite`` subprocess failed: the last ``fite: error:`` line of its ``console``
    log (the message alone), else its last line that is not a progress bar."""
    try:
        text = console.read_text("utf-8", "replace").replace("\r", "\n")
    except OSError:
        text = ""
    lines = [ln.strip() for ln in text.split("\n") if ln.strip()]
    for ln in reversed(lines):
        if ln.startswith("fite: error:"):
            return ln[len("fite: error:"):].strip()
    last = next((ln for ln in reversed(lines) if "%|" not in ln), "")
    return f"{command} failed (exit {returncode})" + (f": {last}" if last else "")


def last_progress_line(path: Path, tail: int = 4096) -> str:
    """The last progress-bar line of a training subprocess's console log (the stage it is
    in and how far, e.g. "template: samples + correspondences: 40%| 4/10"), or ""."""
    if not path.exists():
        return ""
    with open(path, "rb") as fh:
        fh.seek(max(0, path.stat().st_size - tail))
        text = fh.read().decode("utf-8", "replace")
    parts = [p.strip() for p in text.replace("\r", "\n").split("\n")]
    parts = [p for p in parts if p and not p.startswith(("+ ", "fite: warning"))]
    line = parts[-1] if parts else ""
    bar = line.find("|")  # drop the drawn bar, keep the label, the percentage and the count
    if bar > 0 and line.count("|") >= 2:
        line = line[:bar] + line[line.rindex("|") + 1:]
    return line[:120]


def poll_training() -> float | None:
    """``bpy.app.timers`` callback: progress and loss into ``window_manager.fite_train``."""
    job = runtime().training
    if job is None:
        return None
    read_log(job)
    status = bpy.context.window_manager.fite_train
    status.run_dir = str(job.run_dir)
    status.elapsed = time.time() - job.started
    if job.steps:
        from fite_core.eval.pictures import loss_curve_pixels

        status.step, status.total, status.loss = job.steps[-1], job.total, job.losses[-1]
        set_image("FITE Loss", loss_curve_pixels(job.steps, job.losses))
    rc = job.process.poll()
    status.running = rc is None
    if rc is None:
        stage = last_progress_line(job.console_log)
        status.message = f"step {status.step}/{status.total}" if job.steps else \
            (stage or "starting...")
        return 1.0
    read_log(job)
    if rc == 0:
        status.message = f"done: {job.run_dir}"
    else:
        tail = job.console_log.read_text("utf-8", "replace").strip().splitlines()[-1:] \
            if job.console_log.exists() else []
        status.message = f"failed (exit {rc}): {tail[0] if tail else ''}"[:200]
    return None


def stop_process(process: subprocess.Popen, timeout: float = 10.0) -> None:
    """Terminate a subprocess, killing it if it has not ended after ``timeout`` seconds."""
    process.terminate()
    try:
        process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def cancel_training() -> bool:
    job = runtime().training
    if job is None or job.process.poll() is not None:
        return False
    stop_process(job.process)
    return True


class FITE_OT_train_start(Reporting, bpy.types.Operator):
    """Start training in a subprocess (fite template train / fite avatar train)"""

    bl_idname = "fite.train_start"
    bl_label = "Start Training"

    kind: EnumProperty(name="Stage", items=[("TEMPLATE", "Template", ""),
                                            ("AVATAR", "Avatar", ""), ("PANEL", "Panel", "")],
                       default="PANEL")
    subject: StringProperty(name="Subject", subtype="DIR_PATH", options=PATH_OPTIONS)
    template: StringProperty(name="Template", subtype="FILE_PATH", options=PATH_OPTIONS)
    profile: StringProperty(name="Profile", default="")
    out: StringProperty(name="Run Folder", subtype="DIR_PATH", options=PATH_OPTIONS)

    def _run(self, context):
        s = _settings(context)
        kind = s.train_kind if self.kind == "PANEL" else self.kind
        subject = self.subject or s.subject_dir
        if not subject:
            raise ValueError("choose a subject folder")
        job = start_training(kind, subject, self.profile or s.profile, self.out or s.train_out,
                             self.template or s.template_path)
        status = context.window_manager.fite_train
        status.running, status.step, status.total, status.message = True, 0, 0, "starting..."
        status.run_dir = str(job.run_dir)
        self.report({"INFO"}, f"training into {job.run_dir}")
        return {"FINISHED"}


class FITE_OT_train_cancel(bpy.types.Operator):
    """Stop the running training subprocess (its last checkpoint stays)"""

    bl_idname = "fite.train_cancel"
    bl_label = "Cancel Training"

    def execute(self, context):
        if not cancel_training():
            self.report({"WARNING"}, "no training is running")
            return {"CANCELLED"}
        poll_training()
        context.window_manager.fite_train.message = "cancelled"
        return {"FINISHED"}


# ---------------------------------------------------------------- template inspection


def _template_source(context: Any) -> tuple[Any, Any]:
    """``(template, avatar | None)`` from the active avatar object or the panel's path."""
    obj = context.active_object
    live = avatar_object.live_avatar(obj) if avatar_object.is_avatar_object(obj) else None
    if live is not None:
        return live.avatar.template, live.avatar
    path = _settings(context).template_path
    if path:
        from fite_core.template.package import ClothedTemplate

        return ClothedTemplate.load(bpy.path.abspath(path)), None
    raise ValueError("select a FITE avatar object or set a template file")


def show_template(context: Any, template: Any, name: str = "FITE Template") -> Any:
    """The canonical template mesh (Y-up body space, rotated to Z-up) with one float
    attribute per joint weight (``w_<joint>``)."""
    from fite_core.geometry.axes import Y_UP_TO_Z_UP_EULER

    mesh = avatar_object.new_faces_mesh(name, template.mesh_vertices, template.mesh_faces,
                                        smooth=True)
    w = np.asarray(template.mesh_weights, np.float32)
    for j, (jname, _, _) in enumerate(JOINT_ITEMS):
        attr = mesh.attributes.new(f"w_{jname}", "FLOAT", "POINT")
        attr.data.foreach_set("value", np.ascontiguousarray(w[:, j]))
    obj = bpy.data.objects.new(name, mesh)
    obj.rotation_euler = Y_UP_TO_Z_UP_EULER
    obj["fite_template"] = True
    context.collection.objects.link(obj)
    return obj


def color_by_joint(obj: Any, joint: str) -> None:
    """Colour a template object by the skinning weight of ``joint``."""
    from fite_core.eval.pictures import weight_colors

    mesh = obj.data
    attr = mesh.attributes.get(f"w_{joint}")
    if attr is None:
        raise ValueError(f"{obj.name}: no weights (make it with 'Show Template')")
    vals = np.empty(len(mesh.vertices), np.float32)
    attr.data.foreach_get("value", vals)
    col = mesh.color_attributes.get("fite_weight") or mesh.color_attributes.new(
        "fite_weight", "FLOAT_COLOR", "POINT")
    col.data.foreach_set("color", weight_colors(vals).reshape(-1))
    mesh.color_attributes.active_color = col
    mesh.update()


class FITE_OT_template_show(Reporting, bpy.types.Operator):
    """Show the canonical clothed template of the active avatar (or the chosen file)"""

    bl_idname = "fite.template_show"
    bl_label = "Show Template"
    bl_options = {"REGISTER", "UNDO"}

    def _run(self, context):
        template, _ = _template_source(context)
        obj = show_template(context, template)
        color_by_joint(obj, _settings(context).joint)
        self.report({"INFO"}, f"{obj.name}: {len(obj.data.vertices)} vertices")
        return {"FINISHED"}


class FITE_OT_template_weights(Reporting, bpy.types.Operator):
    """Colour the template by the skinning weight of the chosen joint"""

    bl_idname = "fite.template_weights"
    bl_label = "Colour by Joint Weight"
    bl_options = {"REGISTER", "UNDO"}
    requires = ("numpy", "fite_core")

    joint: StringProperty(name="Joint", default="")

    def _run(self, context):
        obj = context.active_object
        if obj is None or not obj.get("fite_template"):
            obj = next((o for o in context.scene.objects if o.get("fite_template")), None)
        if obj is None:
            raise ValueError("no template object; use 'Show Template' first")
        color_by_joint(obj, self.joint or _settings(context).joint)
        return {"FINISHED"}


class FITE_OT_field_slice(Reporting, bpy.types.Operator):
    """An image of a slice of the skinning field (weight of the chosen joint)"""

    bl_idname = "fite.field_slice"
    bl_label = "Skinning Field Slice"

    def _run(self, context):
        from fite_core.eval.pictures import field_slice_image
        from fite_core.skinning.diffused import SkinningField

        s = _settings(context)
        if not s.field_path:
            raise ValueError("choose a skinning field file")
        template, _ = _template_source(context)
        field = SkinningField.load(bpy.path.abspath(s.field_path))
        j = [n for n, _, _ in JOINT_ITEMS].index(s.joint)
        set_image("FITE Field Slice", field_slice_image(field, template.body_vertices, j,
                                                        s.slice_axis, s.slice_offset))
        return {"FINISHED"}


class FITE_OT_posmaps(Reporting, bpy.types.Operator):
    """Images of the current frame's four posmaps of the active avatar"""

    bl_idname = "fite.posmaps"
    bl_label = "Current Posmaps"

    def _run(self, context):
        obj = _active_avatar(context)
        live = avatar_object.live_avatar(obj)
        arm = avatar_object.armature_of(obj)
        if live is None or arm is None:
            raise ValueError(f"{obj.name}: its avatar or armature is not available")
        from fite_core.eval.pictures import posmap_pictures

        pose, _ = avatar_object.current_pose(arm)
        for k, img in enumerate(posmap_pictures(live.avatar.posmaps(pose))):
            set_image(f"FITE Posmap {k}", img)
        return {"FINISHED"}


class FITE_OT_features_pca(Reporting, bpy.types.Operator):
    """The avatar's geometric features as PCA colours on its canonical points"""

    bl_idname = "fite.features_pca"
    bl_label = "Features as PCA Colours"
    bl_options = {"REGISTER", "UNDO"}

    def _run(self, context):
        from fite_core.eval.pictures import pca_colors
        from fite_core.geometry.axes import Y_UP_TO_Z_UP_EULER

        obj = _active_avatar(context)
        live = avatar_object.live_avatar(obj)
        av = live.avatar if live else None
        feats = getattr(av, "features", None)
        state = getattr(av, "state", None)
        if feats is None or state is None:
            raise ValueError("this avatar exposes no geometric features")
        f = feats[av.subject_index]
        f = f.detach().cpu().numpy() if hasattr(f, "detach") else np.asarray(f)
        mesh = avatar_object.new_points_mesh("FITE Features", state.points_np, None)
        col = mesh.color_attributes.new("fite_pca", "FLOAT_COLOR", "POINT")
        col.data.foreach_set("color", pca_colors(f).reshape(-1))
        pobj = bpy.data.objects.new("FITE Features", mesh)
        pobj.rotation_euler = Y_UP_TO_Z_UP_EULER
        context.collection.objects.link(pobj)
        avatar_object.add_points_modifier(pobj, avatar_object.splat_radius(state.points_np))
        return {"FINISHED"}


CLASSES = (
    FiteSceneSettings, FiteTrainingStatus, FITE_OT_import_motion, FITE_OT_load_avatar,
    FITE_OT_use_shipped_avatar, FITE_OT_colors_from_scan, FITE_OT_bake, FITE_OT_train_start,
    FITE_OT_train_cancel,
    FITE_OT_template_show, FITE_OT_template_weights, FITE_OT_field_slice, FITE_OT_posmaps,
    FITE_OT_features_pca,
)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.fite = PointerProperty(type=FiteSceneSettings)
    bpy.types.WindowManager.fite_train = PointerProperty(type=FiteTrainingStatus)
    bpy.types.WindowManager.fite_last_bake = StringProperty(default="")
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    cancel_training()
    if bpy.app.timers.is_registered(poll_training):
        bpy.app.timers.unregister(poll_training)
    runtime().training = None
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    del bpy.types.WindowManager.fite_last_bake
    del bpy.types.WindowManager.fite_train
    del bpy.types.Scene.fite
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
