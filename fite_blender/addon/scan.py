"""The Scan panel's work: fit the body to an imported scan, edit the fit, write the subject.

Ids: ``fite.scan_fit`` (Fit Body), ``fite.scan_refit`` (Refit), ``fite.scan_cancel``,
``fite.scan_write_subject``.

- **Fit Body** exports the scan (the active mesh object, evaluated, world space) to a PLY in
  metres with Z up and runs ``fite scan fit SCAN --unit m --up z --json`` as a subprocess
  into a fresh folder of this session's scratch folder; its stderr (the tqdm bar) is the
  progress shown in the panel and the status bar. From the UI it is a modal operator (a
  timer polls the subprocess, Esc cancels: the subprocess is killed and its folder removed,
  the previous result stays); from a script or in background mode it waits.
- The result is the "FITE Fitted Body" mesh, skinned to an SMPL-named armature
  (:mod:`.armature`) posed to the fit. The armature converts body space (Y-up metres) to
  Blender (Z-up; ``1 / scale_length`` for a scene not in metres), which is the frame the
  scan was exported in, so the body overlays the scan.
- The shape is one slider per shape parameter (``scene.fite_scan.shape``, clamped to the
  body's bounds): a change reshapes the rest body, moves the bones and keeps the pose.
- **Refit** writes a start (``fit.npz`` keys: names, shape, scale, pose [1,72], transl [1,3],
  body space) from the sliders and the armature's current pose and runs the fit with
  ``--init``.
- **Write Subject** copies the last fit's subject folder to the chosen folder.

The process state (the running job, the scratch folder, the loaded bodies) is a
:class:`ScanSession` in :func:`.preferences.runtime`; what is saved with the .blend is
``scene.fite_scan``. The scratch folder lives as long as the Blender session.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

import bpy
import numpy as np
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from . import avatar_object
from .armature import apply_pose, build_body_rig, read_pose, reshape_rig
from .bake import absolute_folder
from .operators import (
    PATH_OPTIONS,
    ModalJob,
    Reporting,
    failure_message,
    fite_error_class,
    last_progress_line,
    stop_process,
    subprocess_env,
)
from .preferences import runtime

FITTED_NAME = "FITE Fitted Body"
RIG_NAME = "FITE Fitted Body Rig"
#: what ``fite scan fit`` needs besides what the add-on itself uses
FIT_REQUIRES = ("numpy", "torch", "scipy", "trimesh", "igl", "tqdm", "fite_core")
#: the result of one fit inside its run folder
SUBJECT = "subject"
#: a fitted body further than this (median, metres) from its fitted/NAME.ply is reported
OVERLAY_TOLERANCE_M = 0.01


# ---------------------------------------------------------------- settings


def _shape_get(self: Any) -> float:
    return self.stored


def _shape_set(self: Any, value: float) -> None:
    self.stored = min(max(float(value), self.lo), self.hi)


def _shape_update(self: Any, context: Any) -> None:
    """A slider moved: reshape the fitted body (an update callback cannot report, so a
    failure goes to the panel's status line)."""
    try:
        reshape_from_sliders(context)
    except (fite_error_class(), ImportError, ValueError, OSError, RuntimeError) as exc:
        context.window_manager.fite_scan_status.message = f"shape not applied: {exc}"[:200]


class FiteShapeValue(bpy.types.PropertyGroup):
    """One shape parameter of the fitted body (``name`` is the parameter's)."""

    lo: FloatProperty(name="Lowest", default=0.0)
    hi: FloatProperty(name="Highest", default=1.0)
    fitted: FloatProperty(name="Fitted", description="the value of the last fit")
    stored: FloatProperty(name="Stored", options={"HIDDEN"})
    # one value, two soft ranges: a slider for parameters within [0, 1] (the open body's
    # phenotype), a wider one for SMPL's betas (+-5); both clamp to [lo, hi]
    value: FloatProperty(name="Value", get=_shape_get, set=_shape_set, update=_shape_update,
                         soft_min=0.0, soft_max=1.0, step=1, precision=3,
                         description="shape parameter (clamped to the body's range)")
    value_wide: FloatProperty(name="Value", get=_shape_get, set=_shape_set,
                              update=_shape_update, soft_min=-5.0, soft_max=5.0, step=5,
                              precision=3,
                              description="shape parameter (clamped to the body's range)")


class FiteScanSettings(bpy.types.PropertyGroup):
    """The Scan panel's inputs and the last fit, saved with the .blend (``scene.fite_scan``)."""

    config_path: StringProperty(
        name="Fit Settings", subtype="FILE_PATH", options=PATH_OPTIONS,
        description="a TOML with a [config] table of ScanFitConfig values (fewer points and "
                    "steps fit faster); empty = the defaults")
    subject_out: StringProperty(name="Subject Folder", subtype="DIR_PATH",
                                default="//fite_subject/", options=PATH_OPTIONS,
                                description="where Write Subject puts the fit (an earlier "
                                            "fit there is replaced)")
    scan: PointerProperty(name="Scan", type=bpy.types.Object,
                          poll=lambda self, obj: obj.type == "MESH")
    fitted: PointerProperty(name="Fitted Body", type=bpy.types.Object)
    shape: CollectionProperty(type=FiteShapeValue)
    scale: FloatProperty(name="Scale", default=1.0,
                         description="the fit's uniform scale after the shape")
    body_spec: StringProperty(name="Fitted Body's Body", default="open")
    result_dir: StringProperty(name="Last Fit", subtype="DIR_PATH",
                               description="the last fit's subject folder (scratch)")
    summary: StringProperty(name="Summary", description="the last fit's JSON line")
    avatar_out: StringProperty(name="Avatar Folder", subtype="DIR_PATH",
                               default="//fite_scan_avatar/", options=PATH_OPTIONS,
                               description="where Make Avatar builds the avatar (a stopped "
                                           "one there is resumed)")
    avatar_profile: EnumProperty(
        name="Quality", default="draft",
        items=[("tiny", "Test", "seconds: a rough avatar to try the steps"),
               ("draft", "Draft", "minutes on a laptop CPU: the default"),
               ("cpu", "CPU", "twice the feature steps on more scan points"),
               ("paper", "Paper", "the published sizes (hours without a GPU)")])
    prior_dir: StringProperty(name="Prior", subtype="DIR_PATH", options=PATH_OPTIONS,
                              description="a stage-two run trained on other subjects; empty "
                                          "= the prior shipped with the extension")
    avatar_points: IntProperty(name="Points", default=0, min=0, max=200_000,
                               description="template points the avatar trains; 0 = the "
                                           "prior's")


class FiteScanStatus(bpy.types.PropertyGroup):
    """Live fit progress (``window_manager.fite_scan_status``; not saved)."""

    running: BoolProperty(default=False)
    message: StringProperty(default="")
    done: IntProperty(default=0)
    total: IntProperty(default=0)
    elapsed: FloatProperty(default=0.0)


def settings(context: Any) -> FiteScanSettings:
    return context.scene.fite_scan


# ---------------------------------------------------------------- process state


class ProcessJob:
    """What the jobs of the Scan panel share: a ``process`` (``subprocess.Popen``, started
    by :func:`spawn` at time ``started``) writing into open ``files`` (its stdout and its
    stderr, the ``console`` log); ``cancelled`` once :meth:`stop` ended it."""

    process: subprocess.Popen
    files: list[IO]
    started: float
    cancelled: bool
    console: Path

    def running(self) -> bool:
        return self.process.poll() is None

    def close(self) -> None:
        for fh in self.files:
            fh.close()
        self.files.clear()

    def stop(self) -> None:
        """Terminate the subprocess (:func:`.operators.stop_process`) and close its files."""
        stop_process(self.process)
        self.cancelled = True
        self.close()


def spawn(cmd: list[str], stdout: Path, console: Path) -> tuple[subprocess.Popen, list[IO]]:
    """Start ``cmd`` (a ``fite`` command line) with its stdout into ``stdout`` and its stderr
    into ``console``; returns the process and the two open files."""
    out = open(stdout, "w", encoding="utf-8")
    err = open(console, "w", encoding="utf-8")
    try:
        return subprocess.Popen(cmd, stdout=out, stderr=err, env=subprocess_env()), [out, err]
    except OSError:
        out.close()
        err.close()
        raise


def read_progress(status: Any, job: ProcessJob) -> tuple[str, re.Match | None]:
    """``status.running`` and ``status.elapsed`` of ``job``; returns the last progress line of
    its console and the ``done/total`` count in it (None when there is none)."""
    status.running = job.running()
    status.elapsed = time.time() - job.started
    line = last_progress_line(job.console)
    return line, re.search(r"(\d+)/(\d+)", line)


@dataclasses.dataclass
class ScanFitJob(ProcessJob):
    """A ``fite scan fit`` subprocess and its run folder (the scan PLY, the start of a refit,
    its stdout and stderr, the subject folder it writes)."""

    process: subprocess.Popen
    folder: Path
    scan: str  # the scan object's name
    name: str  # the scan file's stem: the frame's name
    body: str  # the body spec ('open' or an absolute file)
    refit: bool
    started: float
    files: list[IO] = dataclasses.field(default_factory=list)
    cancelled: bool = False

    @property
    def out(self) -> Path:
        return self.folder / SUBJECT

    @property
    def console(self) -> Path:
        return self.folder / "console.log"

    @property
    def stdout(self) -> Path:
        return self.folder / "stdout.json"

    @property
    def scan_ply(self) -> Path:
        return self.folder / f"{self.name}.ply"


@dataclasses.dataclass
class ScanSession:
    """The Scan panel's process state: the running job, this session's scratch folder (one
    subfolder per fit), the bodies loaded so far (by spec)."""

    root: Path | None = None
    job: ScanFitJob | None = None
    bodies: dict[str, Any] = dataclasses.field(default_factory=dict)
    runs: int = 0

    def new_folder(self) -> Path:
        if self.root is None or not self.root.is_dir():
            self.root = Path(tempfile.mkdtemp(prefix="fite_scan_"))
        while True:
            self.runs += 1
            folder = self.root / f"fit{self.runs:03d}"
            if not folder.exists():
                folder.mkdir()
                return folder

    def owns(self, path: Path) -> bool:
        return self.root is not None and path.resolve().is_relative_to(self.root.resolve())


def session() -> ScanSession:
    rt = runtime()
    if rt.scan is None:
        rt.scan = ScanSession()
    return rt.scan


def fit_running() -> bool:
    job = runtime().scan.job if runtime().scan is not None else None
    return job is not None and job.running()


def base_body(spec: str) -> Any:
    """The body ``spec`` names, unshaped (loaded once per session)."""
    cache = session().bodies
    if spec not in cache:
        from fite_core.body.files import load_body

        cache[spec] = load_body(spec)
    return cache[spec]


def unit_scale(context: Any) -> float:
    """Metres per Blender unit."""
    return float(context.scene.unit_settings.scale_length) or 1.0


# ---------------------------------------------------------------- the scan and the fit


def is_fite_object(obj: Any) -> bool:
    """Made by this extension (the fitted body, an avatar, a template...), not a scan."""
    return bool(obj.get("fite_fitted_body") or obj.get("fite_fitted_rig")
                or obj.get("fite_template") or obj.get("fite_baked")
                or avatar_object.is_avatar_object(obj))


def _in_scene(context: Any, obj: Any) -> bool:
    return obj is not None and context.scene.objects.get(obj.name) == obj


def find_scan(context: Any) -> tuple[Any | None, str]:
    """``(scan object, "")``, or ``(None, what to do)``.

    The scan is the active mesh object; while the fitted body or its armature is active
    (editing the fit), it is the scan fitted last.
    """
    obj = context.active_object
    if obj is not None and obj.type == "MESH" and not is_fite_object(obj):
        return obj, ""
    stored = settings(context).scan
    if (obj is None or obj.get("fite_fitted_body") or obj.get("fite_fitted_rig")) \
            and _in_scene(context, stored):
        return stored, ""
    if obj is None:
        return None, ("no active object: select the scan, a mesh object imported with File > "
                      "Import (OBJ, PLY, STL, glTF)")
    if obj.type != "MESH":
        kind = obj.type.lower().replace("_", " ")
        return None, (f"{obj.name!r} is {'an' if kind[0] in 'aeiou' else 'a'} {kind} object, "
                      "not a mesh: select the scan, a mesh object imported with File > Import")
    return None, f"{obj.name!r} was made by FITE: select the scan (an imported mesh object)"


def fitted_rig(context: Any) -> tuple[Any, Any] | None:
    """``(armature, fitted body mesh)`` of the last fit, when both are still in the scene."""
    mesh = settings(context).fitted
    if not _in_scene(context, mesh):
        return None
    arm = mesh.parent
    if arm is None or arm.type != "ARMATURE" or not _in_scene(context, arm):
        return None
    return arm, mesh


def file_stem(name: str) -> str:
    """An object name as a file stem (the fit's frame name)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "scan"


def export_scan(context: Any, obj: Any, path: Path) -> dict:
    """Write ``obj``'s evaluated mesh in world space as a PLY in metres (Z up, Blender's);
    returns its vertex and face counts and height. Refuses an object with no vertices or
    one that is not a standing person's height along Z."""
    from fite_core.data.scans import PERSON_HEIGHT_M
    from fite_core.geometry.ply import write_ply

    evaluated = obj.evaluated_get(context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        n = len(mesh.vertices)
        co = np.empty(n * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        mesh.calc_loop_triangles()
        tris = np.empty(len(mesh.loop_triangles) * 3, np.int32)
        mesh.loop_triangles.foreach_get("vertices", tris)
        world = np.array(evaluated.matrix_world, dtype=np.float64)
    finally:
        evaluated.to_mesh_clear()
    if n == 0:
        raise ValueError(f"{obj.name!r} has no vertices: select the scan")
    points = (co.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T + world[:3, 3])
    points *= unit_scale(context)
    if not np.isfinite(points).all():
        raise ValueError(f"{obj.name!r} has vertices at NaN or infinity")
    faces = tris.reshape(-1, 3).astype(np.int64)
    if np.linalg.det(world[:3, :3]) < 0:  # a mirroring transform: keep the faces outward
        faces = faces[:, ::-1]
    height = float(np.ptp(points[:, 2]))
    lo, hi = PERSON_HEIGHT_M
    if not lo <= height <= hi:
        raise ValueError(
            f"{obj.name!r} is {height:.3g} m tall along Z, and a person is {lo:g} to {hi:g} m: "
            "the scan must stand upright along Blender's Z, in metres (a centimetre scan "
            "needs a scale of 0.01; a Y-up file needs the importer's Up axis set)")
    write_ply(path, points.astype(np.float32), faces if len(faces) else None)
    return {"vertices": n, "faces": int(len(faces)), "height_m": height}


def fit_command(scan: Path, out: Path, body: str, config: Path | None = None,
                init: Path | None = None) -> list[str]:
    """The ``fite scan fit`` command line, as this Python runs it."""
    cmd = [sys.executable, "-m", "fite_core.cli", "scan", "fit", str(scan), "--out", str(out),
           "--body", body, "--unit", "m", "--up", "z", "--json"]
    if config is not None:
        cmd += ["--config", str(config)]
    if init is not None:
        cmd += ["--init", str(init)]
    return cmd


def _body_arg(spec: str) -> str:
    spec = spec.strip() or "open"
    return spec if spec == "open" else str(absolute_folder(spec, "body file"))


def rig_frame(context: Any, arm: Any) -> np.ndarray:
    """The rigid ``[4, 4]`` from the armature's space to the fit's body frame: identity while
    the armature object stays where it was put; a move of the object becomes part of the
    root's rotation and translation."""
    from fite_core.geometry.axes import Y_UP_TO_Z_UP

    home_inv = np.eye(4)
    home_inv[:3, :3] = Y_UP_TO_Z_UP.T * unit_scale(context)  # metres, Y up
    frame = home_inv @ np.array(arm.matrix_world, dtype=np.float64)  # translation: metres
    rot = frame[:3, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-4:
        raise ValueError(f"{arm.name!r} is scaled: clear its scale (Object > Clear > Scale) "
                         "and change the body's size with the shape sliders")
    return frame


def current_fit(context: Any) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """``(shape [S], scale, pose [72], transl [3])`` of the sliders and the fitted armature's
    current pose, in body space."""
    rig = fitted_rig(context)
    if rig is None:
        raise ValueError("no fitted body: use Fit Body first")
    s = settings(context)
    shape = np.array([item.value for item in s.shape], dtype=np.float64)
    pose, transl = read_pose(rig[0], rig_frame(context, rig[0]))
    return shape, float(s.scale), np.asarray(pose, np.float64), np.asarray(transl, np.float64)


def write_start(path: Path, name: str, shape: np.ndarray, scale: float, pose: np.ndarray,
                transl: np.ndarray) -> None:
    """A start for ``fite scan fit --init``: one scan's fit in ``fit.npz``'s keys."""
    from fite_core.fileio import save_npz_atomic

    save_npz_atomic(path, names=np.array([name]), shape=np.asarray(shape, np.float64),
                    scale=np.array(float(scale)), pose=np.asarray(pose, np.float64)[None],
                    transl=np.asarray(transl, np.float64)[None])


def start_fit(context: Any, refit: bool = False) -> ScanFitJob:
    """Export the scan and start ``fite scan fit`` (``refit``: from the sliders and the
    armature's pose) as a subprocess; poll the job, then :func:`finish_fit`."""
    sess = session()
    if sess.job is not None and sess.job.running():
        raise ValueError("a fit is already running: cancel it first")
    obj, hint = find_scan(context)
    if obj is None:
        raise ValueError(hint)
    s = settings(context)
    start = current_fit(context) if refit else None
    body = _body_arg(s.body_spec if refit else context.scene.fite.body)
    config = absolute_folder(s.config_path, "fit settings file") if s.config_path else None
    if config is not None and not config.is_file():
        raise ValueError(f"{config}: the fit settings file does not exist")
    folder = sess.new_folder()
    try:
        name = file_stem(obj.name)
        export_scan(context, obj, folder / f"{name}.ply")
        init = None
        if start is not None:
            init = folder / "start.npz"
            write_start(init, name, *start)
        cmd = fit_command(folder / f"{name}.ply", folder / SUBJECT, body, config, init)
        proc, files = spawn(cmd, folder / "stdout.json", folder / "console.log")
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    job = ScanFitJob(proc, folder, obj.name, name, body, refit, time.time(), files)
    sess.job = job
    status = context.window_manager.fite_scan_status
    status.running, status.done, status.total, status.elapsed = True, 0, 0, 0.0
    status.message = "starting fite scan fit..."
    return job


def update_status(context: Any, job: ScanFitJob) -> float:
    """Progress of ``job`` from its stderr bar into ``window_manager.fite_scan_status``;
    returns the fraction done."""
    status = context.window_manager.fite_scan_status
    line, found = read_progress(status, job)
    if found:
        status.done, status.total = int(found[1]), int(found[2])
    label = line.split(":", 1)[0].strip() if ":" in line else ""
    if label and status.total:
        status.message = f"{label}: {status.done}/{status.total}, {status.elapsed:.0f} s"
    else:
        status.message = f"starting fite scan fit... {status.elapsed:.0f} s"
    return status.done / status.total if status.total else 0.0


def error_message(job: ScanFitJob) -> str:
    """What failed (:func:`.operators.failure_message`), the temporary PLY's path replaced by
    the object's name."""
    return failure_message(job.console, job.process.returncode, "fite scan fit").replace(
        str(job.scan_ply), repr(job.scan))


def cancel_fit() -> bool:
    """Stop the running fit: kill the subprocess, remove its folder (the previous result
    stays). False when none is running."""
    sess = runtime().scan
    job = sess.job if sess is not None else None
    if job is None or not job.running():
        return False
    job.stop()
    shutil.rmtree(job.folder, ignore_errors=True)
    sess.job = None
    return True


def fill_sliders(s: FiteScanSettings, space: Any, values: np.ndarray) -> None:
    """One slider per shape parameter of ``space`` at ``values`` (no reshape is triggered)."""
    s.shape.clear()
    for name, (lo, hi), value in zip(space.names, space.bounds, values, strict=True):
        item = s.shape.add()
        item.name = name
        item.lo, item.hi = float(lo), float(hi)
        item.stored = item.fitted = float(value)


def _remove_object(obj: Any) -> None:
    data = obj.data
    bpy.data.objects.remove(obj)
    if data is not None and data.users == 0:
        if isinstance(data, bpy.types.Mesh):
            bpy.data.meshes.remove(data)
        elif isinstance(data, bpy.types.Armature):
            bpy.data.armatures.remove(data)


def place_fitted_body(context: Any, base: Any, body: Any) -> tuple[Any, Any]:
    """Create or update the fitted body's armature and mesh for the rest body ``body`` (``base``
    shaped and scaled); the armature object maps body space onto the scan's frame."""
    from fite_core.geometry.axes import Y_UP_TO_Z_UP_EULER

    s = settings(context)
    rig = fitted_rig(context)
    if rig is not None and rig[0].get("fite_base_body") == base.fingerprint() \
            and len(rig[1].data.vertices) == body.num_vertices:
        arm, mesh = rig
        reshape_rig(arm, mesh, body, keep_pose=False)
    else:
        for old in (rig or ()):
            _remove_object(old)
        arm, mesh = build_body_rig(body, name=RIG_NAME)
        mesh.name = mesh.data.name = FITTED_NAME
        mesh["fite_fitted_body"] = True
        arm["fite_fitted_rig"] = True
        arm["fite_base_body"] = base.fingerprint()
        s.fitted = mesh
    arm.location = (0.0, 0.0, 0.0)
    arm.rotation_mode = "XYZ"
    arm.rotation_euler = Y_UP_TO_Z_UP_EULER
    arm.scale = (1.0 / unit_scale(context),) * 3
    return arm, mesh


def overlay_error(context: Any, mesh: Any, fitted_ply: Path) -> float:
    """Median distance (metres) between the fitted body as Blender shows it and the fitted
    body ``fite scan fit`` wrote over the scan (``fitted/NAME.ply``, the exported frame)."""
    from fite_core.geometry.ply import read_ply

    context.view_layer.update()
    evaluated = mesh.evaluated_get(context.evaluated_depsgraph_get())
    me = evaluated.to_mesh()
    try:
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        world = np.array(evaluated.matrix_world, dtype=np.float64)
    finally:
        evaluated.to_mesh_clear()
    shown = (co.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]) * unit_scale(context)
    written = np.asarray(read_ply(fitted_ply).vertices, np.float64)
    if written.shape != shown.shape:
        return float("inf")
    return float(np.median(np.linalg.norm(shown - written, axis=1)))


def finish_fit(context: Any, job: ScanFitJob) -> dict:
    """Read a finished job: the fitted body and armature, the sliders, the scene's last fit.
    Returns the JSON line plus ``overlay_m`` (:func:`overlay_error`). A failed or cancelled
    job leaves nothing (its folder is removed) and raises with the subprocess's message."""
    sess = session()
    if sess.job is job:
        sess.job = None
    job.process.wait()
    job.close()
    status = context.window_manager.fite_scan_status
    status.running = False
    if job.cancelled:
        status.message = "cancelled"
        raise ValueError("the fit was cancelled")
    if job.process.returncode != 0:
        message = error_message(job)
        shutil.rmtree(job.folder, ignore_errors=True)
        status.message = f"failed: {message}"[:200]
        raise ValueError(message)
    from fite_core.fitting.export import read_start

    lines = job.stdout.read_text("utf-8").strip().splitlines()
    info = json.loads(lines[-1])
    start = read_start(job.out, [job.name])
    base = base_body(job.body)
    body = base.shaped(start.shape).scaled(start.scale)
    arm, mesh = place_fitted_body(context, base, body)
    apply_pose(arm, start.pose[0], start.transl[0])
    arm["fite_fit_pose"] = [float(x) for x in start.pose[0]]
    arm["fite_fit_transl"] = [float(x) for x in start.transl[0]]
    s = settings(context)
    if base.shape_space is not None:
        fill_sliders(s, base.shape_space, start.shape)
    else:
        s.shape.clear()
    info["overlay_m"] = overlay_error(context, mesh, job.out / "fitted" / f"{job.name}.ply")
    previous = Path(s.result_dir).parent if s.result_dir else None
    s.result_dir, s.body_spec, s.scale = str(job.out), job.body, float(start.scale)
    s.summary = json.dumps(info)
    scan = bpy.data.objects.get(job.scan)
    if scan is not None:
        s.scan = scan
    if previous is not None and previous != job.folder and sess.owns(previous):
        shutil.rmtree(previous, ignore_errors=True)
    status.message = summary_line(info)
    return info


def summary_line(info: dict) -> str:
    row = info["per_scan"][0]
    return (f"height {info['height_m']:.2f} m, scale {info['scale']:.3g}, "
            f"{row['mean_scan_to_body_m'] * 100:.1f} cm from the scan ({row['start']}), "
            f"{info['fit_s']:.0f} s")


def reshape_from_sliders(context: Any) -> None:
    """The fitted body at the sliders' shape, keeping its pose."""
    rig = fitted_rig(context)
    s = settings(context)
    if rig is None or not s.shape:
        return
    values = np.array([item.value for item in s.shape], dtype=np.float64)
    body = base_body(s.body_spec).shaped(values).scaled(s.scale)
    reshape_rig(rig[0], rig[1], body, keep_pose=True)


def edited_since_fit(context: Any) -> bool:
    """Whether the sliders or the armature's pose differ from the last fit."""
    rig = fitted_rig(context)
    if rig is None:
        return False
    s = settings(context)
    if any(abs(item.value - item.fitted) > 1e-6 for item in s.shape):
        return True
    fit_pose, fit_transl = rig[0].get("fite_fit_pose"), rig[0].get("fite_fit_transl")
    if fit_pose is None or fit_transl is None:
        return False
    _, _, pose, transl = current_fit(context)
    return bool(np.abs(pose - np.asarray(fit_pose)).max() > 1e-4
                or np.abs(transl - np.asarray(fit_transl)).max() > 1e-5)


def write_subject(context: Any, directory: str) -> tuple[Path, bool]:
    """Copy the last fit's subject folder to ``directory`` (its ``subject.toml`` named after
    the folder); returns ``(folder, whether an earlier fit was replaced)``. A folder holding
    anything but an earlier fit is refused; so is a ``//`` folder on an unsaved file."""
    from fite_core.data.subject import SUBJECT_FILE, read_subject_info, write_subject_info
    from fite_core.fileio import atomic_folder
    from fite_core.fitting.export import FIT_FILE, check_output_folder

    s = settings(context)
    src = Path(s.result_dir) if s.result_dir else None
    if src is None:
        raise ValueError("no fit to write: use Fit Body first")
    if not (src / FIT_FILE).is_file():
        raise ValueError(f"the last fit's folder is gone ({src}; fits live as long as the "
                         "Blender session): use Fit Body or Refit again")
    if not (src / SUBJECT_FILE).is_file():
        raise ValueError("the scan is a point cloud: its fit has no training frame (a subject "
                         "needs a mesh scan)")
    if not directory:
        raise ValueError("choose a subject folder")
    dest = absolute_folder(directory, "subject folder")
    if dest == src.resolve() or dest.is_relative_to(src.resolve()):
        raise ValueError(f"{dest}: choose a folder outside the scratch fit")
    check_output_folder(dest)
    replaced = dest.is_dir() and any(dest.iterdir())
    with atomic_folder(dest) as tmp:
        shutil.copytree(src, tmp, dirs_exist_ok=True)
        info = read_subject_info(tmp)
        write_subject_info(tmp, dataclasses.replace(info, name=dest.name))
    return dest, replaced


# ---------------------------------------------------------------- operators


def _redraw(context: Any) -> None:
    screen = getattr(context, "screen", None)
    for area in getattr(screen, "areas", []):
        if area.type == "VIEW_3D":
            area.tag_redraw()


class JobOperator(Reporting, ModalJob):
    """An operator running a subprocess job: modal from the UI (a timer polls it, the status
    bar shows its progress, Esc cancels), waiting for it in scripts and background mode
    (``execute``). Subclasses give :meth:`job_start`, :meth:`job_update`, :meth:`job_cancel`,
    :meth:`job_finish` and :meth:`job_status` (``cancel`` is Blender's own callback)."""

    bl_options = {"REGISTER"}
    #: what the status bar and the cancel warning call the job
    what = "job"
    cancelled_note = "the previous result is kept"

    _job = None

    def job_start(self, context) -> Any:
        raise NotImplementedError

    def job_update(self, context, job) -> float:
        """Progress into :meth:`job_status`; returns the fraction done."""
        raise NotImplementedError

    def job_cancel(self) -> bool:
        raise NotImplementedError

    def job_finish(self, context, job) -> set:
        raise NotImplementedError

    def job_status(self, context) -> Any:
        """The window manager's status property group (``running``, ``message``)."""
        raise NotImplementedError

    def _run(self, context):  # scripts and background mode: wait for the subprocess
        job = self.job_start(context)
        wm = context.window_manager
        wm.progress_begin(0.0, 1.0)
        try:
            while job.running():
                time.sleep(0.1)
                wm.progress_update(self.job_update(context, job))
        except BaseException:
            self.job_cancel()
            raise
        finally:
            wm.progress_end()
        return self.job_finish(context, job)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        return self.start_job(context, lambda: self.job_start(context), lambda job: 1.0, 0.25)

    def _stop(self, context):
        self.stop_job(context)
        if getattr(context, "workspace", None) is not None:
            context.workspace.status_text_set(None)
        _redraw(context)

    def modal(self, context, event):
        job = self._job
        if job.cancelled or (event.type == "ESC" and job.running()):
            self.job_cancel()
            self._stop(context)
            self.job_status(context).running = False
            self.job_status(context).message = "cancelled"
            self.report({"WARNING"}, f"{self.what} cancelled; {self.cancelled_note}")
            return {"CANCELLED"}
        if event.type not in ("TIMER", "ESC"):  # Esc after the end: take the result
            return {"PASS_THROUGH"}
        if job.running():
            context.window_manager.progress_update(self.job_update(context, job))
            if getattr(context, "workspace", None) is not None:
                context.workspace.status_text_set(
                    "FITE: " + self.job_status(context).message + "  (Esc cancels)")
            _redraw(context)
            return {"RUNNING_MODAL"}
        self._stop(context)
        try:
            return self.job_finish(context, job)
        except (fite_error_class(), ImportError, ValueError, OSError, RuntimeError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}


class _FitOperator(JobOperator):
    """Fit Body and Refit."""

    requires = FIT_REQUIRES
    refit = False
    what = "fit"

    def job_start(self, context):
        return start_fit(context, self.refit)

    def job_update(self, context, job):
        return update_status(context, job)

    def job_cancel(self):
        return cancel_fit()

    def job_status(self, context):
        return context.window_manager.fite_scan_status

    def job_finish(self, context, job):
        info = finish_fit(context, job)
        self.report({"INFO"}, f"{'refitted' if self.refit else 'fitted'} "
                              f"{job.scan}: {summary_line(info)}")
        if info["overlay_m"] > OVERLAY_TOLERANCE_M:
            self.report({"WARNING"}, f"the fitted body lies {info['overlay_m'] * 100:.1f} cm "
                                     "(median) from the fit's own fitted/ mesh")
        return {"FINISHED"}


class FITE_OT_scan_fit(_FitOperator, bpy.types.Operator):
    """Fit the body's pose and shape to the active mesh (the scan) in a subprocess; the
    fitted body appears over it on an armature (Esc cancels)"""

    bl_idname = "fite.scan_fit"
    bl_label = "Fit Body"

    @classmethod
    def poll(cls, context):
        if fit_running():
            cls.poll_message_set("a fit is running (Esc or Cancel Fit stops it)")
            return False
        return True


class FITE_OT_scan_refit(_FitOperator, bpy.types.Operator):
    """Fit again, starting from the shape sliders and the armature's current pose (Esc
    cancels)"""

    bl_idname = "fite.scan_refit"
    bl_label = "Refit"
    refit = True

    @classmethod
    def poll(cls, context):
        if fit_running():
            cls.poll_message_set("a fit is running (Esc or Cancel Fit stops it)")
            return False
        if fitted_rig(context) is None:
            cls.poll_message_set("no fitted body: use Fit Body first")
            return False
        return True


class CancelJobOperator(bpy.types.Operator):
    """Stops a subprocess job: ``stop()`` (False when none runs), then the window manager's
    status ``status_attr`` says ``cancelled``."""

    status_attr = "fite_scan_status"
    cancelled_text = "cancelled"
    idle_text = "nothing is running"

    @staticmethod
    def stop() -> bool:
        raise NotImplementedError

    def execute(self, context):
        if not self.stop():
            self.report({"WARNING"}, self.idle_text)
            return {"CANCELLED"}
        status = getattr(context.window_manager, self.status_attr)
        status.running, status.message = False, self.cancelled_text
        return {"FINISHED"}


class FITE_OT_scan_cancel(CancelJobOperator):
    """Stop the running fit (nothing of it is kept; the previous result stays)"""

    bl_idname = "fite.scan_cancel"
    bl_label = "Cancel Fit"
    idle_text = "no fit is running"
    stop = staticmethod(lambda: cancel_fit())


class FITE_OT_scan_write_subject(Reporting, bpy.types.Operator):
    """Copy the last fit (subject.toml, train/, fitted/, fit.npz) to the subject folder for
    training; an earlier fit there is replaced, any other non-empty folder is refused"""

    bl_idname = "fite.scan_write_subject"
    bl_label = "Write Subject"
    requires = ("numpy", "fite_core")

    directory: StringProperty(name="Folder", subtype="DIR_PATH", options=PATH_OPTIONS,
                              description="default: the panel's subject folder")

    @classmethod
    def poll(cls, context):
        if not settings(context).result_dir:
            cls.poll_message_set("no fit yet: use Fit Body first")
            return False
        return True

    def _run(self, context):
        try:
            edited = edited_since_fit(context)
        except ValueError:  # e.g. the armature scaled: cannot tell, say so
            edited = True
        dest, replaced = write_subject(context, self.directory or settings(context).subject_out)
        context.scene.fite.subject_dir = str(dest)  # the Training panel's subject
        self.report({"INFO"}, f"{'replaced the earlier fit in' if replaced else 'wrote'} {dest}")
        if edited:
            self.report({"WARNING"}, "the shape or pose was edited after the last fit and the "
                                     "subject holds the fit: Refit to include the edits")
        return {"FINISHED"}


CLASSES = (FiteShapeValue, FiteScanSettings, FiteScanStatus, FITE_OT_scan_fit,
           FITE_OT_scan_refit, FITE_OT_scan_cancel, FITE_OT_scan_write_subject)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.fite_scan = PointerProperty(type=FiteScanSettings)
    bpy.types.WindowManager.fite_scan_status = PointerProperty(type=FiteScanStatus)


def unregister() -> None:
    cancel_fit()
    sess = runtime().scan
    if sess is not None and sess.root is not None:
        shutil.rmtree(sess.root, ignore_errors=True)
    runtime().scan = None
    del bpy.types.WindowManager.fite_scan_status
    del bpy.types.Scene.fite_scan
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
