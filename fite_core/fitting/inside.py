"""Inside the clothing: a scan's generalized winding number sampled on a grid.

The fitter keeps the body inside the scan (docs/design.md §12.2): a body vertex whose winding
number is low sticks out of the clothing. Winding numbers are computed once per scan with
libigl (a triangle mesh as a triangle soup; a point cloud from its points, normals and an
area per point) on a regular grid of ``cell``-sized voxels around the scan, then read by
trilinear interpolation in torch. Open meshes (no soles, holes under the arms) give about
one half near their holes, which the fitter treats as neither in nor out.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

CELL_M = 0.02
"""Default voxel edge (metres)."""
MARGIN_M = 0.15
"""Default space added around the scan's bounding box (metres)."""
MAX_NODES = 4_000_000
"""At most this many grid nodes (a larger scene gets coarser voxels)."""


@dataclasses.dataclass
class InsideGrid:
    """Winding numbers of a surface on a regular grid.

    Attributes:
        origin: ``[3]`` position of node ``(0, 0, 0)`` (metres, body space).
        cell: node spacing (metres).
        values: ``[nz, ny, nx]`` float32 winding numbers (node ``(i, j, k)`` at
            ``origin + cell * (k, j, i)``).
    """

    origin: np.ndarray
    cell: float
    values: torch.Tensor

    @classmethod
    def of_points(cls, points: np.ndarray, normals: np.ndarray, areas: np.ndarray,
                  cell: float = CELL_M, margin: float = MARGIN_M) -> InsideGrid:
        """From an oriented point cloud: ``points [N,3]``, unit outward ``normals [N,3]``,
        the surface area each point stands for ``areas [N]`` (relative sizes matter: the
        result is scaled so that deep inside it is one)."""
        import igl

        nodes, origin, cell, dims = _grid_nodes(points, cell, margin)
        w = igl.fast_winding_number(np.ascontiguousarray(points, np.float64),
                                    np.ascontiguousarray(normals, np.float64),
                                    np.ascontiguousarray(areas, np.float64), nodes)
        # the areas are estimates, off by a common factor (w is linear in them): scale the
        # winding number so that its inside plateau is one
        high = w > 0.5 * np.percentile(w, 99.5)
        if high.any() and np.median(w[high]) > 0:
            w = w / np.median(w[high])
        return cls(origin, cell, _as_volume(w, dims))

    @classmethod
    def of_mesh(cls, vertices: np.ndarray, faces: np.ndarray, cell: float = CELL_M,
                margin: float = MARGIN_M) -> InsideGrid:
        """From a triangle mesh ``(vertices [V,3], faces [F,3])`` (open or not)."""
        from fite_core.geometry.mesh import winding_numbers

        nodes, origin, cell, dims = _grid_nodes(vertices, cell, margin)
        return cls(origin, cell, _as_volume(winding_numbers(vertices, faces, nodes), dims))

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """Winding numbers ``[...]`` at ``points [..., 3]`` (trilinear; 0 outside the grid).
        Differentiable in ``points``."""
        lead = points.shape[:-1]
        nz, ny, nx = self.values.shape
        size = torch.tensor([nx - 1, ny - 1, nz - 1], dtype=points.dtype, device=points.device)
        origin = torch.as_tensor(self.origin, dtype=points.dtype, device=points.device)
        g = (points.reshape(1, 1, 1, -1, 3) - origin) / (self.cell * size) * 2.0 - 1.0
        vol = self.values.to(points.dtype).to(points.device)[None, None]
        out = F.grid_sample(vol, g, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(lead)


def _grid_nodes(points: np.ndarray, cell: float, margin: float
                ) -> tuple[np.ndarray, np.ndarray, float, tuple[int, int, int]]:
    lo = np.asarray(points, np.float64).min(0) - margin
    hi = np.asarray(points, np.float64).max(0) + margin
    # a large scene gets coarser voxels rather than more than MAX_NODES of them
    cell = max(cell, float(np.prod(hi - lo) / MAX_NODES) ** (1.0 / 3.0) * 1.01)
    dims = tuple(int(np.ceil((h - lo_) / cell)) + 1 for lo_, h in zip(lo, hi, strict=True))
    axes = [lo[a] + cell * np.arange(dims[a]) for a in range(3)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    nodes = np.stack([xx, yy, zz], -1).reshape(-1, 3)
    return np.ascontiguousarray(nodes), lo, cell, dims  # type: ignore[return-value]


def _as_volume(w: np.ndarray, dims: tuple[int, int, int]) -> torch.Tensor:
    nx, ny, nz = dims
    return torch.from_numpy(np.asarray(w, np.float32).reshape(nz, ny, nx).copy())


def point_areas(points: np.ndarray, k: int = 8) -> np.ndarray:
    """The surface area each point of a cloud ``[N,3]`` stands for: ``pi * d_k^2 / k`` with
    ``d_k`` the distance to its ``k``-th neighbour (``k`` points share that disc)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64)
    k = min(k, len(pts) - 1)
    if k < 1:
        return np.ones(len(pts))
    d, _ = cKDTree(pts).query(pts, k=k + 1)
    return np.pi * d[:, -1] ** 2 / k
