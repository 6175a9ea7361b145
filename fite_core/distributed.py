"""Training on several processes with PyTorch's own distributed engine (docs/design.md §9.8).

Stage two runs under ``torchrun`` with ``DistributedDataParallel``: gloo on the CPU, NCCL on
CUDA. What this module adds around it:

- :class:`DistContext`: rank, world size and device of this process, from ``torchrun``'s
  environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``);
  a plain process is rank 0 of 1 and never touches ``torch.distributed``.
- :func:`shard_frames`: every step's global batch (one subject's frames) is split across the
  ranks the way ``torch.utils.data.DistributedSampler`` splits a dataset (rank ``r`` takes
  positions ``r, r + N, ...``), without its padding, and each rank's frame losses are
  weighted by its share so that DDP's gradient average equals the single-process gradient
  of the whole batch.
- :class:`GlobalBatchNorm`: batch statistics over the whole global batch (sums and counts
  all-reduced with autograd), so a sharded batch normalises exactly as the single-process
  one does. ``torch.nn.SyncBatchNorm`` does the same on GPUs only.
- :func:`reduce_metrics`: the logged losses are those of the whole global batch.

Only rank 0 writes (checkpoints, logs, progress, the run folder's lock); every rank reads
the same checkpoint on resume, which holds no per-rank state, so a run may resume with
another number of ranks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from fite_core.errors import FiteError


@dataclasses.dataclass(frozen=True)
class DistContext:
    """This process's place in a distributed run (``world == 1``: a plain process)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str = ""
    owns_group: bool = False

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def writer(self) -> bool:
        """Whether this process writes the run folder (rank 0)."""
        return self.rank == 0

    def device(self, requested: torch.device) -> torch.device:
        """The device of this rank: ``cuda:LOCAL_RANK`` when training on CUDA."""
        if self.active and requested.type == "cuda":
            return torch.device("cuda", self.local_rank)
        return requested

    def barrier(self) -> None:
        """Wait for every rank (nothing in a plain process)."""
        if self.active:
            torch.distributed.barrier()

    def close(self) -> None:
        """Leave the process group when :func:`context_from_env` joined it."""
        if self.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


class LauncherStop(Exception):
    """The launcher (``torchrun``) stopped this rank with SIGTERM, as it does to every rank
    when another one fails."""


@contextlib.contextmanager
def stop_on_sigterm(ctx: DistContext) -> Iterator[None]:
    """While the block runs in a distributed job, SIGTERM raises :class:`LauncherStop` (so
    the rank reports where it was instead of dying silently); a plain process is left
    alone."""
    if not ctx.active or threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:  # noqa: ARG001
        raise LauncherStop(f"rank {ctx.rank} of {ctx.world} stopped by the launcher")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def is_rank_zero() -> bool:
    """Whether this process prints and writes: rank 0 of a ``torchrun`` job, or a plain
    process."""
    return int(os.environ.get("RANK", "0") or 0) == 0


