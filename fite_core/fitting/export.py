"""Writing a fit: a subject folder for training, the fitted bodies over the user's files.

``write_fit(result, scans, targets, out, body_spec)`` writes, all at once (into a sibling
folder that then takes ``out``'s place, so an interrupted run leaves the previous fit or
nothing)::

    out/subject.toml        SubjectInfo: the body, its fitted [shape] and scale
    out/train/NAME.npz      pose, transl, scan_v, scan_f, scan_pc, scan_n (body space)
    out/fitted/NAME.ply     the fitted posed body in the scan file's own units and axes
    out/fit.npz             names, shape, scale, pose [K,72], transl [K,3] (a start for
                            ``fite scan fit --init``)
    out/fit.toml            the ScanFitConfig and what each scan's fit measured

A point-cloud scan has no surface to train stage one on: its fit is written (``fitted/``,
``fit.npz``) but not a ``train/`` frame; ``fit.toml`` says so.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fite_core.body.lbs import pose_body
from fite_core.data.scans import Scan
from fite_core.data.subject import (
    SUBJECT_FILE,
    ScanFrame,
    SubjectInfo,
    write_frame,
    write_subject_info,
)
from fite_core.errors import FiteError
from fite_core.fileio import (
    atomic_folder,
    config_to_dict,
    load_npz,
    save_npz_atomic,
    write_toml,
)
from fite_core.fitting.fit import FitResult, FitStart, ScanTarget
from fite_core.geometry.ply import write_ply

FIT_FILE = "fit.npz"
FIT_INFO_FILE = "fit.toml"


def fit_summary(result: FitResult) -> dict:
    """The JSON line ``fite scan fit`` prints."""
    return {
        "scans": [s.name for s in result.scans],
        "shape": result.body.shape_dict(), "scale": round(result.scale, 6),
        "height_m": round(result.body.height(), 4),
        "per_scan": [{"name": s.name, "pose": [round(float(x), 5) for x in s.pose],
                      "transl": [round(float(x), 5) for x in s.transl],
                      "mean_scan_to_body_m": round(s.mean_scan_to_body_m, 5),
                      "inside_fraction": round(s.inside_fraction, 4), "start": s.start}
                     for s in result.scans],
        "fit_s": result.fit_s,
    }


def write_fit(result: FitResult, scans: Sequence[Scan], targets: Sequence[ScanTarget],
              out: str | Path, body_spec: str = "open") -> Path:
    """Write the fit into the folder ``out`` (see the module docstring); returns ``out``.

    ``out`` may be a previous fit (it is replaced) or absent; any other non-empty folder is
    refused. ``body_spec`` is what ``subject.toml`` names as the body (``"open"`` or a
    body file, written absolute).
    """
    out = Path(out)
    check_output_folder(out)
    with atomic_folder(out) as tmp:
        _write_into(tmp, result, scans, targets, out.name, body_spec)
    return out


def check_output_folder(out: str | Path) -> None:
    """Refuse ``out`` unless it is absent, empty or an earlier fit (checked before a fit
    starts, and again when it is written)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FiteError("the output is a file, not a folder", path=out)
    if out.exists() and any(out.iterdir()) and not (out / FIT_FILE).exists():
        raise FiteError("the output folder holds something else than a fit", path=out,
                        expected=f"an empty folder or an earlier fit ({FIT_FILE})")


def _write_into(root: Path, result: FitResult, scans: Sequence[Scan],
                targets: Sequence[ScanTarget], name: str, body_spec: str) -> None:
    body = result.body
    spec = body_spec if body_spec == "open" else str(Path(body_spec).expanduser().resolve())
    base = body.shape_space
    write_subject_info(root, SubjectInfo(
        name=name, body=spec, shape=body.shape_dict() if base is not None else {},
        scale=result.scale, outfit="",
        notes=f"fitted by `fite scan fit` to {len(scans)} scan(s)"))
    posed = pose_body(body, result.poses, result.transls).vertices.numpy()
    skipped = []
    for i, (scan, target, fit) in enumerate(zip(scans, targets, result.scans, strict=True)):
        write_ply(root / "fitted" / f"{fit.name}.ply",
                  scan.to_file(posed[i]).astype(np.float32), body.faces)
        if scan.faces is None:
            skipped.append(fit.name)
            continue
        (root / "train").mkdir(exist_ok=True)
        write_frame(root / "train" / f"{fit.name}.npz", ScanFrame(
            fit.name, fit.pose, fit.transl, scan.vertices, scan.faces, target.points,
            target.normals))
    save_npz_atomic(root / FIT_FILE, names=np.array([s.name for s in result.scans]),
                    shape=result.shape, scale=np.array(result.scale), pose=result.poses,
                    transl=result.transls, body_id=np.array(body.fingerprint()))
    info = {"summary": {k: v for k, v in fit_summary(result).items() if k != "per_scan"},
            "scans": [{**{k: v for k, v in dataclasses.asdict(s).items()
                          if k not in ("pose", "transl")},
                       "file": str(sc.path), "unit": sc.unit, "up": sc.up,
                       "train_frame": s.name not in skipped}
                      for s, sc in zip(result.scans, scans, strict=True)],
            "config": config_to_dict(result.config)}
    write_toml(root / FIT_INFO_FILE, info)
    if len(skipped) == len(scans):  # point clouds alone make a fit, not training data
        (root / SUBJECT_FILE).unlink()


def read_start(path: str | Path, names: Sequence[str]) -> FitStart:
    """A :class:`FitStart` from a ``fit.npz`` (or a fit folder) for scans named ``names``
    (matched by name; every scan must be in the file)."""
    path = Path(path)
    if path.is_dir():
        path = path / FIT_FILE
    if not path.exists():
        raise FiteError("fit file not found", path=path, expected=f"a {FIT_FILE}")
    data = load_npz(path)
    for key in ("names", "shape", "scale", "pose", "transl"):
        if key not in data:
            raise FiteError("missing key", path=path, field=key, found=f"keys {sorted(data)}")
    have = [str(n) for n in np.asarray(data["names"]).reshape(-1)]
    missing = [n for n in names if n not in have]
    if missing:
        raise FiteError("the start has no fit for some scans", path=path, field="names",
                        expected=", ".join(names), found=", ".join(have))
    rows = [have.index(n) for n in names]
    pose = np.asarray(data["pose"], np.float64).reshape(-1, 72)[rows]
    transl = np.asarray(data["transl"], np.float64).reshape(-1, 3)[rows]
    return FitStart(np.asarray(data["shape"], np.float64).reshape(-1),
                    float(np.asarray(data["scale"])), pose, transl)
