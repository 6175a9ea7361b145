import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from fite_core.avatar.config import profile_config
from fite_core.avatar.decode import SubjectState, decode_points, lbs_template
from fite_core.avatar.fit_scan import fit_scan
from fite_core.avatar.model import Avatar
from fite_core.avatar.networks import make_nets
from fite_core.avatar.posmap import PosmapConfig
from fite_core.avatar.train import train_avatar
from fite_core.body.lbs import pose_body, relative_transforms, skin_points
from fite_core.cli import main
from fite_core.data.subject import ScanFrame, SubjectInfo, write_frame, write_subject_info
from fite_core.errors import FiteError
from fite_core.geometry.mesh import (
    face_normals,
    sample_mesh_surface,
    smooth_vertex_values,
    smoothing_step,
)
from fite_core.geometry.ply import read_ply, write_ply
from fite_core.geometry.pointcache import read_pc2, write_pc2
from fite_core.template.package import template_from_body
from tests.helpers import procedural_body


def make_subject(root, body, frames=(4, 2), seed=0, offset=0.01):
    """A subject folder: the posed body, its surface pushed out by ``offset`` as the scan."""
    rng = np.random.default_rng(seed)
    write_subject_info(root, SubjectInfo(name=root.name))
    for split, n in zip(("train", "test"), frames, strict=True):
        for i in range(n):
            pose = rng.normal(0, 0.15, 72).astype(np.float32)
            transl = rng.normal(0, 0.1, 3).astype(np.float32)
            v = pose_body(body, pose, transl).vertices[0].numpy()
            pts, fidx, _ = sample_mesh_surface(v, body.faces, 500, seed=seed * 100 + i)
            nrm = face_normals(v, body.faces)[fidx]
            write_frame(root / split / f"{i:03d}.npz",
                        ScanFrame(str(i), pose, transl, v, body.faces, pts + offset * nrm, nrm))
    return root


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("avatar")
    body = procedural_body(subdivisions=2)
    tpl = template_from_body(body, 400, seed=0)
    tpl.save(root / "tpl.npz")
    subj = make_subject(root / "toy", body)
    cfg = profile_config("tiny")
    train_avatar([subj], [root / "tpl.npz"], root / "run", cfg, progress=False)
    return {"root": root, "body": body, "tpl": root / "tpl.npz", "subj": subj, "cfg": cfg,
            "run": root / "run"}


def test_run_folder_layout(setup):
    run = setup["run"]
    assert (run / "config.toml").exists() and (run / "checkpoint.pt").exists()
    ck = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ck["step"] == setup["cfg"].steps
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert lines[0]["event"] == "start" and lines[-1]["event"] == "done"
    steps = lines[1:-1]
    assert [r["step"] for r in steps] == list(range(1, setup["cfg"].steps + 1))
    assert all({"step", "total", "loss", "time", "epoch", "lambda_n"} <= set(r) for r in steps)


