"""The Scan panel's Make Avatar: from the last fit to an avatar on the fitted armature.

Ids: ``fite.scan_avatar`` (Make Avatar), ``fite.scan_avatar_cancel``.

**Make Avatar** copies the last fit's subject folder into the avatar folder
(``scene.fite_scan.avatar_out``, as ``subject/``) and runs ``fite scan avatar subject --out
FOLDER --json`` there as a subprocess: stage one on the scan, the template, the features
started from the prior (the shipped one, or ``prior_dir``) and fitted with the networks
frozen. Its stderr (the stage and its bar) is the progress in the panel and the status bar;
Esc or Cancel stops it and keeps the folder, so Make Avatar again resumes where it stopped.
When it ends the avatar is loaded onto the fitted armature (the Avatar panel's Show As,
Points and Precision) and becomes the Avatar panel's run, so Load Avatar puts it on any
imported motion's armature, and Bake writes it.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

import bpy
from bpy.props import PointerProperty

from .bake import absolute_folder
from .operators import colours_from_scan, failure_message, load_avatar_onto
from .preferences import runtime
from .scan import (
    SUBJECT,
    CancelJobOperator,
    FiteScanStatus,
    JobOperator,
    ProcessJob,
    fitted_rig,
    read_progress,
    settings,
    spawn,
)

#: what ``fite scan avatar`` needs
AVATAR_REQUIRES = ("numpy", "torch", "scipy", "trimesh", "skimage", "igl", "tqdm", "fite_core")
CONSOLE = "console.log"
RESULT = "make_avatar.json"


@dataclasses.dataclass
class ScanAvatarJob(ProcessJob):
    """A ``fite scan avatar`` subprocess writing the avatar folder ``out``."""

    process: subprocess.Popen
    out: Path
    started: float
    files: list[IO] = dataclasses.field(default_factory=list)
    cancelled: bool = False

    @property
    def console(self) -> Path:
        return self.out / CONSOLE

    @property
    def result(self) -> Path:
        return self.out / RESULT


def _job() -> ScanAvatarJob | None:
    return runtime().scan_avatar


def avatar_running() -> bool:
    job = _job()
    return job is not None and job.running()


def avatar_command(subject: Path, out: Path, profile: str, prior: str, points: int
                   ) -> list[str]:
    """The ``fite scan avatar`` command line, as this Python runs it."""
    cmd = [sys.executable, "-m", "fite_core.cli", "scan", "avatar", str(subject), "--out",
           str(out), "--profile", profile, "--json"]
    if prior:
        cmd += ["--prior", prior]
    if points:
        cmd += ["--points", str(points)]
    return cmd


def _same_fit(a: Path, b: Path) -> bool:
    from fite_core.fitting.export import FIT_FILE

    return (a / FIT_FILE).is_file() and (b / FIT_FILE).is_file() and \
        (a / FIT_FILE).read_bytes() == (b / FIT_FILE).read_bytes()


def prepare_folder(fit_dir: Path, out: Path) -> Path:
    """The avatar folder with the fit's subject copied in (``out/subject``); returns that
    subject. A folder holding another fit's avatar, or anything that is not an avatar of
    this one, is refused (nothing is overwritten)."""
    from fite_core.avatar.scan_avatar import CONFIG_NAME

    subject = out / SUBJECT
    if out.is_dir() and any(out.iterdir()):
        if not (out / CONFIG_NAME).exists() and not subject.is_dir():
            raise ValueError(f"{out}: the avatar folder holds other files; choose an empty "
                             "or new folder")
        if subject.is_dir() and not _same_fit(subject, fit_dir):
            raise ValueError(f"{out}: the folder holds the avatar of another fit; choose "
                             "another folder (or remove it to start over)")
    out.mkdir(parents=True, exist_ok=True)
    if not subject.is_dir():
        tmp = out / ".subject.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(fit_dir, tmp)
        tmp.rename(subject)
    return subject


def start_scan_avatar(context: Any, directory: str = "") -> ScanAvatarJob:
    """Start ``fite scan avatar`` on the last fit into ``directory`` (default the panel's
    avatar folder)."""
    from fite_core.data.subject import SUBJECT_FILE

    if avatar_running():
        raise ValueError("an avatar is already being made: cancel it first")
    s = settings(context)
    fit_dir = Path(s.result_dir) if s.result_dir else None
    if fit_dir is None or not fit_dir.is_dir():
        raise ValueError("no fit (or its scratch folder is gone): use Fit Body first")
    if not (fit_dir / SUBJECT_FILE).is_file():
        raise ValueError("the scan is a point cloud: an avatar needs a mesh scan")
    if fitted_rig(context) is None:
        raise ValueError("the fitted body's armature is gone: use Fit Body again")
    out = absolute_folder(directory or s.avatar_out, "avatar folder")
    prior = str(absolute_folder(s.prior_dir, "prior folder")) if s.prior_dir else ""
    subject = prepare_folder(fit_dir, out)
    cmd = avatar_command(subject, out, s.avatar_profile, prior, int(s.avatar_points))
    proc, files = spawn(cmd, out / RESULT, out / CONSOLE)
    job = ScanAvatarJob(proc, out, time.time(), files)
    runtime().scan_avatar = job
    status = context.window_manager.fite_scan_avatar_status
    status.running, status.done, status.total, status.elapsed = True, 0, 0, 0.0
    status.message = "starting fite scan avatar..."
    return job


def update_avatar_status(context: Any, job: ScanAvatarJob) -> float:
    """The stage and its bar from the job's stderr into ``fite_scan_avatar_status``."""
    status = context.window_manager.fite_scan_avatar_status
    line, found = read_progress(status, job)
    if found:
        status.done, status.total = int(found[1]), int(found[2])
    else:
        status.done, status.total = 0, 0
    status.message = f"{line or 'starting fite scan avatar...'} ({status.elapsed:.0f} s)"
    return status.done / status.total if status.total else 0.0


