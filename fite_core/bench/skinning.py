"""Speed and accuracy of the diffused skinning field (``fite skinning bench``)."""

from __future__ import annotations

import os
import resource
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from fite_core.body.files import load_body
from fite_core.body.model import BodyModel
from fite_core.skinning.diffused import (
    DiffusedFieldConfig,
    SkinningField,
    build_diffused_field,
    check_field,
)

# ---------------------------------------------------------------- benchmark


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0



def reference_grid_sample(field: SkinningField, points: torch.Tensor) -> torch.Tensor:
    """The straightforward query: ``F.grid_sample`` on a channels-first copy of the grid
    (border padding, aligned corners) -> ``[N, 24]`` (the benchmark's reference)."""
    grid = field.values.permute(3, 2, 1, 0)[None].contiguous()  # [1, 24, Z, Y, X]
    return _grid_sample(grid, field, points)



def _grid_sample(grid_cf: torch.Tensor, field: SkinningField, points: torch.Tensor
                 ) -> torch.Tensor:
    o = torch.tensor(field.grid.origin, dtype=torch.float32)
    g = (points - o) / field.grid.side * 2.0 - 1.0
    out = F.grid_sample(grid_cf, g[None, None, None], mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out[0, :, 0, 0].T



def bench_skinning(resolutions: Sequence[int], body: BodyModel | None = None,
                   n_query: int = 1_000_000, progress: bool = False,
                   body_spec: str = "open") -> list[dict[str, Any]]:
    """Build, check and time the diffused field at each resolution (ascending).

    One dict per resolution: ``solve_s``, ``peak_rss_mb`` (process peak so far, so read in
    ascending order), ``surface_l1``, ``max_jump``, ``file_mb_f32``, ``file_mb_f16``,
    ``query_pts_per_s`` beside ``ref_grid_sample_pts_per_s`` (plain ``F.grid_sample`` on the
    same grid and points, same run) and their largest disagreement, ``threads``, ``load``.
    """
    body = body or load_body(body_spec)
    rows: list[dict[str, Any]] = []
    for res in sorted(int(r) for r in resolutions):
        cfg = DiffusedFieldConfig(resolution=res)
        t0 = time.perf_counter()
        field = build_diffused_field(body, cfg, progress=progress, body_spec=body_spec)
        solve_s = time.perf_counter() - t0
        rss = _peak_rss_mb()
        chk = check_field(field, body)
        with tempfile.TemporaryDirectory() as tmp:
            sizes = {}
            for st in ("float32", "float16"):
                p = Path(tmp) / f"field_{st}.npz"
                field.save(p, storage=st)
                sizes[st] = p.stat().st_size / 2**20
        gen = torch.Generator().manual_seed(0)
        lo = torch.tensor(field.grid.origin, dtype=torch.float32)
        pts = lo + torch.rand(n_query, 3, generator=gen) * field.grid.side
        cf = field.values.permute(3, 2, 1, 0)[None].contiguous()
        with torch.no_grad():
            field.query(pts[:1000])
            _grid_sample(cf, field, pts[:1000])
            t = time.perf_counter()
            ours = field.query(pts)
            t_ours = time.perf_counter() - t
            t = time.perf_counter()
            ref = _grid_sample(cf, field, pts)
            t_ref = time.perf_counter() - t
        rows.append({
            "resolution": res,
            "solve_s": round(solve_s, 2),
            "solve_cpu_s": field.meta["solve_cpu_seconds"],
            "iterations": field.meta["iterations"],
            "peak_rss_mb": round(rss, 1),
            "surface_l1": round(chk["surface_l1"], 5),
            "max_jump": round(chk["max_jump"], 5),
            "max_jump_nearest": round(chk["max_jump_nearest"], 5),
            "sum_err": chk["sum_err"],
            "file_mb_f32": round(sizes["float32"], 2),
            "file_mb_f16": round(sizes["float16"], 2),
            "query_pts_per_s": round(n_query / t_ours),
            "ref_grid_sample_pts_per_s": round(n_query / t_ref),
            "query_vs_ref_max_diff": float((ours - ref).abs().max()),
            "n_query": n_query,
            "threads": torch.get_num_threads(),
            "load": round(os.getloadavg()[0], 2),
        })
        del field, cf, ours, ref
    return rows
