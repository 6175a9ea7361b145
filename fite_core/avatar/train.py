"""Stage-two training (paper A.4) into a run folder.

Losses per frame (:mod:`fite_core.avatar.losses`); the run folder (:mod:`fite_core.runs`):
``config.toml`` (:class:`~fite_core.avatar.config.AvatarConfig`), ``checkpoint.pt``,
``log.jsonl``, ``templates/`` (the templates trained on, copied) and, once trained,
``mesh_mask.npz`` + ``.toml`` (:mod:`fite_core.avatar.mesh_mask`).

Every random choice of step ``k`` (batch order, scan subsets) derives from ``(seed, k)``, so a
run resumed from its checkpoint reproduces the uninterrupted run exactly.

Under ``torchrun`` (``WORLD_SIZE > 1``) the same loop trains with ``DistributedDataParallel``
(:mod:`fite_core.distributed`): each step's batch is sharded across the ranks, the features
and networks are one DDP module, and rank 0 alone writes the run folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.avatar.config import AvatarConfig, load_avatar_config
from fite_core.avatar.decode import SubjectState, decode_points
from fite_core.avatar.features import model_point_index
from fite_core.avatar.losses import (
    FRAME_TERMS,
    batch_loss,
    lambda_n_at,
    lr_factor,
    weighted_loss,
)
from fite_core.avatar.mesh_mask import (
    MESH_MASK_FILE,
    MeshMaskConfig,
    fit_face_mask,
    save_mesh_masks,
)
from fite_core.avatar.model import CHECKPOINT_FORMAT, Avatar
from fite_core.avatar.networks import GEOM_CHANNELS, make_nets
from fite_core.avatar.posmap import PosmapConfig
from fite_core.data.subject import SubjectFrames, load_subject_frames
from fite_core.device import resolve_device, resolve_precision
from fite_core.distributed import (
    DistContext,
    LauncherStop,
    context_from_env,
    no_buffer_sync,
    reduce_metrics,
    set_batch_share,
    shard_frames,
    stop_on_sigterm,
    use_global_batch_norm,
)
from fite_core.errors import FiteError
from fite_core.fileio import save_config
from fite_core.runs import LoopResult, RunFolder, run_loop
from fite_core.template.package import ClothedTemplate

RESUME_FREE: tuple[str, ...] = ("checkpoint_every", "log_every")
"""Stage-two config keys a resumed run may change (bookkeeping only: the schedule depends on
every other key)."""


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


class StepModel(torch.nn.Module):
    """The networks and every subject's features as one module whose forward is a step's
    loss: what ``DistributedDataParallel`` wraps under ``torchrun``."""

    def __init__(self, trainer: Trainer) -> None:
        super().__init__()
        self.nets = trainer.nets
        self.features = trainer.features
        self.trainer = [trainer]  # a list: not a submodule

    def forward(self, s: int, poses: torch.Tensor, transl: torch.Tensor, gt: torch.Tensor,
                gt_n: torch.Tensor, lam_n: float, frame_weight: float
                ) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss of subject ``s``'s frames (``poses [B,72]``, ``transl [B,3]``, scan points
        and normals ``[B,M,3]``) and its terms (:func:`~fite_core.avatar.losses.batch_loss`)."""
        tr = self.trainer[0]
        out = decode_points(self.nets, tr.states[s], self.features[s], poses, transl,
                            dtype=tr.dtype)
        return batch_loss(tr.config, out, self.features[s], gt, gt_n, lam_n, frame_weight,
                          neighbours=tr.states[s].neighbours if tr.config.lambda_smooth > 0
                          else None)


