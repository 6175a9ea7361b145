"""Evenly spread points on surfaces: exact and blocked farthest-point sampling."""

from __future__ import annotations

import numpy as np
import torch

from fite_core.errors import FiteError
from fite_core.geometry.mesh import face_normals, sample_mesh_surface, vertex_normals

# ----------------------------------------------------------------------------- sampling


def farthest_point_sampling(points: torch.Tensor, n: int, start: int = 0) -> torch.Tensor:
    """Exact farthest-point sampling: indices ``[n]`` into ``points [M, 3]``.

    The running min-distance is updated in place; one O(M) pass per pick.
    """
    m = points.shape[0]
    if n >= m:
        return torch.arange(m)
    pts = points.to(torch.float32)
    out = torch.empty(n, dtype=torch.long)
    dist = torch.full((m,), float("inf"))
    cur = int(start)
    buf = torch.empty(m)
    for i in range(n):
        out[i] = cur
        torch.sum((pts - pts[cur]) ** 2, 1, out=buf)
        torch.minimum(dist, buf, out=dist)
        cur = int(torch.argmax(dist))
    return out



def blocked_fps(points: torch.Tensor, n: int, blocks: int = 64, seed: int = 0,
                neighbours: int = 8) -> torch.Tensor:
    """Farthest-point sampling run in ``blocks`` spatial blocks at once (vectorised).

    Points are split into blocks of equal count along a recursive median split (k-d order);
    each block gets its share of ``n`` picks (proportional to its count) and runs FPS, all
    blocks in lockstep, so the Python loop has about ``n / blocks`` iterations. A block's
    distances are also updated by the picks of its ``neighbours`` nearest blocks, so picks on
    either side of a border keep apart. Measured (1 thread, 4x candidates on the open body):
    uniformity CV 0.147 at n=5000 (exact FPS 0.129, random 0.52) in 0.8 s (exact 1.7 s);
    n=50000 in 7.8 s, CV 0.158 (exact FPS: about 160 s by its O(n m) cost).

    Returns indices ``[n]``.
    """
    m = points.shape[0]
    if n >= m:
        return torch.arange(m)
    pts = points.to(torch.float32)
    order = _kd_order(pts, blocks)
    per = int(np.ceil(m / blocks))
    pad = per * blocks - m
    idx = torch.cat([order, order[:pad]]) if pad else order
    grid = pts[idx].reshape(blocks, per, 3)
    quota = torch.full((blocks,), n // blocks, dtype=torch.long)
    quota[: n - int(quota.sum())] += 1
    steps = int(quota.max())
    g = torch.Generator().manual_seed(seed)
    cur = torch.randint(per, (blocks,), generator=g)
    dist = torch.full((blocks, per), float("inf"))
    picks = torch.empty(blocks, steps, dtype=torch.long)
    ar = torch.arange(blocks)
    # each block also sees the picks of its nearest blocks (by centroid): fewer close pairs
    # across block borders
    cen = grid.mean(1)
    k = min(blocks, neighbours + 1)
    nb = torch.cdist(cen, cen).topk(k, largest=False).indices  # [blocks,k], self first
    for i in range(steps):
        picks[:, i] = cur
        c = grid[ar, cur]  # [blocks,3]
        d = ((grid[:, :, None, :] - c[nb][:, None, :, :]) ** 2).sum(-1).min(-1).values
        torch.minimum(dist, d, out=dist)
        cur = dist.argmax(1)
    keep = torch.arange(steps)[None] < quota[:, None]
    local = picks[keep]
    block = ar[:, None].expand(-1, steps)[keep]
    return idx.reshape(blocks, per)[block, local]



def _kd_order(pts: torch.Tensor, blocks: int) -> torch.Tensor:
    """A permutation of ``pts`` whose consecutive equal chunks are compact spatial blocks."""
    groups = [torch.arange(pts.shape[0])]
    while len(groups) < blocks:
        nxt = []
        for gi in groups:
            p = pts[gi]
            ax = int((p.max(0).values - p.min(0).values).argmax())
            o = torch.argsort(p[:, ax])
            half = len(gi) // 2
            nxt += [gi[o[:half]], gi[o[half:]]]
        groups = nxt
    return torch.cat(groups)



def sample_template_points(v: np.ndarray, f: np.ndarray, n: int, oversample: int = 4,
                           seed: int = 0, method: str = "blocked"
                           ) -> tuple[np.ndarray, np.ndarray]:
    """``n`` evenly spread points on a mesh with their normals.

    ``oversample * n`` area-uniform random candidates, then farthest-point sampling
    (``method`` "exact" or "blocked"); normals interpolated from vertex normals.

    Returns ``(points [n,3], normals [n,3])`` float32.
    """
    cand, fidx, bary = sample_mesh_surface(v, f, max(n, oversample * n), seed)
    vn = vertex_normals(v, f)
    nrm = (vn[f[fidx]] * bary[:, :, None]).sum(1)
    bad = np.linalg.norm(nrm, axis=1) < 1e-6
    if bad.any():
        nrm[bad] = face_normals(v, f)[fidx[bad]]
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    ct = torch.as_tensor(cand)
    if method == "exact":
        sel = farthest_point_sampling(ct, n)
    elif method == "blocked":
        sel = blocked_fps(ct, n, blocks=max(1, min(256, n // 200)), seed=seed)
    else:
        raise FiteError("unknown sampling method", field="method", expected="exact or blocked",
                        found=repr(method))
    sel = sel.numpy()
    return cand[sel].astype(np.float32), nrm[sel].astype(np.float32)


def point_spacing(points: np.ndarray, sample: int = 4000, seed: int = 0) -> float:
    """The typical distance between neighbouring points of ``points [N, 3]``: the median
    nearest-neighbour distance (over at most ``sample`` points); 0 for fewer than 2 points."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    probe = pts if len(pts) <= sample else pts[rng.choice(len(pts), sample, replace=False)]
    dist, _ = cKDTree(pts).query(probe, k=2)
    return float(np.median(dist[:, 1]))
