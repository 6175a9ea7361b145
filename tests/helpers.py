"""Shared test helpers: small bodies, subjects, runs and files that exercise the real code paths.

Bodies: :func:`toy_body` (random points, no shape), :func:`sphere_body` (a closed sphere with
smooth weights), :func:`procedural_body` and :func:`stand_in_body` (crude humanoids).
Subjects: :func:`write_subject` writes any frames as a subject folder; :func:`posed_frames`
makes frames whose scans are a posed body; :func:`write_posed_subject` (random poses) and
:func:`write_ball_subject` (sphere scans) combine them. Runs: :func:`untrained_avatar_run`;
the trained tiny stage-two run is the session fixture ``tiny_avatar`` of ``conftest.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.data.subject import ScanFrame
from fite_core.geometry.mesh import largest_components

# ------------------------------------------------------------------ bodies

_TOY_JOINTS = np.array([
    (0, 0, 0), (0.07, -0.09, 0), (-0.07, -0.09, 0), (0, 0.11, 0), (0.11, -0.47, 0),
    (-0.11, -0.47, 0), (0, 0.24, 0), (0.09, -0.87, -0.02), (-0.09, -0.87, -0.02), (0, 0.29, 0),
    (0.12, -0.93, 0.1), (-0.12, -0.93, 0.1), (0, 0.5, -0.01), (0.08, 0.41, 0), (-0.08, 0.41, 0),
    (0, 0.59, 0.03), (0.18, 0.43, 0), (-0.18, 0.43, 0), (0.44, 0.41, -0.02), (-0.44, 0.41, -0.02),
    (0.7, 0.42, 0), (-0.7, 0.42, 0), (0.78, 0.42, 0), (-0.78, 0.42, 0)], dtype=np.float32)

TOY_PELVIS = (0.05, 0.9, -0.02)


def toy_body(n: int = 120, seed: int = 0) -> BodyModel:
    """``n`` random vertices joined as a triangle strip, 24 random joints with the pelvis at
    :data:`TOY_PELVIS` (well away from the origin) and random sparse weights: for posing and
    file tests that need no real shape."""
    rng = np.random.default_rng(seed)
    joints = rng.normal(size=(24, 3)).astype(np.float32) * 0.3
    joints[0] = TOY_PELVIS
    verts = (rng.normal(size=(n, 3)) * 0.5 + np.asarray(TOY_PELVIS)).astype(np.float32)
    w = rng.random((n, 24)).astype(np.float32) ** 4
    w /= w.sum(1, keepdims=True)
    faces = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)
    return BodyModel(verts, faces, w, joints, np.array(SMPL_PARENTS), name="toy")


def sphere_body(weights: np.ndarray | None = None, subdivisions: int = 2, seed: int = 0
                ) -> BodyModel:
    """An icosphere of radius 0.4 around y = 0.9 with smooth random weights (or ``weights``,
    broadcast to every vertex) and random joints near its centre."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.4)
    v = np.asarray(m.vertices) + np.array([0.0, 0.9, 0.0])
    rng = np.random.default_rng(seed)
    if weights is None:
        centres = rng.normal(size=(24, 3))
        logits = 3.0 * (v - [0, 0.9, 0]) @ centres.T / 0.4
        w = np.exp(logits - logits.max(1, keepdims=True))
        weights = w / w.sum(1, keepdims=True)
    joints = np.array([0.0, 0.9, 0.0]) + rng.normal(size=(24, 3)) * 0.2
    return BodyModel(v, np.asarray(m.faces), np.broadcast_to(weights, (len(v), 24)), joints,
                     np.array(SMPL_PARENTS), name="sphere")


