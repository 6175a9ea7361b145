"""A trained stage-two run reduced to what inference needs (the shipped demo avatar and the
shipped prior are made this way).

``export_run(run, out)`` writes ``out`` atomically (a sibling folder that then takes its
place): ``config.toml``, ``checkpoint.pt`` without optimiser state and with the network
weights and the geometric features in float16 (loading casts them back), ``templates/``
keeping only the points the run trained, and the mesh mask when the run has one.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path

import torch

from fite_core.avatar.mesh_mask import MESH_MASK_CONFIG_FILE, MESH_MASK_FILE
from fite_core.errors import FiteError
from fite_core.fileio import atomic_folder
from fite_core.runs import CHECKPOINT_FILE, CONFIG_FILE
from fite_core.template.package import ClothedTemplate

KEEP_KEYS: tuple[str, ...] = ("format", "nets", "subjects", "point_index", "features", "step",
                              "config")
"""Checkpoint entries inference uses (no optimiser or RNG state)."""


def export_run(run_dir: str | Path, out_dir: str | Path,
               extra: Callable[[Path], None] | None = None) -> Path:
    """Export ``run_dir`` for inference into ``out_dir``; ``extra(folder)`` may add files to
    the folder before it takes ``out_dir``'s place. Returns ``out_dir``."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if not (run_dir / CHECKPOINT_FILE).exists():
        raise FiteError("no checkpoint in the run folder", path=run_dir / CHECKPOINT_FILE)
    ck = torch.load(run_dir / CHECKPOINT_FILE, map_location="cpu", weights_only=True)
    keep = {k: v for k, v in ck.items() if k in KEEP_KEYS}
    keep["nets"] = {k: v.half() if v.is_floating_point() else v for k, v in ck["nets"].items()}
    keep["features"] = [f.half() for f in ck["features"]]
    with atomic_folder(out_dir) as tmp:
        tmp.chmod(0o755)
        (tmp / "templates").mkdir(parents=True)
        keep["point_index"] = []
        for info, idx in zip(ck["subjects"], ck["point_index"], strict=True):
            tpl = ClothedTemplate.load(run_dir / info["template"])
            sel = idx.numpy()
            tpl = dataclasses.replace(tpl, points=tpl.points[sel], normals=tpl.normals[sel],
                                      point_weights=tpl.point_weights[sel])
            tpl.save(tmp / info["template"])
            keep["point_index"].append(torch.arange(len(sel), dtype=idx.dtype))
        torch.save(keep, tmp / CHECKPOINT_FILE)
        shutil.copy2(run_dir / CONFIG_FILE, tmp / CONFIG_FILE)
        for name in (MESH_MASK_FILE, MESH_MASK_CONFIG_FILE):
            if (run_dir / name).exists():
                shutil.copy2(run_dir / name, tmp / name)
        if extra is not None:
            extra(tmp)
    return out_dir
