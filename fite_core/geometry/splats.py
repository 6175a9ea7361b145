"""Oriented discs ("splats") for points with normals, as plain mesh geometry.

A splat is a regular polygon of ``sides`` vertices around its point, in the plane normal to
the point's normal, wound counter-clockwise about it (its face normal is the point's). As
mesh geometry, splats play from any vertex cache (PC2, Alembic, USD) in any Blender or
renderer: the orientation is in the vertices, not in an attribute a cache would leave
behind. The centres and normals come back exactly from the vertices
(:func:`splat_centres`).
"""

from __future__ import annotations

import numpy as np

SPLAT_SIDES = 6


def disc_axes(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit axes ``[N, 3]`` each spanning the plane normal to ``normals [N, 3]``, with
    ``u x v = n``: ``u`` is ``n x e`` for ``e`` the world axis least aligned with ``n``."""
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    pick = np.abs(n).argmin(1)
    e = np.zeros_like(n)
    e[np.arange(len(n)), pick] = 1.0
    u = np.cross(n, e)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    return u, np.cross(n, u)


def splat_vertices(points: np.ndarray, normals: np.ndarray, radius: float,
                   sides: int = SPLAT_SIDES) -> np.ndarray:
    """The disc vertices ``[N * sides, 3]`` float32 of ``points [N, 3]``: point ``i`` owns rows
    ``i * sides ... i * sides + sides - 1``, counter-clockwise about its normal."""
    p = np.asarray(points, np.float64)
    u, v = disc_axes(normals)
    angle = 2.0 * np.pi * np.arange(sides) / sides
    ring = (np.cos(angle)[None, :, None] * u[:, None] + np.sin(angle)[None, :, None] * v[:, None])
    return (p[:, None] + radius * ring).reshape(-1, 3).astype(np.float32)


def splat_faces(count: int, sides: int = SPLAT_SIDES) -> np.ndarray:
    """``[count, sides]`` int32: one polygon per splat of :func:`splat_vertices`."""
    return (np.arange(count, dtype=np.int32)[:, None] * sides
            + np.arange(sides, dtype=np.int32)[None])


def splat_centres(vertices: np.ndarray, sides: int = SPLAT_SIDES
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``(points [N, 3], unit normals [N, 3])`` float32 back from splat vertices
    ``[N * sides, 3]`` (the ring's mean, and the normal of its first and second spokes)."""
    ring = np.asarray(vertices, np.float64).reshape(-1, sides, 3)
    centre = ring.mean(1)
    n = np.cross(ring[:, 0] - centre, ring[:, 1] - centre)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    return centre.astype(np.float32), n.astype(np.float32)
