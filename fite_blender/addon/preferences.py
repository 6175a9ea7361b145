"""Extension preferences: Python dependency status and the two ways to provide them.

1. "Install into this extension's folder": ``pip install --target`` into
   ``bpy.utils.extension_path_user(__package__, path="site-packages", create=True)``, run as
   a subprocess polled by a timer (Blender stays responsive); the folder is appended to
   ``sys.path`` at register time.
2. "Use an existing Python environment": a ``site-packages`` folder (or a venv root) of the
   same Python minor version, appended to ``sys.path``.

Nothing here imports torch or fite_core: status comes from ``importlib.util.find_spec`` and
package metadata, so registration never fails for a missing dependency.

The one piece of process state (the sys.path entries added, the running installer,
training and scan-fit subprocesses, the live avatars) is a :class:`Runtime` created by
:func:`register` and dropped by :func:`unregister`; Blender add-ons need it because
handlers and timers cannot carry Python objects.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import bpy
from bpy.props import EnumProperty, StringProperty

# (import name, distribution name, pip requirement)
DEPENDENCIES: tuple[tuple[str, str, str], ...] = (
    ("numpy", "numpy", "numpy>=1.24,<2"),
    ("torch", "torch", "torch>=2.3"),
    ("scipy", "scipy", "scipy>=1.11"),
    ("trimesh", "trimesh", "trimesh>=4.0"),
    ("skimage", "scikit-image", "scikit-image>=0.22"),
    ("igl", "libigl", "libigl>=2.5"),
    ("tqdm", "tqdm", "tqdm>=4.66"),
    ("matplotlib", "matplotlib", "matplotlib>=3.8"),
    ("fite_core", "fite_core", ""),
)
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"


def addon_package() -> str:
    """The extension's package name (``bl_ext.<repo>.fite``, or ``fite_blender.addon`` from a
    checkout)."""
    return __name__.rpartition(".")[0]


@dataclasses.dataclass
class DependencyStatus:
    module: str
    distribution: str
    found: bool
    version: str
    location: str


@dataclasses.dataclass
class Runtime:
    """Process state of the extension (see the module docstring)."""

    added_paths: list[str] = dataclasses.field(default_factory=list)
    installer: subprocess.Popen | None = None
    installer_log: str = ""
    installer_message: str = ""
    live: dict[str, Any] = dataclasses.field(default_factory=dict)
    training: Any = None
    scan: Any = None  # the Scan panel's fits (scan.ScanSession)
    scan_avatar: Any = None  # the running Make Avatar (scan_avatar.ScanAvatarJob)


_RUNTIME: list[Runtime] = []  # holds at most one Runtime, between register and unregister


def runtime() -> Runtime:
    """The registered :class:`Runtime` (a fresh one if called outside registration)."""
    if not _RUNTIME:
        _RUNTIME.append(Runtime())
    return _RUNTIME[0]


def _version_of(module: str, dist: str) -> str:
    for name in (dist, "fite-blender") if module == "fite_core" else (dist,):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    mod = sys.modules.get(module)
    return str(getattr(mod, "__version__", "?")) if mod else "?"


def dependency_status() -> list[DependencyStatus]:
    """Found / missing, version and location of each dependency, without importing it."""
    importlib.invalidate_caches()
    out = []
    for module, dist, _ in DEPENDENCIES:
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            out.append(DependencyStatus(module, dist, False, "", ""))
            continue
        loc = spec.origin or (list(spec.submodule_search_locations or []) or [""])[0]
        out.append(DependencyStatus(module, dist, True, _version_of(module, dist), str(loc)))
    return out


def missing_dependencies() -> list[str]:
    return [d.module for d in dependency_status() if not d.found]


def preferences() -> Any | None:
    """This extension's AddonPreferences, or None when it is not enabled as an add-on."""
    addon = bpy.context.preferences.addons.get(addon_package())
    return addon.preferences if addon is not None else None


