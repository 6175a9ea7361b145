"""Synthetic subjects: how they are made and how physical they came out (no Blender).

A synthetic subject is the open body (shaped by :attr:`SynthConfig.shape`, :func:`synth_body`)
in a procedural garment (:mod:`fite_core.data.garments`) made around that body and simulated
by Blender's cloth solver (``fite_blender.headless.synth``, which imports this
module for everything that needs no ``bpy``). Besides the subject format
(:mod:`fite_core.data.subject`) its folder holds:

- ``synth.toml``: the :class:`SynthConfig` it was made with;
- ``splits.toml`` (:data:`fite_core.data.splits.SPLITS_FILE`): which test frames are
  interpolation and which extrapolation (:func:`split_of`);
- ``garment.npz``: the garment's rest mesh, weights, pins, hem and per-frame simulated
  vertices, for :func:`subject_stats`;
- ``synth_timing.toml``: how long each part took.

Each motion starts from FITE's canonical pose: ``settle_frames`` frames held there, then
``blend_frames`` easing into the motion's first frame (:func:`~fite_core.motion.sequence.warmup`),
then ``lead_frames`` of a built-in motion's ease-in, simulated but not exported
(:func:`resolve_motions`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from fite_core.body.files import load_body
from fite_core.body.lbs import canonical_pose, joint_transforms, relative_transforms, skin_points
from fite_core.body.model import BodyModel
from fite_core.data.garments import Garment
from fite_core.data.subject import open_subject
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, read_toml
from fite_core.geometry.mesh import winding_numbers
from fite_core.motion.builtin import procedural_motion
from fite_core.motion.files import load_motion
from fite_core.motion.sequence import PoseSequence

GARMENT_FILE = "garment.npz"
CONFIG_FILE = "synth.toml"
TIMING_FILE = "synth_timing.toml"
# physical checks of subject_stats
MAX_DISTANCE_M = 0.3
#: the long gown's hem stands 30-50 cm off the legs by design
MAX_DISTANCE_BY_OUTFIT_M = {"gown": 0.9}
MAX_INSIDE_FRACTION = 0.02
MIN_HEM_MOTION_M = 0.02
SWINGING_OUTFITS = ("dress", "gown")  # outfits whose hem must swing (hem_walk_ok)
SNUG_OUTFITS = ("tight",)  # close-fitting outfits must stay on the body (snug_ok)
MAX_SNUG_DISTANCE_M = 0.1  # a limb out of its sleeve measured 0.2


@dataclasses.dataclass
class SynthConfig:
    """How a synthetic subject is made (saved as ``synth.toml`` in the subject folder).

    Attributes:
        outfit: a :data:`fite_core.data.garments.OUTFITS` name.
        shape: the body's shape parameters ``{name: value}`` (the open body's phenotype,
            ``fite body info``; the others keep their default); empty: the body as it is.
            The garment, the simulation and every frame use the shaped body, and
            ``subject.toml`` records its full shape (:func:`subject_shape`).
        motions: built-in motion names (:data:`fite_core.motion.builtin.BUILTIN_MOTIONS`).
        motion_file: an extra AMASS/FITE motion file ("" for none), one more motion.
        frames: frames per motion after the warm-up (a motion file is cut to this).
        fps: simulation and export frame rate.
        points: ``scan_pc`` samples per frame.
        seed: seed of the motions and the samples.
        resolution: garment edge length, metres.
        holdout_motions: the extrapolation split (default: the last motion).
        interp_every: every n-th frame of a training motion is an interpolation test frame.
        settle_frames: frames held in the canonical pose before a motion.
        blend_frames: frames easing from the canonical pose into the motion.
        lead_frames: frames of a built-in motion simulated but not exported, so the exported
            frames start after the motion's ease-in (its acceleration) is over.
        quality: cloth solver steps per frame.
        collision_quality: collision steps per solver step.
        collision_distance: cloth-body collision distance, metres.
        mass: cloth vertex mass, kg.
        stiffness: tension/compression stiffness.
        bending: bending stiffness.
        air_damping: air viscosity (Blender's default is 1).
        pin_stiffness: stiffness of the springs pulling pinned vertices to the skinned ones.
        body_collision: whether the cloth collides with the body (without it, pin springs
            alone keep the garment near the skinned one and parts may sink into the body).
    """

    outfit: str = "dress"
    shape: dict = dataclasses.field(default_factory=dict)
    motions: tuple = ("walk", "run", "squat", "twist")
    motion_file: str = ""
    frames: int = 36
    fps: float = 30.0
    points: int = 20000
    seed: int = 0
    resolution: float = 0.025
    holdout_motions: tuple = ()
    interp_every: int = 10
    settle_frames: int = 12
    blend_frames: int = 15
    lead_frames: int = 45
    quality: int = 5
    collision_quality: int = 2
    collision_distance: float = 0.006
    mass: float = 0.1
    stiffness: float = 40.0
    bending: float = 4.0
    air_damping: float = 0.3
    pin_stiffness: float = 1.0
    body_collision: bool = True


def outfit_defaults(outfit: str) -> dict:
    """Simulation settings that differ from :class:`SynthConfig`'s defaults for ``outfit``.

    The close-fitting suit is light and held near the skinned body by stiff pin springs
    (CAPE-like: it follows the body, with small pose-dependent deviations).
    """
    if outfit == "tight":
        return {"mass": 0.05, "pin_stiffness": 5.0, "collision_quality": 1}
    return {}


def synth_config(outfit: str = "dress", **overrides: object) -> SynthConfig:
    """A :class:`SynthConfig` for ``outfit`` with its :func:`outfit_defaults`, then
    ``overrides`` (field names of :class:`SynthConfig`)."""
    return SynthConfig(**{"outfit": outfit, **outfit_defaults(outfit), **overrides})


# ------------------------------------------------------------------ body


def synth_body(cfg: SynthConfig, body: BodyModel | None = None) -> BodyModel:
    """The body a synthetic subject is made on: ``body`` (default the open body) with
    ``cfg.shape`` applied, checked against the body's shape space (unknown names and values
    outside their range are errors naming ``shape.<name>``)."""
    if body is None:
        body = load_body("open")
    if not cfg.shape:
        return body
    if body.shape_space is None:
        raise FiteError("this body has no shape parameters", path=body.name, field="shape",
                        expected="no shape", found=str(sorted(cfg.shape)))
    return body.shaped(dict(cfg.shape), field="shape")


def subject_shape(cfg: SynthConfig, body: BodyModel) -> dict[str, float]:
    """The ``[shape]`` table of the subject's ``subject.toml``: every parameter of the shaped
    ``body`` (:func:`synth_body`), unrounded, so that ``Subject.load_body()`` rebuilds the
    same body (same fingerprint); empty when ``cfg.shape`` is."""
    if not cfg.shape or body.shape_space is None:
        return {}
    return {n: float(v) for n, v in zip(body.shape_space.names, body.shape_values, strict=True)}


# ------------------------------------------------------------------ motions and splits


def resolve_motions(cfg: SynthConfig, body: BodyModel) -> list[tuple[str, PoseSequence, int]]:
    """``[(name, Y-up sequence at cfg.fps, lead)]`` for the config's motions: the sequence's
    first ``lead`` frames are simulated, not exported; ``cfg.frames`` frames follow them.

    Built-in motions ease in from the canonical pose over up to a second; their lead is
    ``cfg.lead_frames``, so the exported frames show the motion at its own speed. A motion
    file is retargeted to ``body``, starts where it starts (lead 0) and is cut to
    ``cfg.frames``.
    """
    out: list[tuple[str, PoseSequence, int]] = []
    lead = max(0, int(cfg.lead_frames))
    for k, name in enumerate(cfg.motions):
        out.append((str(name), procedural_motion(str(name), cfg.frames + lead, cfg.fps,
                                                 cfg.seed + k), lead))
    if cfg.motion_file:
        seq = load_motion(cfg.motion_file).retarget(body.joints[0])
        if abs(seq.fps - cfg.fps) > 1e-6:
            seq = seq.resample(cfg.fps)
        seq = seq.slice(0, min(cfg.frames, seq.num_frames))
        base = Path(cfg.motion_file).stem or "motion"
        name = base
        i = 1
        while name in {n for n, _, _ in out}:
            name = f"{base}{i}"
            i += 1
        out.append((name, seq, 0))
    if not out:
        raise FiteError("no motions given", field="motions", expected="at least one motion")
    names = [n for n, _, _ in out]
    if len(set(names)) != len(names):
        raise FiteError("a motion is given twice", field="motions", expected="distinct names",
                        found=str(names))
    return out


def split_of(motion: str, index: int, holdout: set[str], every: int) -> tuple[str, str]:
    """``(folder, kind)``: ("test", "extrapolation"), ("test", "interpolation") or
    ("train", "train") for frame ``index`` of ``motion``."""
    if motion in holdout:
        return "test", "extrapolation"
    if every > 0 and index % every == every // 2:
        return "test", "interpolation"
    return "train", "train"


# ------------------------------------------------------------------ garment


def garment_rest_vertices(garment: Garment, body: BodyModel) -> np.ndarray:
    """The garment unposed from FITE's canonical pose into the body's rest pose ``[V,3]``.

    Blender's Armature modifier deforms from the armature's rest pose (the body's rest,
    legs straight), while garments are made in the canonical pose (legs opened 15 degrees):
    inverse LBS with the garment's own weights makes a canonical-pose frame reproduce the
    garment exactly.
    """
    t, _ = joint_transforms(canonical_pose(), torch.as_tensor(body.joints), body.parents)
    rest = skin_points(torch.as_tensor(garment.vertices), torch.as_tensor(garment.weights), t,
                       inverse=True)[0]
    return rest.numpy().astype(np.float32)


# ------------------------------------------------------------------ physical checks


def subject_stats(root: str | Path) -> dict:
    """Physical sanity of a synthetic subject folder ``root``.

    - ``max_garment_body_distance``: largest distance (m) of a garment vertex to the posed
      body mesh over every frame (bound: :data:`MAX_DISTANCE_M`).
    - ``inside_fraction``: fraction of the garment's ``scan_pc`` samples inside the body
      (winding number of the body mesh > 0.5; bound: :data:`MAX_INSIDE_FRACTION`);
      ``inside_vertex_fraction`` the same for garment vertices.
    - ``hem_motion``: per motion, mean distance (m) between the simulated hem and the same hem
      merely skinned from the rest garment (the pose-dependent motion; a swinging outfit
      must exceed :data:`MIN_HEM_MOTION_M` while walking: ``hem_walk_ok``);
      ``garment_motion`` the same over all garment vertices.
    - ``max_distance_by_motion``: the largest distance per motion.
    - ``snug_ok`` (close-fitting outfits only): the largest distance is under
      :data:`MAX_SNUG_DISTANCE_M`, i.e. the suit stays on the body.
    """
    import igl

    root = Path(root)
    subj = open_subject(root)
    g = load_npz(root / GARMENT_FILE)
    names = [str(n) for n in g["frame_names"]]
    motions = [str(m) for m in g["frame_motion"]]
    nb, fb = int(g["body_vertex_count"]), int(g["body_face_count"])
    gf = g["garment_faces"].astype(np.int64)
    hem = g["garment_hem"].astype(bool)
    rest = torch.as_tensor(g["garment_rest"])
    gw = torch.as_tensor(g["garment_weights"])
    body = subj.load_body()
    joints = torch.as_tensor(body.joints)
    canon = canonical_pose()
    paths = {p.stem: p for s in ("train", "test") for p in subj.frame_paths(s)}
    missing = [n for n in names if n not in paths]
    if missing:
        raise FiteError("frame files missing", path=root, field="frame_names",
                        expected="every frame listed in garment.npz", found=str(missing[:3]))
    max_d = 0.0
    inside_s = total_s = 0
    inside_v = total_v = 0
    per_motion: dict[str, list[tuple[float, float]]] = {}
    max_by_motion: dict[str, float] = {}
    for k, name in enumerate(names):
        fr = subj.load_frame(paths[name])
        bv = fr.scan_v[:nb].astype(np.float64)
        bf = fr.scan_f[:fb].astype(np.int64)
        gv = g["garment_vertices"][k].astype(np.float64)
        sq, _, _ = igl.point_mesh_squared_distance(gv, bv, bf)
        d_max = float(np.sqrt(sq.max()))
        max_d = max(max_d, d_max)
        max_by_motion[motions[k]] = max(max_by_motion.get(motions[k], 0.0), d_max)
        wv = winding_numbers(bv, bf, gv)
        inside_v += int((wv > 0.5).sum())
        total_v += len(gv)
        sq_g, _, _ = igl.point_mesh_squared_distance(fr.scan_pc.astype(np.float64), gv, gf)
        on_g = sq_g < 1e-8
        if on_g.any():
            ws = winding_numbers(bv, bf, fr.scan_pc[on_g])
            inside_s += int((ws > 0.5).sum())
            total_s += int(on_g.sum())
        rel = relative_transforms(torch.as_tensor(fr.pose)[None], canon, joints, body.parents)
        skinned = skin_points(rest, gw, rel, torch.as_tensor(fr.transl)[None])[0].numpy()
        d = np.linalg.norm(skinned - gv, axis=1)
        per_motion.setdefault(motions[k], []).append(
            (float(d[hem].mean()) if hem.any() else float("nan"), float(d.mean())))
    hem_motion = {m: round(float(np.mean([a for a, _ in v])), 4) for m, v in per_motion.items()}
    garment_motion = {m: round(float(np.mean([b for _, b in v])), 4)
                      for m, v in per_motion.items()}
    inside_frac = inside_s / max(total_s, 1)
    out = {
        "subject": str(root), "outfit": subj.info.outfit, "frames": len(names),
        "garment_vertices": int(len(g["garment_rest"])),
        "max_garment_body_distance": round(max_d, 4),
        "max_distance_by_motion": {m: round(v, 4) for m, v in max_by_motion.items()},
        "inside_fraction": round(inside_frac, 5),
        "garment_samples": total_s,
        "inside_vertex_fraction": round(inside_v / max(total_v, 1), 5),
        "hem_motion": hem_motion, "garment_motion": garment_motion,
    }
    bound = MAX_DISTANCE_BY_OUTFIT_M.get(subj.info.outfit, MAX_DISTANCE_M)
    checks = {"max_distance_ok": max_d < bound,
              "inside_ok": inside_frac < MAX_INSIDE_FRACTION}
    if subj.info.outfit in SNUG_OUTFITS:
        checks["snug_ok"] = max_d < MAX_SNUG_DISTANCE_M
    if "walk" in hem_motion and subj.info.outfit in SWINGING_OUTFITS:
        checks["hem_walk_ok"] = hem_motion["walk"] > MIN_HEM_MOTION_M
    out.update(checks)
    timing_path = root / TIMING_FILE
    if timing_path.exists():
        out["timing"] = read_toml(timing_path)
    return out
