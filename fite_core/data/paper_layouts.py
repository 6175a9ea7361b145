"""The paper's own data, as prepared for the reference code, into subject folders
(docs/design.md §6.10).

The FITE layout (:func:`import_fite_layout`)::

    ROOT/data_scans/NAME/{train,test}/*.npz   pose [72], transl [3], scan_v, scan_f,
                                              scan_pc, scan_n (the subject frame's keys)
    ROOT/data_templates/NAME/NAME_minimal_tpose.ply   the minimal body in T-pose
    ROOT/data_templates/gender_list.yaml              one ``NAME: female|male`` per line

Its frames already have the keys and conventions of a subject frame (Y-up metres, SMPL's
``transl``), so they are validated and linked (or copied) as they are. The body's shape is
fitted to the minimal T-pose mesh by least squares on the shape space's blend shapes; a
mean vertex residual above :data:`MAX_BODY_RESIDUAL` means the minimal body is not of the
given body model, and the import stops.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.body.files import load_body
from fite_core.body.model import BodyModel
from fite_core.data.splits import SPLITS_FILE
from fite_core.data.subject import (
    SubjectInfo,
    frame_from_arrays,
    load_frame_arrays,
    write_subject_info,
)
from fite_core.errors import FiteError
from fite_core.fileio import atomic_folder, save_config, write_toml
from fite_core.geometry.ply import read_ply
from fite_core.progress import progress as progress_bar

GENDER_FILE = "gender_list.yaml"
MAX_BODY_RESIDUAL = 0.005
"""Largest mean vertex distance (metres) between the minimal T-pose mesh and the fitted
body before an import is refused."""
IMPORT_FILE = "import.toml"
SPLIT_CHOICES: tuple[str, ...] = ("official", "paper")
GENDERS: tuple[str, ...] = ("female", "male", "neutral")


@dataclasses.dataclass
class FiteImportConfig:
    """One ``fite data import --from fite`` (saved as ``import.toml`` in the subject).

    ``body``: ``open``, an SMPL ``.pkl``/``.npz`` file, or a folder of them (the file is
    picked by the subject's gender). ``split``: ``official`` keeps the layout's train and
    test folders (test frames: extrapolation); ``paper`` trains on every second frame of the
    official train split and holds out the rest as interpolation frames, the official test
    frames staying extrapolation (FITE's protocol). ``copy``: copy the frame files instead
    of linking them.
    """

    root: str
    subject: str
    body: str = "open"
    split: str = "official"
    copy: bool = False


def read_gender_list(path: str | Path) -> dict[str, str]:
    """``{subject: gender}`` from a ``gender_list.yaml`` of ``name: gender`` lines (blank
    lines and ``#`` comments allowed); anything else is a :class:`FiteError` naming the
    line."""
    path = Path(path)
    if not path.is_file():
        raise FiteError("the gender list is missing", path=path,
                        expected=f"{GENDER_FILE}: one `NAME: female|male` per line")
    out = {}
    for no, raw in enumerate(path.read_text("utf-8", errors="replace").splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"['\"]?([^'\":]+?)['\"]?\s*:\s*['\"]?([A-Za-z]+)['\"]?", line)
        if m is None or m.group(2).lower() not in GENDERS:
            raise FiteError("not a `NAME: gender` line", path=path, field=f"line {no}",
                            expected=f"NAME: {'|'.join(GENDERS)}", found=repr(raw))
        out[m.group(1).strip()] = m.group(2).lower()
    return out


def pick_body_file(folder: str | Path, gender: str) -> Path:
    """The SMPL file of ``gender`` in ``folder``: the one ``.pkl``/``.npz`` whose name says
    that gender (``SMPL_FEMALE.pkl``, ``basicModel_f_lbs_...``, ``smpl_male.npz``...)."""
    folder = Path(folder)
    tags = {"female": ("female", "_f_", "_f."), "male": ("male", "_m_", "_m."),
            "neutral": ("neutral", "_n_", "_n.")}[gender]
    found = []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in (".pkl", ".npz"):
            continue
        name = p.name.lower()
        hits = [t for t in tags if t in name]
        if gender == "male":
            hits = [t for t in hits if not (t == "male" and "female" in name)]
        if hits:
            found.append(p)
    if len(found) != 1:
        raise FiteError(f"no single {gender} body file in the folder", path=folder,
                        field="--body", expected=f"one .pkl/.npz named for {gender}",
                        found=", ".join(p.name for p in found) or "none")
    return found[0]


def fit_shape(body: BodyModel, target: np.ndarray, path: str | Path
              ) -> tuple[BodyModel, float, float]:
    """The body shaped to rest vertices ``target [V, 3]`` (least squares over the shape
    space, within its bounds), with the mean and largest vertex residual in metres."""
    from scipy.optimize import least_squares

    target = np.asarray(target, dtype=np.float64)
    if target.shape != (body.num_vertices, 3):
        raise FiteError("the minimal body has another vertex count than the body model",
                        path=path, field="vertices",
                        expected=f"{body.num_vertices} vertices ({body.name})",
                        found=str(len(target)))
    space = body.shape_space
    if space is None:
        fitted = body
    else:
        import torch

        base = torch.as_tensor(body.vertices.astype(np.float64)
                               - space.offsets(body.shape_values) - target)

        def residual_t(values: torch.Tensor) -> torch.Tensor:
            return (base + space.offsets(values)).reshape(-1)

        def residual(values: np.ndarray) -> np.ndarray:
            return residual_t(torch.as_tensor(values, dtype=torch.float64)).numpy()

        def jacobian(values: np.ndarray) -> np.ndarray:
            x = torch.as_tensor(values, dtype=torch.float64)
            return torch.autograd.functional.jacobian(residual_t, x, vectorize=True,
                                                      strategy="forward-mode").numpy()

        lo, hi = space.bounds.T
        # the open body's phenotype is not linear in its parameters: other starts when the
        # first one ends above a tenth of a millimetre
        starts = [np.clip(space.default, lo, hi)]
        if space.basis != "betas":
            starts += [lo + (hi - lo) * f for f in (0.25, 0.75)]
        best = None
        for x0 in starts:
            sol = least_squares(residual, x0, jac=jacobian, bounds=(lo, hi), method="dogbox",
                                xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=100)
            if best is None or sol.cost < best.cost:
                best = sol
            if np.sqrt(2 * best.cost / len(target)) < 1e-4:
                break
        fitted = body.shaped(np.clip(best.x, lo, hi))
    err = np.linalg.norm(fitted.vertices.astype(np.float64) - target, axis=1)
    return fitted, float(err.mean()), float(err.max())


def _frames(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.npz")) if folder.is_dir() else []


def import_fite_layout(config: FiteImportConfig, out: str | Path, progress: bool = True
                       ) -> dict[str, Any]:
    """Import one subject of the FITE layout into the subject folder ``out`` (written
    whole or not at all; an existing non-empty ``out`` is refused).

    Returns the report: frames per split, gender, body file, fitted shape, the minimal
    body's residual (mm), seconds in all and per frame.
    """
    t0 = time.perf_counter()
    if config.split not in SPLIT_CHOICES:
        raise FiteError("unknown split rule", field="--split-like",
                        expected=" or ".join(SPLIT_CHOICES), found=config.split)
    root, name, out = Path(config.root), config.subject, Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FiteError("the output folder is not empty", path=out,
                        expected="a new or empty folder")
    scans = root / "data_scans" / name
    official = {split: _frames(scans / split) for split in ("train", "test")}
    if not official["train"]:
        raise FiteError("no training frames", path=scans / "train",
                        expected="train/*.npz frames of the subject", found="none")
    genders = read_gender_list(root / "data_templates" / GENDER_FILE)
    if name not in genders:
        raise FiteError("the subject is not in the gender list",
                        path=root / "data_templates" / GENDER_FILE, field=name,
                        expected="a `NAME: gender` line for it",
                        found=f"{len(genders)} other subjects")
    gender = genders[name]

    body_path = None
    if config.body != "open":
        body_path = Path(config.body).expanduser().resolve()
        if body_path.is_dir():
            body_path = pick_body_file(body_path, gender)
    body = load_body(body_path if body_path is not None else "open")
    tpose_path = root / "data_templates" / name / f"{name}_minimal_tpose.ply"
    if not tpose_path.is_file():
        raise FiteError("the minimal T-pose body is missing", path=tpose_path)
    fitted, res_mean, res_max = fit_shape(body, read_ply(tpose_path).vertices, tpose_path)
    if res_mean > MAX_BODY_RESIDUAL:
        raise FiteError("the minimal body does not match the body model", path=tpose_path,
                        field="vertices",
                        expected=f"mean residual <= {MAX_BODY_RESIDUAL * 1e3:g} mm after "
                                 f"fitting the shape of {body_path or 'the open body'}",
                        found=f"{res_mean * 1e3:.2f} mm (largest {res_max * 1e3:.2f} mm)")

    # every frame is validated before anything is written
    num_points = None
    all_paths = official["train"] + official["test"]
    for p in progress_bar(all_paths, "check frames", quiet=not progress):
        frame = frame_from_arrays(load_frame_arrays(p), p, num_points=num_points)
        num_points = len(frame.scan_pc)
    if config.split == "paper":
        layout = {"train": official["train"][::2],
                  "test": official["train"][1::2] + official["test"]}
        kinds = {"interpolation": [p.name for p in official["train"][1::2]],
                 "extrapolation": [p.name for p in official["test"]]}
    else:
        layout = dict(official)
        kinds = {"interpolation": [], "extrapolation": [p.name for p in official["test"]]}
    # (file names, not stems: the layout's names have dots, "NAME.motion.00020.npz")

    for split, paths in layout.items():
        names = [p.name for p in paths]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise FiteError("two frames of the same name would land in one split",
                            path=scans, field=split, expected="distinct frame file names",
                            found=", ".join(twice[:3]))
    with atomic_folder(out) as tmp:
        for split, paths in layout.items():
            (tmp / split).mkdir(parents=True, exist_ok=True)
            for p in paths:
                dst = tmp / split / p.name
                if config.copy:
                    shutil.copy2(p, dst)
                else:
                    os.symlink(p.resolve(), dst)
        shape = fitted.shape_dict() if fitted.shape_space is not None else {}
        write_subject_info(tmp, SubjectInfo(
            name=name, body="open" if body_path is None else str(body_path), shape=shape,
            outfit=name, notes=f"imported from the FITE layout {root.resolve()} "
                               f"({gender}; minimal body residual {res_mean * 1e3:.2f} mm)"))
        write_toml(tmp / SPLITS_FILE, {"split_rule": config.split, **kinds})
        save_config(dataclasses.replace(config, root=str(root.resolve())), tmp / IMPORT_FILE)
    seconds = time.perf_counter() - t0
    return {"subject": str(out), "name": name, "gender": gender,
            "body": "open" if body_path is None else str(body_path), "shape": shape,
            "body_residual_mm": round(res_mean * 1e3, 3),
            "body_residual_max_mm": round(res_max * 1e3, 3),
            "frames": {k: len(v) for k, v in layout.items()}, "points": num_points,
            "split": config.split, "linked": not config.copy,
            "seconds": round(seconds, 3), "seconds_per_frame": round(seconds / len(all_paths), 4)}
