"""Scan import: each format with its units and axes, point clouds, glTF scenes, bad files."""

import json
import struct

import numpy as np
import pytest
import trimesh

from fite_core.data.scans import UNITS, load_scan, to_body
from fite_core.errors import FiteError
from fite_core.geometry.axes import y_up_to_z_up
from fite_core.geometry.mesh import face_normals, vertex_normals
from fite_core.geometry.ply import write_ply
from tests.helpers import merge_meshes, plane_grid, procedural_body, sphere_mesh, tube_mesh

TOL_M = 1e-5


@pytest.fixture(scope="module")
def body_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A small body-shaped mesh in body space: ``(vertices [V,3] float64, faces [F,3])``."""
    body = procedural_body(subdivisions=1)
    return body.vertices.astype(np.float64), np.asarray(body.faces, np.int64)


def file_coords(v_body: np.ndarray, unit: str, up: str) -> np.ndarray:
    """Body-space points -> the coordinates a file in ``unit`` with ``up`` stores."""
    v = y_up_to_z_up(v_body) if up == "z" else np.asarray(v_body, np.float64)
    return v / UNITS[unit]


def write_mesh(path, v_body, faces, unit: str, up: str):
    trimesh.Trimesh(file_coords(v_body, unit, up), faces, process=False).export(path)
    return path


def sorted_triangles(tri: np.ndarray) -> np.ndarray:
    """Triangles ``[F,3,3]`` in a canonical order, corners sorted too (for files that may
    reorder faces, and for mirrored parts whose corners come reversed)."""
    corner = np.argsort(np.round(tri, 4) @ np.array([1.0, 0.3183, 0.1234]), axis=1)
    tri = np.take_along_axis(tri, corner[:, :, None], axis=1)
    key = np.round(tri.reshape(len(tri), -1), 4)
    return tri[np.lexsort(key.T[::-1])]


def assert_on_surface(scan, pts, nrm):
    import igl

    d2, fidx, _ = igl.point_mesh_squared_distance(
        pts.astype(np.float64), scan.vertices.astype(np.float64), scan.faces)
    assert np.sqrt(d2).max() < 1e-5
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    fn = face_normals(scan.vertices, scan.faces)[fidx]
    assert np.median(np.einsum("ij,ij->i", nrm, fn)) > 0.999


CASES = [("obj", "cm", "z"), ("ply", "cm", "z"), ("stl", "cm", "z"), ("glb", "cm", "z"),
         ("obj", "m", "y"), ("ply", "mm", "z"), ("stl", "mm", "y"), ("glb", "m", "y")]


@pytest.mark.parametrize("fmt,unit,up", CASES)
def test_mesh_formats_units_axes(tmp_path, body_mesh, fmt, unit, up):
    v, f = body_mesh
    path = write_mesh(tmp_path / f"scan.{fmt}", v, f, unit, up)
    auto = load_scan(path)
    explicit = load_scan(path, unit=unit, up=up)
    for scan in (auto, explicit):
        assert (scan.unit, scan.up, scan.format, scan.path) == (unit, up, fmt, str(path))
        assert not scan.is_point_cloud and scan.vertices.dtype == np.float32
        assert scan.faces.dtype == np.int64 and len(scan.faces) == len(f)
        got, want = scan.vertices[scan.faces], v[f]
        if fmt == "obj":  # trimesh's OBJ reader may regroup faces
            got, want = sorted_triangles(got), sorted_triangles(want)
        np.testing.assert_allclose(got, want, atol=TOL_M)
        assert scan.height == pytest.approx(np.ptp(v[:, 1]), abs=TOL_M)
        # to_file inverts the import: back onto the file's own coordinates
        np.testing.assert_allclose(scan.to_file(scan.vertices[scan.faces]),
                                   file_coords(scan.vertices[scan.faces], unit, up),
                                   rtol=0, atol=1e-12 / UNITS[unit])
        np.testing.assert_allclose(scan.to_file(got), file_coords(want, unit, up),
                                   atol=TOL_M / UNITS[unit])
        # normals: unit, and a mesh's are its own
        np.testing.assert_allclose(np.linalg.norm(scan.normals, axis=1), 1.0, atol=1e-5)
        area_weighted = vertex_normals(scan.vertices, scan.faces)
        defined = np.linalg.norm(area_weighted, axis=1) > 0.5
        assert defined.mean() > 0.99
        np.testing.assert_allclose(scan.normals[defined], area_weighted[defined], atol=1e-5)
    pts, nrm = auto.sample(500, seed=1)
    assert pts.shape == nrm.shape == (500, 3)
    assert_on_surface(auto, pts, nrm)
    again, _ = auto.sample(500, seed=1)
    np.testing.assert_array_equal(pts, again)


def test_to_file_is_the_exact_inverse(tmp_path, body_mesh):
    v, f = body_mesh
    scan = load_scan(write_mesh(tmp_path / "s.ply", v, f, "mm", "z"))
    x = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_allclose(scan.to_body(scan.to_file(x)), x, rtol=0, atol=1e-13)
    np.testing.assert_allclose(scan.to_file(scan.to_body(x)), x, rtol=0, atol=1e-10)
    homog = np.c_[x, np.ones(len(x))] @ scan.file_to_body.T
    np.testing.assert_allclose(homog[:, :3], to_body(x, "mm", "z"), atol=1e-15)


def test_explicit_unit_and_up_override_auto(tmp_path, body_mesh):
    v, f = body_mesh
    path = write_mesh(tmp_path / "s.obj", v, f, "cm", "z")
    as_mm = load_scan(path, unit="mm")  # the user knows better: any height is accepted
    assert as_mm.unit == "mm" and as_mm.height == pytest.approx(np.ptp(v[:, 1]) / 10, 1e-5)
    as_y = load_scan(path, unit="cm", up="y")  # Y is then the depth: no rotation
    np.testing.assert_allclose(as_y.to_file(as_y.vertices).max(0),
                               file_coords(v, "cm", "z").max(0), atol=1e-3)
    assert as_y.height == pytest.approx(np.ptp(v[:, 2]), abs=TOL_M)


def test_unit_auto_refuses_a_height_that_fits_no_unit(tmp_path, body_mesh):
    v, f = body_mesh
    path = write_mesh(tmp_path / "decimetres.ply", v * 10.0, f, "m", "y")  # 17 units tall
    with pytest.raises(FiteError, match="--unit") as exc:
        load_scan(path)
    assert str(path) in str(exc.value)
    assert load_scan(path, unit="m").height == pytest.approx(10 * np.ptp(v[:, 1]), 1e-5)


def test_point_cloud_with_normals(tmp_path, body_mesh):
    v, f = body_mesh
    n = vertex_normals(v, f)
    _, first = np.unique(v, axis=0, return_index=True)  # no coincident points
    keep = np.sort(first)[np.linalg.norm(n[np.sort(first)], axis=1) > 0.5]
    v, n = v[keep], n[keep]
    colors = np.random.default_rng(0).integers(0, 256, (len(v), 4)).astype(np.uint8)
    path = tmp_path / "cloud.ply"
    write_ply(path, file_coords(v, "cm", "z"), None, y_up_to_z_up(n), colors)
    for scan in (load_scan(path), load_scan(path, unit="cm", up="z")):
        assert scan.is_point_cloud and scan.faces is None
        assert (scan.unit, scan.up) == ("cm", "z")
        np.testing.assert_allclose(scan.vertices, v, atol=TOL_M)
        np.testing.assert_allclose(scan.normals, n, atol=1e-5)
        np.testing.assert_array_equal(scan.colors, colors)
        np.testing.assert_allclose(scan.to_file(scan.vertices), file_coords(v, "cm", "z"),
                                   atol=TOL_M / 0.01)
    pts, nrm = scan.sample(100, seed=2)
    # a subset of the cloud's own points, with their own normals
    match = np.argmin(np.linalg.norm(pts[:, None] - scan.vertices[None], axis=2), axis=1)
    assert len(np.unique(match)) == 100
    np.testing.assert_array_equal(pts, scan.vertices[match])
    np.testing.assert_array_equal(nrm, scan.normals[match])
    with pytest.raises(FiteError, match="not enough points"):
        scan.sample(len(v) + 1)
    summary = scan.summary()
    assert summary["point_cloud"] and summary["faces"] == 0 and summary["parts"] is None
    assert summary["has_normals"] and summary["has_colors"]


def test_point_cloud_without_normals_cannot_be_sampled(tmp_path, body_mesh):
    v, _ = body_mesh
    path = tmp_path / "bare.ply"
    write_ply(path, file_coords(v, "m", "y"))
    scan = load_scan(path)
    assert scan.is_point_cloud and scan.normals is None and scan.colors is None
    with pytest.raises(FiteError, match="no normals") as exc:
        scan.sample(10)
    assert str(path) in str(exc.value)


def test_gltf_scene_nodes_and_camera(tmp_path):
    """Every mesh of a glTF scene with its node transform (instances included); a camera
    node is ignored; a mirroring node keeps the faces outward."""
    torso = trimesh.creation.box(extents=(40, 30, 150))
    head = trimesh.creation.icosphere(subdivisions=2, radius=12)
    turn = trimesh.transformations.rotation_matrix(0.3, [0, 0, 1])
    lift = trimesh.transformations.translation_matrix([0, 0, 90]) @ turn
    mirror = trimesh.transformations.translation_matrix([40, 0, 0]) @ np.diag([-1, 1, 1, 1.0])
    scene = trimesh.Scene()
    scene.add_geometry(torso, node_name="torso", geom_name="torso")
    scene.add_geometry(head, node_name="head", geom_name="head", transform=lift)
    scene.add_geometry(head, node_name="hand", geom_name="head", transform=mirror)
    expected_v, expected_f = merge_meshes(
        (torso.vertices, torso.faces), (trimesh.transform_points(head.vertices, lift),
                                        head.faces),
        (trimesh.transform_points(head.vertices, mirror), head.faces))
    expected = sorted_triangles(to_body(expected_v, "cm", "z")[expected_f])
    files = scene.export(file_type="gltf")
    doc = json.loads(files["model.gltf"])
    doc["cameras"] = [{"type": "perspective", "perspective": {"yfov": 0.8, "znear": 0.1}}]
    doc["nodes"].append({"name": "camera", "camera": 0, "translation": [500.0, 0, 0]})
    doc["scenes"][0]["nodes"].append(len(doc["nodes"]) - 1)
    files["model.gltf"] = json.dumps(doc).encode()
    folder = tmp_path / "gltf"
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    scene.export(tmp_path / "scene.glb")
    for path in (folder / "model.gltf", tmp_path / "scene.glb"):
        scan = load_scan(path)
        assert (scan.unit, scan.up) == ("cm", "z") and len(scan.faces) == len(expected_f)
        np.testing.assert_allclose(sorted_triangles(scan.vertices[scan.faces]), expected,
                                   atol=TOL_M)
        assert scan.summary()["parts"] == 3
        # outward faces everywhere, the mirrored instance included
        centre = to_body(np.array([40.0, 0, 0]), "cm", "z")
        pts, nrm = scan.sample(2000, seed=0)
        near = np.linalg.norm(pts - centre, axis=1) < 0.125
        assert near.sum() > 20
        assert (np.einsum("ij,ij->i", nrm[near], pts[near] - centre) > 0).all()


def test_multi_part_open_and_non_manifold_meshes_load_as_they_are(tmp_path):
    legs = [tube_mesh(0.08, 0.0, 0.9, sections=16, rings=4)]
    legs.append((legs[0][0] + [0.3, 0, 0], legs[0][1]))
    torso = tube_mesh(0.2, 0.9, 1.5, sections=16, rings=4)
    head = sphere_mesh(0.1, subdiv=1, center=(0.15, 0.0, 1.62))
    v, f = merge_meshes(*legs, torso, head)
    fin = np.array([[f[0, 0], f[0, 1], len(v)]])  # a third face on one edge: non-manifold
    v = np.vstack([v, v[f[0, 0]] + [0, 0.05, 0.0]])
    f = np.vstack([f, fin])
    path = tmp_path / "parts.obj"
    trimesh.Trimesh(v * 100, f, process=False).export(path)
    scan = load_scan(path)
    assert (scan.unit, scan.up) == ("cm", "z")
    assert len(scan.faces) == len(f) and len(scan.vertices) == len(v)
    info = scan.summary()
    assert info["parts"] == 4 and info["watertight"] is False
    np.testing.assert_allclose(sorted_triangles(scan.vertices[scan.faces]),
                               sorted_triangles(to_body(v, "m", "z")[f]), atol=TOL_M)
    pts, nrm = scan.sample(300)
    assert_on_surface(scan, pts, nrm)


def test_stl_duplicates_are_merged_and_quads_triangulated(tmp_path):
    box = trimesh.creation.box(extents=(0.4, 1.7, 0.3))
    box.export(tmp_path / "box.stl")
    stl = load_scan(tmp_path / "box.stl")
    assert len(stl.vertices) == 8 and len(stl.faces) == 12
    assert stl.summary()["watertight"] and stl.summary()["parts"] == 1
    quads = "\n".join(f"v {x} {y} {z}" for x, y, z in box.vertices) + "\n"
    # the box's 6 sides as quads, from its triangle pairs
    quads += "f 1 2 4 3\nf 5 7 8 6\nf 1 5 6 2\nf 3 4 8 7\nf 1 3 7 5\nf 2 6 8 4\n"
    (tmp_path / "quads.obj").write_text(quads)
    obj = load_scan(tmp_path / "quads.obj")
    assert len(obj.faces) == 12 and obj.height == pytest.approx(1.7)
    assert obj.summary()["watertight"]


def test_vertex_colours_from_ply_mesh(tmp_path, body_mesh):
    v, f = body_mesh
    rgba = np.random.default_rng(1).integers(0, 256, (len(v), 4)).astype(np.uint8)
    path = tmp_path / "coloured.ply"
    write_ply(path, v, f, colors=rgba)
    scan = load_scan(path)
    assert scan.colors is not None and scan.colors.shape == (len(scan.vertices), 4)
    # merged vertices keep the colour of their first occurrence
    first = {tuple(np.round(p, 5)): c for p, c in zip(v[::-1], rgba[::-1], strict=True)}
    want = np.array([first[tuple(np.round(p, 5))] for p in scan.vertices.astype(np.float64)])
    np.testing.assert_array_equal(scan.colors, want)


# ---------------------------------------------------------------------------- bad scans


def _valid(tmp_path, fmt: str):
    v, f = sphere_mesh(0.85, subdiv=2, center=(0, 0.9, 0))
    return write_mesh(tmp_path / f"valid.{fmt}", v * [0.3, 1, 0.2], f, "cm", "y")


def _truncated(fmt: str):
    def make(tmp_path):
        raw = _valid(tmp_path, fmt).read_bytes()
        path = tmp_path / f"cut.{fmt}"
        path.write_bytes(raw[: int(len(raw) * 0.6)])
        return path
    return make


def _text(ext: str):
    def make(tmp_path):
        path = tmp_path / f"notes.{ext}"
        path.write_text("my scan, version 2\nsee the other folder\n" * 5)
        return path
    return make


def _nan(fmt: str, value: float):
    def make(tmp_path):
        v, f = sphere_mesh(0.85, subdiv=2, center=(0, 0.9, 0))
        v = v * [0.3, 1, 0.2]
        v[7, 1] = value
        with np.errstate(invalid="ignore"):  # trimesh's STL writer takes the face normals
            return write_mesh(tmp_path / f"nan.{fmt}", v, f, "m", "y")
    return make


def _flat(tmp_path):
    v, f = plane_grid(8, 0.25)  # 1.75 m square in z = 0
    path = tmp_path / "plane.ply"
    write_ply(path, v, f)
    return path


def _empty_ply(tmp_path):
    path = tmp_path / "empty.ply"
    trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64)).export(path)
    return path


def _gltf_without_mesh(tmp_path):
    path = tmp_path / "camera.gltf"
    path.write_text(json.dumps({
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "cam", "camera": 0}],
        "cameras": [{"type": "perspective", "perspective": {"yfov": 1.0, "znear": 0.1}}]}))
    return path


def _gltf_missing_buffer(tmp_path):
    v, f = sphere_mesh(0.85, subdiv=2, center=(0, 0.9, 0))
    files = trimesh.Trimesh(v, f).export(file_type="gltf")
    for name, data in files.items():
        if not name.endswith(".bin"):
            (tmp_path / name).write_bytes(data)
    return tmp_path / "model.gltf"


def _stl_header_only(tmp_path):
    path = tmp_path / "header.stl"
    path.write_bytes(b"\0" * 80 + struct.pack("<I", 1000))
    return path


def _folder(tmp_path):
    (tmp_path / "scan.obj").mkdir()
    return tmp_path / "scan.obj"


def _write(name: str, data: bytes):
    def make(tmp_path):
        (tmp_path / name).write_bytes(data)
        return tmp_path / name
    return make


BAD_SCANS = {
    "missing": (lambda tmp_path: tmp_path / "nowhere.obj", "file not found"),
    "folder": (_folder, "not a file"),
    "extension": (_write("scan.fbx", b"Kaydara FBX Binary  \0"), "unknown scan file type"),
    "zero_bytes": (_write("zero.stl", b""), "empty"),
    "empty_ply": (_empty_ply, "no vertex"),
    "empty_obj": (_write("comments.obj", b"# exported by nothing\n"), "no vertices"),
    "nan_obj": (_nan("obj", np.nan), "NaN or infinite"),
    "nan_ply": (_nan("ply", np.nan), "NaN or infinite"),
    "inf_stl": (_nan("stl", np.inf), "NaN or infinite"),
    "text_ply": (_text("ply"), "not a PLY file"),
    "text_stl": (_text("stl"), "not an STL mesh"),
    "text_obj": (_text("obj"), "no mesh or point cloud"),
    "text_glb": (_text("glb"), "not a GLB file"),
    "text_gltf": (_text("gltf"), "not a glTF file"),
    "gltf_no_mesh": (_gltf_without_mesh, "no mesh or point cloud"),
    "gltf_missing_buffer": (_gltf_missing_buffer, "missing"),
    "truncated_ply": (_truncated("ply"), "ends early"),
    "truncated_stl": (_truncated("stl"), "truncated"),
    "truncated_stl_header": (_stl_header_only, "truncated"),
    "truncated_glb": (_truncated("glb"), "truncated"),
    "flat_plane": (_flat, "flat plane"),
    "one_point": (_write("point.obj", b"v 1 2 3\nv 1 2 3\nv 1 2 3\nf 1 2 3\n"),
                  "same point"),
}


@pytest.mark.parametrize("case", sorted(BAD_SCANS))
def test_bad_scan_gives_one_error_naming_the_file(tmp_path, case):
    make, words = BAD_SCANS[case]
    path = make(tmp_path)
    with pytest.raises(FiteError) as exc:
        load_scan(path)
    message = str(exc.value)
    assert message.startswith(str(path)) and words in message, message
    assert exc.value.path == str(path) and "\n" not in message


def test_bad_options_are_refused(tmp_path):
    path = _valid(tmp_path, "ply")
    with pytest.raises(FiteError, match="unit"):
        load_scan(path, unit="inch")
    with pytest.raises(FiteError, match="up axis"):
        load_scan(path, up="x")


def test_sampling_a_mesh_without_area_names_the_file(tmp_path):
    path = tmp_path / "needles.obj"  # thick point set, every triangle degenerate
    path.write_text("v 0 0 0\nv 0.4 0 0\nv 0 1.7 0\nv 0 0 0.3\nf 1 1 2\nf 3 3 4\n")
    scan = load_scan(path)
    with pytest.raises(FiteError, match="no surface to sample") as exc:
        scan.sample(10)
    assert str(path) in str(exc.value)