def procedural_body(subdivisions: int = 3) -> BodyModel:
    """A crude 24-joint humanoid (tubes along the SMPL bones, a head sphere) with distance-
    based skinning weights, for tests and benchmarks when no real body is at hand."""
    import trimesh

    parents = np.array(SMPL_PARENTS)
    parts = []
    radius = {0: 0.12, 3: 0.12, 6: 0.13, 9: 0.13, 1: 0.08, 2: 0.08, 4: 0.06, 5: 0.06,
              7: 0.045, 8: 0.045, 12: 0.05, 13: 0.06, 14: 0.06, 16: 0.045, 17: 0.045,
              18: 0.035, 19: 0.035, 20: 0.03, 21: 0.03}
    for child in range(1, 24):
        par = int(parents[child])
        a, b = _TOY_JOINTS[par], _TOY_JOINTS[child]
        if par not in radius or np.linalg.norm(b - a) < 1e-3:
            continue
        seg = trimesh.creation.cylinder(radius=radius[par], segment=np.stack([a, b]),
                                        sections=12)
        parts.append(seg)
    head = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.1)
    head.apply_translation(_TOY_JOINTS[15] + np.array([0, 0.06, 0]))
    parts.append(head)
    mesh = trimesh.util.concatenate(parts)
    v = np.asarray(mesh.vertices, dtype=np.float32)
    d = np.linalg.norm(v[:, None] - _TOY_JOINTS[None], axis=2)
    w = np.exp(-(d - d.min(1, keepdims=True)) / 0.03)
    w /= w.sum(1, keepdims=True)
    return BodyModel(v, np.asarray(mesh.faces), w.astype(np.float32), _TOY_JOINTS.copy(),
                     parents, name="procedural")


