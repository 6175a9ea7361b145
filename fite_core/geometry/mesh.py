"""Triangle-mesh operations on numpy arrays (``vertices [V,3]``, ``faces [F,3]``).

Areas, normals, surface sampling, connected components, watertightness, boundaries,
adjacency and smoothing, and the generalized winding number (libigl) that decides
inside/outside for open and layered scans.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from fite_core.errors import FiteError


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[F]`` triangle areas (float64) of ``vertices [V,3]``, ``faces [F,3]``."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)



def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals ``[F, 3]`` (counter-clockwise = outward)."""
    tri = vertices[faces].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)



def sample_mesh_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform random surface samples.

    Returns ``(points [n,3], face_index [n], barycentric [n,3])``.
    """
    rng = np.random.default_rng(seed)
    tri = vertices[faces].astype(np.float64)
    area = face_areas(vertices, faces)
    if area.sum() <= 0:
        raise FiteError("mesh has zero area", field="faces")
    fidx = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    pts = (tri[fidx] * bary[:, :, None]).sum(1)
    return pts.astype(np.float32), fidx, bary.astype(np.float32)


# ---------------------------------------------------------------- surface gradients (Eq. 3)


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``[E, 2]`` (``i < j``) of a triangle mesh ``[F, 3]``."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 0)
    e = np.sort(e, 1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)



def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``[V, 3]`` (zero for isolated vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for c in range(3):
        np.add.at(vn, f[:, c], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.where(norm > 1e-20, vn / np.maximum(norm, 1e-20), 0.0)



def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Volume enclosed by a triangle mesh (positive when faces are oriented outward)."""
    t = v[f].astype(np.float64)
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)



def mesh_components(f: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of a mesh over shared vertices: ``(count, label per vertex [V])``."""
    if len(f) == 0:
        return 0, np.zeros(n_vertices, np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices,) * 2)
    n, labels = csgraph.connected_components(adj, directed=False)
    used = np.unique(f)
    return int(len(np.unique(labels[used]))), labels



def face_components(faces: np.ndarray) -> np.ndarray:
    """Connected components of triangles ``[F, 3]`` over shared edges: a label per face
    ``[F]`` (int64; faces that touch only at a vertex are apart)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros(0, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 0), 1)
    key = e[:, 0] * (int(f.max()) + 1) + e[:, 1]
    face = np.tile(np.arange(len(f)), 3)
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    a, b = face[order][:-1][same], face[order][1:][same]
    adj = sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(len(f),) * 2)
    return csgraph.connected_components(adj, directed=False)[1].astype(np.int64)



def is_watertight(f: np.ndarray) -> bool:
    """Every edge shared by exactly two faces, with opposite orientations."""
    if len(f) == 0:
        return False
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = e[:, 0] * (int(e.max()) + 1) + e[:, 1]
    rkey = e[:, 1] * (int(e.max()) + 1) + e[:, 0]
    uniq, counts = np.unique(key, return_counts=True)
    if (counts != 1).any():
        return False
    return bool(np.isin(rkey, uniq).all())



