"""Stage one's per-frame training data: occupancy samples and their cached correspondences."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.body.lbs import (
    canonical_to_posed_transforms,
    pose_body,
)
from fite_core.body.model import BodyModel
from fite_core.data.occupancy import OccupancySampleConfig, occupancy_samples
from fite_core.data.subject import select_frames
from fite_core.errors import FiteError
from fite_core.fileio import load_npz, require_array, save_npz_atomic
from fite_core.skinning.deformer import WeightField
from fite_core.template.correspondences import (
    ALL_BONES,
    SearchConfig,
    search_correspondences,
)
from fite_core.template.network import pose_condition

HAND_JOINTS: tuple[int, ...] = (20, 21, 22, 23)
"""L/R wrist and L/R hand: the body region whose skinning weights define "the hands"."""



def hand_vertex_mask(body: BodyModel, threshold: float = 0.5) -> np.ndarray:
    """Body vertices ``[V]`` bool whose skinning weight on the hand joints (20-23) exceeds
    ``threshold`` (any body: found from weights, not from vertex numbers)."""
    hw = body.weights[:, list(HAND_JOINTS)].sum(1)
    mask = hw > threshold
    if not mask.any():
        mask = hw >= 0.5 * hw.max() if hw.max() > 0 else mask
    return mask

CACHE_VERSION = 1



# ----------------------------------------------------------------------------- data


@dataclasses.dataclass
class FramePool:
    """One training frame's cached samples.

    ``points [M, 3]`` world, ``occ [M]``, ``cond [69]``, ``tfs [24, 4, 4]``, ``transl [3]``;
    with cached correspondences ``xc [M, K, 3]`` and ``valid [M, K]`` (points without any
    valid candidate are dropped when cached).
    """

    name: str
    points: torch.Tensor
    occ: torch.Tensor
    cond: torch.Tensor
    tfs: torch.Tensor
    transl: torch.Tensor
    xc: torch.Tensor | None = None
    valid: torch.Tensor | None = None



def hand_focus_points(body: BodyModel, pose: np.ndarray, transl: np.ndarray,
                      max_points: int = 256) -> np.ndarray:
    """The posed hand region ``[K, 3]`` (vertices weighted to joints 20-23), world space."""
    mask = hand_vertex_mask(body)
    idx = np.nonzero(mask)[0]
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).round().astype(int)]
    posed = pose_body(body, pose[None], transl[None]).vertices[0].numpy()
    return posed[idx]



def frame_seed(name: str, offset: int = 0) -> int:
    """A frame's sample seed from its file name (stable when the frame selection changes):
    ``offset`` (the split's base, e.g. 10 000 for evaluation frames) plus a name hash."""
    return int(offset // 10_000) * 10_000 + zlib.crc32(name.encode()) % 10_000



def build_frame_pool(subject: Any, path: Path, index: int, body: BodyModel, field: WeightField,
                     search_cfg: SearchConfig, seed: int, cache_dir: Path, init_bones: tuple,
                     n_draws: int, sample_cfg: OccupancySampleConfig, search: bool = True,
                     drop_invalid: bool = True) -> tuple[FramePool, dict[str, float]]:
    """Samples (and, with ``search``, correspondences) of one frame, from ``cache_dir`` when
    present.

    ``n_draws`` draws of ``sample_cfg`` seeded from ``seed`` and the frame's name; Broyden
    (``search_cfg``) from ``init_bones``; points with no valid candidate are dropped when
    ``drop_invalid``. The cache file's name hashes everything the result depends on.
    """
    frame = subject.load_frame(path)
    index = frame_seed(path.name, index)
    search_key = json.dumps(dataclasses.asdict(search_cfg), sort_keys=True)
    key = hashlib.sha1(f"v{CACHE_VERSION}:{search_key}:{seed}:{path.name}:{index}:{n_draws}:"
                       f"{tuple(init_bones)}:{sample_cfg.key()}:"
                       f"{getattr(field, 'field_id', '')}".encode()).hexdigest()[:16]
    cpath = cache_dir / f"{frame.name}-{key}.npz"
    tfs = canonical_to_posed_transforms(body, frame.pose)[0]
    transl = torch.as_tensor(frame.transl)
    cond = pose_condition(frame.pose)
    stats: dict[str, float] = {"search_s": 0.0, "searched": 0.0}
    if cpath.exists():
        try:
            d = load_npz(cpath)
            pts = require_array(d, "points", cpath, (None, 3))
            occ = require_array(d, "occ", cpath, (len(pts),))
            xc = valid = None
            if search:
                xc = torch.as_tensor(require_array(d, "xc", cpath, (len(pts), len(init_bones), 3)))
                valid = torch.as_tensor(require_array(d, "valid", cpath,
                                                      (len(pts), len(init_bones)), dtype_kind="b"))
            return FramePool(frame.name, torch.as_tensor(pts), torch.as_tensor(occ), cond, tfs,
                             transl, xc, valid), stats
        except FiteError:
            pass  # damaged cache: recompute
    focus = hand_focus_points(body, frame.pose, frame.transl) if sample_cfg.n_focus else None
    parts = [subject_samples(frame, sample_cfg, seed * 1_000_003 + index * 101 + d, focus,
                             cache_dir) for d in range(n_draws)]
    pts = np.concatenate([p for p, _ in parts]).astype(np.float32)
    occ = np.concatenate([o for _, o in parts]).astype(np.float32)
    arrays: dict[str, np.ndarray] = {"points": pts, "occ": occ}
    xc_t = valid_t = None
    if search:
        t0 = time.perf_counter()
        c = search_correspondences(field, torch.as_tensor(pts), tfs, transl, init_bones,
                                   search_cfg)
        stats["search_s"] = time.perf_counter() - t0
        stats["searched"] = float(len(pts))
        keep = c.valid.any(1).numpy()
        stats["no_candidate_inside"] = float(((~keep) & (occ > 0.5)).sum())
        stats["no_candidate"] = float((~keep).sum())
        xc_np, valid_np = c.xc.numpy(), c.valid.numpy()
        if drop_invalid:
            pts, occ, xc_np, valid_np = pts[keep], occ[keep], xc_np[keep], valid_np[keep]
        arrays.update(points=pts, occ=occ, xc=xc_np, valid=valid_np)
        xc_t, valid_t = torch.as_tensor(xc_np), torch.as_tensor(valid_np)
    save_npz_atomic(cpath, compressed=False, **arrays)
    return FramePool(frame.name, torch.as_tensor(pts), torch.as_tensor(occ), cond, tfs, transl,
                     xc_t, valid_t), stats



def subject_samples(frame: Any, sample_cfg: OccupancySampleConfig, seed: int,
                    focus: np.ndarray | None, cache_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """One draw of occupancy samples of ``frame`` (cached under ``cache_dir/samples``)."""
    return occupancy_samples(frame, sample_cfg, seed, focus_points=focus,
                             cache_dir=cache_dir / "samples")



def near_surface_config(sample_cfg: OccupancySampleConfig, n: int) -> OccupancySampleConfig:
    """Evaluation samples: ``n`` surface + noise only (no uniform, no hands)."""
    return dataclasses.replace(sample_cfg, n_surface=n, uniform_fraction=0.0, n_focus=0)



def eval_pools(subject: Any, body: BodyModel, field: WeightField, search_cfg: SearchConfig,
               sample_cfg: OccupancySampleConfig, seed: int, cache_dir: Path, n_frames: int,
               n_points: int, split: str = "test") -> list[FramePool]:
    """Near-surface samples of up to ``n_frames`` frames of ``split`` with correspondences from
    all 24 bones (cached)."""
    paths = select_frames(subject.frame_paths(split), n_frames)
    scfg = near_surface_config(sample_cfg, n_points)
    pools = []
    for i, p in enumerate(paths):
        pool, _ = build_frame_pool(subject, p, 10_000 + i, body, field, search_cfg, seed,
                                   cache_dir, ALL_BONES, 1, scfg, search=True,
                                   drop_invalid=False)
        pools.append(pool)
    return pools
