"""FITE-LS: the learned skinning field, its implicit correspondence gradient, pretraining."""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from fite_core.body.lbs import joint_transforms
from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.errors import FiteError
from fite_core.skinning.deformer import deform_jacobian, forward_skin
from fite_core.skinning.learned import (
    LearnedSkinningConfig,
    LearnedSkinningField,
    learned_field_for_body,
    pretrain_on_body,
)
from fite_core.template.correspondences import implicit_correspondences, newton_correspondences

JOINTS = np.array([[0.0, 0.0, 0.0]] + [[0.1 * np.sin(k), 0.05 * k - 0.6, 0.02 * np.cos(k)]
                                       for k in range(1, 24)], dtype=np.float64)


def toy_field(seed: int = 0) -> LearnedSkinningField:
    cfg = LearnedSkinningConfig(width=12, depth=2, softmax_scale=3.0, seed=seed)
    field = LearnedSkinningField(cfg, center=(0.0, -0.3, 0.0), scale=0.6).double()
    with torch.no_grad():  # sharper than the near-uniform init, so weights vary in space
        field.layers[-1].weight.mul_(10.0)
    return field


def toy_transforms(seed: int = 0) -> torch.Tensor:
    pose = torch.as_tensor(np.random.default_rng(seed).normal(0, 0.25, 72))
    t, _ = joint_transforms(pose[None], torch.as_tensor(JOINTS), np.array(SMPL_PARENTS))
    return t[0]


def toy_problem(n: int = 6):
    field, tfs = toy_field(), toy_transforms()
    xc_true = torch.as_tensor(np.random.default_rng(3).uniform(-0.4, 0.4, (n, 3)))
    with torch.no_grad():
        xd = forward_skin(field, xc_true, tfs)
    return field, tfs, xc_true, xd


def test_field_weights_and_gradient():
    field = toy_field()
    x = torch.as_tensor(np.random.default_rng(0).normal(0, 0.3, (5, 3)))
    w = field.query(x)
    assert w.shape == (5, 24)
    assert torch.allclose(w.sum(-1), torch.ones(5, dtype=w.dtype))
    w2, dw = field.query_with_grad(x)
    assert torch.allclose(w, w2) and dw.shape == (5, 24, 3)
    eps = 1e-6
    for a in range(3):
        e = torch.zeros(3, dtype=x.dtype)
        e[a] = eps
        fd = (field.query(x + e) - field.query(x - e)) / (2 * eps)
        assert torch.allclose(dw[..., a], fd, atol=1e-7)
    # the deformer's Jacobian against finite differences
    tfs = toy_transforms()
    j = deform_jacobian(field, x, tfs)
    for a in range(3):
        e = torch.zeros(3, dtype=x.dtype)
        e[a] = eps
        fd = (forward_skin(field, x + e, tfs) - forward_skin(field, x - e, tfs)) / (2 * eps)
        assert torch.allclose(j[..., a], fd, atol=1e-7)


def test_newton_finds_the_root():
    field, tfs, xc_true, xd = toy_problem()
    x, r = newton_correspondences(field, xd, tfs, xc_true + 0.02)
    assert float(r.max()) < 1e-10
    assert torch.allclose(x, xc_true, atol=1e-8)