def site_packages_dir(create: bool = False) -> Path:
    """The extension's own ``site-packages`` (user-writable, survives upgrades)."""
    pkg = addon_package()
    if pkg.startswith("bl_ext."):
        return Path(bpy.utils.extension_path_user(pkg, path="site-packages", create=create))
    path = Path(bpy.utils.user_resource("CONFIG", path="fite")) / "site-packages"
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return path


def resolve_environment(path: str) -> Path:
    """A ``site-packages`` folder from a venv/conda root or a site-packages path."""
    p = Path(bpy.path.abspath(path)).expanduser()
    if p.name == "site-packages" or not (p / "lib").is_dir():
        return p
    want = p / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    if want.is_dir():
        return want
    found = sorted((p / "lib").glob("python*/site-packages"))
    return found[0] if found else p


def add_path(path: str | Path) -> bool:
    """Append ``path`` to ``sys.path`` (after Blender's own packages, so Blender's bundled
    numpy stays first); remembered so :func:`unregister` removes it."""
    path = str(path)
    if not path or not os.path.isdir(path) or path in sys.path:
        return False
    sys.path.append(path)
    runtime().added_paths.append(path)
    importlib.invalidate_caches()
    return True


def apply_paths() -> None:
    add_path(site_packages_dir())
    prefs = preferences()
    if prefs is not None and prefs.python_path:
        add_path(resolve_environment(prefs.python_path))


def pip_command(target: Path, torch_index: str) -> list[str]:
    """The pip command line installing the missing requirements into ``target``."""
    reqs = [req for module, _, req in DEPENDENCIES
            if req and importlib.util.find_spec(module) is None]
    numpy_mod = importlib.util.find_spec("numpy")
    if numpy_mod is not None:
        import numpy

        # pin Blender's bundled numpy so the install cannot shadow it with another version
        reqs = [r for r in reqs if not r.startswith("numpy")] + [f"numpy=={numpy.__version__}"]
    cmd = [sys.executable, "-m", "pip", "install", "--disable-pip-version-check",
           "--target", str(target), "--upgrade", *reqs]
    if torch_index == "CPU":
        cmd[4:4] = ["--extra-index-url", TORCH_CPU_INDEX]
    return cmd


def _poll_installer() -> float | None:
    rt = runtime()
    proc = rt.installer
    if proc is None:
        return None
    if proc.poll() is None:
        try:
            lines = Path(rt.installer_log).read_text("utf-8", "replace").splitlines()
            rt.installer_message = lines[-1][:120] if lines else "running pip..."
        except OSError:
            pass
        return 1.0
    rt.installer = None
    rt.installer_message = ("dependencies installed" if proc.returncode == 0
                            else f"pip failed (exit {proc.returncode}), see {rt.installer_log}")
    apply_paths()
    _redraw()
    return None


def _redraw() -> None:
    wm = bpy.context.window_manager
    for win in getattr(wm, "windows", []):
        for area in win.screen.areas:
            area.tag_redraw()


class FITE_OT_deps_refresh(bpy.types.Operator):
    """Look for the Python dependencies again"""

    bl_idname = "fite.deps_refresh"
    bl_label = "Refresh"

    def execute(self, context):
        apply_paths()
        missing = missing_dependencies()
        self.report({"INFO"}, "all dependencies found" if not missing
                    else "missing: " + ", ".join(missing))
        return {"FINISHED"}