def drop_unused_vertices(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.unique(faces)
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(len(used))
    return verts[used], remap[faces]



def largest_components(verts: np.ndarray, faces: np.ndarray, count: int = 1
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Keep the ``count`` connected components with the most faces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(verts)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 0)
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, lab = connected_components(adj, directed=False)
    flab = lab[faces[:, 0]]
    sizes = np.bincount(flab)
    best = np.argsort(-sizes)[:count]
    return drop_unused_vertices(verts, faces[np.isin(flab, best)])



# ------------------------------------------------------------------ weights, hem, entry point


def vertex_adjacency(n: int, faces: np.ndarray):
    """Row-normalised vertex adjacency ``[n, n]`` (scipy sparse) of a triangle/quad mesh."""
    from scipy.sparse import coo_matrix, diags

    k = faces.shape[1]
    e = np.concatenate([faces[:, [i, (i + 1) % k]] for i in range(k)], 0)
    e = np.concatenate([e, e[:, ::-1]], 0)
    a = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a.data[:] = 1.0
    deg = np.asarray(a.sum(1)).ravel()
    return diags(1.0 / np.maximum(deg, 1)) @ a



def boundary_vertices(n: int, faces: np.ndarray) -> np.ndarray:
    """``[n]`` bool: vertices on an edge used by exactly one face."""
    k = faces.shape[1]
    e = np.sort(np.concatenate([faces[:, [i, (i + 1) % k]] for i in range(k)], 0), 1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    out = np.zeros(n, bool)
    out[uniq[cnt == 1].ravel()] = True
    return out



class MeshSmoother:
    """Screened smoothing of per-vertex values over a mesh, at a length in metres.

    Solves ``(I + length^2 L) u = values`` per frame and channel, where ``L`` is the graph
    Laplacian with edge weights ``2 / (3 |e|^2)`` (on a regular triangulation, the negative
    Laplace operator, whatever the edge length). The smoothing kernel falls off over about
    ``length`` on the surface, on a coarse mesh or a fine one alike; constants are kept
    exactly. ``vertices [V, 3]``, ``faces [F, 3]``; the factorisation is made once.
    """

    MIN_EDGE = 1e-4
    """Edges shorter than this (metres; marching cubes makes some) weigh as this long."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, length: float) -> None:
        from scipy.sparse.linalg import splu

        faces = np.asarray(faces, dtype=np.int64)
        v = np.asarray(vertices, dtype=np.float64)
        n = len(v)
        e = mesh_edges(faces)
        length_e = np.maximum(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1), self.MIN_EDGE)
        w = (2.0 / 3.0) * (float(length) / length_e) ** 2
        adj = sparse.coo_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]),
                                np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()
        system = sparse.diags(1.0 + np.asarray(adj.sum(1)).ravel()) - adj
        self.length = float(length)
        self._lu = splu(system.tocsc())

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """``values [T, V, C]`` smoothed per frame and channel (same shape and dtype)."""
        t, n, c = values.shape
        flat = values.transpose(1, 0, 2).reshape(n, t * c).astype(np.float64)
        return self._lu.solve(flat).reshape(n, t, c).transpose(1, 0, 2).astype(values.dtype)



def compact_faces(faces: np.ndarray, keep: np.ndarray | None, num_vertices: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The kept faces renumbered onto the vertices they use.

    Returns ``(vertex_index [Vk], faces [Fk,3])``: ``vertex_index`` lists the template mesh
    vertices used by a kept face (ascending); all ``num_vertices`` vertices and every face
    when ``keep`` is None.
    """
    faces = np.asarray(faces, dtype=np.int64)
    if keep is None:
        return np.arange(int(num_vertices), dtype=np.int64), faces
    kept = faces[np.asarray(keep, dtype=bool)]
    vertex_index, inverse = np.unique(kept.reshape(-1), return_inverse=True)
    return vertex_index.astype(np.int64), inverse.reshape(-1, 3).astype(np.int64)



# ---------------------------------------------------------------------------- winding numbers


def winding_numbers(v: np.ndarray, f: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Generalized winding numbers of mesh ``(v [V,3], f [F,3])`` at ``queries [M,3]``.

    Returns ``[M]`` float64: about 1 inside a closed, outward-oriented surface, about 0
    outside, and a smooth in-between value near the holes of an open surface (libigl's fast
    winding number for triangle soups).
    """
    q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    if len(q) == 0:
        return np.zeros(0, dtype=np.float64)
    import igl

    return np.asarray(igl.fast_winding_number(
        np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64), q))


def signed_distance(v: np.ndarray, f: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Signed distance ``[M]`` (float64, positive outside) of ``queries [M,3]`` to the closed
    mesh ``(v [V,3], f [F,3])``, signed by the fast winding number (libigl)."""
    q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    if len(q) == 0:
        return np.zeros(0, dtype=np.float64)
    import igl

    s, _, _, _ = igl.signed_distance(
        q, np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64),
        igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
    return np.asarray(s, dtype=np.float64)
