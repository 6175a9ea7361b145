"""The ``fite`` command line.

Each command group is a module of this package with ``register(subparsers)``; groups that
need Blender come from other distributions through the ``fite.commands`` entry-point group,
so ``fite_core`` never imports ``bpy``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from importlib.metadata import entry_points
from typing import Any

from fite_core.errors import FiteError

# Command groups, in the order ``fite --help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "body", "motion", "skinning", "data", "scan", "template", "avatar", "animate", "evaluate",
    "bench",
)


class FullNameParser(argparse.ArgumentParser):
    """An argument parser that takes options by their full names only. Its subcommands'
    parsers are of the same class. With argparse's default abbreviations, ``fite eval --seed
    1`` was read as ``--seeds 1`` without a word, because ``fite eval`` has no ``--seed``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = FullNameParser(
        prog="fite",
        description="FITE: implicit templates for point-based clothed human avatars.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        modname = f"fite_core.cli.{name}"
        if importlib.util.find_spec(modname) is None:
            continue
        importlib.import_module(modname).register(sub)
    for ep in entry_points(group="fite.commands"):
        try:
            register_group = ep.load()
        except ImportError as exc:  # a broken plugin must not take the other commands down
            print(f"fite: warning: command group {ep.name!r} ({ep.value}) is unavailable: "
                  f"{exc}", file=sys.stderr)
            continue
        register_group(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except FiteError as exc:
        print(f"fite: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fite: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
