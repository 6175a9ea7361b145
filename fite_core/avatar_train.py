"""Stage-two training (paper A.4), novel-scan fitting (A.6) and evaluation.

Losses per frame (model points ``x`` with normals ``n``; scan points ``s`` with normals
``m``; nearest pairs found without gradient (k-d tree on CPU, chunked distances on CUDA),
gradients through the chosen pairs):

    L = lambda_p (mean_s |s - x(s)|^2 + mean_x ((x - s(x)) . m(x))^2)
      + lambda_n mean_x |n - m(x)|_1 + lambda_c mean |0.005 C(z)|^2
      + lambda_r mean |0.01 r|^2 + lambda_g mean z^2

Every random choice of step ``k`` (batch order, scan subsets) derives from ``(seed, k)``, so a
run resumed from its checkpoint reproduces the uninterrupted run exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.avatar import (
    CHECKPOINT_FORMAT,
    AvatarConfig,
    SubjectState,
    _device,
    build_from_checkpoint,
    decode_points,
    idw_features,
    load_checkpoint,
    make_nets,
    model_point_index,
)
from fite_core.avatar_nets import GEOM_CHANNELS
from fite_core.errors import FiteError
from fite_core.fileio import (
    atomic_path,
    config_from_dict,
    load_config,
    read_log_upto,
    save_config,
)
from fite_core.posmap import PosmapConfig
from fite_core.template import ClothedTemplate


@dataclasses.dataclass
class SubjectFrames:
    """A subject's training frames held in memory: ``poses [F,72]``, ``transl [F,3]``,
    ``points [F,N,3]``, ``normals [F,N,3]`` (float32 numpy)."""

    name: str
    poses: np.ndarray
    transl: np.ndarray
    points: np.ndarray
    normals: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])


def load_subject_frames(root: str | Path, split: str = "train") -> SubjectFrames:
    """Read a subject folder's ``split`` (interface 5) into a :class:`SubjectFrames`."""
    from fite_core.scans import open_subject

    subj = open_subject(root)
    frames = list(subj.frames(split))
    if not frames:
        raise FiteError("no frames", path=Path(root) / split, expected="*.npz frame files",
                        found="none")
    return SubjectFrames(
        subj.info.name, np.stack([f.pose for f in frames]), np.stack([f.transl for f in frames]),
        np.stack([f.scan_pc for f in frames]), np.stack([f.scan_n for f in frames]))


# ------------------------------------------------------------------- losses


