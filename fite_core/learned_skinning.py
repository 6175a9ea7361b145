"""FITE-LS: a learned skinning field trained jointly with the implicit template (SNARF-style).

The ablation of paper B.2 ("Diffused skinning"): instead of the fixed diffused field, stage one
learns its skinning network together with the occupancy network, as SNARF does. The skinning
network maps a canonical point to 24 weights, ``w(x_c) = softmax(scale * MLP(x_c))``; it starts
from (is pretrained on) the minimal body's own weights.

Because the field now has parameters ``theta``, a canonical correspondence ``x_c`` of a posed
point ``x_d`` (the root of ``f(x_c, theta) = LBS(x_c; w_theta(x_c)) - x_d = 0``) depends on
``theta``. The root finder runs without gradients; the gradient comes from the implicit
function theorem at the root::

    d x_c / d theta = -J^{-1} d LBS / d theta,      d x_c / d x_d = J^{-1},
    J = d LBS / d x_c = sum_j w_j R_j + sum_j (T_j x_c) (grad w_j)^T       [3, 3]

implemented by :class:`ImplicitCorrespondence` (a ``torch.autograd.Function`` whose backward
is exactly the two products above). :func:`train_template_ls` is stage one with this field:
it writes the same run folder as ``fite_core.implicit_train.train_template`` (so
``fite_core.extract.extract_run(run, out, field=load_learned_field(run))`` extracts it) plus
``skinning.toml`` (:class:`LearnedSkinningConfig`) and ``skinning_field.npz``.

Shapes: ``N`` points, ``K`` candidates, 24 joints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fite_core.body import NUM_JOINTS, BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import (
    atomic_path,
    load_config,
    load_npz_format,
    require_array,
    save_config,
    save_npz_atomic,
    write_text_atomic,
)

FIELD_FORMAT = "fite-learned-skinning-1"
RUN_FORMAT = "fite-template-ls-run-1"
_SAMPLES_ONLY = SimpleNamespace(field_id="learned-skinning")
"""What :func:`train_template_ls` hands stage one's sample builder in place of a field (no
search: only the ``field_id`` of the cache key is read, and it must not change as the field
trains)."""
SKINNING_CONFIG_FILE = "skinning.toml"
SKINNING_FIELD_FILE = "skinning_field.npz"


@dataclasses.dataclass
class LearnedSkinningConfig:
    """The skinning network and its training (saved as ``RUN/skinning.toml``).

    Network (SNARF's skinning network): ``depth`` hidden layers of ``width``, softplus
    (``softplus_beta``) activations, 24 outputs, weights ``softmax(softmax_scale * logits)``.
    Pretraining: ``pretrain_steps`` Adam steps (``pretrain_lr``) fitting the body's weights at
    ``pretrain_points`` canonical body-surface points per step, jittered by
    ``pretrain_noise`` metres (target: the nearest body vertex's weights).
    Joint training: Adam ``lr`` for the skinning network; for the first
    ``body_weight_fraction`` of the steps a term ``lambda_body`` x the same fit keeps the field
    near the body (SNARF's early bone-weight loss). ``steps`` and ``points_per_frame`` > 0
    replace stage one's: each step re-searches its correspondences under the learned
    network, so a step of the ``cpu`` profile's size costs about 100x one with cached
    correspondences on the diffused grid (8.6 s against 0.08 s here); the ``cpu`` profile
    trains FITE-LS for 450 steps of a quarter of the points.
    """

    width: int = 128
    depth: int = 4
    softplus_beta: float = 100.0
    softmax_scale: float = 20.0
    pretrain_steps: int = 500
    pretrain_lr: float = 1e-3
    pretrain_points: int = 4096
    pretrain_noise: float = 0.01
    lr: float = 1e-4
    steps: int = 0
    points_per_frame: int = 0
    lambda_body: float = 1.0
    body_weight_fraction: float = 0.25
    body_points: int = 1024
    seed: int = 0


LS_PROFILES: dict[str, dict[str, Any]] = {
    "paper": dict(pretrain_steps=2000),
    "cpu": dict(steps=450, points_per_frame=500),
    "tiny": dict(width=16, depth=2, pretrain_steps=20, pretrain_points=256, body_points=128),
}


def ls_profile_config(name: str, **overrides: Any) -> LearnedSkinningConfig:
    """The :class:`LearnedSkinningConfig` of profile ``paper``, ``cpu`` or ``tiny``."""
    if name not in LS_PROFILES:
        raise FiteError("unknown profile", field="profile",
                        expected=f"one of {list(LS_PROFILES)}", found=repr(name))
    return LearnedSkinningConfig(**{**LS_PROFILES[name], **overrides})


# ----------------------------------------------------------------------------- the field


class LearnedSkinningField(nn.Module):
    """A skinning network in canonical space with the ``SkinningField`` query interface.

    ``forward(points [..., N, 3]) -> weights [..., N, 24]`` (rows sum to 1, differentiable
    w.r.t. points and parameters). Inputs are normalised by ``center [3]`` and ``scale``
    (buffers: half the largest extent of the canonical body's bounding box).
    """

    def __init__(self, config: LearnedSkinningConfig, center: Sequence[float] = (0.0, 0.0, 0.0),
                 scale: float = 1.0, body_id: str = "") -> None:
        super().__init__()
        if config.depth < 1 or config.width < 1:
            raise FiteError("bad skinning network size", field="depth/width",
                            expected=">= 1", found=f"{config.depth}/{config.width}")
        self.config = config
        self.body_id = str(body_id)
        self.register_buffer("center", torch.tensor(list(center), dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(float(scale), dtype=torch.float32))
        dims = [3] + [config.width] * config.depth + [NUM_JOINTS]
        with torch.random.fork_rng(devices=[]):  # seeded init without touching global state
            torch.manual_seed(config.seed)
            self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:],
                                                                          strict=True))
        with torch.no_grad():  # start near uniform weights; pretraining shapes them
            self.layers[-1].weight.mul_(0.1)
            self.layers[-1].bias.zero_()
        self.act = nn.Softplus(beta=config.softplus_beta)

    @property
    def field_id(self) -> str:
        """``learned-<body>-<hash of the current parameters>`` (changes as it trains)."""
        h = hashlib.sha1()
        for t in self.state_dict().values():
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
        return f"learned-{self.body_id or 'body'}-{h.hexdigest()[:12]}"

    def logits(self, points: torch.Tensor) -> torch.Tensor:
        """Raw network outputs ``[..., N, 24]`` (before the scaled softmax)."""
        h = (points.to(self.center.dtype) - self.center) / self.scale
        last = len(self.layers) - 1
        for i, lin in enumerate(self.layers):
            h = lin(h)
            if i < last:
                h = self.act(h)
        return h

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.config.softmax_scale * self.logits(points), -1)

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """``[..., N, 3] -> [..., N, 24]`` (same as calling the module)."""
        return self.forward(points)

    def log_weights(self, points: torch.Tensor) -> torch.Tensor:
        """``log w`` ``[..., N, 24]`` (for cross-entropy fits)."""
        return torch.log_softmax(self.config.softmax_scale * self.logits(points), -1)

    def query_with_grad(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[N, 3] -> (weights [N, 24], dW/dx [N, 24, 3])`` (forward-mode autodiff; the
        results are detached from the parameters)."""
        pts = points.detach().to(self.center.dtype)
        with torch.no_grad():
            w = self.forward(pts)
        params = {k: v.detach() for k, v in self.named_parameters()}
        buffers = dict(self.named_buffers())

        def one_func(p: torch.Tensor) -> torch.Tensor:
            return torch.func.functional_call(self, (params, buffers), (p[None],))[0]

        dw = torch.func.vmap(torch.func.jacfwd(one_func))(pts) if len(pts) else \
            torch.zeros(0, NUM_JOINTS, 3, dtype=pts.dtype, device=pts.device)
        return w, dw

    # ------------------------------------------------------------------ files

    def save(self, path: str | Path) -> None:
        """Write the field as a plain ``.npz`` (parameters + config JSON), atomically."""
        arrays = {f"param.{k}": v.detach().cpu().float().numpy()
                  for k, v in self.state_dict().items()}
        save_npz_atomic(path, format=np.array(FIELD_FORMAT), body_id=np.array(self.body_id),
                        config=np.array(json.dumps(dataclasses.asdict(self.config))), **arrays)

    @classmethod
    def load(cls, path: str | Path, body: BodyModel | None = None) -> LearnedSkinningField:
        """Read :meth:`save`'s file; refuses a field built for another body when ``body``."""
        path = Path(path)
        data = load_npz_format(path, FIELD_FORMAT, "learned skinning field")
        body_id = str(data.get("body_id", ""))
        if body is not None and body_id and body_id != body.fingerprint():
            raise FiteError("the skinning field was built for another body", path=path,
                            field="body_id", expected=body.fingerprint(), found=body_id)
        try:
            cfg = LearnedSkinningConfig(**json.loads(str(data["config"])))
        except (KeyError, TypeError, json.JSONDecodeError) as exc:
            raise FiteError("unreadable field config", path=path, field="config",
                            found=str(exc)) from exc
        field = cls(cfg, body_id=body_id)
        state = {}
        for k, ref in field.state_dict().items():
            arr = require_array(data, f"param.{k}", path, tuple(ref.shape))
            state[k] = torch.as_tensor(arr, dtype=ref.dtype)
        field.load_state_dict(state)
        return field


def canonical_box(body: BodyModel) -> tuple[np.ndarray, float]:
    """``(center [3], scale)``: the canonical body's bounding-box centre and half extent."""
    from fite_core.template import body_in_canonical_pose

    canon = body_in_canonical_pose(body)
    lo, hi = canon.min(0), canon.max(0)
    return (lo + hi) / 2.0, float((hi - lo).max() / 2.0)


def learned_field_for_body(body: BodyModel, config: LearnedSkinningConfig | None = None
                           ) -> LearnedSkinningField:
    """An untrained :class:`LearnedSkinningField` normalised to ``body``'s canonical box."""
    center, scale = canonical_box(body)
    return LearnedSkinningField(config or LearnedSkinningConfig(), center.tolist(), scale,
                                body.fingerprint())


class BodyWeightTargets:
    """Canonical body-surface samples with their target weights (the pretraining data).

    ``sample(n, generator) -> (points [n, 3], weights [n, 24])``: body vertices in the
    canonical pose jittered by ``noise`` metres; the target is the body vertex's weights.
    """

    def __init__(self, body: BodyModel, noise: float) -> None:
        from fite_core.template import body_in_canonical_pose

        self.points = torch.as_tensor(body_in_canonical_pose(body), dtype=torch.float32)
        self.weights = torch.as_tensor(body.weights, dtype=torch.float32)
        self.noise = float(noise)

    def sample(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        idx = torch.randint(len(self.points), (n,), generator=generator)
        jitter = torch.randn(n, 3, generator=generator) * self.noise
        return self.points[idx] + jitter, self.weights[idx]


def body_weight_loss(field: LearnedSkinningField, points: torch.Tensor, target: torch.Tensor
                     ) -> torch.Tensor:
    """Cross-entropy ``-mean sum_j t_j log w_j(x)`` of the field against target weights
    ``[N, 24]`` at ``points [N, 3]`` (minus the targets' entropy, so 0 = exact fit)."""
    dev = field.center.device
    pts, tgt = points.to(dev), target.to(dev)
    ce = -(tgt * field.log_weights(pts)).sum(-1)
    ent = -(tgt * torch.log(tgt.clamp_min(1e-12))).sum(-1)
    return (ce - ent).mean()


def pretrain_on_body(field: LearnedSkinningField, body: BodyModel, steps: int | None = None,
                     progress: bool = False) -> list[float]:
    """Fit ``field`` to the body's own weights (:class:`BodyWeightTargets`); returns the
    per-step losses (KL divergence to the targets, nats)."""
    from fite_core.cli.common import progress as bar

    cfg = field.config
    n_steps = cfg.pretrain_steps if steps is None else int(steps)
    targets = BodyWeightTargets(body, cfg.pretrain_noise)
    opt = torch.optim.Adam(field.parameters(), lr=cfg.pretrain_lr)
    g = torch.Generator().manual_seed(cfg.seed + 17)
    losses = []
    for _ in bar(range(n_steps), "learned skinning: pretrain", quiet=not progress):
        pts, tgt = targets.sample(cfg.pretrain_points, g)
        loss = body_weight_loss(field, pts, tgt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.item()))
    return losses


# ----------------------------------------------------------------------------- deformer


def forward_skin(field: Any, xc: torch.Tensor, tfs: torch.Tensor,
                 transl: torch.Tensor | None = None) -> torch.Tensor:
    """The forward deformer ``x_d = sum_j w_j(x_c) T_j x_c (+ transl)``.

    Args:
        field: anything with ``query(points [M, 3]) -> [M, 24]``.
        xc: canonical points ``[..., 3]`` (any leading shape).
        tfs: relative transforms canonical -> posed ``[24, 4, 4]``.
        transl: ``[3]`` or None.

    Returns: posed points of ``xc``'s shape (differentiable w.r.t. points and field).
    """
    flat = xc.reshape(-1, 3)
    w = field.query(flat)
    blend = (w @ tfs.reshape(NUM_JOINTS, 16)[:, :12].to(w.dtype)).reshape(-1, 3, 4)
    out = (blend[..., :3] @ flat.to(w.dtype)[..., None])[..., 0] + blend[..., 3]
    if transl is not None:
        out = out + transl.to(out.dtype)
    return out.reshape(xc.shape)


def deform_jacobian(field: Any, x: torch.Tensor, tfs: torch.Tensor) -> torch.Tensor:
    """``J = d x_d / d x_c`` at ``x [M, 3]``: ``sum_j w_j R_j + sum_j (T_j x)(grad w_j)^T``
    -> ``[M, 3, 3]`` (from ``field.query_with_grad``; no gradient flows through it)."""
    with torch.no_grad():
        w, dw = field.query_with_grad(x)
        t = tfs.to(w.dtype)
        rot = t[:, :3, :3]
        xt = x.to(w.dtype)
        tx = torch.einsum("jab,mb->mja", rot, xt) + t[None, :, :3, 3]
        return torch.einsum("mj,jab->mab", w, rot) + torch.einsum("mja,mjb->mab", tx, dw)


class ImplicitCorrespondence(torch.autograd.Function):
    """Canonical correspondences with implicit-function-theorem gradients.

    ``apply(xc_star [M,3], xd [M,3], j_inv [M,3,3], residual_fn, *params) -> xc [M,3]``:
    the value is ``xc_star`` (the root found without gradients); ``residual_fn(xc_star)``
    must return ``LBS_theta(xc_star)`` ``[M,3]`` built from ``params`` (the field's
    parameters). Backward, for an incoming gradient ``g [M,3]``: ``u = J^{-T} g``;
    ``d/d xd = u``, ``d/d params = -u^T d LBS/d params`` (one vector-Jacobian product).
    """

    @staticmethod
    def forward(ctx: Any, xc_star: torch.Tensor, xd: torch.Tensor, j_inv: torch.Tensor,
                residual_fn: Callable[[torch.Tensor], torch.Tensor], *params: torch.Tensor
                ) -> torch.Tensor:
        ctx.save_for_backward(xc_star, j_inv, *params)
        ctx.residual_fn = residual_fn
        return xc_star.clone()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        xc_star, j_inv, *params = ctx.saved_tensors
        u = torch.einsum("mba,mb->ma", j_inv, grad)  # J^{-T} g
        grads: tuple[Any, ...] = (None,) * len(params)
        need = [p for p, n in zip(params, ctx.needs_input_grad[4:], strict=True) if n]
        if need:
            with torch.enable_grad():
                lbs = ctx.residual_fn(xc_star.detach())
                got = torch.autograd.grad(lbs, need, -u, allow_unused=True)
            it = iter(got)
            grads = tuple(next(it) if n else None for n in ctx.needs_input_grad[4:])
        return (None, u if ctx.needs_input_grad[1] else None, None, None, *grads)


def implicit_correspondences(field: LearnedSkinningField, xc_star: torch.Tensor,
                             xd: torch.Tensor, tfs: torch.Tensor,
                             transl: torch.Tensor | None = None) -> torch.Tensor:
    """Attach implicit gradients to roots of ``LBS(x_c; w_theta(x_c)) + transl = x_d``.

    Args:
        field: the learned skinning field (its parameters get the gradient).
        xc_star: converged canonical roots ``[M, 3]`` (found without gradients; only valid
            roots: an unconverged row would give a meaningless Jacobian).
        xd: the posed points ``[M, 3]`` they explain (may require grad).
        tfs: canonical -> posed transforms ``[24, 4, 4]`` of the frame.
        transl: the frame's translation ``[3]``.

    Returns: ``xc [M, 3]`` equal to ``xc_star`` with ``d xc/d theta = -J^{-1} dLBS/d theta``
    and ``d xc / d xd = J^{-1}``.
    """
    xs = xc_star.detach()
    j_inv = torch.linalg.inv(deform_jacobian(field, xs, tfs)).to(xs.dtype)
    params = [p for p in field.parameters()]

    def lbs(x: torch.Tensor) -> torch.Tensor:
        return forward_skin(field, x, tfs, transl)

    return ImplicitCorrespondence.apply(xs, xd, j_inv, lbs, *params)


def newton_correspondences(field: Any, xd: torch.Tensor, tfs: torch.Tensor, x0: torch.Tensor,
                           transl: torch.Tensor | None = None, steps: int = 30,
                           tol: float = 1e-10) -> tuple[torch.Tensor, torch.Tensor]:
    """Newton's method with the exact Jacobian for ``LBS(x) + transl = xd`` from ``x0``
    (``[M, 3]`` each; in the field's dtype, e.g. float64 for gradient checks).

    Returns ``(x [M, 3], residual [M])``. Stage one's training uses the Broyden search of
    ``fite_core.implicit``; this one is for checks and small problems.
    """
    x = x0.detach().clone()
    with torch.no_grad():
        for _ in range(steps):
            r = forward_skin(field, x, tfs, transl) - xd
            if float(r.norm(dim=-1).max()) < tol:
                break
            j = deform_jacobian(field, x, tfs)
            x = x - torch.linalg.solve(j, r[..., None])[..., 0]
        r = forward_skin(field, x, tfs, transl) - xd
    return x, r.norm(dim=-1)


# ----------------------------------------------------------------------------- training


def load_learned_field(run_dir: str | Path, body: BodyModel | None = None
                       ) -> LearnedSkinningField:
    """The trained skinning field of a FITE-LS run (``RUN/skinning_field.npz``)."""
    return LearnedSkinningField.load(Path(run_dir) / SKINNING_FIELD_FILE, body=body)


def _append(path: Path, rec: dict[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as fh:
        fh.write(json.dumps(rec) + "\n")


def _save_checkpoint(path: Path, net: nn.Module, field: LearnedSkinningField,
                     opt: torch.optim.Optimizer, step: int, elapsed: float,
                     cfg: Any, ls_cfg: LearnedSkinningConfig) -> None:
    state = {"model": net.state_dict(), "skinning": field.state_dict(),
             "optimizer": opt.state_dict(), "step": step, "rng": torch.get_rng_state(),
             "elapsed": elapsed,
             "config": {k: list(v) if isinstance(v, tuple) else v
                        for k, v in dataclasses.asdict(cfg).items()},
             "skinning_config": dataclasses.asdict(ls_cfg), "format": RUN_FORMAT}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def ls_train_step(net: Any, field: LearnedSkinningField, opt: torch.optim.Optimizer,
                  pools: list[Any], cfg: Any, ls_cfg: LearnedSkinningConfig, step: int,
                  targets: BodyWeightTargets, device: torch.device) -> dict[str, float]:
    """One joint step: re-search the batch's correspondences under the current field, attach
    implicit gradients, aggregate occupancy, BCE (+ the early body-weight term). Returns
    ``{"loss", "bce", "body", "valid"}``."""
    from fite_core.implicit import aggregate_occupancy, search_correspondences
    from fite_core.implicit_train import lr_at

    g = torch.Generator().manual_seed(cfg.seed * 7_919 + step)
    fidx = torch.randint(len(pools), (cfg.batch_frames,), generator=g).tolist()
    bones = tuple(int(b) for b in cfg.init_bones)
    probs, occs, valid_frac = [], [], []
    for fi in fidx:
        pool = pools[fi]
        pidx = torch.randint(pool.points.shape[0], (cfg.points_per_frame,), generator=g)
        xd = pool.points[pidx].to(device)
        tfs, transl = pool.tfs.to(device), pool.transl.to(device)
        c = search_correspondences(field, xd, tfs, transl, bones, cfg.search())
        valid = c.valid
        k = valid.shape[1]
        logits = torch.zeros(valid.shape, device=device)
        if bool(valid.any()):
            xd_rep = xd[:, None].expand(-1, k, -1)[valid]
            xc = implicit_correspondences(field, c.xc[valid], xd_rep, tfs, transl)
            emb = net.embed(pool.cond.to(device))
            vals = net(xc, cond_emb=emb.expand(xc.shape[0], -1))
            logits = logits.masked_scatter(valid, vals)
        probs.append(aggregate_occupancy(logits, valid, "softmax", cfg.soft_blend))
        occs.append(pool.occ[pidx].to(device))
        valid_frac.append(float(valid.any(1).float().mean()))
    prob, occ = torch.cat(probs), torch.cat(occs)
    bce = F.binary_cross_entropy(prob.clamp(1e-6, 1 - 1e-6), occ)
    loss = bce
    body_term = torch.zeros((), device=device)
    if ls_cfg.lambda_body > 0 and step < ls_cfg.body_weight_fraction * cfg.steps:
        pts, tgt = targets.sample(ls_cfg.body_points, g)
        body_term = body_weight_loss(field, pts, tgt)
        loss = loss + ls_cfg.lambda_body * body_term
    lr = lr_at(cfg, step)
    for group in opt.param_groups:  # the occupancy network's groups, then the skinning field
        group["lr"] = lr * group.get("lr_mult", 1.0)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return {"loss": float(loss.item()), "bce": float(bce.item()),
            "body": float(body_term.item()), "valid": float(np.mean(valid_frac))}


def train_template_ls(subject_dir: str | Path, run_dir: str | Path, config: Any = None,
                      ls_config: LearnedSkinningConfig | None = None, progress: bool = True
                      ) -> dict[str, Any]:
    """Stage one with a jointly learned skinning field (FITE-LS), into ``run_dir``.

    ``config`` is stage one's ``TemplateTrainConfig`` (default: the run's saved one, else the
    ``cpu`` profile); correspondences are re-searched every step under the current field
    (nothing is cached but the occupancy samples). Resumes from ``RUN/checkpoint.pt``.
    Writes ``config.toml``, ``skinning.toml``, ``checkpoint.pt``, ``log.jsonl``,
    ``subject.txt`` and, at the end, ``skinning_field.npz``.

    Returns ``{"run_dir", "step", "loss", "prep_s", "train_s", "pretrain_loss"}``.
    """
    from fite_core.cli.common import default_device
    from fite_core.cli.common import progress as bar
    from fite_core.implicit_train import (
        CHECKPOINT_FILE,
        CONFIG_FILE,
        LOG_FILE,
        build_frame_pool,
        build_network,
        filter_motions,
        load_checkpoint,
        load_run_config,
        profile_config,
    )
    from fite_core.implicit_train import _select_frames as select_frames
    from fite_core.scans import open_subject

    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    if config is None:
        config = load_run_config(run) if (run / CONFIG_FILE).exists() else profile_config("cpu")
    cfg = dataclasses.replace(config, cache_correspondences=False)
    if ls_config is None and (run / SKINNING_CONFIG_FILE).exists():
        ls_config = load_config(LearnedSkinningConfig, run / SKINNING_CONFIG_FILE)
    if ls_config is not None:
        over = {k: int(getattr(ls_config, k)) for k in ("steps", "points_per_frame")
                if getattr(ls_config, k) > 0}
        cfg = dataclasses.replace(cfg, **over)
    if ls_config is None:
        ls_path = run / SKINNING_CONFIG_FILE
        ls_config = load_config(LearnedSkinningConfig, ls_path) if ls_path.exists() \
            else ls_profile_config(cfg.profile if cfg.profile in LS_PROFILES else "cpu")
    device = default_device()
    subject = open_subject(subject_dir)
    body = subject.load_body()
    paths = select_frames(filter_motions(subject.frame_paths("train"), cfg.train_motions),
                          cfg.max_train_frames)
    if not paths:
        raise FiteError("the subject has no training frames", path=subject.root / "train",
                        expected="one or more *.npz frames", found="none")
    save_config(cfg, run / CONFIG_FILE)
    save_config(ls_config, run / SKINNING_CONFIG_FILE)
    write_text_atomic(run / "subject.txt", str(Path(subject_dir).resolve()) + "\n")

    t0 = time.perf_counter()
    field = learned_field_for_body(body, ls_config).to(device)
    ckpt_path = run / CHECKPOINT_FILE
    ckpt = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    if ckpt is not None and ckpt.get("format") != RUN_FORMAT:
        raise FiteError("the run folder holds a checkpoint of another kind of run",
                        path=ckpt_path, field="format", expected=RUN_FORMAT,
                        found=str(ckpt.get("format")))
    pre_losses: list[float] = []
    if ckpt is None:
        pre_losses = pretrain_on_body(field, body, progress=progress)
    # samples only (no cached correspondences: the field changes every step)
    pools = []
    for i, p in enumerate(bar(paths, "template-LS: samples", quiet=not progress)):
        pool, _ = build_frame_pool(subject, p, i, body, _SAMPLES_ONLY, cfg, run / "cache",
                                   tuple(int(b) for b in cfg.init_bones), cfg.pool_draws,
                                   cfg.samples(), search=False)
        pools.append(pool)
    prep_s = time.perf_counter() - t0

    net = build_network(cfg, body).to(device)
    opt = torch.optim.Adam(net.param_groups(cfg.lr) + [
        {"params": list(field.parameters()), "lr": ls_config.lr,
         "lr_mult": ls_config.lr / cfg.lr}])
    step, elapsed = 0, 0.0
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
        field.load_state_dict(ckpt["skinning"])
        opt.load_state_dict(ckpt["optimizer"])
        step, elapsed = int(ckpt["step"]), float(ckpt["elapsed"])
    log_path = run / LOG_FILE
    if step == 0:
        write_text_atomic(log_path, "")
        _append(log_path, {"event": "start", "step": 0, "total": cfg.steps, "loss": math.nan,
                           "time": 0.0, "prep_s": prep_s, "frames": len(pools),
                           "pretrain_loss": pre_losses[-1] if pre_losses else None})
    targets = BodyWeightTargets(body, ls_config.pretrain_noise)
    t_start = time.perf_counter() - elapsed
    last: dict[str, float] = {"loss": math.nan}
    acc: dict[str, float] = {}
    n_acc = 0
    for s in bar(range(step, cfg.steps), "template-LS: training", total=cfg.steps - step,
                 quiet=not progress):
        net.train()
        out = ls_train_step(net, field, opt, pools, cfg, ls_config, s, targets, device)
        for k, v in out.items():
            acc[k] = acc.get(k, 0.0) + v
        n_acc += 1
        step = s + 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            last = {k: v / n_acc for k, v in acc.items()}
            _append(log_path, {"step": step, "total": cfg.steps, "time":
                               time.perf_counter() - t_start, **last})
            acc, n_acc = {}, 0
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            _save_checkpoint(ckpt_path, net, field, opt, step, time.perf_counter() - t_start,
                             cfg, ls_config)
    train_s = time.perf_counter() - t_start
    field.cpu().save(run / SKINNING_FIELD_FILE)
    _append(log_path, {"event": "done", "step": step, "total": cfg.steps,
                       "loss": last.get("loss", math.nan), "time": train_s, "prep_s": prep_s})
    return {"run_dir": run, "step": step, "loss": last.get("loss", math.nan),
            "prep_s": prep_s, "train_s": train_s,
            "pretrain_loss": pre_losses[-1] if pre_losses else None}