def test_outputs_reproducible_for_a_seed(setup, tmp_path):
    train_avatar([setup["subj"]], [setup["tpl"]], tmp_path / "again", setup["cfg"],
                 progress=False)
    poses = np.random.default_rng(5).normal(0, 0.2, (2, 72))
    transl = np.zeros((2, 3))
    a = Avatar.load(setup["run"]).pose(poses, transl)
    b = Avatar.load(tmp_path / "again").pose(poses, transl)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_resume_equals_uninterrupted_run(setup, tmp_path):
    cfg = setup["cfg"]
    out = tmp_path / "resumed"
    rec = train_avatar([setup["subj"]], [setup["tpl"]], out, cfg, stop_after=3, progress=False)
    assert rec["step"] == 3 and "event" not in rec
    # a stray log line past the checkpoint is dropped on resume
    with open(out / "log.jsonl", "a") as fh:
        fh.write(json.dumps({"step": 99, "total": 6, "loss": 0.0, "time": 0.0}) + "\n")
    train_avatar([setup["subj"]], [setup["tpl"]], out, cfg, progress=False)
    a = torch.load(setup["run"] / "checkpoint.pt", weights_only=True)
    b = torch.load(out / "checkpoint.pt", weights_only=True)
    assert a["step"] == b["step"] == cfg.steps
    for k in a["nets"]:
        assert torch.equal(a["nets"][k], b["nets"][k]), k
    assert torch.equal(a["features"][0], b["features"][0])
    la = [json.loads(x) for x in (setup["run"] / "log.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["event"] for r in lb if "event" in r] == ["start", "resume", "done"]
    assert [r.get("loss") for r in la if r.get("event") != "resume"] == \
        [r.get("loss") for r in lb if r.get("event") != "resume"]
    # another configuration in the same folder is refused
    with pytest.raises(FiteError, match="another configuration"):
        train_avatar([setup["subj"]], [setup["tpl"]], out, profile_config("tiny", seed=3),
                     progress=False)


def test_pose_rejects_bad_input(setup):
    av = Avatar.load(setup["run"])
    with pytest.raises(FiteError, match="poses"):
        av.pose(np.zeros((2, 69)), np.zeros((2, 3)))
    with pytest.raises(FiteError, match="transl"):
        av.pose(np.zeros((2, 72)), np.zeros((3, 3)))
    bad = np.zeros((2, 72))
    bad[1, 7] = np.nan
    with pytest.raises(FiteError, match="non-finite"):
        av.pose(bad, np.zeros((2, 3)))
    with pytest.raises(FiteError, match="non-finite"):
        av.pose_mesh(np.zeros((1, 72)), np.full((1, 3), np.inf))
    with pytest.raises(FiteError):
        av.pose(np.zeros((1, 72)), np.zeros((1, 3)), points=0)
    with pytest.raises(FiteError, match="no checkpoint"):
        Avatar.load(setup["root"])


def test_pose_shapes_budget_and_mesh(setup):
    av = Avatar.load(setup["run"])
    poses = np.random.default_rng(3).normal(0, 0.2, (3, 72))
    transl = np.random.default_rng(4).normal(0, 0.2, (3, 3))
    p, n = av.pose(poses, transl)
    assert p.shape == n.shape == (3, av.num_points, 3) and p.dtype == np.float32
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    # batching over frames changes nothing; a budget is a fixed subset of the same points
    p1, _ = av.pose(poses[1:2], transl[1:2])
    assert np.allclose(p1[0], p[1], atol=1e-5)
    small, _ = av.pose(poses, transl, points=50)
    assert small.shape == (3, 50, 3)
    dist = np.linalg.norm(small[1][:, None] - p[1][None], axis=-1).min(1)
    assert dist.max() < 1e-5
    assert np.array_equal(av.pose(poses, transl, points=50)[0], small)
    mv = av.pose_mesh(poses, transl)
    assert mv.shape == (3, len(av.mesh_vertex_index), 3)
    assert av.mesh_faces.max() == mv.shape[1] - 1
    assert av.posmaps(poses[0]).shape == (4, 3, 32, 32)


def test_output_point_formula(setup):
    """With zero residuals and corrections the output is the LBS-posed template; residuals
    are rotated by the per-point LBS rotation; transl is added; the root rotates rigidly."""
    tpl_path = setup["tpl"]
    from fite_core.template.package import ClothedTemplate

    tpl = ClothedTemplate.load(tpl_path)
    cfg = setup["cfg"]
    torch.manual_seed(0)
    nets = make_nets(cfg).eval()
    st = SubjectState("t", tpl, np.arange(tpl.num_points), PosmapConfig(cfg.resolution),
                      torch.device("cpu"))
    feats = torch.randn(st.num_points, 64) * 0.01
    poses = torch.as_tensor(np.random.default_rng(0).normal(0, 0.3, (2, 72)),
                            dtype=torch.float32)
    transl = torch.tensor([[0.1, 0.2, 0.3], [0.0, -1.0, 0.5]])
    with torch.no_grad():
        nets.correction.linears[-1].weight.zero_()
        nets.correction.linears[-1].bias.zero_()
        nets.decoder.head_w2[0].zero_()
        nets.decoder.head_b2[0].zero_()
        nets.decoder.head_b2[0, 0, 1] = 1.0  # r = (0, 1, 0) -> 0.01 R e_y
        out = decode_points(nets, st, feats, poses, transl)
        t = relative_transforms(poses, torch.as_tensor(tpl.canonical_pose),
                                torch.as_tensor(tpl.body_joints), tpl.parents)
        base = skin_points(torch.as_tensor(tpl.points), torch.as_tensor(tpl.point_weights), t,
                           transl)
        tip = skin_points(torch.as_tensor(tpl.points) + torch.tensor([0.0, 0.01, 0.0]),
                          torch.as_tensor(tpl.point_weights), t, transl)
        assert torch.allclose(out["points"], tip, atol=1e-5)
        lbs_p, _ = lbs_template(st, poses, transl)
        assert torch.allclose(lbs_p, base, atol=1e-5)
        # root rotation rotates the whole output about the root joint
        rot_pose = poses.clone()
        rot_pose[:, :3] = torch.tensor([0.0, math.pi / 2, 0.0])
        zero_root = poses.clone()
        zero_root[:, :3] = 0
        a = decode_points(nets, st, feats, rot_pose, torch.zeros(2, 3))["points"]
        b = decode_points(nets, st, feats, zero_root, torch.zeros(2, 3))["points"]
        j0 = torch.as_tensor(tpl.body_joints[0])
        ry = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
        assert torch.allclose(a, (b - j0) @ ry.T + j0, atol=1e-4)


def test_fit_scan_optimises_only_features(setup, tmp_path):
    body = setup["body"]
    new = make_subject(tmp_path / "new", body, frames=(2, 1), seed=7, offset=0.02)
    rec = fit_scan(setup["run"], new, tmp_path / "fitted", steps=2, progress=False)
    assert rec["event"] == "done" and rec["step"] == 2
    a = torch.load(setup["run"] / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "fitted" / "checkpoint.pt", weights_only=True)
    for k in a["nets"]:
        assert torch.equal(a["nets"][k], b["nets"][k]), k
    assert not torch.equal(a["features"][0], b["features"][0])
    av = Avatar.load(tmp_path / "fitted")
    assert av.subjects == ["new"]
    assert av.pose(np.zeros((1, 72)), np.zeros((1, 3)))[0].shape == (1, av.num_points, 3)


def test_pc2_and_ply_round_trip(tmp_path):
    frames = np.random.default_rng(0).normal(size=(5, 7, 3)).astype(np.float32)
    write_pc2(tmp_path / "a.pc2", frames, start=1.0, sample_rate=1.0)
    assert np.array_equal(read_pc2(tmp_path / "a.pc2"), frames)
    assert (tmp_path / "a.pc2").stat().st_size == 32 + frames.nbytes
    (tmp_path / "bad.pc2").write_bytes(b"POINTCACHE3\0" + bytes(20))
    with pytest.raises(FiteError, match="not a PC2"):
        read_pc2(tmp_path / "bad.pc2")
    with pytest.raises(FiteError, match="non-finite"):
        write_pc2(tmp_path / "n.pc2", np.full((1, 2, 3), np.nan))
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    write_ply(tmp_path / "m.ply", frames[0], faces=faces, normals=frames[1])
    back = read_ply(tmp_path / "m.ply")
    assert np.array_equal(back.vertices, frames[0]) and np.array_equal(back.normals, frames[1])
    assert np.array_equal(back.faces, faces)


def test_cli_animate_eval_bench(setup, tmp_path, capsys):
    out = tmp_path / "anim"
    rc = main(["animate", "--avatar", str(setup["run"]), "--motion", "walk:3", "--out", str(out),
               "--format", "ply,npz,pc2", "--mesh", "--quiet", "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["frames"] == 3
    data = np.load(out / "animation.npz")
    assert np.array_equal(read_pc2(out / "points.pc2"), data["points"])
    assert np.array_equal(read_pc2(out / "mesh.pc2"), data["mesh_vertices"])
    assert len(list(out.glob("points_*.ply"))) == 3
    rc = main(["avatar", "eval", str(setup["run"]), "--subject", str(setup["subj"]), "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["frames"] == 2 and rep["fite"]["d_cham"] > 0 and 0 <= rep["fite"]["s_cos"] <= 1
    assert rep["mesh"]["d_cham"] > 0 and 0 <= rep["mesh"]["s_cos"] <= 1
    assert rc == 0
    from fite_core.bench.avatar import bench_avatar

    rows = bench_avatar(("tiny",), (200,), frames=1, reps=1)
    assert rows[0]["points"] == 200 and rows[0]["decoder_fraction_of_matmul"] > 0
    assert main(["avatar", "train", "--subjects", str(setup["subj"]), "--template",
                 str(setup["tpl"]), "--out", str(tmp_path / "r"), "--profile", "tiny",
                 "--steps", "0"]) == 2


def test_inference_fast_path_matches_module_path():
    """Eval-mode inference folds batch norm into the matmuls and runs softplus in place; it
    must compute what the plain modules compute."""
    cfg = profile_config("tiny")
    torch.manual_seed(1)
    nets = make_nets(cfg)
    nets.train()
    x = torch.randn(64, nets.decoder.in_ch)
    z = torch.randn(64, 64)
    with torch.no_grad():  # give the batch norms non-trivial running statistics
        for _ in range(3):
            nets.decoder(x * 2 + 1)
            nets.correction(z * 3)
    nets.eval()
    with torch.enable_grad():
        slow = nets.decoder(x), nets.correction(z)
    with torch.inference_mode():
        fast = nets.decoder(x), nets.correction(z)
    for a, b in zip((*slow[0], slow[1]), (*fast[0], fast[1]), strict=True):
        assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()


def test_mesh_mask_written_by_training_and_applied(setup, tmp_path, capsys):
    import shutil

    from fite_core.avatar.mesh_mask import (
        MESH_MASK_FILE,
        MeshMaskConfig,
        load_mesh_mask,
        save_mesh_masks,
    )
    from fite_core.geometry.mesh import compact_faces

    assert (setup["run"] / MESH_MASK_FILE).exists()
    assert (setup["run"] / "mesh_mask.toml").exists()
    run = tmp_path / "run"
    shutil.copytree(setup["run"], run)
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
        av.config = dataclasses.replace(av.config, mesh_smooth=0)
    assert np.allclose(masked.pose_mesh(poses, transl), full.pose_mesh(poses, transl)[:, vi],
                       atol=1e-5)
    # smoothing moves only the displacements from plain LBS
    lbs = masked.pose_mesh_lbs(poses, transl)
    rough = masked.pose_mesh(poses, transl)
    masked.config = dataclasses.replace(masked.config, mesh_smooth=10)
    smooth = masked.pose_mesh(poses, transl)
    step = smoothing_step(fk, len(vi))
    assert np.allclose(smooth - lbs, smooth_vertex_values(rough - lbs, step, 10), atol=1e-5)
    # the CLI refits it: loose bounds keep every face, so does a bound nothing meets
    for bound in ("1.0", "1e-6"):
        assert main(["avatar", "mesh-mask", str(run), "--subjects", str(setup["subj"]),
                     "--max-distance", bound, "--json"]) == 0
        rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rep["subjects"][0]["kept"] == len(faces)
        assert load_mesh_mask(run, 0, len(faces)).all()
    assert main(["avatar", "mesh-mask", str(run), "--subjects",
                 f"{setup['subj']},{setup['subj']}"]) == 2


def test_lr_schedule_decays_to_the_floor():
    from fite_core.avatar.losses import LR_FLOOR, lr_factor

    cfg = profile_config("cpu")
    total = cfg.steps
    f = [lr_factor(cfg, s, total) for s in range(total + 1)]
    start = int((1 - cfg.lr_decay) * total)
    assert all(x == 1.0 for x in f[:start + 1])
    assert all(a >= b for a, b in zip(f, f[1:], strict=False))
    assert math.isclose(f[-1], LR_FLOOR)
    assert all(lr_factor(profile_config("paper"), s, 100) == 1.0 for s in range(101))


def test_smooth_vertex_values_keeps_constants_and_flattens_spikes():
    body = procedural_body(subdivisions=1)
    tpl = template_from_body(body, 10, seed=0)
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
