"""Stage one: correspondence search, marching cubes, resumable training, extraction."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fite_core.body.files import load_body
from fite_core.body.lbs import body_in_canonical_pose, canonical_to_posed_transforms, pose_body
from fite_core.cli import main as fite_main
from fite_core.data.subject import ScanFrame, SubjectInfo, write_frame, write_subject_info
from fite_core.errors import FiteError
from fite_core.geometry.mesh import face_normals, is_watertight, mesh_components
from fite_core.geometry.sampling import blocked_fps, farthest_point_sampling
from fite_core.skinning.deformer import forward_skin
from fite_core.skinning.gaussian import JointGaussianField
from fite_core.template.correspondences import (
    TRAIN_INIT_BONES,
    SearchConfig,
    aggregate_occupancy,
    search_correspondences,
)
from fite_core.template.extract import extract_run, grid_mesh, multires_grid, template_info
from fite_core.template.package import ClothedTemplate
from fite_core.template.samples import hand_vertex_mask
from fite_core.template.train import profile_config, train_template


@pytest.fixture(scope="module")
def body():
    return load_body("open")


@pytest.fixture(scope="module")
def field(body):
    return JointGaussianField(body, 0.12)


def _pose(seed: int, scale: float = 0.25) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.zeros(72, np.float32)
    p[3:] = rng.normal(0, scale, 69)
    return p


def _write_subject(root: Path, body, n_train: int = 3, n_test: int = 1,
                   body_file: str = "open") -> Path:
    write_subject_info(root, SubjectInfo(name=root.name, body=body_file))
    for split, n, off in (("train", n_train, 0), ("test", n_test, 100)):
        for i in range(n):
            pose = _pose(off + i, 0.15)
            transl = np.array([0.05 * i, 0.0, -0.03 * i], np.float32)
            v = pose_body(body, pose[None], transl[None]).vertices[0].numpy()
            rng = np.random.default_rng(i)
            fidx = rng.integers(len(body.faces), size=2000)
            pc = v[body.faces[fidx]].mean(1)
            write_frame(root / split / f"{i:04d}.npz",
                        ScanFrame(f"{i:04d}", pose, transl, v, body.faces, pc,
                                  face_normals(v, body.faces)[fidx]))
    return root


def test_broyden_recovers_canonical_points_and_flags_failures(body, field):
    canon = torch.as_tensor(body_in_canonical_pose(body))
    g = torch.Generator().manual_seed(0)
    xc = canon[torch.randint(len(canon), (600,), generator=g)]
    xc = xc + 0.02 * torch.randn(600, 3, generator=g)
    tfs = canonical_to_posed_transforms(body, _pose(3, 0.3))[0]
    transl = torch.tensor([0.2, -0.1, 0.3])
    xd = forward_skin(field, xc, tfs, transl)
    c = search_correspondences(field, xd, tfs, transl, TRAIN_INIT_BONES)
    assert c.xc.shape == (600, len(TRAIN_INIT_BONES), 3)
    assert c.valid.any(1).all()
    err = (c.xc - xc[:, None]).norm(dim=-1)
    one = c.valid.sum(1) == 1  # one root: the mapping is one-to-one there
    assert one.float().mean() > 0.5
    assert err[one][c.valid[one]].max() < 1e-5
    # elsewhere the true canonical point is almost always among the valid roots
    best = torch.where(c.valid, err, torch.full_like(err, 1.0)).min(1).values
    assert (best < 1e-5).float().mean() > 0.95
    # every valid candidate really solves LBS(x_c) = x_d
    flat = c.xc[c.valid]
    rep = xd[:, None].expand_as(c.xc)[c.valid]
    assert (forward_skin(field, flat, tfs, transl) - rep).norm(dim=-1).max() < 2e-5
    # with one Broyden step most searches do not converge; the flags agree with residuals
    short = search_correspondences(field, xd, tfs, transl, TRAIN_INIT_BONES,
                                   SearchConfig(max_steps=1, unique_tol=0.0))
    res = (forward_skin(field, short.xc.reshape(-1, 3), tfs, transl)
           - xd[:, None].expand_as(short.xc).reshape(-1, 3)).norm(dim=-1).reshape(600, -1)
    assert (~short.valid).float().mean() > 0.5
    assert (res[~short.valid] >= 1e-5 * 0.999).all()
    assert (res[short.valid] < 1e-5 * 1.001).all()


def test_aggregation_masks_invalid_candidates():
    logits = torch.tensor([[5.0, -5.0, 9.0], [-3.0, 2.0, 0.0], [1.0, 1.0, 1.0]])
    valid = torch.tensor([[True, True, False], [True, True, True], [False, False, False]])
    mx = aggregate_occupancy(logits, valid, "max")
    sm = aggregate_occupancy(logits, valid, "softmax", 5.0)
    assert torch.allclose(mx, torch.tensor([torch.sigmoid(torch.tensor(5.0)).item(),
                                            torch.sigmoid(torch.tensor(2.0)).item(), 0.0]))
    assert sm[2] == 0.0 and (sm[:2] <= mx[:2] + 1e-6).all() and sm[0] > 0.5
    with pytest.raises(FiteError):
        aggregate_occupancy(logits, valid, "mean")


def test_marching_cubes_of_sphere_has_right_radius():
    center, radius = torch.tensor([0.1, 0.9, -0.05]), 0.37

    def fn(p):
        return 10.0 * (radius - (p - center).norm(dim=-1))

    lo = (center - 0.5).numpy()
    grids = multires_grid(fn, lo, lo + 1.0, coarse_res=16, levels=2)
    assert grids[-1].values.shape == (65, 65, 65)
    assert grids[-1].evaluated < 0.5 * 65 ** 3  # only near the surface
    v, f = grid_mesh(grids[-1])
    r = np.linalg.norm(v - center.numpy(), axis=1)
    assert abs(r.mean() - radius) < 2e-3 and r.std() < 2e-3
    assert is_watertight(f) and mesh_components(f, len(v))[0] == 1
    # outward orientation: positive volume close to the sphere's
    from fite_core.geometry.mesh import signed_volume

    assert abs(signed_volume(v, f) / (4 / 3 * np.pi * radius ** 3) - 1) < 0.02


def test_farthest_point_sampling_spreads_points():
    from fite_core.eval.metrics import uniformity_cv

    pts = torch.rand(4000, 3)
    for sel in (farthest_point_sampling(pts, 500), blocked_fps(pts, 500, blocks=8)):
        assert len(sel) == 500 and len(set(sel.tolist())) == 500
        assert uniformity_cv(pts[sel].numpy()) < 0.6 * uniformity_cv(pts[:500].numpy())


def test_hand_region_from_weights(body):
    mask = hand_vertex_mask(body)
    canon = body_in_canonical_pose(body)
    assert 0 < mask.sum() < 0.35 * len(mask)
    # the hands are the body's lateral extremes in the T-pose
    assert np.abs(canon[mask, 0]).min() > 0.5 * np.abs(canon[:, 0]).max()


def _tiny(**over):
    return profile_config("tiny", **over)


def _losses(run: Path) -> list[tuple[int, float]]:
    out = []
    for line in (run / "log.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if "event" not in rec:
            out.append((rec["step"], rec["loss"]))
    return out


def test_resume_after_interrupt_repeats_the_loss_curve(tmp_path, body, field):
    subj = _write_subject(tmp_path / "subj", body)
    cfg = _tiny(steps=8, checkpoint_every=4)
    straight = train_template(subj, tmp_path / "a", cfg, field=field, progress=False)
    assert straight.step == 8 and straight.iou is not None

    def stop(step, loss):
        if step == 6:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_template(subj, tmp_path / "b", cfg, field=field, progress=False, callback=stop)
    ck = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 4
    resumed = train_template(subj, tmp_path / "b", cfg, field=field, progress=False)
    assert resumed.step == 8
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert [s for s, _ in la] == list(range(1, 9)) == [s for s, _ in lb]
    assert la == lb
    last = json.loads((tmp_path / "b" / "log.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "done"

    # extraction of the tiny run: a closed one-component template package
    tpl, stats = extract_run(tmp_path / "a", tmp_path / "t.npz", n_points=300, field=field)
    back = ClothedTemplate.load(tmp_path / "t.npz")
    info = template_info(back)
    assert info["watertight"] and info["components"] == 1 and info["points"] == 300
    assert back.point_weights.shape == (300, 24) and back.body_id == body.fingerprint()
    assert np.allclose(back.point_weights.sum(1), 1, atol=1e-4)
    assert stats["evaluated"][-1] < stats["dense"][-1]
    assert fite_main(["template", "info", str(tmp_path / "t.npz"), "--json"]) == 0


def test_subject_errors_are_clear(tmp_path, body, field):
    subj = _write_subject(tmp_path / "empty", body, n_train=0)
    with pytest.raises(FiteError, match="no training frames"):
        train_template(subj, tmp_path / "r1", _tiny(), field=field, progress=False)
    other = body.__class__(body.vertices * 1.1, body.faces, body.weights, body.joints * 1.1,
                           body.parents, name="bigger")
    other.save_npz(tmp_path / "bigger.npz")
    subj2 = _write_subject(tmp_path / "mismatch", other, n_train=1, n_test=0,
                           body_file=str(tmp_path / "bigger.npz"))
    with pytest.raises(FiteError, match="another body"):
        train_template(subj2, tmp_path / "r2", _tiny(), field=field, progress=False)
    # a run folder of another configuration is refused, not silently mixed
    subj3 = _write_subject(tmp_path / "ok", body, n_train=1, n_test=0)
    train_template(subj3, tmp_path / "r3", _tiny(steps=2, eval_frames=0), field=field,
                   progress=False)
    with pytest.raises(FiteError, match="another configuration"):
        train_template(subj3, tmp_path / "r3", _tiny(steps=2, network={"width": 16}, eval_frames=0),
                       field=field, progress=False)


def test_feature_grid_network_learns_a_shape_and_starts_as_the_sphere():
    from fite_core.template.network import NetworkConfig, OccupancyNetwork

    torch.manual_seed(0)
    cfg = NetworkConfig(width=32, depth=3, skip_layer=1, weight_norm=False, grid_res=8,
                        grid_levels=2, grid_channels=4)
    net = OccupancyNetwork(cfg)
    plain = OccupancyNetwork(dataclasses.replace(cfg, grid_res=0))
    x = torch.rand(2000, 3) * 2 - 1
    cond = torch.zeros(69)
    # zero grids: the features vanish and the initial shape is the geometric-init sphere
    # (approximately so at this small width), as without a grid
    assert torch.count_nonzero(net.grid_features(x)) == 0
    r = x.norm(dim=-1)
    far = (r - 0.5).abs() > 0.1
    for n in (net, plain):
        inside = n(x, cond) > 0
        assert (inside == (r < 0.5))[far].float().mean() > 0.85
    # a box is learned, with the grid at its own learning rate
    groups = net.param_groups(1e-3)
    assert [g["lr_mult"] for g in groups] == [1.0, cfg.grid_lr_mult]
    opt = torch.optim.Adam(groups)
    target = ((x.abs() < torch.tensor([0.7, 0.3, 0.4])).all(-1)).float()
    for _ in range(150):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x, cond), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc = ((net(x, cond) > 0).float() == target).float().mean()
    assert acc > 0.9
    assert torch.count_nonzero(net.grid_features(x)) > 0
    assert float(net.grid_smoothness().detach()) > 0.0


def test_extraction_condition_modes():
    from fite_core.body.lbs import canonical_pose
    from fite_core.template.extract import extraction_condition
    from fite_core.template.network import pose_condition

    poses = np.stack([_pose(1), _pose(2)])
    assert torch.allclose(extraction_condition("mean", poses),
                          pose_condition(poses).mean(0))
    assert torch.equal(extraction_condition("zero", poses), torch.zeros(69))
    can = extraction_condition("canonical", poses)
    assert can.shape == (69,) and torch.allclose(can, pose_condition(canonical_pose()))
    assert can.abs().max() > 0  # the legs are opened
    with pytest.raises(FiteError, match="condition"):
        extraction_condition("median", poses)


def test_frame_selection_by_motion_and_stable_seeds():
    from fite_core.data.subject import filter_motions
    from fite_core.template.samples import frame_seed

    paths = [Path(f"{m}_{i:04d}.npz") for m in ("run", "squat", "walk") for i in range(3)]
    assert [p.stem for p in filter_motions(paths, ("walk", "run"))] == \
        ["run_0000", "run_0001", "run_0002", "walk_0000", "walk_0001", "walk_0002"]
    assert filter_motions(paths, ()) == paths
    assert frame_seed("walk_0001.npz", 3) == frame_seed("walk_0001.npz", 7)
    assert frame_seed("walk_0001.npz") != frame_seed("walk_0002.npz")
    assert frame_seed("walk_0001.npz", 10_000) >= 10_000


def test_field_switch_trains_and_extracts_with_the_runs_field(tmp_path, body, capsys):
    subj = _write_subject(tmp_path / "subj", body, n_train=2, n_test=0)
    run = tmp_path / "ns"
    assert fite_main(["template", "train", "--subject", str(subj), "--profile", "tiny",
                      "--out", str(run), "--field", "nearest", "--steps", "3", "--quiet",
                      "--json"]) == 0
    from fite_core.template.train import load_run_config

    cfg = load_run_config(run)
    assert cfg.field == "nearest"
    tpl, _ = extract_run(run, tmp_path / "ns.npz", n_points=200)
    assert tpl.field_id.startswith("nearest")  # the run's field, nothing built
    assert not (run / "field.npz").exists()
    capsys.readouterr()
    assert fite_main(["template", "train", "--subject", str(subj), "--profile", "tiny",
                      "--out", str(tmp_path / "bad"), "--field", str(tmp_path / "none.npz"),
                      "--quiet"]) != 0
    err = capsys.readouterr().err
    assert "skinning field not found" in err and "none.npz" in err


def test_bench_template_rows(body):
    from fite_core.bench.template import bench_template

    rows = bench_template(steps=1, threads=1, body=body, frames=2, points=200,
                          fps_sizes=(400,))
    cases = [r["case"] for r in rows]
    assert cases == ["reference", "broyden_train_bones", "broyden_all_bones",
                     "train_iterations", "fps"]
    it = rows[3]
    assert it["its_per_s_cached"] > 0 and it["ref_its_per_s_mlp_128x6_cached"] > 0
    assert rows[1]["valid_fraction"] > 0.5
    assert rows[4]["blocked_cv"] < rows[4]["random_cv"]
