"""``fite`` command groups that need Blender (registered through the ``fite.commands``
entry point). Importing this module must not import ``bpy``: each group imports it lazily."""

from __future__ import annotations

import argparse
import importlib
import importlib.util

COMMAND_MODULES: tuple[str, ...] = ("synth_cli", "extension_cli", "demo_cli", "prior_cli")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``synth``, ``build-extension``, ``demo`` and ``prior`` command groups."""
    for name in COMMAND_MODULES:
        modname = f"{__package__}.{name}"
        if importlib.util.find_spec(modname) is None:
            continue
        importlib.import_module(modname).register(sub)
