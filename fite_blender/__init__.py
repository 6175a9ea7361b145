"""FITE for Blender: the extension entry point (Blender 4.2+ extension, no ``bl_info``).

Importing this package does not import ``bpy`` (the ``fite`` command line imports
``fite_blender.commands`` outside Blender). ``register()`` imports bpy and the modules that
define classes; missing Python dependencies (torch, scipy, ...) never stop registration:
the panels and the preferences say what is missing.
"""

from __future__ import annotations

import importlib

# Modules holding Blender classes, in registration order (unregistered in reverse).
_CLASS_MODULES: tuple[str, ...] = ("preferences", "operators", "avatar_object", "panels")


def _modules() -> list:
    return [importlib.import_module(f"{__name__}.{m}") for m in _CLASS_MODULES]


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
