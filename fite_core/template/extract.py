"""From a trained implicit template to the clothed template package (docs/design.md §8).

Multi-resolution marching cubes of the canonical occupancy: the network is evaluated on a
coarse grid, then only in cells near the 0.5 level at each finer level (other values are
interpolated); a low-resolution mesh (the template mesh, weights from the field) and a
high-resolution one (where the n template points are farthest-point sampled) are kept, each
reduced to its largest connected component.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from fite_core.body.lbs import body_in_canonical_pose, canonical_pose
from fite_core.body.model import LIMB_ENDS, BodyModel
from fite_core.data.subject import open_subject
from fite_core.errors import FiteError
from fite_core.geometry.mesh import (
    is_watertight,
    largest_components,
    mesh_components,
    signed_volume,
)
from fite_core.geometry.sampling import sample_template_points
from fite_core.skinning.deformer import WeightField
from fite_core.template.config import COND_MODES, ExtractConfig
from fite_core.template.fields import load_or_build_field
from fite_core.template.network import OccupancyNetwork, pose_condition
from fite_core.template.package import ClothedTemplate
from fite_core.template.train import SUBJECT_FILE, load_trained_network


@dataclasses.dataclass
class GridLevel:
    """One level of :func:`multires_grid`: ``values [R+1, R+1, R+1]`` (logits; > 0 inside),
    ``bmin [3]``, ``cell`` size (metres), ``evaluated`` network evaluations at this level."""

    values: np.ndarray
    bmin: np.ndarray
    cell: float
    evaluated: int



def multires_grid(fn: Callable[[torch.Tensor], torch.Tensor], bmin: np.ndarray,
                  bmax: np.ndarray, coarse_res: int, levels: int, level: float = 0.0,
                  chunk: int = 65536) -> list[GridLevel]:
    """Evaluate ``fn(points [M,3]) -> values [M]`` on a cube grid, refining near ``level``.

    The cube spans the largest extent of ``[bmin, bmax]``; level 0 has ``coarse_res`` cells per
    axis, each further level twice as many. At a finer level, values are the trilinear
    upsampling of the coarser ones, replaced by exact evaluations at the corners of every cell
    whose coarse cell (dilated by one) straddles ``level``.

    Returns: the ``levels + 1`` grids, coarse first.
    """
    bmin = np.asarray(bmin, np.float64)
    side = float((np.asarray(bmax, np.float64) - bmin).max())
    res = int(coarse_res)

    def coords(idx: np.ndarray, r: int) -> torch.Tensor:
        return torch.as_tensor(bmin + idx * (side / r), dtype=torch.float32)

    def evaluate(pts: torch.Tensor) -> np.ndarray:
        out = [fn(pts[s:s + chunk]).detach().cpu().numpy() for s in range(0, len(pts), chunk)]
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    axis = np.arange(res + 1)
    idx = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    vals = evaluate(coords(idx, res)).reshape(res + 1, res + 1, res + 1)
    out = [GridLevel(vals, bmin, side / res, int(idx.shape[0]))]
    for _ in range(levels):
        above = vals > level
        cmin = np.ones((res, res, res), bool)
        cmax = np.zeros((res, res, res), bool)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    a = above[dx:dx + res, dy:dy + res, dz:dz + res]
                    cmin &= a
                    cmax |= a
        cross = cmax & ~cmin
        cross = _dilate(cross)
        fine = F.interpolate(torch.as_tensor(vals, dtype=torch.float32)[None, None],
                             size=(2 * res + 1,) * 3, mode="trilinear",
                             align_corners=True)[0, 0].numpy()
        # corners of the fine cells inside refined coarse cells
        mark = np.zeros((2 * res + 1,) * 3, bool)
        ci = np.nonzero(cross)
        for dx in (0, 1, 2):
            for dy in (0, 1, 2):
                for dz in (0, 1, 2):
                    mark[2 * ci[0] + dx, 2 * ci[1] + dy, 2 * ci[2] + dz] = True
        res *= 2
        pidx = np.stack(np.nonzero(mark), -1)
        if len(pidx):
            fine[mark] = evaluate(coords(pidx, res))
        vals = fine
        out.append(GridLevel(vals, bmin, side / res, int(len(pidx))))
    return out



def _dilate(mask: np.ndarray) -> np.ndarray:
    """A 3x3x3 box dilation of a boolean volume, axis by axis."""
    m = mask.copy()
    for ax in range(3):
        m2 = m.copy()
        sl_lo = [slice(None)] * 3
        sl_hi = [slice(None)] * 3
        sl_lo[ax], sl_hi[ax] = slice(1, None), slice(None, -1)
        m2[tuple(sl_lo)] |= m[tuple(sl_hi)]
        m2[tuple(sl_hi)] |= m[tuple(sl_lo)]
        m = m2
    return m



LIMB_END_REACH = 0.03
"""How far from a limb end's body vertices (metres) the body joins the occupancy."""


