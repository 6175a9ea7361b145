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
from collections import Counter
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from fite_core.body.files import load_body
from fite_core.body.model import BodyModel
from fite_core.data.splits import SPLITS_FILE
from fite_core.data.subject import (
    ScanFrame,
    SubjectInfo,
    frame_from_arrays,
    load_frame_arrays,
    write_frame,
    write_subject_info,
)
from fite_core.errors import FiteError
from fite_core.fileio import (
    atomic_folder,
    load_npz,
    require_array,
    save_config,
    save_npz_atomic,
    write_toml,
)
from fite_core.geometry.ply import read_ply
from fite_core.geometry.poisson import POISSON_DEPTH, poisson_surface
from fite_core.progress import progress as progress_bar
from fite_core.progress import progress_counter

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


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FiteError("the output folder is not empty", path=out,
                        expected="a new or empty folder")


def _check_split(rule: str) -> None:
    if rule not in SPLIT_CHOICES:
        raise FiteError("unknown split rule", field="--split-like",
                        expected=" or ".join(SPLIT_CHOICES), found=rule)


def _split_layout(train: list, test: list, rule: str, where: Path
                  ) -> tuple[dict[str, list], dict[str, list[str]]]:
    """The subject's ``{train, test}`` frames (paths, or anything with a ``.name``) and the
    ``splits.toml`` lists of frame file names by kind, from the official splits by ``rule``
    (``official`` or ``paper``: every second train frame trained on, the rest held out as
    interpolation; the official test frames are extrapolation)."""
    _check_split(rule)
    if rule == "paper":
        layout = {"train": train[::2], "test": train[1::2] + test}
        kinds = {"interpolation": [p.name for p in train[1::2]],
                 "extrapolation": [p.name for p in test]}
    else:
        layout = {"train": list(train), "test": list(test)}
        kinds = {"interpolation": [], "extrapolation": [p.name for p in test]}
    # (file names, not stems: the layouts' names have dots, "NAME.motion.00020.npz")
    for split, items in layout.items():
        twice = sorted(n for n, c in Counter(p.name for p in items).items() if c > 1)
        if twice:
            raise FiteError("two frames of the same name would land in one split",
                            path=where, field=split, expected="distinct frame file names",
                            found=", ".join(twice[:3]))
    return layout, kinds


def import_fite_layout(config: FiteImportConfig, out: str | Path, progress: bool = True
                       ) -> dict[str, Any]:
    """Import one subject of the FITE layout into the subject folder ``out`` (written
    whole or not at all; an existing non-empty ``out`` is refused).

    Returns the report: frames per split, gender, body file, fitted shape, the minimal
    body's residual (mm), seconds in all and per frame.
    """
    t0 = time.perf_counter()
    _check_split(config.split)
    root, name, out = Path(config.root), config.subject, Path(out)
    _check_out(out)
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
    layout, kinds = _split_layout(official["train"], official["test"], config.split, scans)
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


# ---------------------------------------------------------------------- POP packed frames

POP_SPLITS: tuple[str, ...] = ("train", "test", "val")
"""The packed layout's split folders (``val`` is kept in the subject's ``val/``, which
training and evaluation do not read)."""


@dataclasses.dataclass
class PopImportConfig:
    """One ``fite data import --from pop`` (saved as ``import.toml`` in the subject).

    ``root``: ``ROOT/packed/OUTFIT`` with ``{train,test,val}/*.npz`` packed frames.
    ``body``: ``open`` or an SMPL / SMPL-X ``.pkl``/``.npz`` (the body whose mesh
    ``body_verts`` is; SMPL-X is read in SMPL's 24 joints). ``params``: optional folder of
    per-frame body parameters, ``<scan_name>.npz`` (or the packed file's stem) anywhere
    below it, with ``pose [72]`` or ``global_orient [3]`` + ``body_pose [69]`` (SMPL) or
    ``[63]`` (SMPL-X); without it the poses are fitted to ``body_verts``. ``name``: the
    subject's name (default: the outfit folder's). ``depth``: the Poisson octree depth.
    """

    root: str
    body: str = "open"
    params: str = ""
    split: str = "official"
    name: str = ""
    depth: int = POISSON_DEPTH


