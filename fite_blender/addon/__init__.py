"""FITE for Blender: the extension's entry point (Blender 4.2+ extension, no ``bl_info``).

This folder is exactly the package the extension zip ships (beside the repository's
``blender_manifest.toml``, with a generated ``wheels`` entry, and the fite_core wheel).
Installed, Blender imports it as ``bl_ext.<repository>.fite``; from a checkout it is
``fite_blender.addon``. Its modules import
each other relatively and nothing else of this project but ``fite_core`` (inside functions).

Importing this package does not import ``bpy``. ``register()`` imports bpy and the modules
that define classes, but never torch or fite_core: a missing Python dependency (torch,
scipy, fite_core, ...) never stops registration, the panels and the preferences say what is
missing.
"""

from __future__ import annotations

import importlib
from types import ModuleType

# Modules holding Blender classes, in registration order (unregistered in reverse).
_CLASS_MODULES: tuple[str, ...] = ("preferences", "operators", "scan", "scan_avatar",
                                   "avatar_object", "panels")


def _modules() -> list[ModuleType]:
    return [importlib.import_module(f".{m}", __name__) for m in _CLASS_MODULES]


def register() -> None:
    """Register preferences, operators, the frame handler, panels and menus."""
    done = []
    try:
        for mod in _modules():
            mod.register()
            done.append(mod)
    except Exception:
        for mod in reversed(done):
            mod.unregister()
        raise


def unregister() -> None:
    """Remove every class, handler, timer and menu entry :func:`register` added."""
    for mod in reversed(_modules()):
        mod.unregister()