def stand_in_body(cell: float = 0.02) -> BodyModel:
    """A coarse capsule humanoid with SMPL's 24 joints (1.7 m, feet on y=0, Y-up).

    For tests and for development where the open body asset is not available; weights fall
    off smoothly from each bone segment.
    """
    from skimage.measure import marching_cubes

    j = np.array([
        [0.0, 0.95, 0.0], [0.085, 0.88, 0.0], [-0.085, 0.88, 0.0], [0.0, 1.05, -0.01],
        [0.1, 0.5, 0.01], [-0.1, 0.5, 0.01], [0.0, 1.18, -0.01], [0.1, 0.09, -0.02],
        [-0.1, 0.09, -0.02], [0.0, 1.25, 0.0], [0.11, 0.02, 0.1], [-0.11, 0.02, 0.1],
        [0.0, 1.46, -0.01], [0.07, 1.39, -0.01], [-0.07, 1.39, -0.01], [0.0, 1.55, 0.02],
        [0.18, 1.4, -0.02], [-0.18, 1.4, -0.02], [0.44, 1.4, -0.03], [-0.44, 1.4, -0.03],
        [0.68, 1.4, -0.03], [-0.68, 1.4, -0.03], [0.76, 1.4, -0.03], [-0.76, 1.4, -0.03],
    ], np.float32)
    # (joint that moves it, start, end, radius start, radius end, depth scale)
    segs: list[tuple[int, np.ndarray, np.ndarray, float, float, float]] = []

    def seg(jid: int, a: np.ndarray, b: np.ndarray, ra: float, rb: float, dz: float = 1.0
            ) -> None:
        segs.append((jid, a, b, ra, rb, dz))

    seg(0, j[0] + [0, -0.05, 0], j[3], 0.15, 0.14, 1.5)
    seg(3, j[3], j[6], 0.14, 0.135, 1.6)
    seg(6, j[6], j[9], 0.135, 0.15, 1.5)
    seg(9, j[9], j[12] + [0, -0.06, 0], 0.15, 0.1, 1.6)
    seg(12, j[12] - [0, 0.04, 0], j[15], 0.055, 0.05)
    seg(15, j[15] + [0, 0.08, 0], j[15] + [0, 0.12, 0], 0.1, 0.09)
    for s in (0, 1):
        hip, knee, ank, foot = (1 + s, 4 + s, 7 + s, 10 + s)
        seg(hip, j[hip], j[knee], 0.085, 0.055)
        seg(knee, j[knee], j[ank], 0.05, 0.038)
        seg(ank, j[ank], j[foot], 0.035, 0.03)
        seg(foot, j[foot], j[foot] + [0, 0, 0.05], 0.028, 0.025)
        col, sh, el, wr, hd = 13 + s, 16 + s, 18 + s, 20 + s, 22 + s
        seg(col, j[col], j[sh], 0.06, 0.05)
        seg(sh, j[sh], j[el], 0.048, 0.04)
        seg(el, j[el], j[wr], 0.038, 0.028)
        seg(wr, j[wr], j[hd], 0.028, 0.025)
        seg(hd, j[hd], j[hd] + np.sign(j[hd, 0]) * np.array([0.07, 0, 0]), 0.022, 0.018)

    lo, hi = np.array([-0.95, -0.05, -0.3]), np.array([0.95, 1.8, 0.3])
    shape = np.ceil((hi - lo) / cell).astype(int) + 1
    axes = [lo[i] + cell * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def seg_dist(p: np.ndarray, s: tuple) -> np.ndarray:
        _, a, b, ra, rb, dz = s
        q = (p - a) * np.array([1.0, 1.0, dz])
        ab = (b - a) * np.array([1.0, 1.0, dz])
        t = np.clip((q @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        return np.linalg.norm(q - t[:, None] * ab, axis=1) - (ra + t * (rb - ra))

    d = np.stack([seg_dist(grid, s) for s in segs], 1)
    k = 0.02  # smooth minimum
    field = -k * np.log(np.exp(-(d - d.min(1, keepdims=True)) / k).sum(1)) + d.min(1)
    verts, faces, _, _ = marching_cubes(field.reshape(*shape), 0.0, spacing=(cell,) * 3)
    verts = (verts + lo).astype(np.float32)
    faces = faces.astype(np.int64)
    verts, faces = largest_components(verts, faces)
    tri = verts[faces].astype(np.float64)
    if np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() < 0:
        faces = faces[:, [0, 2, 1]]  # outward (positive volume)
    dv = np.stack([seg_dist(verts.astype(np.float64), s) for s in segs], 1)
    logits = -(dv - dv.min(1, keepdims=True)) / 0.012
    ws = np.exp(logits)
    w = np.zeros((len(verts), 24), np.float64)
    for i, s in enumerate(segs):
        w[:, s[0]] += ws[:, i]
    w /= w.sum(1, keepdims=True)
    return BodyModel(verts, faces, w.astype(np.float32), j, np.array(SMPL_PARENTS),
                     name="stand_in")


# ------------------------------------------------------------------ poses and motions


def random_pose(seed: int, scale: float = 0.25) -> np.ndarray:
    """An SMPL pose ``[72]`` (float32) with no root rotation, joint angles ~ N(0, scale)."""
    p = np.zeros(72, np.float32)
    p[3:] = np.random.default_rng(seed).normal(0, scale, 69)
    return p


def random_sequence(t: int = 12, seed: int = 0, up: str = "z", fps: float = 60.0):
    """A random AMASS-like :class:`PoseSequence` of ``t`` frames (no hand joints)."""
    from fite_core.motion.sequence import PoseSequence

    rng = np.random.default_rng(seed)
    poses = rng.normal(size=(t, 72)) * 0.3
    poses[:, 66:] = 0.0  # SMPL-H/X carry no SMPL hand joints
    transl = rng.normal(size=(t, 3))
    return PoseSequence(poses, transl, fps, up, "test", rng.normal(size=10), "female", "amass")


def rotation_angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The angle (radians) of the rotation from axis-angle ``a`` to ``b``, per row."""
    from fite_core.geometry.rotations import axis_angle_to_quat

    qa, qb = axis_angle_to_quat(a), axis_angle_to_quat(b)
    return 2 * np.arccos(np.clip(np.abs((qa * qb).sum(-1)), 0, 1))


# ------------------------------------------------------------------ files


def write_body_npz(path: Path, body: BodyModel, **overrides: Any) -> Path:
    """``body`` as the plain arrays of a body ``.npz``; ``overrides`` replace arrays (``None``
    drops the key), for the bad-file tests."""
    arrays = {"v_template": body.vertices, "f": body.faces, "weights": body.weights,
              "joints": body.joints, "parents": body.parents, **overrides}
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


def write_amass_npz(path: Path, frames: int = 8, **overrides: Any) -> Path:
    """A still AMASS (SMPL-H) motion file; ``overrides`` replace arrays (``None`` drops the
    key), for the bad-file tests."""
    arrays = {"poses": np.zeros((frames, 156), np.float32),
              "trans": np.zeros((frames, 3), np.float32),
              "mocap_framerate": np.array(60.0), "gender": np.array("male"), **overrides}
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


# ------------------------------------------------------------------ meshes and scans


def sphere_mesh(radius: float = 0.5, subdiv: int = 3, center=(0.0, 0.0, 0.0)
                ) -> tuple[np.ndarray, np.ndarray]:
    """An outward icosphere ``(vertices, faces)``."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return np.asarray(s.vertices) + np.asarray(center), np.asarray(s.faces)


def tube_mesh(radius: float, z0: float, z1: float, sections: int = 48, rings: int = 12,
              capped: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A cylinder about the z axis, outward-oriented; open ends unless ``capped``."""
    ang = np.linspace(0, 2 * math.pi, sections, endpoint=False)
    zs = np.linspace(z0, z1, rings + 1)
    v = np.array([[radius * math.cos(a), radius * math.sin(a), z] for z in zs for a in ang])
    faces = []
    for r in range(rings):
        for s in range(sections):
            a, b = r * sections + s, r * sections + (s + 1) % sections
            c, d = a + sections, b + sections
            faces += [[a, b, d], [a, d, c]]
    if capped:
        lo, hi = len(v), len(v) + 1
        v = np.vstack([v, [[0, 0, z0], [0, 0, z1]]])
        top = rings * sections
        for s in range(sections):
            faces.append([lo, (s + 1) % sections, s])
            faces.append([hi, top + s, top + (s + 1) % sections])
    return v, np.array(faces)


def merge_meshes(*meshes: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.vstack(vs), np.vstack(fs)


def plane_grid(n: int = 6, h: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """An ``n x n`` vertex grid in the z = 0 plane (spacing ``h``), two triangles per cell."""
    xs, ys = np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [(a, b, c), (a, c, d)]
    return v, np.array(faces)


def sphere_frame(name: str = "f000", n: int = 300, seed: int = 0, radius: float = 0.5
                 ) -> ScanFrame:
    """A frame whose scan is a sphere (outer-surface samples) and whose pose is random."""
    from fite_core.data.occupancy import outer_surface_samples

    v, f = sphere_mesh(radius)
    pts, nrm = outer_surface_samples(v, f, n, seed=seed)
    rng = np.random.default_rng(seed)
    return ScanFrame(name, rng.normal(0, 0.2, 72), rng.normal(0, 0.1, 3), v, f, pts, nrm)


def posed_frames(body: BodyModel, poses: np.ndarray, transl: np.ndarray | None = None,
                 names: Sequence[str] | None = None, *, points: int = 500,
                 offset: float = 0.0, noise: float = 0.0, seed: int = 0) -> list[ScanFrame]:
    """Frames whose scans are ``body`` posed by ``poses [T,72]`` (and ``transl [T,3]``):
    ``points`` area-uniform surface samples with face normals, pushed out by ``offset``
    metres along the normals, after Gaussian vertex ``noise`` (metres). Named ``names``
    (default ``0000``, ``0001``, ...)."""
    from fite_core.body.lbs import pose_body
    from fite_core.geometry.mesh import face_normals, sample_mesh_surface

    poses = np.asarray(poses, np.float32).reshape(-1, 72)
    transl = (np.zeros((len(poses), 3), np.float32) if transl is None
              else np.asarray(transl, np.float32).reshape(-1, 3))
    names = [f"{i:04d}" for i in range(len(poses))] if names is None else list(names)
    rng = np.random.default_rng(seed)
    verts = pose_body(body, poses, transl).vertices.numpy()
    frames = []
    for i, (name, pose, t, v) in enumerate(zip(names, poses, transl, verts, strict=True)):
        if noise:
            v = v + rng.normal(0, noise, v.shape).astype(np.float32)
        pts, fidx, _ = sample_mesh_surface(v, body.faces, points, seed=seed * 1000 + i)
        nrm = face_normals(v, body.faces)[fidx]
        frames.append(ScanFrame(name, pose, t, v, body.faces, pts + offset * nrm, nrm))
    return frames


def write_subject(root: Path, frames: Mapping[str, Sequence[ScanFrame]], *,
                  body: BodyModel | None = None, splits: Mapping[str, list] | None = None,
                  **info: Any) -> Path:
    """A subject folder: ``subject.toml`` from ``info`` (``SubjectInfo`` fields; the name
    defaults to the folder's), each split's frames as ``<split>/<frame name>.npz``, ``body``
    (if given) saved as ``body.npz`` and named by ``subject.toml``, and ``splits`` (kind ->
    frame names) as ``splits.toml``."""
    from fite_core.data.subject import SubjectInfo, write_frame, write_subject_info
    from fite_core.fileio import toml_text, write_text_atomic

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if body is not None:
        body.save_npz(root / "body.npz")
        info.setdefault("body", "body.npz")
    write_subject_info(root, SubjectInfo(**{"name": root.name, **info}))
    for split, split_frames in frames.items():
        (root / split).mkdir(exist_ok=True)
        for frame in split_frames:
            write_frame(root / split / f"{frame.name}.npz", frame)
    if splits is not None:
        write_text_atomic(root / "splits.toml", toml_text(dict(splits)))
    return root


def write_posed_subject(root: Path, body: BodyModel, n_train: int = 3, n_test: int = 1, *,
                        points: int = 2000, pose_scale: float = 0.15, offset: float = 0.0,
                        seed: int = 0, save_body: bool = False, **info: Any) -> Path:
    """A subject whose scans are ``body`` in random poses (no root rotation, a few cm of
    translation): ``n_train`` + ``n_test`` frames of :func:`posed_frames`. With ``save_body``
    the body is stored in the subject (else ``subject.toml`` names the open body)."""
    rng = np.random.default_rng(seed)
    frames = {}
    for split, n in (("train", n_train), ("test", n_test)):
        poses = np.zeros((n, 72), np.float32)
        poses[:, 3:] = rng.normal(0, pose_scale, (n, 69))
        transl = rng.normal(0, 0.05, (n, 3))
        frames[split] = posed_frames(body, poses, transl, points=points, offset=offset,
                                     seed=seed)
    return write_subject(root, frames, body=body if save_body else None, **info)


def write_ball_subject(root: Path, frames: int = 2, n: int = 300) -> Path:
    """A subject 'ball' whose scans are spheres (:func:`sphere_frame`), ``frames`` per split."""
    return write_subject(root, {split: [sphere_frame(f"{i:04d}", n, seed=i)
                                        for i in range(frames)] for split in ("train", "test")},
                         name="ball", outfit="none", shape={"beta0": 0.5, "beta1": -1.0})


def write_two_kind_subject(root: Path) -> Path:
    """The procedural body (stored in the subject) with a little vertex noise as the scans:
    two training frames and two test frames, ``walk_0100`` (interpolation) and ``twist_0000``
    (extrapolation: the notes hold the twist out)."""
    body = procedural_body(subdivisions=1)
    rng = np.random.default_rng(0)
    poses = np.zeros((4, 72), np.float32)
    poses[:, 3:] = rng.normal(0, 1, (4, 69)) * np.array([[0.1], [0.1], [0.1], [0.3]])
    frames = posed_frames(body, poses, rng.normal(0, 0.05, (4, 3)),
                          ["walk_0000", "walk_0001", "walk_0100", "twist_0000"], points=400,
                          noise=0.002)
    return write_subject(root, {"train": frames[:2], "test": frames[2:]}, body=body,
                         name="toy", outfit="toy", notes="held out twist")


def write_broken_frames(root: Path) -> dict[str, str]:
    """Broken frames in ``root/train`` next to a ball subject's (300 points): file name ->
    a part of the message that must name what is wrong."""
    from fite_core.fileio import save_npz_atomic

    good = sphere_frame("x", 300)
    arrays = {k: getattr(good, k) for k in
              ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n")}
    train = root / "train"
    cases = {}
    save_npz_atomic(train / "missing_key.npz", **{k: a for k, a in arrays.items()
                                                  if k != "scan_n"})
    cases["missing_key.npz"] = "scan_n"
    nan = dict(arrays, scan_pc=arrays["scan_pc"].copy())
    nan["scan_pc"][7, 1] = np.nan
    save_npz_atomic(train / "nan.npz", **nan)
    cases["nan.npz"] = "non-finite"
    save_npz_atomic(train / "short_pose.npz", **dict(arrays, pose=arrays["pose"][:69]))
    cases["short_pose.npz"] = "pose"
    (train / "text.npz").write_text("this is not an archive\n")
    cases["text.npz"] = "not a readable .npz"
    fewer = dict(arrays, scan_pc=arrays["scan_pc"][:250], scan_n=arrays["scan_n"][:250])
    save_npz_atomic(train / "zz_fewer_points.npz", **fewer)
    cases["zz_fewer_points.npz"] = "point count"
    return cases


# ------------------------------------------------------------------ a learned skinning problem

CHAIN_JOINTS = np.array([[0.0, 0.0, 0.0]] + [[0.1 * np.sin(k), 0.05 * k - 0.6,
                                              0.02 * np.cos(k)] for k in range(1, 24)],
                        dtype=np.float64)


def learned_toy_field(seed: int = 0):
    """A small float64 FITE-LS field whose weights vary in space."""
    from fite_core.skinning.learned import LearnedSkinningConfig, LearnedSkinningField

    cfg = LearnedSkinningConfig(width=12, depth=2, softmax_scale=3.0, seed=seed)
    field = LearnedSkinningField(cfg, center=(0.0, -0.3, 0.0), scale=0.6).double()
    with torch.no_grad():  # sharper than the near-uniform init, so weights vary in space
        field.layers[-1].weight.mul_(10.0)
    return field


def chain_transforms(seed: int = 0) -> torch.Tensor:
    """Joint transforms ``[24, 4, 4]`` of a random pose of :data:`CHAIN_JOINTS`."""
    from fite_core.body.lbs import joint_transforms

    pose = torch.as_tensor(np.random.default_rng(seed).normal(0, 0.25, 72))
    t, _ = joint_transforms(pose[None], torch.as_tensor(CHAIN_JOINTS), np.array(SMPL_PARENTS))
    return t[0]


def learned_toy_problem(n: int = 6):
    """``(field, transforms, canonical points [n,3], their deformed points)``."""
    from fite_core.skinning.deformer import forward_skin

    field, tfs = learned_toy_field(), chain_transforms()
    xc_true = torch.as_tensor(np.random.default_rng(3).uniform(-0.4, 0.4, (n, 3)))
    with torch.no_grad():
        xd = forward_skin(field, xc_true, tfs)
    return field, tfs, xc_true, xd


# ------------------------------------------------------------------ runs


@dataclasses.dataclass(frozen=True)
class TinyAvatar:
    """A trained tiny-profile stage-two run (see the ``tiny_avatar`` fixture)."""

    root: Path       # holds the template, the subject and the run; no checkpoint of its own
    body: BodyModel
    template: Path
    subject: Path
    config: Any
    run: Path


def untrained_avatar_run(root: Path) -> Path:
    """``root/run``: an untrained tiny-profile stage-two run on the open body's template,
    built through :class:`fite_core.avatar.train.Trainer`."""
    from fite_core.avatar.config import profile_config
    from fite_core.avatar.train import Trainer
    from fite_core.body.files import load_body
    from fite_core.fileio import save_config
    from fite_core.runs import RunFolder
    from fite_core.template.package import template_from_body

    run = root / "run"
    (run / "templates").mkdir(parents=True)
    tpl = template_from_body(load_body("open"), 400, seed=0)
    tpl.save(run / "templates" / "s.npz")
    cfg = profile_config("tiny")
    save_config(cfg, run / "config.toml")
    trainer = Trainer(cfg, run, [{"name": "s", "template": "templates/s.npz"}], [tpl],
                      torch.device("cpu"))
    RunFolder(run).save_checkpoint(trainer.state_dict())
    return run


# ------------------------------------------------------------------ the CLI


def cli_json(capsys, argv: list[str]) -> dict:
    """Run ``fite argv`` in-process: it must exit 0 and print exactly one JSON line."""
    from fite_core.cli import main

    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, out
    return json.loads(out[0])


def cli_error(capsys, argv: list[str]) -> str:
    """Run ``fite argv`` in-process: it must exit 2 with one ``fite: error:`` line on stderr
    and nothing on stdout; returns that line."""
    from fite_core.cli import main

    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fite: error: "), captured.err
    assert captured.out == ""
    return lines[0]


# ------------------------------------------------------------------ Blender


def evaluated_vertices(obj) -> np.ndarray:
    """The deformed vertices ``[V, 3]`` of a Blender object from the depsgraph, in the body
    frame (Blender world, Z-up, turned Y-up), float64."""
    import bpy

    from fite_core.geometry.axes import z_up_to_y_up

    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        co = np.zeros(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
    finally:
        evaluated.to_mesh_clear()
    world = np.array(evaluated.matrix_world, dtype=np.float64)
    pts = co.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T + world[:3, 3]
    return z_up_to_y_up(pts)


#: a `fite scan fit --config` file small enough for the test suite (about 5 s per fit on
#: one thread): the CLI and the Blender Scan panel tests share it
SMALL_FIT_TOML = """[config]
scan_points = 1500
coarse_points = 800
body_points = 800
yaw_deg = [0.0, 180.0]
arms = ["A"]
align_rigid_steps = 8
align_pose_steps = 8
coarse_steps = 10
fine_steps = 8
limb_steps = 3
height_steps = 3
"""


# ------------------------------------------------------------------ SMPL-X layout

def smplx_arrays(body: BodyModel, seed: int = 0, face: bool = True) -> dict[str, np.ndarray]:
    """``body`` written in SMPL-X's file layout: 55 joints (``kintree_table [2,55]``,
    ``weights [V,55]``, ``J_regressor [55,V]``, ``posedirs [V,3,486]``, ``shapedirs [V,3,20]``,
    10 shape + 10 expression blend shapes). The head's weight is shared with the jaw and the
    eyes, each hand's with its 15 finger joints (placed at vertices near the hand joint).
    ``face=False``: SMPL-H's layout instead (no jaw or eyes: 52 joints, 16 betas)."""
    rng = np.random.default_rng(seed)
    v = body.num_vertices
    verts = body.vertices.astype(np.float64)
    parents = [*SMPL_PARENTS[:22], *([15, 15, 15] if face else [])]  # jaw, eyes
    for wrist in (20, 21):  # five chains of three finger joints per hand
        for _ in range(5):
            base = len(parents)
            parents += [wrist, base, base + 1]
    nj = len(parents)
    reg = np.zeros((nj, v))
    reg[:22] = body.shape_space.regressor[:22] if body.shape_space is not None else 0.0
    if body.shape_space is None:
        for j in range(22):
            reg[j, np.argsort(np.linalg.norm(verts - body.joints[j], axis=1))[:4]] = 0.25
    w = np.zeros((v, nj))
    w[:, :22] = body.weights[:, :22]
    if face:
        near_head = np.argsort(np.linalg.norm(verts - body.joints[15], axis=1))
        for k, j in enumerate((22, 23, 24)):  # jaw and eyes at vertices near the head
            reg[j, near_head[10 + k]] = 1.0
        head = w[:, 15].copy()
        share = np.clip((verts[:, 2] - body.joints[15, 2]) * 8.0, 0.0, 0.6)  # the face
        w[:, 15] = head * (1 - share)
        w[:, 22], w[:, 23], w[:, 24] = head * share * 0.6, head * share * 0.2, head * share * 0.2
    first_finger = nj - 30
    for hand, first in ((22, first_finger), (23, first_finger + 15)):
        near = np.argsort(np.linalg.norm(verts - body.joints[hand], axis=1))
        joints = np.arange(first, first + 15)
        for k, j in enumerate(joints):
            reg[j, near[k * 3]] = 1.0
        pos = verts[near[np.arange(15) * 3]]
        d = np.linalg.norm(verts[:, None] - pos[None], axis=-1)
        part = np.exp(-d / 0.01)
        part /= part.sum(1, keepdims=True)
        w[:, joints] = body.weights[:, hand:hand + 1] * part
    kt = np.array([parents, list(range(nj))], dtype=np.int64)
    kt[0, 0] = 4294967295
    posedirs = rng.normal(size=(v, 3, nj - 1, 9)) * 0.002
    posedirs[:, :, 21:] *= (w[:, 22:] > 1e-3)[:, None, :, None]  # a finger's own vertices only
    return {"v_template": verts, "f": body.faces.astype(np.uint32), "weights": w,
            "J_regressor": reg, "kintree_table": kt,
            "shapedirs": rng.normal(size=(v, 3, 20 if face else 16)) * 0.003,
            "posedirs": posedirs.reshape(v, 3, (nj - 1) * 9)}


def lbs_reference(arrays: dict[str, np.ndarray], pose: np.ndarray, betas: np.ndarray,
                  transl: np.ndarray) -> np.ndarray:
    """Vertices ``[V,3]`` of a body file of any joint count posed by ``pose [J*3]``: shape
    blend shapes, pose correctives of joints 1.., forward kinematics, LBS (numpy, float64;
    the reference the folded bodies are checked against)."""
    from scipy.spatial.transform import Rotation

    parents = arrays["kintree_table"][0].astype(np.int64)
    j = len(parents)
    dirs = arrays["shapedirs"][..., :len(betas)]
    verts = arrays["v_template"] + dirs @ betas
    joints = arrays["J_regressor"] @ verts
    rot = Rotation.from_rotvec(pose.reshape(j, 3)).as_matrix()
    feat = (rot[1:] - np.eye(3)).reshape(-1)
    verts = verts + arrays["posedirs"] @ feat
    world = np.zeros((j, 4, 4))
    for k in range(j):
        local = np.eye(4)
        local[:3, :3] = rot[k]
        local[:3, 3] = joints[k] - (joints[parents[k]] if k else 0.0)
        world[k] = local if k == 0 else world[parents[k]] @ local
    world[:, :3, 3] -= np.einsum("kxy,ky->kx", world[:, :3, :3], joints)
    blend = np.einsum("vk,kxy->vxy", arrays["weights"], world)
    return np.einsum("vxy,vy->vx", blend[:, :3, :3], verts) + blend[:, :3, 3] + transl
