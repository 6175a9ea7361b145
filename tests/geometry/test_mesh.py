"""Mesh operations: winding numbers, compacting a face subset, smoothing vertex values."""

import numpy as np

from fite_core.geometry.mesh import (
    compact_faces,
    smooth_vertex_values,
    smoothing_step,
    winding_numbers,
)
from fite_core.template.package import template_from_body
from tests.helpers import plane_grid, procedural_body, sphere_mesh, tube_mesh


def test_winding_numbers_closed_and_open():
    v, f = sphere_mesh(0.5, subdiv=3)
    q = np.array([[0, 0, 0], [0.3, 0.1, 0], [0.7, 0, 0], [0, 2, 0]], float)
    w = winding_numbers(v, f, q)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=0.02)
    tv, tf = tube_mesh(0.3, -1.0, 1.0)  # long open tube: ~1 in its middle, ~0.5 at an open end
    w = winding_numbers(tv, tf, np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 3.0]]))
    assert w[0] > 0.85 and abs(w[1] - 0.5) < 0.05 and abs(w[2]) < 0.05


def test_compact_faces_renumbers_the_kept_triangles():
    v, f = plane_grid(4)
    keep = np.zeros(len(f), bool)
    keep[[0, 5, 7]] = True
    vi, fk = compact_faces(f, keep, len(v))
    assert np.array_equal(vi[fk], f[keep]) and np.all(np.diff(vi) > 0)
    assert set(vi.tolist()) == set(f[keep].ravel().tolist())
    vi, fk = compact_faces(f, None, len(v))
    assert np.array_equal(fk, f) and len(vi) == len(v)


def test_smooth_vertex_values_keeps_constants_and_flattens_spikes():
    tpl = template_from_body(procedural_body(subdivisions=1), 10, seed=0)
    faces = np.asarray(tpl.mesh_faces)
    n = len(tpl.mesh_vertices)
    const = np.full((2, n, 3), 0.25, np.float32)
    step = smoothing_step(faces, n)
    assert np.allclose(smooth_vertex_values(const, step, 5), const, atol=1e-6)
    spike = np.zeros((1, n, 1), np.float32)
    spike[0, 7] = 1.0
    out = smooth_vertex_values(spike, step, 3)
    ring = np.unique(faces[(faces == 7).any(1)])
    ring = ring[ring != 7]
    assert out[0, 7, 0] < 0.5 and out.min() >= 0 and (out[0, ring, 0] > 0).all()
    assert np.array_equal(smooth_vertex_values(spike, step, 0), spike)
