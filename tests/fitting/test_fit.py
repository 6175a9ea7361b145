"""Fitting the body to scans: the inside grid, the losses, a small fit, units and axes."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from fite_core.body.lbs import pose_body
from fite_core.data.scans import load_scan
from fite_core.errors import FiteError
from fite_core.eval.fitting import fit_errors
from fite_core.fitting.fit import (
    ALL_JOINTS,
    ScanFitConfig,
    _BodyModel,
    _limb_search,
    _Objective,
    _optimise,
    fit_scans,
    scan_targets,
    unique_names,
    vertex_normals_batched,
)
from fite_core.fitting.inside import InsideGrid, point_areas
from fite_core.geometry.ply import write_ply
from tests.helpers import sphere_mesh

#: a fit small enough for the test suite (the defaults take 1-2 minutes per scan)
SMALL = dict(scan_points=2500, coarse_points=1200, body_points=1500, yaw_deg=(0.0, 180.0),
             arms=("A",), align_rigid_steps=15, align_pose_steps=25, coarse_steps=60,
             fine_steps=40, limb_steps=10, height_tries=(0.03,), height_steps=10)


def bare_scan(body, path, yaw_deg=30.0, shape="height=0.62,weight=0.3"):
    """A PLY of the open body, shaped and posed (knee and elbow bent, arms lowered), turned
    about the up axis; returns ``(path, true body, pose, transl)``."""
    true = body.shaped(body.shape_space.parse(shape))
    pose = np.zeros(72)
    pose[1] = math.radians(yaw_deg)
    pose[3 * 16 + 2], pose[3 * 17 + 2] = -0.8, 0.8
    pose[3 * 1 + 0], pose[3 * 4 + 0] = -0.5, 0.7
    pose[3 * 19 + 1] = 0.5
    transl = np.array([0.2, 0.01, -0.1])
    v = pose_body(true, pose[None], transl[None]).vertices[0].numpy()
    write_ply(path, v, true.faces)
    return path, true, pose, transl


def test_inside_grid_of_a_mesh_and_of_points():
    v, f = sphere_mesh(0.5, 3)
    grid = InsideGrid.of_mesh(v, f, cell=0.05)
    q = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.75, 0.0, 0.0], [5.0, 0.0, 0.0]])
    w = grid.query(q).numpy()
    assert w[0] == pytest.approx(1.0, abs=0.02) and w[1] == pytest.approx(1.0, abs=0.05)
    assert abs(w[2]) < 0.05 and w[3] == 0.0  # outside, and off the grid
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    pts = InsideGrid.of_points(v, n, point_areas(v), cell=0.05)
    np.testing.assert_allclose(pts.query(q).numpy(), w, atol=0.1)
    area = point_areas(v).sum()
    # an estimate: only relative sizes matter
    assert area == pytest.approx(4 * math.pi * 0.25, rel=0.5)
    qq = q[:2].clone().requires_grad_(True)
    grid.query(qq).sum().backward()
    assert torch.isfinite(qq.grad).all()


def test_inside_term_charges_only_vertices_out_of_the_clothing(tmp_path, open_body):
    """A sphere scan around the pelvis: the body's legs and head stick out of it and pay;
    shrunk inside a big sphere the same body pays nothing."""
    model = _BodyModel(open_body)
    cfg = ScanFitConfig(**SMALL)
    centre = open_body.joints[0]
    terms = {}
    for radius in (0.4, 1.5):
        v, f = sphere_mesh(radius, 3, center=tuple(centre))
        cfg = ScanFitConfig(**dict(SMALL, cell=0.05))
        write_ply(tmp_path / f"s{radius}.ply", v, f)
        scan = load_scan(tmp_path / f"s{radius}.ply", unit="m")
        obj = _Objective(model, scan_targets([scan], cfg), cfg, 1200, None)
        obj.owner = [0]
        verts = model.v0[None]
        normals = vertex_normals_batched(verts, model.faces_t)
        terms[radius] = obj.data_terms(verts, normals, 0.05)["inside"].item()
    assert terms[0.4] > 1.0 and terms[1.5] == 0.0


def test_data_terms_on_two_threads_equal_one(tmp_path, open_body):
    """Several rows (bodies posed differently against two scans) and one row: the pairs found
    on two threads (each search starting its own, or the fit's pool) give the same terms and
    the same gradients, bit for bit, as on one."""
    from fite_core.device import torch_threads

    model = _BodyModel(open_body)
    cfg = ScanFitConfig(**SMALL)
    scans = [load_scan(bare_scan(open_body, tmp_path / f"b{y}.ply", yaw_deg=y)[0])
             for y in (0.0, 40.0)]
    obj = _Objective(model, scan_targets(scans, cfg), cfg, 1200, None)
    rng = np.random.default_rng(0)
    base = model.v0[None].repeat(5, 1, 1)
    offsets = torch.as_tensor(rng.normal(0.0, 0.02, base.shape), dtype=torch.float32)
    for rows in (5, 1):
        obj.owner = [b % 2 for b in range(rows)]
        got = []
        # one thread; two, each search starting its own; two from the fit's own pool
        for threads, pool in ((1, None), (2, None), (2, ThreadPoolExecutor(2))):
            model.search_pool = pool
            verts = (base[:rows] + offsets[:rows]).requires_grad_(True)
            with torch_threads(1):
                normals = vertex_normals_batched(verts, model.faces_t)
            with torch_threads(threads):
                terms = obj.data_terms(verts, normals, 0.05)
            with torch_threads(1):  # torch's own sums differ in the last bit across threads
                sum(t.sum() for t in terms.values()).backward()
            got.append(({k: t.detach() for k, t in terms.items()}, verts.grad))
            if pool is not None:
                pool.shutdown()
        model.search_pool = None
        t1, g1 = got[0]
        assert t1["scan_to_body"].shape == (rows,) and g1.abs().sum() > 0
        for t2, g2 in got[1:]:
            for k in t1:
                assert torch.equal(t1[k], t2[k]), k
            assert torch.equal(g1, g2)


def test_a_fit_starts_its_search_threads_once(tmp_path, open_body, monkeypatch):
    """On two threads, a whole fit's pair searches (hundreds of them) run on one pool opened
    for the fit, not on threads started per search: beside other jobs each start waits for a
    core, which made fits 3x slower."""
    import fite_core.fitting.fit as fit_module
    from fite_core.device import torch_threads

    pools = []

    class CountedPool(ThreadPoolExecutor):
        def __init__(self, *args, **kwargs):
            pools.append(1)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(fit_module, "ThreadPoolExecutor", CountedPool)
    cfg = ScanFitConfig(**dict(SMALL, align_rigid_steps=3, align_pose_steps=3, coarse_steps=4,
                               fine_steps=3, limb_steps=2, height_tries=()))
    scan = load_scan(bare_scan(open_body, tmp_path / "b.ply")[0])
    with torch_threads(2):
        fit_scans(scan_targets([scan], cfg), open_body, cfg)
    assert len(pools) == 1


def test_pairs_are_searched_every_pairs_every_steps_and_scored_as_found(tmp_path, open_body):
    """``_optimise`` searches pairs on steps 0, k, 2k, ... and scores the last ones between;
    terms on pairs passed in equal those found on the spot at the same positions; a pair
    interval below 1 or not an integer is refused by name."""
    model = _BodyModel(open_body)
    cfg = ScanFitConfig(**SMALL)
    obj = _Objective(model, scan_targets([load_scan(bare_scan(open_body, tmp_path / "b.ply")[0])],
                                         cfg), cfg, 1200, None)
    obj.owner = [0]
    pose, transl = torch.zeros(1, 72), torch.zeros(1, 3)
    shape = model.values0.clone()
    verts, normals, _ = model.posed(shape, 1.0, pose, transl)
    fresh = obj.data_terms(verts, normals, 0.05)
    given = obj.data_terms(verts, normals, 0.05, pairs=obj.find_pairs(verts, normals))
    for k in fresh:
        assert torch.equal(fresh[k], given[k]), k
    searches = []
    find = obj.find_pairs
    obj.find_pairs = lambda v, n: searches.append(1) or find(v, n)
    for every, expected in ((1, 7), (3, 3)):  # every step; steps 0, 3 and 6
        searches.clear()
        _optimise(obj, pose.clone(), transl.clone(), shape.clone(), 1.0, 7, (0.05, 0.05),
                  ALL_JOINTS, True, cfg, lambda: None, pairs_every=every)
        assert len(searches) == expected, every
    for bad in (0, "3", 2.5):  # below 1, or not an integer (a TOML "3")
        with pytest.raises(FiteError, match="fine_pairs_every"):
            ScanFitConfig(fine_pairs_every=bad)


def test_a_limb_search_drops_its_worst_candidates_and_keeps_the_others_paths(
        tmp_path, open_body, monkeypatch):
    """A leg search from a straightened leg (the scan's is bent): with ``limb_keep = 2`` the
    rows searched after ``limb_prune_step`` are the two best candidates and the current
    pose's (counted as pair searches), and the pose found is bit for bit the one of the
    search that keeps every candidate (the winner is among those kept, and a kept candidate
    follows the same path); on two threads, from a fit's pool, the same rows are searched.
    Bad pruning values are refused by name."""
    from fite_core.device import torch_threads

    path, true, pose, transl = bare_scan(open_body, tmp_path / "b.ply")
    base = open_body.shaped(open_body.shape_space.default)
    model = _BodyModel(base)
    shape = torch.as_tensor(true.shape_values, dtype=torch.float32)
    start = torch.as_tensor(pose, dtype=torch.float32)[None].clone()
    start[0, 3:6] = 0.0   # the left hip
    start[0, 12:15] = 0.0  # the left knee
    searched = []
    row_pairs = _Objective._row_pairs
    monkeypatch.setattr(_Objective, "_row_pairs",
                        lambda self, *a, **k: searched.append(1) or row_pairs(self, *a, **k))
    found, counts = [], []
    # every candidate, one thread; pruned, one thread; pruned, two threads from a fit's pool
    for keep, threads in ((0, 1), (2, 1), (2, 2)):
        cfg = ScanFitConfig(**dict(SMALL, limb_steps=8, limb_keep=keep, limb_prune_step=3))
        targets = scan_targets([load_scan(path)], cfg)
        searched.clear()
        model.search_pool = ThreadPoolExecutor(2) if threads > 1 else None
        with torch_threads(threads):
            p, t, score = _limb_search(model, targets, cfg, "L_leg", start.clone(),
                                       torch.as_tensor(transl, dtype=torch.float32)[None],
                                       shape, 1.0, (0.1, 0.05), lambda: None)
        if model.search_pool is not None:
            model.search_pool.shutdown()
        found.append((p, t, score))
        counts.append(len(searched))
    model.search_pool = None
    n = 9  # the current pose and 8 variants
    # all n for 3 steps and the ranking, then 5 steps and the final ranking of the two best
    # and the current pose (two rows where that is one of the two)
    assert counts[0] == 9 * n and counts[1] - 4 * n in (6 * 2, 6 * 3)
    assert counts[2] == counts[1]
    for a, b, c in zip(*found, strict=True):
        assert torch.equal(a, b)
        torch.testing.assert_close(c, b, rtol=0, atol=1e-4)  # torch's sums on two threads
    assert float(found[0][0][0, 3:15].abs().sum()) > 0.3  # the straightened leg moved
    for bad in (dict(limb_keep=-1), dict(limb_prune_step=0)):
        with pytest.raises(FiteError, match="limb_keep/limb_prune_step"):
            ScanFitConfig(**bad)


def test_a_small_fit_recovers_pose_and_shape(tmp_path, open_body):
    path, true, pose, transl = bare_scan(open_body, tmp_path / "bare.ply")
    cfg = ScanFitConfig(**SMALL)
    res = fit_scans(scan_targets([load_scan(path)], cfg), open_body, cfg)
    err = fit_errors(res.body, res.poses[0], res.transls[0], true, pose, transl, samples=4000)
    assert err["surface_m"] < 0.015 and err["joint_m"] < 0.03
    # this small schedule leaves the body about 4 cm short; the defaults: docs/results.md
    assert abs(err["height_m"]) < 0.05 and res.scale == 1.0
    assert res.scans[0].mean_scan_to_body_m < 0.015
    assert res.body.shape_dict()["height"] > 0.55  # taller than the default
    np.testing.assert_array_equal(res.body.weights, open_body.weights)


def test_same_scan_in_centimetres_z_up_as_obj_ply_glb_gives_the_same_fit(tmp_path, open_body):
    import trimesh

    path, true, _, _ = bare_scan(open_body, tmp_path / "m.ply", yaw_deg=-20.0)
    scan_m = load_scan(path)
    v = scan_m.vertices.astype(np.float64)
    cm_z_up = np.stack([v[:, 0], -v[:, 2], v[:, 1]], 1) * 100.0
    mesh = trimesh.Trimesh(cm_z_up, true.faces, process=False)
    files = []
    for ext in ("obj", "ply", "glb"):
        files.append(tmp_path / f"cm.{ext}")
        mesh.export(files[-1])
    cfg = ScanFitConfig(**dict(SMALL, coarse_steps=10, fine_steps=10))
    fits = []
    for p in files:
        scan = load_scan(p)
        assert (scan.unit, scan.up) == ("cm", "z")
        np.testing.assert_allclose(scan.vertices, scan_m.vertices, atol=1e-4)
        fits.append(fit_scans(scan_targets([scan], cfg), open_body, cfg))
    for other in fits[1:]:
        np.testing.assert_allclose(other.poses, fits[0].poses, atol=2e-3)
        np.testing.assert_allclose(other.transls, fits[0].transls, atol=2e-3)
        np.testing.assert_allclose(other.shape, fits[0].shape, atol=2e-3)


def test_fitting_needs_normals_on_a_point_cloud_and_a_shape_space(tmp_path, open_body):
    pts = np.random.default_rng(0).normal(size=(500, 3)) * [0.2, 0.8, 0.15] + [0, 0.9, 0]
    write_ply(tmp_path / "cloud.ply", pts.astype(np.float32))
    with pytest.raises(FiteError, match=r"cloud.ply.*point cloud needs normals"):
        scan_targets([load_scan(tmp_path / "cloud.ply", unit="m")], ScanFitConfig(**SMALL))
    with pytest.raises(FiteError, match="no scans"):
        fit_scans([], open_body, ScanFitConfig(**SMALL))
    with pytest.raises(FiteError, match="arms"):
        ScanFitConfig(arms=("sideways",))


def test_unique_names():
    assert unique_names(["a/x.ply", "b/x.obj", "y.glb", "c/x.stl"]) == ["x", "x_2", "y", "x_3"]