def nearest(src: torch.Tensor, dst: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Index ``[M]`` of the nearest ``dst [N,3]`` point to each ``src [M,3]`` (no gradient)."""
    if src.device.type == "cpu":
        from scipy.spatial import cKDTree

        _, idx = cKDTree(dst.detach().numpy()).query(src.detach().numpy(), k=1)
        return torch.as_tensor(idx, dtype=torch.int64)
    with torch.no_grad():
        return torch.cat([torch.cdist(src[i:i + chunk], dst).argmin(1)
                          for i in range(0, src.shape[0], chunk)])


def frame_losses(pred: torch.Tensor, pred_n: torch.Tensor, gt: torch.Tensor, gt_n: torch.Tensor
                 ) -> dict[str, torch.Tensor]:
    """Chamfer terms and the normal term for one frame: ``pred [N,3]``, ``gt [M,3]``."""
    i_s2m = nearest(gt, pred).to(pred.device)
    i_m2s = nearest(pred, gt).to(pred.device)
    s2m = ((gt - pred[i_s2m]) ** 2).sum(-1).mean()
    m = gt_n[i_m2s]
    m2s = (((pred - gt[i_m2s]) * m).sum(-1) ** 2).mean()
    normal = (pred_n - m).abs().sum(-1).mean()
    return {"s2m": s2m, "m2s": m2s, "normal": normal}


LR_FLOOR = 0.05


def lr_factor(config: AvatarConfig, step: int, total: int) -> float:
    """The learning-rate multiplier at ``step`` of ``total``: 1, then over the final
    ``config.lr_decay`` of training a half cosine down to :data:`LR_FLOOR`."""
    start = (1.0 - config.lr_decay) * total
    if config.lr_decay <= 0 or step < start or total <= 0:
        return 1.0
    t = min(1.0, (step - start) / max(total - start, 1e-9))
    return LR_FLOOR + (1.0 - LR_FLOOR) * 0.5 * (1.0 + math.cos(math.pi * t))


def lambda_n_at(config: AvatarConfig, step: int, total: int) -> float:
    return config.lambda_n if step >= config.normal_start * total else config.lambda_n_early


def batch_loss(config: AvatarConfig, out: dict[str, torch.Tensor], feats: torch.Tensor,
               gt: torch.Tensor, gt_n: torch.Tensor, lam_n: float
               ) -> tuple[torch.Tensor, dict[str, float]]:
    terms = [frame_losses(out["points"][b], out["normals"][b], gt[b], gt_n[b])
             for b in range(gt.shape[0])]
    s2m = torch.stack([t["s2m"] for t in terms]).mean()
    m2s = torch.stack([t["m2s"] for t in terms]).mean()
    normal = torch.stack([t["normal"] for t in terms]).mean()
    reg_r = (out["offset"] ** 2).sum(-1).mean()
    reg_c = (out["correction"] ** 2).sum(-1).mean()
    reg_g = (feats ** 2).mean()
    loss = (config.lambda_p * (s2m + m2s) + lam_n * normal + config.lambda_c_reg * reg_c
            + config.lambda_r_reg * reg_r + config.lambda_g_reg * reg_g)
    parts = {"s2m": s2m.item(), "m2s": m2s.item(), "normal": normal.item(),
             "reg_r": reg_r.item(), "reg_c": reg_c.item(), "reg_g": reg_g.item()}
    return loss, parts


# ------------------------------------------------------------------- schedule


def epoch_batches(sizes: list[int], batch: int, seed: int, epoch: int
                  ) -> list[tuple[int, np.ndarray]]:
    """The batches of one epoch: ``(subject, frame indices)``, single-subject, shuffled."""
    rng = np.random.default_rng([seed, 1, epoch])
    out = []
    for s, n in enumerate(sizes):
        perm = rng.permutation(n)
        out += [(s, perm[i:i + batch]) for i in range(0, n, batch)]
    order = rng.permutation(len(out))
    return [out[i] for i in order]


def batches_per_epoch(sizes: list[int], batch: int) -> int:
    return sum(-(-n // batch) for n in sizes)


def total_steps(config: AvatarConfig, sizes: list[int]) -> int:
    if config.steps > 0:
        return int(config.steps)
    return int(config.epochs) * batches_per_epoch(sizes, config.batch_size)


# ------------------------------------------------------------------- run folder


def _log(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(record) + "\n")


def _trim_log(path: Path, step: int) -> None:
    """Drop log lines written after the checkpoint being resumed from."""
    if not path.exists():
        return
    keep = read_log_upto(path, step)
    with atomic_path(path) as tmp:
        tmp.write_text("".join(x + "\n" for x in keep), "utf-8")


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


class Trainer:
    """Holds a model under training: networks, per-subject features, optimiser."""

    def __init__(self, config: AvatarConfig, run_dir: Path, subjects: list[dict[str, str]],
                 templates: list[ClothedTemplate], device: torch.device,
                 train_networks: bool = True) -> None:
        self.config = config
        self.run_dir = run_dir
        self.subjects = subjects
        self.device = device
        self.train_networks = train_networks
        torch.manual_seed(config.seed)
        self.nets = make_nets(config).to(device)
        pm_cfg = PosmapConfig(resolution=config.resolution)
        self.states = []
        self.features = torch.nn.ParameterList()
        gen = torch.Generator().manual_seed(config.seed)
        for info, tpl in zip(subjects, templates, strict=True):
            idx = model_point_index(tpl, config.num_points, config.seed)
            self.states.append(SubjectState(info["name"], tpl, idx, pm_cfg, device))
            f = torch.randn(len(idx), GEOM_CHANNELS, generator=gen) * config.feature_init_std
            self.features.append(torch.nn.Parameter(f.to(device)))
        self.make_optimizer()
        self.step = 0
        self.elapsed = 0.0

    def make_optimizer(self) -> None:
        groups = [{"params": list(self.features.parameters()), "lr": self.config.lr_feat}]
        if self.train_networks:
            groups.insert(0, {"params": list(self.nets.parameters()), "lr": self.config.lr_net})
        else:
            for p in self.nets.parameters():
                p.requires_grad_(False)
        self.base_lrs = [float(g["lr"]) for g in groups]  # what lr_factor scales each step
        self.optim = torch.optim.Adam(groups)

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT, "step": self.step, "elapsed": self.elapsed,
            "config": dataclasses.asdict(self.config), "subjects": self.subjects,
            "nets": self.nets.state_dict(), "optim": self.optim.state_dict(),
            "features": [f.detach().cpu() for f in self.features],
            "point_index": [torch.as_tensor(s.point_index) for s in self.states],
            "torch_rng": torch.get_rng_state(), "train_networks": self.train_networks,
        }

    def load_state(self, ck: dict[str, Any]) -> None:
        self.nets.load_state_dict(ck["nets"])
        with torch.no_grad():
            for f, g in zip(self.features, ck["features"], strict=True):
                if f.shape != g.shape:
                    raise FiteError("checkpoint features do not match the run", field="features",
                                    expected=str(list(f.shape)), found=str(list(g.shape)))
                f.copy_(g.to(self.device))
        self.optim.load_state_dict(ck["optim"])
        self.step = int(ck["step"])
        self.elapsed = float(ck.get("elapsed", 0.0))
        torch.set_rng_state(ck["torch_rng"])

    def train_step(self, data: list[SubjectFrames], s: int, frames: np.ndarray, total: int
                   ) -> dict[str, float]:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, 2, self.step])
        d = data[s]
        gt = d.points[frames]
        gt_n = d.normals[frames]
        if 0 < cfg.scan_points < gt.shape[1]:
            sel = rng.choice(gt.shape[1], size=cfg.scan_points, replace=False)
            gt, gt_n = gt[:, sel], gt_n[:, sel]
        dev = self.device
        self.nets.train(self.train_networks)
        poses = torch.as_tensor(d.poses[frames], device=dev)
        transl = torch.as_tensor(d.transl[frames], device=dev)
        out = decode_points(self.nets, self.states[s], self.features[s], poses, transl)
        lam_n = lambda_n_at(cfg, self.step, total)
        loss, parts = batch_loss(cfg, out, self.features[s], torch.as_tensor(gt, device=dev),
                                 torch.as_tensor(gt_n, device=dev), lam_n)
        if not torch.isfinite(loss):
            raise FiteError("training diverged (non-finite loss)", path=self.run_dir,
                            field="loss", found=str(loss.item()), expected="a finite loss")
        factor = lr_factor(cfg, self.step, total)
        for group, base in zip(self.optim.param_groups, self.base_lrs, strict=True):
            group["lr"] = base * factor
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        self.step += 1
        return {"loss": loss.item(), **parts, "lambda_n": lam_n}


def _copy_templates(run_dir: Path, template_paths: list[Path], names: list[str]) -> list[str]:
    rel = []
    (run_dir / "templates").mkdir(parents=True, exist_ok=True)
    for i, (p, name) in enumerate(zip(template_paths, names, strict=True)):
        dst = run_dir / "templates" / f"{i}_{name}.npz"
        tpl = ClothedTemplate.load(p)
        if not dst.exists():
            tpl.save(dst)
        rel.append(str(dst.relative_to(run_dir)))
    return rel


def run_training(
    trainer: Trainer,
    data: list[SubjectFrames],
    stop_after: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train from ``trainer.step`` to the end (or to ``stop_after`` steps), checkpointing and
    logging into the run folder. Returns the final log record."""
    from fite_core.cli.common import progress as bar

    cfg = trainer.config
    run_dir = trainer.run_dir
    sizes = [d.num_frames for d in data]
    total = total_steps(cfg, sizes)
    per_epoch = batches_per_epoch(sizes, cfg.batch_size)
    log_path = run_dir / "log.jsonl"
    ck_path = run_dir / "checkpoint.pt"
    end = total if stop_after is None else min(total, stop_after)
    t_start = time.perf_counter() - trainer.elapsed
    last: dict[str, Any] = {}
    epoch_cache: dict[int, list[tuple[int, np.ndarray]]] = {}
    for _ in bar(range(trainer.step, end), desc="avatar", total=end - trainer.step,
                 quiet=not progress):
        epoch, pos = divmod(trainer.step, per_epoch)
        if epoch not in epoch_cache:
            epoch_cache = {epoch: epoch_batches(sizes, cfg.batch_size, cfg.seed, epoch)}
        s, frames = epoch_cache[epoch][pos]
        parts = trainer.train_step(data, s, frames, total)
        trainer.elapsed = time.perf_counter() - t_start
        last = {"step": trainer.step, "total": total, "time": round(trainer.elapsed, 3),
                "epoch": epoch, **{k: float(v) for k, v in parts.items()}}
        if trainer.step % max(cfg.log_every, 1) == 0 or trainer.step == end:
            _log(log_path, last)
        if trainer.step % max(cfg.checkpoint_every, 1) == 0 or trainer.step == end:
            save_checkpoint(ck_path, trainer.state_dict())
    if trainer.step >= total:
        done = {"event": "done", "step": trainer.step, "total": total,
                "time": round(trainer.elapsed, 3), "loss": last.get("loss")}
        _log(log_path, done)
        return done
    return last


def _open_run(run_dir: Path, config: AvatarConfig, subjects: list[dict[str, str]],
              template_paths: list[Path], device: torch.device, train_networks: bool,
              resume: bool) -> Trainer:
    ck_path = run_dir / "checkpoint.pt"
    if resume and ck_path.exists():
        old = load_config(AvatarConfig, run_dir / "config.toml")
        if dataclasses.asdict(old) != dataclasses.asdict(config):
            diff = [k for k, v in dataclasses.asdict(config).items()
                    if dataclasses.asdict(old)[k] != v]
            raise FiteError("the run folder was started with another configuration (use a new "
                            "--out or delete it)", path=run_dir / "config.toml", field=diff[0],
                            expected=str(getattr(old, diff[0])),
                            found=str(getattr(config, diff[0])))
    run_dir.mkdir(parents=True, exist_ok=True)
    rel = _copy_templates(run_dir, template_paths, [s["name"] for s in subjects])
    for s, r in zip(subjects, rel, strict=True):
        s["template"] = r
    templates = [ClothedTemplate.load(run_dir / r) for r in rel]
    trainer = Trainer(config, run_dir, subjects, templates, device, train_networks)
    if resume and ck_path.exists():
        ck = load_checkpoint(ck_path)
        trainer.load_state(ck)
        _trim_log(run_dir / "log.jsonl", trainer.step)
    else:
        (run_dir / "log.jsonl").unlink(missing_ok=True)
    save_config(config, run_dir / "config.toml")
    return trainer


def train_avatar(
    subject_dirs: list[str | Path],
    template_paths: list[str | Path],
    out: str | Path,
    config: AvatarConfig,
    stop_after: int | None = None,
    resume: bool = True,
    device: str | torch.device | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train a (multi-subject) avatar into the run folder ``out``; resumes when ``out`` holds
    a checkpoint of the same configuration. One template per subject (or one for all)."""
    if len(template_paths) == 1 and len(subject_dirs) > 1:
        template_paths = list(template_paths) * len(subject_dirs)
    if len(template_paths) != len(subject_dirs):
        raise FiteError("one template per subject", field="--template",
                        expected=f"{len(subject_dirs)} templates", found=str(len(template_paths)))
    data = [load_subject_frames(d, "train") for d in subject_dirs]
    subjects = [{"name": d.name, "root": str(Path(p).resolve())}
                for d, p in zip(data, subject_dirs, strict=True)]
    trainer = _open_run(Path(out), config, subjects, [Path(p) for p in template_paths],
                        _device(device), True, resume)
    return finish_run(Path(out), run_training(trainer, data, stop_after, progress), data, device)


def finish_run(run_dir: Path, last: dict[str, Any], data: list[SubjectFrames],
               device: str | torch.device | None) -> dict[str, Any]:
    """After the final step: fit the mesh mask (:mod:`fite_core.avatar_mesh`) unless the run
    folder has one. ``last`` is :func:`run_training`'s record, returned."""
    from fite_core.avatar_mesh import MESH_MASK_FILE, fit_mesh_masks

    if last.get("event") == "done" and not (run_dir / MESH_MASK_FILE).exists():
        fit_mesh_masks(run_dir, data, device=device)
    return last


def fit_scan(
    avatar_run: str | Path,
    scans: str | Path,
    out: str | Path,
    template: str | Path | None = None,
    steps: int | None = None,
    device: str | torch.device | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Novel scan animation (A.6): features of the new subject's template points initialised
    from the trained model (kNN k=16 inverse distance from each subject's points, averaged
    over subjects), then only the features are optimised against the new scans."""
    avatar_run = Path(avatar_run)
    config = load_config(AvatarConfig, avatar_run / "config.toml")
    if steps is not None:
        config = dataclasses.replace(config, steps=int(steps))
    dev = _device(device)
    ck = load_checkpoint(avatar_run / "checkpoint.pt")
    nets, states, feats = build_from_checkpoint(avatar_run, config, ck, dev)
    tpl_path = Path(template) if template is not None else avatar_run / ck["subjects"][0][
        "template"]
    data = [load_subject_frames(scans, "train")]
    subjects = [{"name": data[0].name, "root": str(Path(scans).resolve())}]
    out = Path(out)
    fresh = not (out / "checkpoint.pt").exists()
    trainer = _open_run(out, config, subjects, [tpl_path], dev, False, True)
    if fresh:
        trainer.nets.load_state_dict(nets.state_dict())
        dst = trainer.states[0].points_np
        init = np.mean([idw_features(st.points_np, f.cpu().numpy(), dst, k=16)
                        for st, f in zip(states, feats, strict=True)], axis=0)
        with torch.no_grad():
            trainer.features[0].copy_(torch.as_tensor(init, device=dev))
        trainer.make_optimizer()
    return finish_run(out, run_training(trainer, data, None, progress), data, device)


# ------------------------------------------------------------------- evaluation


def evaluate_avatar(run: str | Path, subject_dir: str | Path, split: str = "test",
                    subject: int | str = 0, device: str | torch.device | None = None,
                    max_frames: int | None = None) -> dict[str, Any]:
    """Point metrics (``fite_core.metrics.point_metrics``) of FITE and of the LBS-posed
    template alone on a subject's ``split``, averaged over frames; and of the
    template-topology mesh: ``mesh`` on 200k surface samples (DESIGN.md section 9),
    ``mesh_equal_samples`` on as many samples as the avatar has points."""
    from fite_core.avatar import Avatar
    from fite_core.avatar_mesh import mesh_point_metrics
    from fite_core.metrics import point_metrics

    av = Avatar.load(run, subject=subject, device=device)
    data = load_subject_frames(subject_dir, split)
    n = data.num_frames if max_frames is None else min(max_frames, data.num_frames)
    fite, base, mesh, mesh_few = [], [], [], []
    faces = av.mesh_faces
    for i in range(n):
        pts, nrm = av.pose(data.poses[i:i + 1], data.transl[i:i + 1])
        bp, bn = av.pose_template(data.poses[i:i + 1], data.transl[i:i + 1])
        fite.append(point_metrics(pts[0], nrm[0], data.points[i], data.normals[i]))
        base.append(point_metrics(bp[0], bn[0], data.points[i], data.normals[i]))
        mv = av.pose_mesh(data.poses[i:i + 1], data.transl[i:i + 1])[0]
        mesh.append(mesh_point_metrics(mv, faces, data.points[i], data.normals[i], seed=i))
        mesh_few.append(mesh_point_metrics(mv, faces, data.points[i], data.normals[i],
                                           samples=av.num_points, seed=i))

    def mean(rows: list[dict[str, float]], key: str) -> float:
        return float(np.mean([r[key] for r in rows]))

    d_f, d_b = mean(fite, "d_cham"), mean(base, "d_cham")
    return {"run": str(run), "subject": data.name, "split": split, "frames": n,
            "points": av.num_points,
            "fite": {"d_cham": d_f, "d_cham_x1e5": d_f * 1e5, "s_cos": mean(fite, "s_cos")},
            "lbs_template": {"d_cham": d_b, "d_cham_x1e5": d_b * 1e5,
                             "s_cos": mean(base, "s_cos")},
            **{key: {"d_cham": mean(rows, "d_cham"), "d_cham_x1e5": mean(rows, "d_cham") * 1e5,
                     "s_cos": mean(rows, "s_cos")}
               for key, rows in (("mesh", mesh), ("mesh_equal_samples", mesh_few))},
            "mesh_faces": int(len(faces)), "template_faces": int(len(av.template.mesh_faces)),
            "d_cham_reduction": float(1 - d_f / d_b) if d_b > 0 else float("nan")}


def config_from_run(run: str | Path) -> AvatarConfig:
    return load_config(AvatarConfig, Path(run) / "config.toml")


def config_with(config: AvatarConfig, **kw: Any) -> AvatarConfig:
    return config_from_dict(AvatarConfig, {**dataclasses.asdict(config), **kw})