class FITE_OT_deps_install(bpy.types.Operator):
    """Install the missing dependencies with pip into this extension's own folder
    (needs network access)"""

    bl_idname = "fite.deps_install"
    bl_label = "Install into Extension Folder"

    def execute(self, context):
        rt = runtime()
        if rt.installer is not None:
            self.report({"WARNING"}, "an install is already running")
            return {"CANCELLED"}
        if not bpy.app.online_access:
            self.report({"ERROR"}, "online access is disabled (Preferences > System > "
                                   "Network); install the packages another way")
            return {"CANCELLED"}
        target = site_packages_dir(create=True)
        prefs = preferences()
        cmd = pip_command(target, prefs.torch_index if prefs else "CPU")
        if importlib.util.find_spec("pip") is None:
            subprocess.run([sys.executable, "-m", "ensurepip", "--user"], check=False)
        rt.installer_log = str(target.parent / "pip-install.log")
        with open(rt.installer_log, "w", encoding="utf-8") as log:
            rt.installer = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        rt.installer_message = "running pip..."
        bpy.app.timers.register(_poll_installer, first_interval=1.0)
        self.report({"INFO"}, " ".join(cmd))
        return {"FINISHED"}


class FITE_OT_deps_use_path(bpy.types.Operator):
    """Add the chosen Python environment's site-packages to sys.path"""

    bl_idname = "fite.deps_use_path"
    bl_label = "Use This Environment"

    def execute(self, context):
        prefs = preferences()
        if prefs is None or not prefs.python_path:
            self.report({"ERROR"}, "set a Python environment path first")
            return {"CANCELLED"}
        path = resolve_environment(prefs.python_path)
        if not path.is_dir():
            self.report({"ERROR"}, f"{path}: not a folder")
            return {"CANCELLED"}
        add_path(path)
        self.report({"INFO"}, f"using {path}")
        return {"FINISHED"}


def draw_dependencies(layout: Any) -> None:
    """The dependency table (shared by the preferences and the panels' warning box)."""
    col = layout.column(align=True)
    for dep in dependency_status():
        row = col.row()
        row.label(text=dep.module, icon="CHECKMARK" if dep.found else "ERROR")
        row.label(text=dep.version if dep.found else "missing")


def python_path_changed(prefs: Any, context: Any) -> None:
    """Update callback of the environment path: put its site-packages on ``sys.path`` now.

    A named function, not a lambda: Blender evaluates the (string) property annotations in
    a namespace whose globals a lambda would keep, so a lambda could not see this module's
    names when called (``NameError: name 'apply_paths' is not defined``)."""
    apply_paths()


class FitePreferences(bpy.types.AddonPreferences):
    bl_idname = addon_package()

    python_path: StringProperty(
        name="Python Environment", subtype="DIR_PATH",
        description="site-packages folder (or venv root) of a Python "
                    f"{sys.version_info[0]}.{sys.version_info[1]} environment with torch",
        update=python_path_changed)
    torch_index: EnumProperty(
        name="torch Build", default="CPU",
        items=[("CPU", "CPU", "the CPU-only torch build (small)"),
               ("DEFAULT", "Default", "PyPI's default torch build (CUDA on Linux, large)")])

    def draw(self, context):
        layout = self.layout
        box = layout.box()
        box.label(text="Python dependencies")
        draw_dependencies(box)
        box.operator(FITE_OT_deps_refresh.bl_idname, icon="FILE_REFRESH")
        box = layout.box()
        box.label(text=f"Install into this extension's folder: {site_packages_dir()}")
        box.prop(self, "torch_index")
        box.operator(FITE_OT_deps_install.bl_idname, icon="IMPORT")
        if runtime().installer_message:
            box.label(text=runtime().installer_message)
        box = layout.box()
        box.label(text="Or use an existing Python environment")
        box.prop(self, "python_path")
        box.operator(FITE_OT_deps_use_path.bl_idname)


CLASSES = (FITE_OT_deps_refresh, FITE_OT_deps_install, FITE_OT_deps_use_path, FitePreferences)


def register() -> None:
    _RUNTIME.clear()
    _RUNTIME.append(Runtime())
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    apply_paths()


def unregister() -> None:
    rt = runtime()
    if bpy.app.timers.is_registered(_poll_installer):
        bpy.app.timers.unregister(_poll_installer)
    if rt.installer is not None and rt.installer.poll() is None:
        rt.installer.terminate()
    for path in rt.added_paths:
        while path in sys.path:
            sys.path.remove(path)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    _RUNTIME.clear()