class _PackedFrame(NamedTuple):
    """A packed frame as the subject names it (``name``: ``SCAN_NAME.npz``) and its index."""

    name: str
    index: int


def read_packed_frame(path: Path, num_vertices: int, num_points: int | None = None
                      ) -> dict[str, Any]:
    """One packed frame, checked: ``scan_pc``/``scan_n [N, 3]``, ``scan_name``,
    ``body_verts [V, 3]`` and ``vtransf [V, 3, 3]`` (V: the body model's vertices)."""
    data = load_frame_arrays(path)
    pc = require_array(data, "scan_pc", path, (None, 3))
    n = require_array(data, "scan_n", path, (len(pc), 3))
    if num_points is not None and len(pc) != num_points:
        raise FiteError("point count differs from the other frames", path=path,
                        field="scan_pc", expected=f"{num_points} points", found=str(len(pc)))
    if "scan_name" not in data:
        raise FiteError("missing key", path=path, field="scan_name", expected="present",
                        found=f"keys {sorted(data)}")
    verts = require_array(data, "body_verts", path, (None, 3))
    if len(verts) != num_vertices:
        smplx = " (an SMPL-X body: pass its model file with --body)" \
            if len(verts) == 10475 else ""
        raise FiteError("the body vertices are not of the body model", path=path,
                        field="body_verts", expected=f"[{num_vertices}, 3]",
                        found=f"{list(verts.shape)}{smplx}")
    require_array(data, "vtransf", path, (num_vertices, 3, 3))
    norms = np.linalg.norm(n.astype(np.float64), axis=1)
    if (norms < 1e-6).any():
        raise FiteError("zero normals", path=path, field="scan_n",
                        expected="non-zero normals", found=f"{int((norms < 1e-6).sum())} rows")
    return {"scan_pc": pc.astype(np.float32), "scan_n": (n / norms[:, None]).astype(np.float32),
            "body_verts": verts.astype(np.float32),
            "scan_name": _text(data["scan_name"])}


def _text(value: Any) -> str:
    """A name stored as a numpy string (or bytes) array, as text."""
    flat = np.asarray(value).reshape(-1)
    item = flat[0] if flat.size else ""
    return item.decode("utf-8", "replace") if isinstance(item, bytes) else str(item)


def _read_params(folder: Path, index: dict[str, list[Path]], keys: list[str], split: str
                 ) -> np.ndarray:
    """``pose [72]`` of the first of ``keys`` with a ``KEY.npz`` below ``folder`` (``index``:
    the files below it by stem), not below a folder named for another split than
    ``split``."""
    for key in keys:
        hits = []
        for h in index.get(key, []):
            splits = set(h.relative_to(folder).parts[:-1]) & set(POP_SPLITS)
            if not splits or split in splits:  # not below another split's folder
                hits.append(h)
        if len(hits) > 1:
            raise FiteError("several parameter files for one frame", path=folder,
                            field="--params", expected=f"one {key}.npz (or one below a "
                                                       f"{split}/ folder)",
                            found=", ".join(str(h) for h in hits[:3]))
        if hits:
            path = hits[0]
            data = load_npz(path)
            if "pose" in data:
                return require_array(data, "pose", path, (72,)).astype(np.float64)
            root = require_array(data, "global_orient", path, (3,))
            body = require_array(data, "body_pose", path, (None,)).reshape(-1)
            if body.size not in (63, 69):
                raise FiteError("wrong shape", path=path, field="body_pose",
                                expected="[69] (SMPL) or [63] (SMPL-X)",
                                found=str(list(np.shape(data["body_pose"]))))
            # SMPL-X's 21 body joints are SMPL's first 21; its hands are SMPL's joints 22/23
            # at rest (the folded body, fite_core.body.files.fold_to_smpl_joints)
            return np.concatenate([root, body, np.zeros(69 - body.size)]).astype(np.float64)
    raise FiteError("no parameters for the frame", path=folder, field="--params",
                    expected=" or ".join(dict.fromkeys(f"{k}.npz" for k in keys)),
                    found="none")