def cancel_scan_avatar() -> bool:
    """Stop the running job; its folder stays, so the next Make Avatar resumes it."""
    job = _job()
    if job is None or not job.running():
        return False
    job.stop()
    runtime().scan_avatar = None
    return True


def finish_scan_avatar(context: Any, job: ScanAvatarJob) -> tuple[Any, dict]:
    """Load a finished job's avatar onto the fitted armature, coloured from the scan when
    the scan has vertex colours; returns ``(object, the JSON line)``. A failed job raises
    with the subprocess's message (its folder stays)."""
    if _job() is job:
        runtime().scan_avatar = None
    job.process.wait()
    job.close()
    status = context.window_manager.fite_scan_avatar_status
    status.running = False
    if job.cancelled:
        status.message = "cancelled (Make Avatar resumes)"
        raise ValueError("making the avatar was cancelled; Make Avatar again resumes it")
    if job.process.returncode != 0:
        message = failure_message(job.console, job.process.returncode, "fite scan avatar")
        status.message = f"failed: {message}"[:200]
        raise ValueError(message)
    info = json.loads(job.result.read_text("utf-8").strip().splitlines()[-1])
    rig = fitted_rig(context)
    if rig is None:
        raise ValueError("the avatar is made but the fitted armature is gone: load "
                         f"{job.out} with Load Avatar")
    fite = context.scene.fite
    obj = load_avatar_onto(context, job.out, rig[0], fite.mode, fite.points,
                           name="FITE Scan Avatar", precision=fite.precision)
    fite.run_dir = str(job.out)
    scan = settings(context).scan
    coloured = ""
    if scan is not None and scan.type == "MESH" and len(scan.data.color_attributes):
        colours_from_scan(obj, scan)  # the avatar stands in the scan's pose here
        coloured = ", coloured from the scan"
    status.message = (f"avatar {job.out.name}: {info['points']} points, "
                      f"{info['total_s']:.0f} s{coloured}")
    return obj, info


class FITE_OT_scan_avatar(JobOperator, bpy.types.Operator):
    """Make an avatar from the fitted scan: stage one on the scan, features from the
    pretrained prior, in a subprocess; it then loads onto the fitted armature (Esc cancels,
    Make Avatar again resumes)"""

    bl_idname = "fite.scan_avatar"
    bl_label = "Make Avatar"
    requires = AVATAR_REQUIRES
    what = "making the avatar"
    cancelled_note = "its folder is kept and Make Avatar resumes it"

    directory: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH",
                                        description="default: the panel's avatar folder")

    @classmethod
    def poll(cls, context):
        if avatar_running():
            cls.poll_message_set("an avatar is being made (Esc or Cancel stops it)")
            return False
        if not settings(context).result_dir:
            cls.poll_message_set("no fit yet: use Fit Body first")
            return False
        return True

    def job_start(self, context):
        return start_scan_avatar(context, self.directory)

    def job_update(self, context, job):
        return update_avatar_status(context, job)

    def job_cancel(self):
        return cancel_scan_avatar()

    def job_status(self, context):
        return context.window_manager.fite_scan_avatar_status

    def job_finish(self, context, job):
        obj, info = finish_scan_avatar(context, job)
        self.report({"INFO"}, f"{obj.name}: {info['points']} points from {info['frames']} "
                              f"scan(s) in {info['total_s']:.0f} s -> {job.out}")
        return {"FINISHED"}


class FITE_OT_scan_avatar_cancel(CancelJobOperator):
    """Stop making the avatar (its folder stays; Make Avatar resumes it)"""

    bl_idname = "fite.scan_avatar_cancel"
    bl_label = "Cancel"
    status_attr = "fite_scan_avatar_status"
    cancelled_text = "cancelled (Make Avatar resumes)"
    idle_text = "no avatar is being made"
    stop = staticmethod(lambda: cancel_scan_avatar())


CLASSES = (FITE_OT_scan_avatar, FITE_OT_scan_avatar_cancel)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.WindowManager.fite_scan_avatar_status = PointerProperty(type=FiteScanStatus)


def unregister() -> None:
    cancel_scan_avatar()
    del bpy.types.WindowManager.fite_scan_avatar_status
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
