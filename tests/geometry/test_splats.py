"""Splats: discs normal to the points' normals, faces outward, centres and normals back."""

import numpy as np

from fite_core.geometry.splats import (
    disc_axes,
    splat_centres,
    splat_faces,
    splat_vertices,
)


def test_discs_lie_normal_to_the_normals_and_come_back_exactly():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)).astype(np.float32)
    nrm = rng.normal(size=(500, 3))
    nrm[:3] = [[1, 0, 0], [0, -1, 0], [0, 0, 1]]  # the axes themselves
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    u, v = disc_axes(nrm)
    np.testing.assert_allclose(np.cross(u, v), nrm, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-12)
    verts = splat_vertices(pts, nrm, 0.01, sides=6)
    assert verts.shape == (3000, 3) and verts.dtype == np.float32
    ring = verts.reshape(500, 6, 3) - pts[:, None]
    np.testing.assert_allclose(np.linalg.norm(ring, axis=2), 0.01, rtol=1e-4)
    assert np.abs((ring * nrm[:, None]).sum(-1)).max() < 1e-6  # in the tangent plane
    faces = splat_faces(500, 6)
    assert faces.shape == (500, 6) and faces[1, 0] == 6 and faces[-1, -1] == 2999
    # counter-clockwise about the normal: the polygon's normal is the point's
    a, b, c = (verts[faces[:, k]].astype(np.float64) for k in range(3))
    face_n = np.cross(b - a, c - a)
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    assert (face_n * nrm).sum(1).min() > 0.999
    centre, back = splat_centres(verts, 6)
    np.testing.assert_allclose(centre, pts, atol=1e-6)
    np.testing.assert_allclose(back, nrm, atol=1e-4)
