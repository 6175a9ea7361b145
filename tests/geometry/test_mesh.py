"""Mesh operations: winding numbers, compacting a face subset, smoothing vertex values."""

import numpy as np

from fite_core.geometry.mesh import (
    MeshSmoother,
    compact_faces,
    face_components,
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


def test_face_components_join_faces_over_edges_not_vertices():
    v, f = plane_grid(4)  # 3 x 3 cells, two triangles each
    labels = face_components(f)
    assert len(np.unique(labels)) == 1 and labels.shape == (len(f),)
    # two cells that touch only at a corner: apart
    corner = np.array([[0, 4, 5], [0, 5, 1], [5, 9, 10], [5, 10, 6]])
    labels = face_components(corner)
    assert labels[0] == labels[1] and labels[2] == labels[3] and labels[0] != labels[2]
    assert face_components(np.zeros((0, 3), np.int64)).shape == (0,)


def test_mesh_smoother_keeps_constants_and_flattens_spikes():
    tpl = template_from_body(procedural_body(subdivisions=1), 10, seed=0)
    v, faces = np.asarray(tpl.mesh_vertices), np.asarray(tpl.mesh_faces)
    n = len(v)
    smooth = MeshSmoother(v, faces, 0.05)
    const = np.full((2, n, 3), 0.25, np.float32)
    out = smooth(const)
    assert out.dtype == np.float32 and np.allclose(out, const, atol=1e-6)
    spike = np.zeros((1, n, 1), np.float32)
    spike[0, 7] = 1.0
    out = smooth(spike)
    ring = np.unique(faces[(faces == 7).any(1)])
    ring = ring[ring != 7]
    assert out[0, 7, 0] < 0.5 and out.min() >= -1e-7 and (out[0, ring, 0] > 0).all()
    assert abs(out.sum() - 1.0) < 1e-4  # the graph Laplacian is symmetric: mass is kept


def test_mesh_smoother_length_is_metres_whatever_the_mesh_resolution():
    """A step across a 40 cm plane, smoothed at 3 cm, on a 1 cm and on a 2.5 mm grid: the
    same profile, falling to about e^-1 of the step's half one length away."""
    profiles = []
    for n, h in ((41, 0.01), (161, 0.0025)):
        v, f = plane_grid(n, h)
        step = (v[:, 0] >= 0.2).astype(np.float32)[None, :, None]
        out = MeshSmoother(v, f, 0.03)(step)[0, :, 0]
        row = np.isclose(v[:, 1], 0.2)
        xs, ys = v[row, 0], out[row]
        profiles.append([ys[np.argmin(np.abs(xs - x))] for x in (0.14, 0.17, 0.23, 0.26)])
    coarse, fine = np.array(profiles)
    np.testing.assert_allclose(coarse, fine, atol=0.03)
    assert 0.12 < fine[1] < 0.28 and 0.72 < fine[2] < 0.88  # one length from the step
    assert fine[0] < fine[1] and fine[2] < fine[3]