def add_body_ends(grid: GridLevel, canon: np.ndarray, faces: np.ndarray, weights: np.ndarray
                  ) -> int:
    """Join the body's limb ends to a grid of occupancy logits, in place: within
    :data:`LIMB_END_REACH` of the vertices of each hand and foot
    (:data:`~fite_core.body.model.LIMB_ENDS`), the value
    becomes the larger of its own and the body's ``-signed distance / cell`` (so a clothed
    surface that reaches past the body keeps its shape, and an eroded one reaches the
    body's). ``canon [V,3]``, ``faces [F,3]``: the canonical body; ``weights [V,24]``.
    Returns the number of grid points changed."""
    from scipy.spatial import cKDTree

    from fite_core.geometry.mesh import signed_distance

    dominant = weights.argmax(1)
    size = np.array(grid.values.shape)
    changed = 0
    for group in LIMB_ENDS.values():
        ends = canon[np.isin(dominant, group)]
        if not len(ends):
            continue
        lo = np.maximum(np.floor((ends.min(0) - LIMB_END_REACH - grid.bmin) / grid.cell), 0)
        hi = np.minimum(np.ceil((ends.max(0) + LIMB_END_REACH - grid.bmin) / grid.cell) + 1,
                        size)
        axes = [np.arange(a, b, dtype=np.int64) for a, b in zip(lo.astype(int), hi.astype(int),
                                                                 strict=True)]
        idx = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        pts = grid.bmin + idx * grid.cell
        near = cKDTree(ends).query(pts, distance_upper_bound=LIMB_END_REACH)[0] < np.inf
        idx, pts = idx[near], pts[near]
        body = (-signed_distance(canon, faces, pts) / grid.cell).astype(grid.values.dtype)
        cur = grid.values[idx[:, 0], idx[:, 1], idx[:, 2]]
        grid.values[idx[:, 0], idx[:, 1], idx[:, 2]] = np.maximum(cur, body)
        changed += int((body > cur).sum())
    return changed