def import_pop_packed(config: PopImportConfig, out: str | Path, progress: bool = True
                      ) -> dict[str, Any]:
    """Import POP/ReSynth/CAPE packed frames into the subject folder ``out`` (written whole
    or not at all).

    Every frame is checked first. Then the body is fitted to the frames' ``body_verts``
    (one shape; the poses too unless ``params`` gives them), refused above
    :data:`MAX_BODY_RESIDUAL`. Each frame's scan surface is the screened Poisson surface of
    its oriented points, so the winding-number occupancy has a closed mesh.

    Returns the report: frames per split, points, body, shape, pose source, body residual
    (mm), the points' mean distance to their surface (mm), and seconds per frame (in all,
    fitting, reconstruction).
    """
    import igl

    from fite_core.body.vertex_fit import fit_body_to_vertices

    t0 = time.perf_counter()
    root, out = Path(config.root), Path(out)
    _check_out(out)
    _check_split(config.split)
    name = config.name or root.name
    official = {split: _frames(root / split) for split in POP_SPLITS}
    if not official["train"]:
        raise FiteError("no training frames", path=root / "train",
                        expected="train/*.npz packed frames", found="none")
    body_path = None if config.body == "open" else Path(config.body).expanduser().resolve()
    body = load_body(body_path if body_path is not None else "open")
    paths = [p for split in POP_SPLITS for p in official[split]]
    # only the bodies stay in memory: the points are read again when each frame is written
    body_verts = np.empty((len(paths), body.num_vertices, 3), np.float32)
    scan_names, num_points = [], None
    for k, p in enumerate(progress_bar(paths, "check frames", quiet=not progress)):
        frame = read_packed_frame(p, body.num_vertices, num_points)
        num_points = len(frame["scan_pc"])
        body_verts[k] = frame["body_verts"]
        scan_names.append(frame["scan_name"])
    # frame files are named after scan_name (as POP names its outputs), else the file
    names = [n if n and "/" not in n else p.stem
             for n, p in zip(scan_names, paths, strict=True)]
    by_split = {split: [_PackedFrame(f"{n}.npz", i) for i, (n, p) in
                        enumerate(zip(names, paths, strict=True)) if p.parent.name == split]
                for split in POP_SPLITS}
    layout, kinds = _split_layout(by_split["train"], by_split["test"], config.split, root)
    layout["val"] = by_split["val"]

    known = None
    if config.params:
        folder = Path(config.params).expanduser()
        index: dict[str, list[Path]] = {}
        for h in sorted(folder.rglob("*.npz")):  # one walk, then a lookup per frame
            index.setdefault(h.name[:-len(".npz")], []).append(h)
        known = np.stack([_read_params(folder, index, [n, p.stem], p.parent.name)
                          for n, p in zip(names, paths, strict=True)])
    t_fit = time.perf_counter()
    with progress_counter("fit body", len(paths), quiet=not progress) as show:
        fit = fit_body_to_vertices(body, body_verts, pose=known, tick=show)
    t_fit = time.perf_counter() - t_fit
    res_mean, res_max = float(fit.residual.mean()), float(fit.residual.max())
    if res_mean > MAX_BODY_RESIDUAL:
        worst = int(fit.residual.argmax())
        raise FiteError("the body vertices do not match the body model", path=paths[worst],
                        field="body_verts",
                        expected=f"mean residual <= {MAX_BODY_RESIDUAL * 1e3:g} mm after "
                                 f"fitting {body_path or 'the open body'}",
                        found=f"{res_mean * 1e3:.2f} mm (largest {res_max * 1e3:.2f} mm)")

    t_rec, surface_mm = 0.0, []
    with atomic_folder(out) as tmp:
        for split, items in layout.items():
            (tmp / split).mkdir(parents=True, exist_ok=True)
            for item in progress_bar(items, f"surfaces {split}", quiet=not progress):
                i = item.index
                f = read_packed_frame(paths[i], body.num_vertices, num_points)
                t = time.perf_counter()
                verts, faces = poisson_surface(f["scan_pc"], f["scan_n"], config.depth)
                t_rec += time.perf_counter() - t
                d2, _, _ = igl.point_mesh_squared_distance(
                    f["scan_pc"].astype(np.float64), verts, faces)
                surface_mm.append(float(np.sqrt(d2).mean()) * 1e3)
                write_frame(tmp / split / item.name, ScanFrame(
                    Path(item.name).stem, fit.pose[i], fit.transl[i], verts, faces, f["scan_pc"],
                    f["scan_n"]))
        shape = fit.body.shape_dict() if fit.body.shape_space is not None else {}
        source = "params" if known is not None else "fitted to body_verts"
        write_subject_info(tmp, SubjectInfo(
            name=name, body="open" if body_path is None else str(body_path), shape=shape,
            outfit=name, notes=f"imported from POP packed frames {root.resolve()} (poses "
                               f"{source}; body residual {res_mean * 1e3:.2f} mm)"))
        write_toml(tmp / SPLITS_FILE, {"split_rule": config.split, **kinds,
                                       "val": [p.name for p in layout["val"]]})
        save_config(dataclasses.replace(config, root=str(root.resolve())), tmp / IMPORT_FILE)
    seconds = time.perf_counter() - t0
    n = len(paths)
    return {"subject": str(out), "name": name,
            "body": "open" if body_path is None else str(body_path), "shape": shape,
            "poses": source, "body_residual_mm": round(res_mean * 1e3, 4),
            "body_residual_max_mm": round(res_max * 1e3, 4),
            "surface_mm": round(float(np.mean(surface_mm)), 3),
            "surface_max_mm": round(float(np.max(surface_mm)), 3),
            "frames": {k: len(v) for k, v in layout.items()}, "points": num_points,
            "split": config.split, "poisson_depth": config.depth,
            "seconds": round(seconds, 3), "seconds_per_frame": round(seconds / n, 4),
            "fit_seconds_per_frame": round(t_fit / n, 4),
            "reconstruction_seconds_per_frame": round(t_rec / n, 4)}