class Trainer:
    """Holds a model under training: networks, per-subject features, optimiser.

    ``dist``: this process's rank in a ``torchrun`` job (default: a plain process). With more
    than one rank, the batch norms of the U-Nets and the decoder take the whole global
    batch's statistics and :attr:`model` is the DDP-wrapped :class:`StepModel`.
    """

    def __init__(self, config: AvatarConfig, run_dir: Path, subjects: list[dict[str, str]],
                 templates: list[ClothedTemplate], device: torch.device,
                 train_networks: bool = True, dist: DistContext | None = None) -> None:
        self.config = config
        self.run_dir = run_dir
        self.subjects = subjects
        self.dist = dist or DistContext()
        self.device = device
        self.train_networks = train_networks
        self.dtype = resolve_precision(config.precision, device)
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
        self.model: torch.nn.Module = StepModel(self)
        if self.dist.active:
            # the correction MLP sees the same features on every rank: its norms stay local
            use_global_batch_norm(self.nets.unets)
            use_global_batch_norm(self.nets.decoder)
            from torch.nn.parallel import DistributedDataParallel

            self.model = DistributedDataParallel(
                self.model, device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=len(self.features) > 1, **no_buffer_sync())
        self.step = 0
        self.elapsed = 0.0

    def make_optimizer(self) -> None:
        """Adam over the features (and the networks when they train)."""
        groups = [{"params": list(self.features.parameters()), "lr": self.config.lr_feat}]
        for p in self.nets.parameters():
            p.requires_grad_(self.train_networks)
        if self.train_networks:
            groups.insert(0, {"params": list(self.nets.parameters()), "lr": self.config.lr_net})
        self.base_lrs = [float(g["lr"]) for g in groups]  # what lr_factor scales each step
        self.optim = torch.optim.Adam(groups)

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint: everything to resume, and what :class:`Avatar` loads."""
        return {
            "format": CHECKPOINT_FORMAT, "step": self.step, "elapsed": self.elapsed,
            "config": dataclasses.asdict(self.config), "subjects": self.subjects,
            "nets": self.nets.state_dict(), "optim": self.optim.state_dict(),
            "features": [f.detach().cpu() for f in self.features],
            "point_index": [torch.as_tensor(s.point_index) for s in self.states],
            "torch_rng": torch.get_rng_state(), "train_networks": self.train_networks,
        }

    def load_state(self, ck: dict[str, Any]) -> None:
        """Continue from checkpoint ``ck``."""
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
        """One step on subject ``s``'s ``frames`` of ``total``; returns the loss and its
        terms."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, 2, self.step])
        d = data[s]
        n_scan = d.points.shape[1]
        sel = rng.choice(n_scan, size=cfg.scan_points, replace=False) \
            if 0 < cfg.scan_points < n_scan else None
        frames, weight = shard_frames(frames, self.dist)
        gt = d.points[frames]
        gt_n = d.normals[frames]
        if sel is not None:
            gt, gt_n = gt[:, sel], gt_n[:, sel]
        dev = self.device
        self.nets.train(self.train_networks)
        poses = torch.as_tensor(d.poses[frames], device=dev)
        transl = torch.as_tensor(d.transl[frames], device=dev)
        lam_n = lambda_n_at(cfg, self.step, total)
        if self.dist.active:
            set_batch_share(self.nets, weight)
        loss, parts = self.model(s, poses, transl, torch.as_tensor(gt, device=dev),
                                 torch.as_tensor(gt_n, device=dev), lam_n, weight)
        if not torch.isfinite(loss):
            raise FiteError("training diverged (non-finite loss)", path=self.run_dir,
                            field="loss", found=str(loss.item()), expected="a finite loss")
        factor = lr_factor(cfg, self.step, total)
        for group, base in zip(self.optim.param_groups, self.base_lrs, strict=True):
            group["lr"] = base * factor
        self.optim.zero_grad(set_to_none=True)
        loss.backward()  # under DDP: the gradients are averaged over the ranks here
        self.optim.step()
        self.step += 1
        if not self.dist.active:
            return {"loss": loss.item(), **parts}
        parts = reduce_metrics(parts, FRAME_TERMS, weight, self.dist)
        return {"loss": float(weighted_loss(cfg, parts, lam_n)), **parts}


def copy_templates(run_dir: Path, template_paths: list[Path], names: list[str],
                   write: bool = True) -> list[str]:
    """Copy each subject's template into ``RUN/templates/`` (a run is self-contained);
    returns the paths relative to the run (``write`` False: only the paths)."""
    rel = []
    if write:
        (run_dir / "templates").mkdir(parents=True, exist_ok=True)
    for i, (p, name) in enumerate(zip(template_paths, names, strict=True)):
        dst = run_dir / "templates" / f"{i}_{name}.npz"
        if write and not dst.exists():
            ClothedTemplate.load(p).save(dst)
        rel.append(str(dst.relative_to(run_dir)))
    return rel




def open_run(run: RunFolder, config: AvatarConfig, subjects: list[dict[str, str]],
             template_paths: list[Path], device: torch.device, train_networks: bool,
             resume: bool, dist: DistContext | None = None
             ) -> tuple[Trainer, dict[str, Any] | None]:
    """A :class:`Trainer` for ``run`` and the checkpoint it continues from (None: a new run,
    or ``resume`` False). A checkpoint of another configuration is an error. Only the
    writing rank (:attr:`DistContext.writer`) writes into ``run``."""
    dist = dist or DistContext()
    ck = run.load_checkpoint(CHECKPOINT_FORMAT) if resume else None
    if ck is not None:
        run.check_resume(ck.get("config", {}), dataclasses.asdict(config), RESUME_FREE)
    if dist.writer:
        run.path.mkdir(parents=True, exist_ok=True)
    rel = copy_templates(run.path, template_paths, [s["name"] for s in subjects], dist.writer)
    for s, r in zip(subjects, rel, strict=True):
        s["template"] = r
    dist.barrier()  # rank 0 has copied the templates: every rank reads the run's own
    templates = [ClothedTemplate.load(run.path / r) for r in rel]
    trainer = Trainer(config, run.path, subjects, templates, device, train_networks, dist)
    if ck is not None:
        trainer.load_state(ck)
    if dist.writer:
        save_config(config, run.config_path)
    return trainer, ck