def context_from_env(device: torch.device) -> DistContext:
    """The :class:`DistContext` of this process. Joins the process group when ``torchrun``
    (or a launcher setting the same variables) started it with ``WORLD_SIZE > 1``: NCCL
    when ``device`` is CUDA, gloo otherwise. A group the caller initialised is used as it
    is."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(),
                           int(os.environ.get("LOCAL_RANK", dist.get_rank())),
                           dist.get_backend())
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return DistContext()
    if not dist.is_available():
        raise FiteError("this torch build has no torch.distributed", field="WORLD_SIZE",
                        expected="1", found=str(world))
    missing = [k for k in ("RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise FiteError("WORLD_SIZE > 1 but the launcher set no " + ", ".join(missing)
                        + " (start with torchrun)", field=missing[0])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if device.type == "cuda" else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    dist.init_process_group(backend)
    return DistContext(dist.get_rank(), dist.get_world_size(), local, backend, owns_group=True)


def shard_frames(frames: np.ndarray, ctx: DistContext) -> tuple[np.ndarray, float]:
    """This rank's frames of a global batch and the weight of its frame losses.

    Rank ``r`` of ``N`` takes ``frames[r::N]``; the weight ``N * n_r / n`` makes the mean
    over ranks of the weighted per-rank means the mean over the whole batch. A rank left
    without frames (a batch smaller than the world) decodes the batch's first frame with
    weight 0, so it still joins every collective.
    """
    frames = np.asarray(frames)
    if not ctx.active:
        return frames, 1.0
    mine = frames[ctx.rank::ctx.world]
    if len(mine) == 0:
        return frames[:1], 0.0
    return mine, ctx.world * len(mine) / len(frames)


def reduce_metrics(parts: Mapping[str, float], frame_keys: Sequence[str], weight: float,
                   ctx: DistContext) -> dict[str, float]:
    """The global batch's metrics from every rank's: keys in ``frame_keys`` (means over this
    rank's frames) become the weighted mean over ranks; the others are the same on every
    rank and stay as they are."""
    out = {k: float(v) for k, v in parts.items()}
    if not ctx.active:
        return out
    keys = [k for k in frame_keys if k in out]
    vec = torch.tensor([out[k] * weight / ctx.world for k in keys], dtype=torch.float64)
    if torch.distributed.get_backend() == "nccl":
        vec = vec.cuda()
    torch.distributed.all_reduce(vec)
    out.update({k: float(v) for k, v in zip(keys, vec.cpu().tolist(), strict=True)})
    return out


class _SumOverRanks(torch.autograd.Function):
    """``all_reduce(SUM)`` with its gradient: the gradient of a sum over ranks, taken on
    every rank, is again the sum over ranks of the incoming gradients."""

    @staticmethod
    def forward(ctx: object, x: torch.Tensor) -> torch.Tensor:  # noqa: ARG004
        y = x.clone()
        torch.distributed.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx: object, grad: torch.Tensor) -> torch.Tensor:  # noqa: ARG004
        g = grad.contiguous().clone()
        torch.distributed.all_reduce(g)
        return g


def sum_over_ranks(x: torch.Tensor) -> torch.Tensor:
    """The elementwise sum of ``x`` over every rank, differentiable."""
    return _SumOverRanks.apply(x)


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """A batch norm whose training statistics are over the batch of every rank.

    Same parameters, buffers and state-dict keys as the ``BatchNorm1d``/``2d`` it replaces
    (:func:`use_global_batch_norm`); in eval mode, or outside a process group, it is the
    plain batch norm. Per channel, the sums of ``x`` and ``x^2`` and the element count are
    summed over the ranks (:func:`sum_over_ranks`, which carries the gradient), giving the
    whole batch's mean and biased variance for normalising; the running variance takes the
    unbiased one, as ``torch.nn.BatchNorm`` does. A rank whose batch share is 0
    (:func:`set_batch_share`) adds nothing to the statistics.
    """

    batch_share: float = 1.0

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {x.dim()}D)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dist = torch.distributed
        if not (self.training and dist.is_available() and dist.is_initialized()
                and dist.get_world_size() > 1):
            return super().forward(x)
        dims = [0] + list(range(2, x.dim()))
        xf = x.float()
        count = torch.tensor([float(x.numel() // x.shape[1])], device=x.device)
        stats = torch.cat([xf.sum(dims), (xf * xf).sum(dims), count]) * \
            (1.0 if self.batch_share > 0 else 0.0)
        stats = sum_over_ranks(stats)
        c = x.shape[1]
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c:2 * c] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else \
                    1.0 / float(self.num_batches_tracked)
                unbiased = var * (n / (n - 1).clamp_min(1.0))
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(unbiased.detach(), alpha=m)
        shape = [1, c] + [1] * (x.dim() - 2)
        y = (xf - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(x.dtype)


def no_buffer_sync() -> dict[str, bool]:
    """``DistributedDataParallel`` keyword that stops it re-sending the buffers every
    forward (the global batch norms keep them equal on every rank): ``forward_sync_buffers``
    where this torch has it, else the older ``broadcast_buffers``."""
    import inspect

    from torch.nn.parallel import DistributedDataParallel

    params = inspect.signature(DistributedDataParallel.__init__).parameters
    return {"forward_sync_buffers": False} if "forward_sync_buffers" in params \
        else {"broadcast_buffers": False}


def set_batch_share(module: nn.Module, share: float) -> None:
    """Tell every :class:`GlobalBatchNorm` in ``module`` this rank's share of the coming
    batch (:func:`shard_frames`'s weight): 0 leaves its stand-in frame out of the
    statistics."""
    for child in module.modules():
        if isinstance(child, GlobalBatchNorm):
            child.batch_share = float(share)


def use_global_batch_norm(module: nn.Module) -> nn.Module:
    """Turn every batch norm inside ``module`` into a :class:`GlobalBatchNorm` in place (the
    same parameter and buffer tensors); returns ``module``."""
    for child in module.modules():
        if isinstance(child, nn.modules.batchnorm._BatchNorm):
            child.__class__ = GlobalBatchNorm
    return module