def test_implicit_gradient_matches_finite_differences():
    field, tfs, xc_true, xd = toy_problem()
    xs, _ = newton_correspondences(field, xd, tfs, xc_true + 0.01)
    coef = torch.as_tensor(np.random.default_rng(5).normal(size=xs.shape))
    xd_var = xd.clone().requires_grad_(True)
    xc = implicit_correspondences(field, xs, xd_var, tfs)
    assert torch.equal(xc.detach(), xs)  # the value is the root itself
    field.zero_grad()
    (coef * xc).sum().backward()

    def objective() -> float:
        x, r = newton_correspondences(field, xd, tfs, xs, tol=1e-14)
        assert float(r.max()) < 1e-12
        return float((coef * x).sum())

    eps = 1e-6
    checked = 0
    for name, p in field.named_parameters():
        flat = p.data.view(-1)
        grad = p.grad.view(-1)
        for i in np.random.default_rng(len(name)).choice(flat.numel(), 3, replace=False):
            old = float(flat[i])
            flat[i] = old + eps
            up = objective()
            flat[i] = old - eps
            down = objective()
            flat[i] = old
            fd = (up - down) / (2 * eps)
            assert float(grad[i]) == pytest.approx(fd, rel=1e-4, abs=1e-8), (name, i)
            checked += abs(fd) > 1e-6
    assert checked >= 3  # the check is not vacuous
    # d xc / d xd = J^{-1}: compare one row against re-solving with a moved target
    k, a = 2, 1
    xd2 = xd.clone()
    xd2[k, a] += eps
    x_up, _ = newton_correspondences(field, xd2, tfs, xs, tol=1e-14)
    xd2[k, a] -= 2 * eps
    x_dn, _ = newton_correspondences(field, xd2, tfs, xs, tol=1e-14)
    fd_row = (coef[k] * (x_up[k] - x_dn[k])).sum() / (2 * eps)
    assert float(xd_var.grad[k, a]) == pytest.approx(float(fd_row), rel=1e-5)


def tube_body() -> BodyModel:
    mesh = trimesh.creation.capsule(height=1.2, radius=0.15, count=[8, 8])
    v = np.asarray(mesh.vertices) + np.array([0.0, 0.0, 0.0])
    v = v[:, [0, 2, 1]]  # capsule axis along y
    d = np.linalg.norm(v[:, None] - JOINTS[None], axis=2)
    w = np.exp(-(d - d.min(1, keepdims=True)) / 0.05)
    w /= w.sum(1, keepdims=True)
    return BodyModel(v, np.asarray(mesh.faces)[:, [0, 2, 1]], w, JOINTS,
                     np.array(SMPL_PARENTS), name="tube")


def test_pretrain_fits_body_weights_and_roundtrip(tmp_path):
    body = tube_body()
    cfg = LearnedSkinningConfig(width=32, depth=2, pretrain_steps=60, pretrain_points=512,
                                pretrain_lr=3e-3, pretrain_noise=0.0)
    field = learned_field_for_body(body, cfg)
    losses = pretrain_on_body(field, body)
    assert len(losses) == 60 and losses[-1] < 0.5 * losses[0]
    path = tmp_path / "ls.npz"
    field.save(path)
    back = LearnedSkinningField.load(path, body=body)
    x = torch.randn(7, 3) * 0.2
    assert torch.allclose(back.query(x), field.query(x).detach())
    assert back.field_id == field.field_id and back.body_id == body.fingerprint()
    other = dataclasses.replace(body, vertices=body.vertices * 1.01)
    with pytest.raises(FiteError, match="another body"):
        LearnedSkinningField.load(path, body=other)
    (tmp_path / "bad.npz").write_text("not a zip")
    with pytest.raises(FiteError, match="bad.npz"):
        LearnedSkinningField.load(tmp_path / "bad.npz")


def make_toy_subject(root, n_train: int = 2):
    """A procedural body posed with small noise as the 'scans' (numpy only)."""
    from fite_core.body.lbs import pose_body
    from fite_core.data.subject import ScanFrame, SubjectInfo, write_frame, write_subject_info
    from fite_core.geometry.mesh import face_normals, sample_mesh_surface
    from tests.helpers import procedural_body

    body = procedural_body(subdivisions=1)
    body.save_npz(root / "body.npz")
    write_subject_info(root, SubjectInfo(name="toy", body="body.npz", outfit="toy"))
    rng = np.random.default_rng(0)
    for i in range(n_train):
        pose = np.zeros(72, np.float32)
        pose[3:] = rng.normal(0, 0.1, 69)
        v = pose_body(body, pose[None]).vertices[0].numpy()
        pc, fi, _ = sample_mesh_surface(v, body.faces, 300, seed=i)
        write_frame(root / "train" / f"walk_{i:04d}.npz",
                    ScanFrame(f"walk_{i:04d}", pose, np.zeros(3), v, body.faces, pc,
                              face_normals(v, body.faces)[fi]))
    return body


