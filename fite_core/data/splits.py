"""Which test frames are interpolation and which extrapolation (``splits.toml``)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from fite_core.errors import FiteError
from fite_core.fileio import read_toml

SPLIT_KINDS: tuple[str, ...] = ("interpolation", "extrapolation")

SPLITS_FILE = "splits.toml"



# ----------------------------------------------------------------------------- splits


def frame_kinds(subject: Any, split: str = "test") -> tuple[dict[str, str], str]:
    """Which frames of ``split`` are interpolation and which extrapolation.

    Returns ``({frame stem: kind}, source)``. Read from ``<subject>/splits.toml`` (lists
    ``interpolation`` and ``extrapolation`` of frame stems), else from ``subject.toml``'s notes
    ("held out a,b": frames named ``<motion>_NNNN`` of those motions are extrapolation), else
    every frame is ``interpolation`` (``source`` says which rule applied). For ``split``
    ``train`` every frame is of kind ``train``.
    """
    stems = [p.stem for p in subject.frame_paths(split)]
    if split != "test":
        return {s: split for s in stems}, "split"
    path = Path(subject.root) / SPLITS_FILE
    if path.exists():
        data = read_toml(path)
        listed: dict[str, str] = {}
        for kind in SPLIT_KINDS:
            names = data.get(kind, [])
            if not isinstance(names, list):
                raise FiteError("wrong type", path=path, field=kind,
                                expected="a list of frame names", found=type(names).__name__)
            for n in names:
                listed[Path(str(n)).stem] = kind
        missing = [s for s in stems if s not in listed]
        if missing:
            raise FiteError("test frames missing from the split file", path=path,
                            field="interpolation/extrapolation",
                            expected="every test frame listed", found=f"{missing[:5]} ...")
        return {s: listed[s] for s in stems}, str(path)
    m = re.search(r"held out ([A-Za-z0-9_,\- ]+)", subject.info.notes or "")
    if m:
        held = {h.strip() for h in m.group(1).split(",") if h.strip()}
        return ({s: "extrapolation" if s.rsplit("_", 1)[0] in held else "interpolation"
                 for s in stems}, "subject.toml notes")
    return {s: "interpolation" for s in stems}, "none (all test frames taken as interpolation)"