def grid_mesh(grid: GridLevel, level: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes (scikit-image) of a grid at ``level``, padded with an outside layer so
    the surface is closed; faces oriented outward (positive volume).

    Returns ``(vertices [V,3] float32 metres, faces [F,3] int64)``.
    """
    from skimage import measure

    vals = grid.values
    pad_val = min(float(vals.min()), level) - 1.0
    padded = np.pad(vals, 1, mode="constant", constant_values=pad_val)
    if not (padded > level).any():
        raise FiteError("the occupancy is empty: no point above the 0.5 level",
                        field="occupancy", expected="an inside region", found="none")
    v, f, _, _ = measure.marching_cubes(padded, level=level, spacing=(grid.cell,) * 3)
    v = v - grid.cell + grid.bmin
    f = f.astype(np.int64)
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v.astype(np.float32), f



# ----------------------------------------------------------------------------- template


def extraction_condition(mode: str, train_poses: np.ndarray | None) -> torch.Tensor:
    """The pose condition ``[69]`` used at extraction: the mean of the training frames'
    conditions (``mean``), the canonical pose's own (``canonical``: T-pose, legs opened) or all
    zeros (``zero``: the rest pose). ``mean`` falls back to ``canonical`` without poses."""
    if mode not in COND_MODES:
        raise FiteError("unknown condition mode", field="cond_mode",
                        expected=" or ".join(COND_MODES), found=repr(mode))
    if mode == "zero":
        return torch.zeros(69)
    if mode == "canonical" or train_poses is None or len(train_poses) == 0:
        return pose_condition(canonical_pose())
    return pose_condition(np.asarray(train_poses, np.float32)).mean(0)



def _levels(cfg: ExtractConfig) -> tuple[int, int]:
    def lv(r: int) -> int:
        k = int(round(np.log2(r / cfg.coarse_res)))
        if k < 0 or cfg.coarse_res * 2 ** k != r:
            raise FiteError("resolution is not coarse_res times a power of two",
                            field="low_res/high_res", expected=f"{cfg.coarse_res} * 2^k",
                            found=str(r))
        return k

    return lv(cfg.low_res), lv(cfg.high_res)



def extract_template(net: OccupancyNetwork, field: WeightField, body: BodyModel,
                     cfg: ExtractConfig, train_poses: np.ndarray | None = None,
                     meta: dict[str, Any] | None = None, seed: int = 0
                     ) -> tuple[ClothedTemplate, dict]:
    """Extract the clothed template of a trained network.

    ``train_poses [T, 72]`` give the ``mean`` condition; ``seed`` the point sampling's. The
    template's ``meta`` records ``extract`` (the whole :class:`ExtractConfig`) and ``seed``.

    Returns ``(template, stats)`` with stats: counts of network evaluations per level
    (against the dense grid's), timings, component counts before the largest is kept.
    """
    t0 = time.perf_counter()
    low_lv, high_lv = _levels(cfg)
    dev = next(net.parameters()).device
    cond = extraction_condition(cfg.cond_mode, train_poses).to(dev)
    with torch.no_grad():
        emb = net.embed(cond)

    def fn(p: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return net(p.to(dev), cond_emb=emb)

    canon = body_in_canonical_pose(body)
    lo, hi = canon.min(0) - cfg.margin, canon.max(0) + cfg.margin
    center = (lo + hi) / 2.0
    side = float((hi - lo).max())
    bmin = center - side / 2.0
    grids = multires_grid(fn, bmin, bmin + side, cfg.coarse_res, max(low_lv, high_lv))
    t_grid = time.perf_counter() - t0
    stats: dict[str, Any] = {"evaluated": [g.evaluated for g in grids],
                             "dense": [(cfg.coarse_res * 2 ** k + 1) ** 3
                                       for k in range(len(grids))],
                             "grid_s": t_grid, "cond_mode": cfg.cond_mode}
    # once per grid: the low and the high level may be the same one
    ends = {lv: add_body_ends(grids[lv], canon, body.faces, body.weights)
            for lv in {low_lv, high_lv}} if cfg.body_ends else {}
    meshes = {}
    for name, lv in (("low", low_lv), ("high", high_lv)):
        if lv in ends:
            stats[f"{name}_body_end_points"] = ends[lv]
        v, f = grid_mesh(grids[lv])
        ncomp, _ = mesh_components(f, len(v))
        v, f = largest_components(v, f)
        stats[f"{name}_components_before"] = ncomp
        edge = grids[lv].values
        stats[f"{name}_touches_border"] = bool(
            (edge[0] > 0).any() or (edge[-1] > 0).any() or (edge[:, 0] > 0).any()
            or (edge[:, -1] > 0).any() or (edge[:, :, 0] > 0).any()
            or (edge[:, :, -1] > 0).any())
        meshes[name] = (v, f)
    mv, mf = meshes["low"]
    hv, hf = meshes["high"]
    t1 = time.perf_counter()
    pts, nrm = sample_template_points(hv, hf, cfg.n_points, cfg.oversample, seed,
                                      cfg.fps_method)
    stats["fps_s"] = time.perf_counter() - t1
    with torch.no_grad():
        mw = field.query(torch.as_tensor(mv).to(dev)).cpu().numpy()
        pw = field.query(torch.as_tensor(pts).to(dev)).cpu().numpy()
    info = dict(meta or {})
    info.update({"source": "implicit template", "extract": dataclasses.asdict(cfg),
                 "seed": int(seed), "high_vertices": int(len(hv)),
                 "high_faces": int(len(hf))})
    tpl = ClothedTemplate(
        mesh_vertices=mv.astype(np.float32), mesh_faces=mf.astype(np.int64),
        mesh_weights=mw.astype(np.float32), points=pts, normals=nrm,
        point_weights=pw.astype(np.float32), body_vertices=canon.astype(np.float32),
        body_faces=body.faces.copy(), body_joints=body.joints.copy(),
        parents=body.parents.copy(), canonical_pose=canonical_pose().numpy(),
        body_id=body.fingerprint(), field_id=str(getattr(field, "field_id", "")), meta=info)
    stats["total_s"] = time.perf_counter() - t0
    return tpl, stats



def template_info(tpl: ClothedTemplate) -> dict[str, Any]:
    """Summary of a template: mesh counts, components, watertightness, points, bbox."""
    ncomp, _ = mesh_components(tpl.mesh_faces, len(tpl.mesh_vertices))
    return {"vertices": int(len(tpl.mesh_vertices)), "faces": int(len(tpl.mesh_faces)),
            "components": ncomp, "watertight": is_watertight(tpl.mesh_faces),
            "points": tpl.num_points,
            "bbox_min": tpl.mesh_vertices.min(0).tolist(),
            "bbox_max": tpl.mesh_vertices.max(0).tolist(),
            "volume": signed_volume(tpl.mesh_vertices, tpl.mesh_faces),
            "body_id": tpl.body_id, "field_id": tpl.field_id}



def extract_run(run_dir: str | Path, out: str | Path, n_points: int | None = None,
                field: WeightField | None = None, cond_mode: str | None = None,
                mesh_res: int | None = None) -> tuple[ClothedTemplate, dict]:
    """Extract ``RUN``'s template into ``out`` (a ``ClothedTemplate`` .npz + .toml) with the
    run's ``extract`` settings; ``n_points``, ``cond_mode`` and ``mesh_res`` (the template
    mesh's resolution, ``low_res``; the points still come from ``high_res``) override them."""
    run = Path(run_dir)
    net, cfg, ckpt = load_trained_network(run)
    sub_file = run / SUBJECT_FILE
    if not sub_file.exists():
        raise FiteError("the run folder does not say its subject", path=sub_file)
    subject = open_subject(sub_file.read_text("utf-8").strip())
    body = subject.load_body()
    if field is None:
        field, _ = load_or_build_field(body, run, None, progress=False)
    poses = np.stack([subject.load_frame(p).pose for p in subject.frame_paths("train")]) \
        if subject.frame_paths("train") else None
    ecfg = dataclasses.replace(cfg.extract, n_points=int(n_points or cfg.extract.n_points),
                               cond_mode=cond_mode or cfg.extract.cond_mode,
                               low_res=int(mesh_res or cfg.extract.low_res))
    tpl, stats = extract_template(net, field, body, ecfg, poses,
                                  meta={"run": str(run.resolve()), "step": int(ckpt["step"]),
                                        "profile": cfg.profile}, seed=cfg.seed)
    tpl.save(out)
    return tpl, stats