def test_train_template_ls_updates_the_field_through_correspondences(tmp_path):
    import json

    from fite_core.skinning.learned import load_learned_field, ls_profile_config
    from fite_core.template.extract import extract_run
    from fite_core.template.train import profile_config
    from fite_core.template.train_ls import train_template_ls

    subj = tmp_path / "subj"
    body = make_toy_subject(subj)
    cfg = profile_config("tiny", steps=3, points_per_frame=48,
                         samples={"n_surface": 80, "n_focus": 0}, eval_frames=0,
                         extract={"low_res": 32, "high_res": 32, "n_points": 200})
    # no pretraining and no body term: any change of the field comes from the occupancy loss
    # through the implicit correspondence gradient
    ls = ls_profile_config("tiny", pretrain_steps=0, lambda_body=0.0, lr=1e-2)
    run = tmp_path / "run"
    res = train_template_ls(subj, run, cfg, ls, progress=False)
    assert res["step"] == 3
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert lines[-1]["event"] == "done" and lines[-1]["step"] == 3
    assert all(np.isfinite(r["loss"]) for r in lines if "bce" in r)
    field = load_learned_field(run, body=body)
    fresh = learned_field_for_body(body, ls)
    moved = max(float((a - b).abs().max()) for a, b in
                zip(field.state_dict().values(), fresh.state_dict().values(), strict=True))
    assert moved > 1e-4
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert set(ckpt) >= {"model", "skinning", "optimizer", "step"} and ckpt["step"] == 3
    tpl, _ = extract_run(run, tmp_path / "tpl.npz", field=field)
    assert tpl.point_weights.shape == (200, 24)
    assert np.allclose(tpl.point_weights.sum(1), 1.0, atol=1e-5)
    # resuming a finished run trains nothing more
    again = train_template_ls(subj, run, None, None, progress=False)
    assert again["step"] == 3


def test_train_template_ls_resumes_and_checks_both_configs(tmp_path):
    from fite_core.runs import RunFolder
    from fite_core.skinning.learned import ls_profile_config
    from fite_core.template.config import profile_config
    from fite_core.template.train_ls import train_template_ls

    subj = tmp_path / "subj"
    make_toy_subject(subj)
    cfg = profile_config("tiny", steps=4, points_per_frame=48, checkpoint_every=2,
                         samples={"n_surface": 80, "n_focus": 0}, eval_frames=0)
    ls = ls_profile_config("tiny", pretrain_steps=5)
    train_template_ls(subj, tmp_path / "straight", cfg, ls, progress=False)

    def stop(step, metrics):
        if step == 3:
            raise KeyboardInterrupt

    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train_template_ls(subj, run, cfg, ls, progress=False, callback=stop)
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 2
    res = train_template_ls(subj, run, None, None, progress=False)
    assert res["step"] == 4
    a, b = RunFolder(tmp_path / "straight"), RunFolder(run)
    assert [(r["step"], r["loss"]) for r in a.step_records()] == \
        [(r["step"], r["loss"]) for r in b.step_records()]
    assert [r.get("event") for r in b.records() if "event" in r] == ["start", "resume", "done"]
    sa = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)
    sb = torch.load(run / "checkpoint.pt", weights_only=True)
    for k in sa["skinning"]:
        assert torch.equal(sa["skinning"][k], sb["skinning"][k]), k
    # another skinning config, or another stage-one config, in the same folder is refused
    with pytest.raises(FiteError, match="field 'skinning_config.lr'"):
        train_template_ls(subj, run, cfg, dataclasses.replace(ls, lr=1e-2), progress=False)
    with pytest.raises(FiteError, match="field 'seed'"):
        train_template_ls(subj, run, dataclasses.replace(cfg, seed=5), ls, progress=False)