def run_training(run: RunFolder, trainer: Trainer, data: list[SubjectFrames],
                 stop_after: int | None = None, progress: bool = True) -> LoopResult:
    """Train from ``trainer.step`` to the end (or to ``stop_after`` steps) with
    :func:`fite_core.runs.run_loop`."""
    cfg = trainer.config
    sizes = [d.num_frames for d in data]
    total = total_steps(cfg, sizes)
    per_epoch = batches_per_epoch(sizes, cfg.batch_size)
    epoch_cache: dict[int, list[tuple[int, np.ndarray]]] = {}

    def step_fn(s: int) -> dict[str, float]:
        epoch, pos = divmod(s, per_epoch)
        if epoch not in epoch_cache:
            epoch_cache.clear()
            epoch_cache[epoch] = epoch_batches(sizes, cfg.batch_size, cfg.seed, epoch)
        subject, frames = epoch_cache[epoch][pos]
        if not trainer.dist.active:
            return trainer.train_step(data, subject, frames, total)
        try:
            with stop_on_sigterm(trainer.dist):
                return trainer.train_step(data, subject, frames, total)
        except (RuntimeError, LauncherStop, torch.distributed.DistError) as exc:
            raise FiteError(
                f"rank {trainer.dist.rank} of {trainer.dist.world} stopped at step {s + 1}: "
                "another rank failed or the launcher ended the job; the last checkpoint in "
                "the run folder is intact, so the same command resumes from it (with any "
                "number of ranks)", path=run.checkpoint_path,
                found=f"{type(exc).__name__}: {exc}".strip()) from exc

    def state_fn(step: int, elapsed: float) -> dict[str, Any]:
        trainer.elapsed = elapsed
        return trainer.state_dict()

    def log_extra(done: int) -> dict[str, Any]:
        return {"epoch": (done - 1) // per_epoch, "lambda_n": lambda_n_at(cfg, done - 1, total)}

    return run_loop(run, start=trainer.step, total=total, step_fn=step_fn, state_fn=state_fn,
                    log_every=cfg.log_every, checkpoint_every=cfg.checkpoint_every,
                    desc="avatar", elapsed=trainer.elapsed, stop_after=stop_after,
                    log_extra=log_extra, progress=progress and trainer.dist.writer,
                    writer=trainer.dist.writer)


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
    a checkpoint of the same configuration. One template per subject (or one for all).
    Returns the last log record (the ``done`` record once finished)."""
    if len(template_paths) == 1 and len(subject_dirs) > 1:
        template_paths = list(template_paths) * len(subject_dirs)
    if len(template_paths) != len(subject_dirs):
        raise FiteError("one template per subject", field="--template",
                        expected=f"{len(subject_dirs)} templates", found=str(len(template_paths)))
    run = RunFolder(out)
    dev = resolve_device(device)
    dist = context_from_env(dev)
    dev = dist.device(dev)
    try:
        with run.lock() if dist.writer else contextlib.nullcontext():
            data = [load_subject_frames(d, "train") for d in subject_dirs]
            subjects = [{"name": d.name, "root": str(Path(p).resolve())}
                        for d, p in zip(data, subject_dirs, strict=True)]
            trainer, _ = open_run(run, config, subjects, [Path(p) for p in template_paths],
                                  dev, True, resume, dist)
            result = run_training(run, trainer, data, stop_after, progress)
            if dist.writer:
                finish_run(run, result, data, dev)
        dist.barrier()  # every rank leaves the group together (gloo aborts a rank otherwise)
    finally:
        dist.close()
    return result.record


def finish_run(run: RunFolder, result: LoopResult, data: list[SubjectFrames],
               device: str | torch.device | None) -> None:
    """After the final step: fit the mesh mask unless the run folder has one."""
    if result.done and not (run.path / MESH_MASK_FILE).exists():
        fit_mesh_masks(run.path, data, device=device)


def config_from_run(run: str | Path) -> AvatarConfig:
    """The :class:`AvatarConfig` saved in a stage-two run folder."""
    return load_avatar_config(Path(run) / "config.toml")


def fit_mesh_masks(avatar_run: str | Path, frames: Sequence[Any],
                   config: MeshMaskConfig | None = None, device: Any = None) -> list[np.ndarray]:
    """Fit and save the face mask of every subject of a trained run.

    ``frames``: per subject of the run, its training frames (``SubjectFrames``: ``poses
    [T,72]``, ``transl [T,3]``, ``points [T,M,3]``). Returns the masks.
    """

    config = config or MeshMaskConfig()
    first = Avatar.load(avatar_run, device=device, mesh_mask=False)
    if len(first.subjects) != len(frames):
        raise FiteError("one subject folder per subject of the run", path=avatar_run,
                        field="subjects", expected=f"{len(first.subjects)} ({first.subjects})",
                        found=str(len(frames)))
    masks = []
    for s, data in enumerate(frames):
        av = first if s == 0 else Avatar.load(avatar_run, subject=s, device=device,
                                              mesh_mask=False)
        count = min(max(1, config.frames), data.num_frames)
        pick = np.unique(np.linspace(0, data.num_frames - 1, count).round().astype(int))
        posed, skinned = av.pose_mesh_and_lbs(data.poses[pick], data.transl[pick])
        masks.append(fit_face_mask(np.asarray(av.template.mesh_vertices), av.mesh_faces,
                                   list(posed), [data.points[i] for i in pick], config,
                                   list(skinned)))
    save_mesh_masks(avatar_run, masks, config)
    return masks

