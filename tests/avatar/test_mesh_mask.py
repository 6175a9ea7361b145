"""The mesh mask: which template faces the avatar's mesh keeps, its file, its use."""

import dataclasses
import shutil

import numpy as np
import pytest

from fite_core.avatar.mesh_mask import (
    MESH_MASK_FILE,
    MeshMaskConfig,
    fit_face_mask,
    load_mesh_mask,
    save_mesh_masks,
)
from fite_core.avatar.model import Avatar
from fite_core.errors import FiteError
from fite_core.fileio import save_npz_atomic
from fite_core.geometry.mesh import (
    MeshSmoother,
    compact_faces,
    face_components,
    face_normals,
)
from tests.helpers import plane_grid


def test_stretched_and_off_scan_faces_are_dropped():
    v, f = plane_grid()
    scan = v + np.array([0.0, 0.0, 0.001])  # the scan hugs the mesh
    posed = v.copy()
    posed[0] += np.array([-0.05, -0.05, 0.0])  # corner vertex dragged away: its face stretches
    cfg = MeshMaskConfig(max_stretch=2.0, max_distance=0.02, min_hole_area=0.0)
    keep = fit_face_mask(v, f, [posed] * 3, [scan] * 3, cfg)
    uses_corner = (f == 0).any(1)
    assert not keep[uses_corner].any() and keep[~uses_corner].all()
    # faces over a part the scan lacks are dropped
    far = v.copy()
    far[:, 2] += (v[:, 0] > 0.035) * 0.05
    keep = fit_face_mask(v, f, [far], [scan], cfg)
    off = (v[f][:, :, 0] > 0.035).any(1)
    assert not keep[off].any() and keep[~off].all()
    # faces that fold against their plain-LBS copy are dropped
    tilted = v.copy()
    tilted[:, 2] += np.maximum(v[:, 0] - 0.035, 0) * 10
    cos = (face_normals(v, f) * face_normals(tilted, f)).sum(1)
    keep = fit_face_mask(v, f, [v], [scan], cfg, skinned=[tilted])
    assert 0 < (~keep).sum() < len(f) and np.array_equal(keep, cos >= cfg.min_normal_dot)
    # a fit that would drop most of the surface keeps it all
    assert fit_face_mask(v, f, [v + [0, 0, 1.0]], [scan], cfg).all()
    with pytest.raises(FiteError, match="one scan per posed frame"):
        fit_face_mask(v, f, [v, v], [scan], cfg)


def test_mesh_mask_file_round_trip_and_errors(tmp_path):
    keep = np.array([True, False, True])
    save_mesh_masks(tmp_path, [keep], MeshMaskConfig())
    assert np.array_equal(load_mesh_mask(tmp_path, 0, 3), keep)
    assert load_mesh_mask(tmp_path / "none", 0, 3) is None
    with pytest.raises(FiteError, match="keep_0"):
        load_mesh_mask(tmp_path, 0, 4)
    with pytest.raises(FiteError, match="keep_1"):
        load_mesh_mask(tmp_path, 1, 3)
    save_mesh_masks(tmp_path, [np.zeros(3, bool)], MeshMaskConfig())
    with pytest.raises(FiteError, match="keeps no face"):
        load_mesh_mask(tmp_path, 0, 3)
    save_npz_atomic(tmp_path / "mesh_mask.npz", format=np.array("other"), keep_0=keep)
    with pytest.raises(FiteError, match="not a mesh mask"):
        load_mesh_mask(tmp_path, 0, 3)


def test_small_dropped_regions_are_kept_as_no_holes():
    """A 20 x 20 cm sheet with 1 cm cells: one face off the scan in the middle (a speck) and
    a 5 cm strip along an edge (a cap). Only the strip goes."""
    v, f = plane_grid(21, 0.01)
    scan = v.copy()
    posed = v.copy()
    posed[:, 2] += (v[:, 0] > 0.145) * 0.05  # the strip leaves the scan
    centre = np.flatnonzero(np.isclose(v[:, 0], 0.10) & np.isclose(v[:, 1], 0.10))[0]
    posed[centre, 2] += 0.05  # one vertex: its six faces leave the scan
    strip = (v[f][:, :, 0] > 0.145).any(1)
    speck = (f == centre).any(1)
    cfg = MeshMaskConfig(min_hole_area=0.0)
    keep = fit_face_mask(v, f, [posed], [scan], cfg)
    assert not keep[strip | speck].any() and keep[~(strip | speck)].all()
    keep = fit_face_mask(v, f, [posed], [scan], MeshMaskConfig(min_hole_area=5e-4))
    assert not keep[strip].any() and keep[~strip].all()
    labels = face_components(f[speck | strip])
    assert len(np.unique(labels)) == 2


def test_mesh_mask_written_by_training_and_applied(tiny_avatar, tmp_path):
    assert (tiny_avatar.run / MESH_MASK_FILE).exists()
    assert (tiny_avatar.run / "mesh_mask.toml").exists()
    run = tmp_path / "run"
    shutil.copytree(tiny_avatar.run, run)
    full = Avatar.load(run, mesh_mask=False)
    faces = np.asarray(full.template.mesh_faces)
    assert np.array_equal(full.mesh_faces, faces)
    keep = np.random.default_rng(0).random(len(faces)) < 0.7
    save_mesh_masks(run, [keep], MeshMaskConfig())
    masked = Avatar.load(run)
    vi, fk = compact_faces(faces, keep, len(full.template.mesh_vertices))
    assert np.array_equal(masked.mesh_vertex_index, vi) and np.array_equal(masked.mesh_faces, fk)
    assert np.array_equal(vi[fk], faces[keep])  # the same triangles, renumbered
    poses = np.random.default_rng(8).normal(0, 0.2, (2, 72))
    transl = np.zeros((2, 3))
    for av in (full, masked):  # the decoder alone (smoothing sees each mesh's own edges)
        av.config = dataclasses.replace(av.config, mesh_smooth_length=0.0)
    assert np.allclose(masked.pose_mesh(poses, transl), full.pose_mesh(poses, transl)[:, vi],
                       atol=1e-5)
    # smoothing moves only the displacements from plain LBS
    lbs = masked.pose_mesh_lbs(poses, transl)
    rough = masked.pose_mesh(poses, transl)
    masked.config = dataclasses.replace(masked.config, mesh_smooth_length=0.04)
    smooth, lbs_too = masked.pose_mesh_and_lbs(poses, transl)
    assert np.array_equal(lbs_too, lbs)
    smoother = MeshSmoother(np.asarray(masked.template.mesh_vertices)[vi], fk, 0.04)
    assert np.allclose(smooth - lbs, smoother(rough - lbs), atol=1e-5)
    assert not np.allclose(smooth, rough, atol=1e-4)
