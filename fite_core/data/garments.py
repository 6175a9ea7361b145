"""Procedural garments fitted around a body in FITE's canonical pose (pure numpy, no bpy).

Five outfits for the synthetic benchmark (``fite_blender.synth`` simulates them):

- ``dress``: a strapless fit-and-flare dress: a fitted bodice from just under the arms over
  the hips, and a flared skirt to just below the knee. A ring grid (quads), pinned down to
  the widest level of the hips.
- ``gown``: a long dress: the dress's bodice, and a skirt flared to the ankles, its hem
  standing far off the legs (``gown_flare``: 30 cm or more from the legs at the hem) -- the
  case where an avatar's template must bridge the space between the legs (ReSynth's long
  dresses in the paper).
- ``skirt``: a short flared skirt from the waist to mid-thigh, pinned at the waistband.
- ``shirt``: a loose short-sleeved shirt (4 cm off the body) over shorts (2 cm off), pinned
  at the shoulders and the shorts' waistband.
- ``tight``: a close-fitting suit (1 cm off the body) from the neck to wrists and ankles,
  every vertex pinned to the skinned body (weight 0.8: it follows the body, CAPE-like),
  firmly (1.0) at the waist and shoulders.

Dress, gown and skirt are star-shaped rings: at each height the convex hull of the body's
cross-section (arms left out) plus ease, falling monotonically below the hips and flared.
Shirt, shorts and suit are offset surfaces of the body (marching cubes of the distance to the
body mesh) clipped by planes and cylinders at the openings. All geometry is in body space
(metres, Y-up), canonical pose; skinning weights come from the nearest body surface points,
smoothed over the garment.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fite_core.body.lbs import (
    body_in_canonical_pose,
    canonical_joints,
)
from fite_core.body.model import SMPL_JOINT_NAMES, BodyModel
from fite_core.errors import FiteError
from fite_core.geometry.mesh import (
    boundary_vertices,
    drop_unused_vertices,
    largest_components,
    vertex_adjacency,
)

OUTFITS: tuple[str, ...] = ("dress", "gown", "skirt", "shirt", "tight")
#: the ring garments (the others are offset surfaces)
RING_OUTFITS: tuple[str, ...] = ("dress", "gown", "skirt")


_J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}

_ARM_JOINTS = tuple(_J[n] for n in ("L_shoulder", "R_shoulder", "L_elbow", "R_elbow",
                                    "L_wrist", "R_wrist", "L_hand", "R_hand"))



@dataclasses.dataclass
class GarmentConfig:
    """How a garment is made.

    Attributes:
        outfit: one of :data:`OUTFITS`.
        resolution: target edge length in metres (ring spacing / marching-cubes cell).
        ease: extra room of fitted parts over the body, metres (dress bodice, waistbands).
        flare: radius gained per metre below the hips (dress and skirt).
        hem_below_knee: how far the dress's hem lies below the knee joints, metres.
        gown_flare: the gown's flare (radius gained per metre below the hips).
        gown_hem_above_ankle: how far the gown's hem lies above the ankle joints, metres.
        smooth_weights: Laplacian smoothing iterations of the skinning weights.
    """

    outfit: str = "dress"
    resolution: float = 0.025
    ease: float = 0.015
    flare: float = 0.05
    hem_below_knee: float = 0.03
    gown_flare: float = 0.65
    gown_hem_above_ankle: float = 0.0
    smooth_weights: int = 8



@dataclasses.dataclass
class Garment:
    """A garment mesh in the canonical pose (body space, metres, Y-up).

    Attributes:
        name: the outfit name.
        vertices: ``[V, 3]`` float32.
        faces: ``[F, 3]`` int64 triangles, counter-clockwise seen from outside.
        quads: ``[Q, 4]`` int64 quads (ring garments) or ``[0, 4]``; Blender's cloth prefers
            quads, the scan export uses ``faces``.
        weights: ``[V, 24]`` float32 skinning weights (rows sum to 1).
        pin: ``[V]`` float32 pin (goal) weights in [0, 1].
        hem: ``[V]`` bool, the lowest boundary loop(s) (where a skirt swings).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    quads: np.ndarray
    weights: np.ndarray
    pin: np.ndarray
    hem: np.ndarray

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def polygons(self) -> list[list[int]]:
        """Faces for Blender: the quads when present, else the triangles."""
        src = self.quads if len(self.quads) else self.faces
        return [list(map(int, p)) for p in src]



