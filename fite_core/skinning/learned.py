"""FITE-LS's skinning field: a network from canonical points to 24 weights (SNARF-style).

The ablation of paper B.2 ("Diffused skinning"): instead of the fixed diffused field, stage one
learns its skinning network together with the occupancy network, as SNARF does. The network
maps a canonical point to 24 weights, ``w(x_c) = softmax(scale * MLP(x_c))``; it starts from
(is pretrained on) the minimal body's own weights. The joint training, whose correspondences
need implicit gradients, lives in :mod:`fite_core.template.train_ls`; a trained field is
saved as ``RUN/skinning_field.npz`` with its config in ``RUN/skinning.toml``.

Shapes: ``N`` points, 24 joints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fite_core.body.model import NUM_JOINTS, BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import load_npz_format, require_array, save_npz_atomic

FIELD_FORMAT = "fite-learned-skinning-1"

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
    from fite_core.body.lbs import body_in_canonical_pose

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
        from fite_core.body.lbs import body_in_canonical_pose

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
    from fite_core.progress import progress as bar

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



# ----------------------------------------------------------------------------- training


def load_learned_field(run_dir: str | Path, body: BodyModel | None = None
                       ) -> LearnedSkinningField:
    """The trained skinning field of a FITE-LS run (``RUN/skinning_field.npz``)."""
    return LearnedSkinningField.load(Path(run_dir) / SKINNING_FIELD_FILE, body=body)
