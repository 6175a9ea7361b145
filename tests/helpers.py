"""Shared test helpers: small bodies, subjects and runs that exercise the real code paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.geometry.mesh import largest_components

_TOY_JOINTS = np.array([
    (0, 0, 0), (0.07, -0.09, 0), (-0.07, -0.09, 0), (0, 0.11, 0), (0.11, -0.47, 0),
    (-0.11, -0.47, 0), (0, 0.24, 0), (0.09, -0.87, -0.02), (-0.09, -0.87, -0.02), (0, 0.29, 0),
    (0.12, -0.93, 0.1), (-0.12, -0.93, 0.1), (0, 0.5, -0.01), (0.08, 0.41, 0), (-0.08, 0.41, 0),
    (0, 0.59, 0.03), (0.18, 0.43, 0), (-0.18, 0.43, 0), (0.44, 0.41, -0.02), (-0.44, 0.41, -0.02),
    (0.7, 0.42, 0), (-0.7, 0.42, 0), (0.78, 0.42, 0), (-0.78, 0.42, 0)], dtype=np.float32)


def procedural_body(subdivisions: int = 3) -> BodyModel:
    """A crude 24-joint humanoid (tubes along the SMPL bones, a head sphere) with distance-
    based skinning weights, for tests and benchmarks when no real body is at hand."""
    import trimesh

    from fite_core.body.model import SMPL_PARENTS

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



def write_posed_subject(root: Path, body: BodyModel, n_train: int = 3, n_test: int = 1,
                        points: int = 2000, pose_scale: float = 0.15, offset: float = 0.0,
                        seed: int = 0, body_file: str = "open") -> Path:
    """A subject folder whose scans are the posed body itself (pushed out by ``offset``
    metres along the normals): ``n_train`` + ``n_test`` frames of random poses."""
    from fite_core.body.lbs import pose_body
    from fite_core.data.subject import ScanFrame, SubjectInfo, write_frame, write_subject_info
    from fite_core.geometry.mesh import face_normals, sample_mesh_surface

    write_subject_info(root, SubjectInfo(name=root.name, body=body_file))
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("test", n_test)):
        for i in range(n):
            pose = np.zeros(72, np.float32)
            pose[3:] = rng.normal(0, pose_scale, 69)
            transl = rng.normal(0, 0.05, 3).astype(np.float32)
            v = pose_body(body, pose[None], transl[None]).vertices[0].numpy()
            pts, fidx, _ = sample_mesh_surface(v, body.faces, points, seed=seed * 1000 + i)
            nrm = face_normals(v, body.faces)[fidx]
            write_frame(root / split / f"{i:04d}.npz",
                        ScanFrame(f"{i:04d}", pose, transl, v, body.faces, pts + offset * nrm,
                                  nrm))
    return root