def write_pop_packed(subject: str | Path, out: str | Path, params: str | Path | None = None
                     ) -> Path:
    """A subject folder written as POP packed frames (``out/{train,test}/NAME.npz`` with
    ``scan_pc``, ``scan_n``, ``scan_name``, ``body_verts``, ``vtransf``), and with ``params``
    its poses and translations as ``params/{train,test}/NAME.npz`` (``pose``, ``transl``):
    the files the import is tested on, the licensed data being out of reach."""
    from fite_core.body.lbs import pose_body
    from fite_core.data.subject import open_subject

    sub = open_subject(subject)
    body = sub.load_body()
    out = Path(out)
    for split in ("train", "test"):
        (out / split).mkdir(parents=True, exist_ok=True)
        for path in sub.frame_paths(split):
            frame = sub.load_frame(path)
            posed = pose_body(body, frame.pose[None], frame.transl[None])
            verts = posed.vertices[0].numpy().astype(np.float32)
            rot = posed.transforms[0, :, :3, :3].numpy().astype(np.float32)
            save_npz_atomic(out / split / f"{frame.name}.npz", scan_pc=frame.scan_pc,
                            scan_n=frame.scan_n, scan_name=np.array(frame.name),
                            body_verts=verts, vtransf=rot)
            if params is not None:
                (Path(params) / split).mkdir(parents=True, exist_ok=True)
                save_npz_atomic(Path(params) / split / f"{frame.name}.npz", pose=frame.pose,
                                transl=frame.transl)
    return out
