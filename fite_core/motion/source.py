"""Which motion a picked file stands for (a file dialog returns one file, not a folder)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def find_frame_folder(path: str | Path) -> Path:
    """The motion source for a picked ``path``: a FITE/POP per-frame ``.npz`` (``pose``
    without ``poses``, among other ``.npz`` files) stands for its folder of frames; anything
    else (an AMASS file, a folder, an unreadable file) for itself."""
    path = Path(path)
    if path.is_dir() or path.suffix.lower() != ".npz":
        return path
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
    except Exception:  # not an npz after all: load_motion says why
        return path
    if "pose" in keys and "poses" not in keys and len(list(path.parent.glob("*.npz"))) > 1:
        return path.parent
    return path