def _dominant(weights: np.ndarray) -> np.ndarray:
    return np.argmax(weights, axis=1)



# ------------------------------------------------------------------ ring garments


def _hull_radius(pts2: np.ndarray, center: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Radius ``[K]`` of the convex hull of ``pts2 [M,2]`` seen from ``center`` at ``theta``."""
    from scipy.spatial import ConvexHull, QhullError

    d = pts2 - center
    try:
        hull = ConvexHull(d)
        eq = hull.equations  # n . p + c <= 0 inside
        n, c = eq[:, :2], -eq[:, 2]
    except (QhullError, ValueError):
        r = float(np.linalg.norm(d, axis=1).max(initial=0.01))
        return np.full(theta.shape, r)
    u = np.stack([np.cos(theta), np.sin(theta)], 1)
    dots = u @ n.T  # [K, E]
    c = np.maximum(c, 1e-4)  # centre inside (or on) the hull
    with np.errstate(divide="ignore"):
        cand = np.where(dots > 1e-9, c[None] / dots, np.inf)
    return cand.min(1)



def _slab_hull_profile(verts: np.ndarray, keep: np.ndarray, center: np.ndarray,
                       levels: np.ndarray, half: float, theta: np.ndarray) -> np.ndarray:
    """Hull radius ``[L, K]`` of the body's cross-section slabs (points with ``keep``)."""
    out = np.zeros((len(levels), len(theta)))
    pts = verts[keep]
    for i, y in enumerate(levels):
        sel = np.abs(pts[:, 1] - y) <= half
        if sel.sum() < 3:
            out[i] = 0.02
            continue
        out[i] = _hull_radius(pts[sel][:, [0, 2]], center, theta)
    return out



def _ring_mesh(rows: np.ndarray, center: np.ndarray, radius: np.ndarray, theta: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Open cylinder grid: ``rows [L]`` heights, ``radius [L,K]`` -> (verts, tris, quads)."""
    n_l, n_k = radius.shape
    x = center[0] + radius * np.cos(theta)[None]
    z = center[1] + radius * np.sin(theta)[None]
    y = np.broadcast_to(rows[:, None], (n_l, n_k))
    verts = np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(n_l * n_k).reshape(n_l, n_k)
    a = idx[:-1, :]
    b = idx[1:, :]
    c = np.roll(idx[1:, :], -1, axis=1)
    d = np.roll(idx[:-1, :], -1, axis=1)
    # rows go downwards (y decreasing), theta counter-clockwise about +y seen from above;
    # the order (a, d, c, b) faces outwards
    quads = np.stack([a, d, c, b], -1).reshape(-1, 4).astype(np.int64)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], 0)
    return verts, tris, quads



def _ring_garment(body: BodyModel, cfg: GarmentConfig) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray, np.ndarray,
                                                                  np.ndarray]:
    verts, joints = body_in_canonical_pose(body), canonical_joints(body)
    dom = _dominant(body.weights)
    not_arm = ~np.isin(dom, _ARM_JOINTS)
    center = joints[_J["pelvis"], [0, 2]].astype(np.float64)
    res = float(cfg.resolution)
    half = max(0.6 * res, 0.012)

    # armpit: the lowest arm vertex close to the torso
    sh_x = np.abs(joints[[_J["L_shoulder"], _J["R_shoulder"]], 0] - center[0]).max()
    near = (~not_arm) & (np.abs(verts[:, 0] - center[0]) < sh_x + 0.12)
    armpit = float(verts[near, 1].min()) if near.any() else float(joints[_J["spine3"], 1])
    y_knee = float(joints[[_J["L_knee"], _J["R_knee"]], 1].mean())
    y_hipj = float(joints[[_J["L_hip"], _J["R_hip"]], 1].mean())
    y_pelvis = float(joints[_J["pelvis"], 1])
    y_spine3 = float(joints[_J["spine3"], 1])

    # waist: the narrowest torso level between the pelvis and the chest
    probe = np.linspace(y_pelvis + 0.02, min(y_spine3, armpit - 0.02), 12)
    th_probe = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    prof = _slab_hull_profile(verts, not_arm, center, probe, 0.015, th_probe)
    y_waist = float(probe[np.argmin(prof.mean(1))])

    flare = float(cfg.gown_flare if cfg.outfit == "gown" else cfg.flare)
    if cfg.outfit == "dress":
        y_top = armpit - 0.03
        y_bottom = y_knee - float(cfg.hem_below_knee)
    elif cfg.outfit == "gown":
        y_top = armpit - 0.03
        y_ankle = float(joints[[_J["L_ankle"], _J["R_ankle"]], 1].mean())
        y_bottom = y_ankle + float(cfg.gown_hem_above_ankle)
    else:  # skirt
        y_top = y_waist
        y_bottom = y_hipj - 0.42 * (y_hipj - y_knee)
    n_rows = max(4, int(round((y_top - y_bottom) / res)) + 1)
    rows = np.linspace(y_top, y_bottom, n_rows)
    # widest level of the hips: below it the garment falls and flares
    hip_rows = (rows < y_waist) & (rows > y_hipj - 0.15)
    th_tmp = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    raw_tmp = _slab_hull_profile(verts, not_arm, center, rows, half, th_tmp)
    if hip_rows.any():
        y_wide = float(rows[hip_rows][np.argmax(raw_tmp[hip_rows].mean(1))])
    else:
        y_wide = float(rows[0])
    circ = float(2 * np.pi * raw_tmp.mean()) + 2 * np.pi * flare * max(0.0, y_wide
                                                                        - y_bottom) / 2
    n_k = max(12, int(round(circ / res)))
    theta = np.linspace(0, 2 * np.pi, n_k, endpoint=False)
    raw = _slab_hull_profile(verts, not_arm, center, rows, half, theta)
    # a ring must also clear the body between it and its neighbours
    dil = raw.copy()
    dil[1:] = np.maximum(dil[1:], raw[:-1])
    dil[:-1] = np.maximum(dil[:-1], raw[1:])
    need = dil + cfg.ease
    r = need.copy()
    below = rows < y_wide
    if below.any():
        first = int(np.argmax(below))
        for i in range(first, n_rows):  # fall straight down from the widest level
            r[i] = np.maximum(r[i], r[i - 1] if i > 0 else r[i])
        drop = np.clip(y_wide - rows, 0.0, None)
        r = r + (flare * drop)[:, None]
    # smooth around and along, never below what the body needs
    for _ in range(3):
        r = (np.roll(r, 1, 1) + 2 * r + np.roll(r, -1, 1)) / 4
        rs = r.copy()
        rs[1:-1] = (r[:-2] + 2 * r[1:-1] + r[2:]) / 4
        r = np.maximum(rs, need)
    v, tris, quads = _ring_mesh(rows, center, r, theta)

    pin = np.zeros(len(v), np.float32)
    row_of = np.repeat(np.arange(n_rows), n_k)
    pin[row_of < 2] = 1.0  # top band
    y = v[:, 1]
    band = 1.0 - np.clip((y_waist - 0.01 - y) / 0.06, 0.0, 1.0)
    if cfg.outfit in ("dress", "gown"):
        # fit and flare: the bodice and the hips are fitted (they follow the body); the skirt
        # swings freely below the widest level of the hips, the pinning fading over 6 cm
        hips = np.clip(1.0 - (y_wide - y) / 0.06, 0.0, 1.0)
        pin = np.maximum(pin, np.where(y >= y_wide - 0.06, hips, 0.0).astype(np.float32))
    else:
        pin = np.maximum(pin, np.where(y >= y_waist - 0.05, band, 0.0).astype(np.float32))
    hem = row_of == n_rows - 1
    return v, tris, quads, pin.astype(np.float32), hem



# ------------------------------------------------------------------ offset garments


def _offset_surface(body_v: np.ndarray, body_f: np.ndarray, offset: float, cell: float,
                    lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The surface at distance ``offset`` from the body mesh inside the box ``[lo, hi]``."""
    import igl
    from skimage.measure import marching_cubes

    cell = min(cell, 1.5 * offset + 0.01)  # coarser grids break thin offset shells apart
    lo = lo - 2 * cell
    hi = hi + 2 * cell
    shape = np.maximum(np.ceil((hi - lo) / cell).astype(int) + 1, 3)
    axes = [lo[i] + cell * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    bv = body_v.astype(np.float64)
    sq, _, _ = igl.point_mesh_squared_distance(grid.astype(np.float64), bv, body_f)
    dist = np.sqrt(sq)
    # signed: negative inside the body (winding number), so no shell forms inside it
    near = dist < offset + 2 * cell
    wn = np.zeros(len(grid))
    wn[near] = igl.fast_winding_number(bv, body_f, grid[near].astype(np.float64))
    dist = np.where(wn > 0.5, -dist, dist).reshape(*shape)
    verts, faces, _, _ = marching_cubes(dist, level=offset, spacing=(cell, cell, cell))
    verts = (verts + lo).astype(np.float64)
    faces = faces.astype(np.int64)
    # orient faces so their normals point towards increasing distance (outwards)
    tri = verts[faces]
    c = tri.mean(1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    sel = np.linspace(0, len(faces) - 1, min(len(faces), 500)).astype(int)
    eps = 0.25 * offset
    d_out, _, _ = igl.point_mesh_squared_distance(c[sel] + eps * n[sel], bv, body_f)
    d_in, _, _ = igl.point_mesh_squared_distance(c[sel] - eps * n[sel], bv, body_f)
    if (d_out > d_in).mean() < 0.5:
        faces = faces[:, [0, 2, 1]]
    return verts, faces



def clip_mesh(verts: np.ndarray, faces: np.ndarray, g: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Keep the part of a triangle mesh where the scalar ``g [V]`` is >= 0.

    Edges crossing ``g = 0`` are split (one new vertex per edge, shared), so the cut is a
    clean polyline. Returns ``(verts [V',3], faces [F',3])``; unused vertices are dropped.
    """
    g = np.where(np.abs(g) < 1e-9, 1e-9, g)
    inside = g > 0
    fin = inside[faces]
    n_in = fin.sum(1)
    keep_full = faces[n_in == 3]
    cut = faces[(n_in == 1) | (n_in == 2)]
    new_pts: list[np.ndarray] = []
    edge_id: dict[tuple[int, int], int] = {}
    base = len(verts)

    def split(a: int, b: int) -> int:
        key = (a, b) if a < b else (b, a)
        if key not in edge_id:
            t = g[a] / (g[a] - g[b])
            new_pts.append(verts[a] + t * (verts[b] - verts[a]))
            edge_id[key] = base + len(new_pts) - 1
        return edge_id[key]

    out = [keep_full]
    extra = []
    for tri in cut:
        ins = inside[tri]
        # rotate so the odd one out comes first
        if ins.sum() == 1:
            k = int(np.argmax(ins))
        else:
            k = int(np.argmin(ins))
        a, b, c = int(tri[k]), int(tri[(k + 1) % 3]), int(tri[(k + 2) % 3])
        ab, ac = split(a, b), split(a, c)
        if ins.sum() == 1:
            extra.append((a, ab, ac))
        else:
            extra.append((ab, b, c))
            extra.append((ab, c, ac))
    if extra:
        out.append(np.array(extra, np.int64))
    all_v = np.concatenate([verts, np.array(new_pts).reshape(-1, 3)], 0)
    all_f = np.concatenate(out, 0) if out else np.zeros((0, 3), np.int64)
    return drop_unused_vertices(all_v, all_f)



def _axis_cut(points: np.ndarray, origin: np.ndarray, direction: np.ndarray, length: float
              ) -> np.ndarray:
    """``length - (p - origin) . direction`` (>= 0 on the near side of the plane)."""
    d = direction / np.linalg.norm(direction)
    return length - (points - origin) @ d



def _neck_cut(points: np.ndarray, neck: np.ndarray, radius: float, y_low: float) -> np.ndarray:
    rho = np.linalg.norm(points[:, [0, 2]] - neck[[0, 2]], axis=1)
    return np.maximum(rho - radius, y_low - points[:, 1])



def _offset_garment(body: BodyModel, cfg: GarmentConfig) -> tuple[np.ndarray, np.ndarray,
                                                                    np.ndarray, np.ndarray]:
    verts, joints = body_in_canonical_pose(body), canonical_joints(body)
    f = body.faces
    cell = float(cfg.resolution)
    j = joints

    def arm_cut(p: np.ndarray, frac: float) -> np.ndarray:
        out = np.full(len(p), np.inf)
        for side in ("L", "R"):
            sh, el, wr = j[_J[f"{side}_shoulder"]], j[_J[f"{side}_elbow"]], j[_J[f"{side}_wrist"]]
            d = el - sh
            if frac <= 1.0:
                length = frac * np.linalg.norm(d)
            else:
                length = np.linalg.norm(d) + (frac - 1.0) * np.linalg.norm(wr - el)
            sel = np.sign(p[:, 0] - j[0, 0]) == np.sign(sh[0] - j[0, 0])
            out = np.where(sel, np.minimum(out, _axis_cut(p, sh, d, length)), out)
        return out

    def leg_cut(p: np.ndarray, frac: float) -> np.ndarray:
        out = np.full(len(p), np.inf)
        for side in ("L", "R"):
            hip, kn = j[_J[f"{side}_hip"]], j[_J[f"{side}_knee"]]
            sel = np.sign(p[:, 0] - j[0, 0]) == np.sign(hip[0] - j[0, 0])
            d = kn - hip
            out = np.where(sel, np.minimum(out, _axis_cut(p, hip, d, frac * np.linalg.norm(d))),
                           out)
        return out

    neck = j[_J["neck"]]
    y_sh = float(j[[_J["L_shoulder"], _J["R_shoulder"]], 1].mean())
    neck_r = float(np.percentile(np.linalg.norm(
        verts[_dominant(body.weights) == _J["neck"]][:, [0, 2]] - neck[[0, 2]], axis=1), 90)
        if (_dominant(body.weights) == _J["neck"]).any() else 0.06)
    y_pelvis = float(j[0, 1])
    y_hip = float(j[[_J["L_hip"], _J["R_hip"]], 1].mean())
    pieces = []
    if cfg.outfit == "shirt":
        off = 0.04
        lo = np.array([verts[:, 0].min(), y_pelvis - 0.2, verts[:, 2].min()])
        hi = np.array([verts[:, 0].max(), neck[1] + 0.1, verts[:, 2].max()])
        span = max(np.linalg.norm(j[_J["L_elbow"]] - j[0]), 0.3) + 0.05
        lo[0], hi[0] = j[0, 0] - span, j[0, 0] + span
        v, fc = _offset_surface(verts, f, off, cell, lo, hi)
        g = np.minimum.reduce([v[:, 1] - (y_pelvis - 0.09), arm_cut(v, 0.55),
                               _neck_cut(v, neck, neck_r + off + 0.025, y_sh - 0.05)])
        v, fc = largest_components(*clip_mesh(v, fc, g))
        yshoulder = y_sh - 0.03
        pin = ((v[:, 1] >= yshoulder) & (np.abs(v[:, 0] - j[0, 0])
                                          < np.abs(j[_J["L_shoulder"], 0] - j[0, 0]) + 0.04))
        pieces.append((v, fc, pin.astype(np.float32)))
        off = 0.02
        lo = np.array([verts[:, 0].min(), j[_J["L_knee"], 1] - 0.05, verts[:, 2].min()])
        hi = np.array([verts[:, 0].max(), y_pelvis + 0.12, verts[:, 2].max()])
        lo[0], hi[0] = j[0, 0] - 0.4, j[0, 0] + 0.4
        v, fc = _offset_surface(verts, f, off, cell, lo, hi)
        y_band = y_pelvis + 0.06
        g = np.minimum(y_band - v[:, 1], leg_cut(v, 0.45))
        v, fc = largest_components(*clip_mesh(v, fc, g))
        pin = np.clip(1.0 - (y_band - 0.015 - v[:, 1]) / 0.05, 0.0, 1.0)
        pieces.append((v, fc, pin.astype(np.float32)))
    elif cfg.outfit == "tight":
        off = 0.01
        lo = verts.min(0)
        hi = verts.max(0)
        hi[1] = neck[1] + 0.1
        y_ank = float(j[[_J["L_ankle"], _J["R_ankle"]], 1].mean())
        lo[1] = y_ank - 0.02
        v, fc = _offset_surface(verts, f, off, cell, lo, hi)
        g = np.minimum.reduce([v[:, 1] - (y_ank + 0.04), arm_cut(v, 1.9),
                               _neck_cut(v, neck, neck_r + off + 0.012, y_sh - 0.02)])
        v, fc = largest_components(*clip_mesh(v, fc, g))
        y_w = y_pelvis + 0.08
        firm = ((np.abs(v[:, 1] - y_w) < 0.04)
                | ((v[:, 1] >= y_sh - 0.03)
                   & (np.abs(v[:, 0] - j[0, 0]) < np.abs(j[_J["L_shoulder"], 0] - j[0, 0]))))
        pin = np.where(firm, 1.0, 0.8).astype(np.float32)
        pieces.append((v, fc, pin))
    else:
        raise FiteError("unknown outfit", field="outfit", expected=f"one of {OUTFITS}",
                        found=cfg.outfit)
    _ = y_hip
    vs, fs, ps = [], [], []
    n = 0
    for v, fc, p in pieces:
        vs.append(v)
        fs.append(fc + n)
        ps.append(p)
        n += len(v)
    v = np.concatenate(vs).astype(np.float32)
    return v, np.concatenate(fs), np.concatenate(ps).astype(np.float32), np.zeros(len(v), bool)



def nearest_body_weights(points: np.ndarray, body_v: np.ndarray, body_f: np.ndarray,
                         body_w: np.ndarray) -> np.ndarray:
    """Skinning weights ``[N, 24]`` of the nearest body surface points (barycentric)."""
    import igl

    _, fi, cp = igl.point_mesh_squared_distance(points.astype(np.float64),
                                                body_v.astype(np.float64), body_f)
    tri = body_v[body_f[fi]].astype(np.float64)
    bary = _barycentric(cp, tri)
    bary = np.clip(np.asarray(bary), 0.0, 1.0)
    bary = bary / np.maximum(bary.sum(1, keepdims=True), 1e-12)
    w = (body_w[body_f[fi]] * bary[:, :, None]).sum(1)
    return (w / w.sum(1, keepdims=True)).astype(np.float32)



def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``[N, 3]`` of points ``p [N,3]`` in triangles ``tri [N,3,3]``."""
    v0, v1 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    v2 = p - tri[:, 0]
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-20)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1 - b1 - b2, b1, b2], 1)



def make_garment(body: BodyModel, config: GarmentConfig | None = None) -> Garment:
    """Build the garment ``config.outfit`` around ``body`` in the canonical pose."""
    cfg = config or GarmentConfig()
    if cfg.outfit not in OUTFITS:
        raise FiteError("unknown outfit", field="outfit", expected=f"one of {OUTFITS}",
                        found=cfg.outfit)
    if not (0.004 <= cfg.resolution <= 0.2):
        raise FiteError("garment resolution out of range", field="resolution",
                        expected="an edge length in metres in [0.004, 0.2]",
                        found=str(cfg.resolution))
    if cfg.outfit in RING_OUTFITS:
        v, tris, quads, pin, hem = _ring_garment(body, cfg)
    else:
        v, tris, pin, hem = _offset_garment(body, cfg)
        quads = np.zeros((0, 4), np.int64)
        bnd = boundary_vertices(len(v), tris)
        low = v[bnd, 1].min() if bnd.any() else v[:, 1].min()
        hem = bnd & (v[:, 1] < low + 0.04)
    canon_v = body_in_canonical_pose(body)
    w = nearest_body_weights(v, canon_v, body.faces, body.weights)
    if cfg.smooth_weights > 0:
        adj = vertex_adjacency(len(v), tris)
        for _ in range(cfg.smooth_weights):
            w = 0.5 * w + 0.5 * (adj @ w)
        w = (w / w.sum(1, keepdims=True)).astype(np.float32)
    return Garment(cfg.outfit, v.astype(np.float32), tris.astype(np.int64),
                   quads.astype(np.int64), w.astype(np.float32), pin.astype(np.float32),
                   hem.astype(bool))
