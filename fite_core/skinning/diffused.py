"""The diffused skinning field of FITE (paper A.2; docs/design.md §7).

A skinning field maps a canonical point ``[3]`` to 24 skinning weights; it lives in
CANONICAL space (the body posed into FITE's canonical pose,
:func:`fite_core.body.lbs.body_in_canonical_pose`). :class:`SkinningField` holds 24 channels
on a regular grid, queried by trilinear interpolation with border clamp and differentiable
w.r.t. the points. :func:`build_diffused_field` solves it (numerics in
:mod:`fite_core.skinning.solver`); it is saved as one ``.npz`` plus a ``.toml`` beside it.
:func:`check_field` measures a field against its body (surface error, smoothness along probe
lines through loose-clothing space, value ranges).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from fite_core.body.lbs import (
    body_in_canonical_pose,
    canonical_joints,
)
from fite_core.body.model import NUM_JOINTS, BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import (
    check_fields,
    config_from_dict,
    load_npz_format,
    require_array,
    save_npz_atomic,
    toml_text,
    write_text_atomic,
)
from fite_core.geometry.mesh import signed_distance
from fite_core.skinning.deformer import flatten_points, refuse_other_body
from fite_core.skinning.nearest import NearestPointField
from fite_core.skinning.solver import GridSpec, solve_field, surface_gradients, total_iterations

FIELD_FORMAT = "fite-skinning-field-1"

DEFAULT_RESOLUTION = 96

_QUERY_CHUNK = 1 << 18



@dataclasses.dataclass
class DiffusedFieldConfig:
    """How a diffused skinning field is built (saved as TOML beside the field).

    Attributes:
        resolution: grid nodes per axis ``R`` (``R^3`` nodes).
        lambda_p: value term weight (paper: 1e3), per body vertex.
        lambda_g: gradient term weight (paper: 5e-2), per body vertex.
        lambda_reg: Hessian regulariser weight (paper: 1), volume integral in metres.
        box_scale: cube side / largest extent of the canonical body (1.1, as the reference;
            docs/design.md §7).
        gradient_mode: ``"ls"`` (least-squares tangent gradient, exact for linear data) or
            ``"mean"`` (Eq. (3) literally); see :func:`surface_gradients`.
        max_iter: multigrid-preconditioned CG iterations at most.
        tol: relative residual (worst channel) at which CG stops.
        coarsest: the multigrid's coarsest grid has fewer than 2x this many nodes per axis.
        smoother_degree: Chebyshev smoothing sweeps per V-cycle side.
        channel_chunk: channels solved together; 0 = choose from the resolution (memory).
        storage: ``"float32"`` or ``"float16"`` grid in the saved file.
        device: where the solve runs: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``.
    """

    resolution: int = DEFAULT_RESOLUTION
    lambda_p: float = 1e3
    lambda_g: float = 5e-2
    lambda_reg: float = 1.0
    box_scale: float = 1.1
    gradient_mode: str = "ls"
    max_iter: int = 40
    tol: float = 1e-4
    coarsest: int = 10
    smoother_degree: int = 3
    channel_chunk: int = 0
    storage: str = "float32"
    device: str = "auto"

    def validate(self) -> None:
        checks = [
            ("resolution", self.resolution >= 4, ">= 4", self.resolution),
            ("lambda_p", self.lambda_p > 0, "> 0", self.lambda_p),
            ("lambda_g", self.lambda_g >= 0, ">= 0", self.lambda_g),
            ("lambda_reg", self.lambda_reg > 0, "> 0", self.lambda_reg),
            ("box_scale", self.box_scale >= 1.0, ">= 1", self.box_scale),
            ("gradient_mode", self.gradient_mode in ("ls", "mean"), "'ls' or 'mean'",
             self.gradient_mode),
            ("coarsest", 4 <= self.coarsest <= 16, "4..16", self.coarsest),
            ("max_iter", self.max_iter >= 1, ">= 1", self.max_iter),
            ("smoother_degree", self.smoother_degree >= 1, ">= 1", self.smoother_degree),
            ("storage", self.storage in ("float32", "float16"), "'float32' or 'float16'",
             self.storage),
        ]
        check_fields("bad skinning config value", checks)

    def chunk(self) -> int:
        """Channels per solve chunk (auto: about 25M unknowns at once, a divisor of 24)."""
        if self.channel_chunk > 0:
            return min(NUM_JOINTS, int(self.channel_chunk))
        fit = max(1, int(25e6 // self.resolution ** 3))
        return max(d for d in (1, 2, 3, 4, 6, 8, 12, 24) if d <= fit)



def _renormalise(values: torch.Tensor) -> torch.Tensor:
    """Clip ``[..., 24]`` to [0, 1] and divide by the channel sum (in place, returned)."""
    values.clamp_(0.0, 1.0)
    s = values.sum(-1, keepdim=True)
    values.div_(s.clamp_min(1e-12))
    return values



class SkinningField:
    """A diffused skinning field on a regular grid in canonical space.

    Args:
        values: node values ``[R, R, R, 24]`` (channels last; node ``(i, j, k)`` at
            ``origin + h (i, j, k)``), clipped to [0, 1] with channel sums 1.
        grid: the grid's box and resolution.
        body_id: :meth:`BodyModel.fingerprint` of the body the field was built for.
        field_id: identity of the field (a hash of its values; computed when empty).
        meta: provenance: ``body_spec``, ``config``, solve statistics...
    """

    kind = "diffused"

    def __init__(self, values: torch.Tensor | np.ndarray, grid: GridSpec, body_id: str,
                 field_id: str = "", meta: dict[str, Any] | None = None) -> None:
        v = torch.as_tensor(values, dtype=torch.float32)
        r = grid.resolution
        if tuple(v.shape) != (r, r, r, NUM_JOINTS):
            raise FiteError("wrong shape", field="values", expected=f"[{r},{r},{r},24]",
                            found=str(list(v.shape)))
        self.grid = grid
        self.values = v.contiguous()
        self.body_id = str(body_id)
        self.meta = dict(meta or {})
        self.field_id = field_id or self._hash()
        self._origin = torch.tensor(grid.origin, dtype=torch.float32, device=v.device)
        self._corner = self._corner_offsets(v.device)

    # ---------------------------------------------------------------- basics
    @property
    def resolution(self) -> int:
        return self.grid.resolution

    @property
    def device(self) -> torch.device:
        return self.values.device

    def _hash(self) -> str:
        h = hashlib.sha256()
        h.update(np.asarray([*self.grid.origin, self.grid.side, self.grid.resolution]).tobytes())
        h.update(self.values.cpu().numpy().tobytes())
        return h.hexdigest()[:16]

    def _corner_offsets(self, device: torch.device) -> torch.Tensor:
        r = self.grid.resolution
        return torch.tensor([((c >> 2 & 1) * r + (c >> 1 & 1)) * r + (c & 1) for c in range(8)],
                            dtype=torch.int32, device=device)

    def to(self, device: str | torch.device) -> SkinningField:
        """Move the grid to ``device`` (in place); returns ``self``."""
        device = torch.device(device)
        self.values = self.values.to(device)
        self._origin = self._origin.to(device)
        self._corner = self._corner.to(device)
        return self

    # ---------------------------------------------------------------- queries
    def _stencil(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``p [N,3]`` -> (flat corner ids ``[N,8]`` int32, fractions ``[N,3]``, inside
        ``[N,3]``)."""
        r = self.grid.resolution
        u = (p - self._origin) * (1.0 / self.grid.spacing)
        inside = (u > 0) & (u < r - 1)
        u = u.clamp(0.0, r - 1.0)
        i0 = u.detach().floor().clamp_(max=r - 2)
        f = u - i0
        i0 = i0.int()
        base = (i0[:, 0] * r + i0[:, 1]) * r + i0[:, 2]
        return base[:, None] + self._corner, f, inside

    @staticmethod
    def _corner_weights(f: torch.Tensor) -> torch.Tensor:
        """Trilinear corner weights ``[N, 8]`` from fractions ``[N, 3]`` (corner order
        ``c = 4 x + 2 y + z``)."""
        g = 1.0 - f
        wx = torch.stack([g[:, 0], f[:, 0]], 1)
        wy = torch.stack([g[:, 1], f[:, 1]], 1)
        wz = torch.stack([g[:, 2], f[:, 2]], 1)
        return (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)

    def _query_flat(self, p: torch.Tensor) -> torch.Tensor:
        idx, f, _ = self._stencil(p)
        w = self._corner_weights(f)
        # a fused gather + weighted sum of the 8 corner rows (differentiable in ``w``)
        return F.embedding_bag(idx, self.values.view(-1, NUM_JOINTS), per_sample_weights=w,
                               mode="sum")

    def query(self, points: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Weights at canonical points: ``[N, 3]`` or ``[B, N, 3]`` -> ``[..., N, 24]``.

        Trilinear interpolation; outside the box the value of the nearest box point (border
        clamp, zero gradient). Differentiable w.r.t. ``points``.
        """
        p, lead = flatten_points(points)
        p = p.to(device=self.device, dtype=torch.float32)
        if p.shape[0] <= _QUERY_CHUNK:
            out = self._query_flat(p)
        else:
            out = torch.cat([self._query_flat(c) for c in p.split(_QUERY_CHUNK)], 0)
        return out.reshape(*lead, NUM_JOINTS)

    def query_with_grad(self, points: torch.Tensor | np.ndarray
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """Weights and their spatial Jacobian: ``[N, 3]`` -> ``([N, 24], dW/dx [N, 24, 3])``
        (zero along an axis where the point is outside the box)."""
        p, lead = flatten_points(points)
        p = p.to(device=self.device, dtype=torch.float32).detach()
        ws, js = [], []
        for chunk in p.split(_QUERY_CHUNK):
            idx, f, inside = self._stencil(chunk)
            g = 1.0 - f
            lin = torch.stack([g, f], 1)  # [N, 2, 3]: weight of corner offset 0/1 per axis
            sgn = torch.tensor([-1.0, 1.0], device=p.device)
            wx, wy, wz = lin[:, :, 0], lin[:, :, 1], lin[:, :, 2]
            w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :])
            dx = sgn[None, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]
            dy = wx[:, :, None, None] * sgn[None, None, :, None] * wz[:, None, None, :]
            dz = wx[:, :, None, None] * wy[:, None, :, None] * sgn[None, None, None, :]
            dw = torch.stack([dx.expand_as(w), dy.expand_as(w), dz.expand_as(w)], -1)
            dw = dw.reshape(-1, 8, 3) * (inside.float() / self.grid.spacing)[:, None, :]
            table = self.values.view(-1, NUM_JOINTS)
            ws.append(F.embedding_bag(idx, table, per_sample_weights=w.reshape(-1, 8),
                                      mode="sum"))
            js.append(torch.stack([
                F.embedding_bag(idx, table, per_sample_weights=dw[:, :, a].contiguous(),
                                mode="sum") for a in range(3)], -1))
        return (torch.cat(ws).reshape(*lead, NUM_JOINTS),
                torch.cat(js).reshape(*lead, NUM_JOINTS, 3))

    # ---------------------------------------------------------------- files
    def save(self, path: str | Path, storage: str | None = None) -> None:
        """Write ``path`` (.npz: grid + metadata) and ``path.with_suffix('.toml')``.

        ``storage`` ``"float16"`` halves the file (values are renormalised on load); default
        the config's choice, else float32.
        """
        path = Path(path)
        storage = storage or str(self.meta.get("config", {}).get("storage", "float32"))
        if storage not in ("float32", "float16"):
            raise FiteError("unknown storage type", field="storage",
                            expected="'float32' or 'float16'", found=repr(storage))
        cfg = self.meta.get("config", {})
        lambdas = [float(cfg.get(k, math.nan)) for k in ("lambda_p", "lambda_g", "lambda_reg")]
        values = self.values.detach().cpu().numpy().astype(storage)
        save_npz_atomic(
            path, format=np.array(FIELD_FORMAT), kind=np.array(self.kind),
            values=values, origin=np.asarray(self.grid.origin, np.float64),
            side=np.array(self.grid.side, np.float64),
            resolution=np.array(self.grid.resolution, np.int64),
            lambdas=np.asarray(lambdas, np.float64),
            body_id=np.array(self.body_id), field_id=np.array(self.field_id),
            body_spec=np.array(str(self.meta.get("body_spec", ""))),
            body_shape=np.array(json.dumps(self.meta.get("body_shape", {}))),
            storage=np.array(storage),
        )
        info = {"format": FIELD_FORMAT, "kind": self.kind, "field_id": self.field_id,
                "body_id": self.body_id, "resolution": self.grid.resolution,
                "origin": list(self.grid.origin), "side": self.grid.side, "storage": storage,
                "meta": {k: v for k, v in self.meta.items() if v is not None}}
        write_text_atomic(path.with_suffix(".toml"), toml_text(info))

    @classmethod
    def load(cls, path: str | Path, body: BodyModel | None = None) -> SkinningField:
        """Read a field; with ``body``, refuse a field built for another body."""
        path = Path(path)
        data = load_npz_format(path, FIELD_FORMAT, "skinning field file")
        res = int(require_array(data, "resolution", path, (), dtype_kind="iu"))
        if res < 4:
            raise FiteError("bad resolution", path=path, field="resolution", expected=">= 4",
                            found=str(res))
        origin = require_array(data, "origin", path, (3,))
        side = float(require_array(data, "side", path, ()))
        if not side > 0:
            raise FiteError("bad box", path=path, field="side", expected="> 0",
                            found=str(side))
        values = require_array(data, "values", path, (res, res, res, NUM_JOINTS),
                               dtype_kind="f")
        for key in ("body_id", "field_id", "body_spec", "storage", "kind"):
            if key not in data:
                raise FiteError("missing key", path=path, field=key, expected="present",
                                found=f"keys {sorted(data)}")
        body_id = str(data["body_id"])
        shape = json.loads(str(data["body_shape"])) if "body_shape" in data else {}
        if body is not None:
            refuse_other_body(body, body_id, shape, path)
        v = torch.from_numpy(values.astype(np.float32))
        if values.dtype != np.float32:
            _renormalise(v)
        elif float(v.min()) < -1e-6 or float(v.max()) > 1 + 1e-6:
            raise FiteError("weights outside [0, 1]", path=path, field="values",
                            expected="values in [0, 1]",
                            found=f"[{float(v.min()):.4g}, {float(v.max()):.4g}]")
        meta: dict[str, Any] = {"body_spec": str(data["body_spec"]), "body_shape": shape,
                                "storage": str(data["storage"])}
        lam = require_array(data, "lambdas", path, (3,))
        meta["config"] = {"lambda_p": float(lam[0]), "lambda_g": float(lam[1]),
                          "lambda_reg": float(lam[2])}
        toml_path = path.with_suffix(".toml")
        if toml_path.exists():
            from fite_core.fileio import read_toml

            meta.update(read_toml(toml_path).get("meta", {}))
        grid = GridSpec(tuple(float(x) for x in origin), side, res)  # type: ignore[arg-type]
        return cls(v, grid, body_id, str(data["field_id"]), meta)

    def config(self) -> DiffusedFieldConfig | None:
        """The build configuration recorded in the metadata (None if not recorded)."""
        cfg = self.meta.get("config")
        if not isinstance(cfg, dict) or "resolution" not in cfg:
            return None
        return config_from_dict(DiffusedFieldConfig, cfg)



# ---------------------------------------------------------------- building


def build_diffused_field(
    body: BodyModel,
    config: DiffusedFieldConfig | None = None,
    progress: bool = True,
    body_spec: str | None = None,
) -> SkinningField:
    """Solve the diffused skinning field of ``body`` (paper A.2) in canonical space.

    Along-surface gradients of the 24 channels at the canonical vertices (Eq. (3)), the
    solve of Eq. (4)-(5) on the grid of docs/design.md §7 (multigrid-preconditioned CG,
    :func:`fite_core.skinning.solver.solve_field`), clip to [0, 1], renormalise.
    ``body_spec`` (``"open"`` or a path) is recorded so that checks can reload the body.
    """
    config = config or DiffusedFieldConfig()
    config.validate()
    t0, c0 = time.perf_counter(), time.process_time()
    canon = body_in_canonical_pose(body).astype(np.float64)
    grads = surface_gradients(canon, body.faces, body.weights, config.gradient_mode)
    grid = GridSpec.around(canon, config.resolution, config.box_scale)
    chunk = config.chunk()
    device = config.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    total = total_iterations(config.max_iter, NUM_JOINTS, chunk)
    ticks: Iterator[int] | None = None
    if progress:
        from fite_core.progress import progress as progress_bar

        ticks = progress_bar(range(total), desc=f"skinning solve {config.resolution}^3",
                             total=total)

    def on_iter(count: int) -> None:
        for _ in range(count):
            next(ticks, None)  # type: ignore[arg-type]

    values, stats = solve_field(
        grid, canon, body.weights, grads, config.lambda_p, config.lambda_g, config.lambda_reg,
        max_iter=config.max_iter, tol=config.tol, coarsest=config.coarsest,
        smoother_degree=config.smoother_degree, channel_chunk=chunk, device=device,
        on_iter=on_iter if ticks is not None else None)
    if ticks is not None:
        for _ in ticks:  # finish (and close) the bar
            pass
    v = _renormalise(torch.from_numpy(values))
    meta = {
        "body_spec": body_spec if body_spec is not None else body.name,
        "body_name": body.name,
        "body_shape": body.shape_dict(),
        "config": dataclasses.asdict(config),
        "solve_seconds": round(time.perf_counter() - t0, 3),
        "solve_cpu_seconds": round(time.process_time() - c0, 3),
        "load_average": round(os.getloadavg()[0], 2),
        "levels": stats.levels,
        "iterations": stats.iterations,
        "coarse_iterations": stats.coarse_iterations,
        "residual": [float(f"{r:.3g}") for r in stats.residual],
        "setup_seconds": round(stats.setup_s, 3),
        "threads": torch.get_num_threads(),
        "device": str(device),
    }
    return SkinningField(v, grid, body.fingerprint(), meta=meta)



# ---------------------------------------------------------------- checks


def probe_lines(body: BodyModel, spacing: float = 1e-3) -> list[np.ndarray]:
    """Probe lines through loose-clothing space, from the body's canonical joints.

    Lines (samples ``spacing`` apart, canonical space): across the gap between the legs at
    four heights (thigh to shin), the same 15 cm in front of the legs, vertical lines under
    each upper arm beside the torso, and horizontal lines from the torso out under both arms.
    Each line is ``[S, 3]``; :func:`check_field` keeps the samples 5-15 cm outside the skin.
    """
    j = canonical_joints(body).astype(np.float64)
    n = {name: i for i, name in enumerate(body.joint_names)}

    def leg(side: str, t: float) -> np.ndarray:
        hip, knee, ankle = j[n[f"{side}_hip"]], j[n[f"{side}_knee"]], j[n[f"{side}_ankle"]]
        return hip + t * (knee - hip) if t <= 1 else knee + (t - 1) * (ankle - knee)

    segs: list[tuple[np.ndarray, np.ndarray]] = []
    front = np.array([0.0, 0.0, 0.15])
    for t in (0.5, 0.8, 1.1, 1.4):
        a, b = leg("L", t), leg("R", t)
        segs.append((a, b))
        segs.append((a + front, b + front))
    for side in ("L", "R"):
        sh, el = j[n[f"{side}_shoulder"]], j[n[f"{side}_elbow"]]
        low = j[n["spine1"]][1]
        for s in (0.25, 0.5):
            top = sh + s * (el - sh)
            segs.append((top, np.array([top[0], low, top[2]])))
    l_el, r_el = j[n["L_elbow"]], j[n["R_elbow"]]
    for y in (0.5 * (j[n["L_shoulder"]][1] + j[n["spine2"]][1]), j[n["spine3"]][1]):
        segs.append((np.array([l_el[0], y, 0.5 * (l_el[2] + r_el[2])]),
                     np.array([r_el[0], y, 0.5 * (l_el[2] + r_el[2])])))
    lines = []
    for a, b in segs:
        length = float(np.linalg.norm(b - a))
        m = max(2, math.ceil(length / spacing) + 1)  # steps at most `spacing`
        t = np.linspace(0.0, 1.0, m)[:, None]
        lines.append((a + t * (b - a)).astype(np.float32))
    return lines



def max_jump(field: SkinningField | NearestPointField, lines: Sequence[np.ndarray],
             masks: Sequence[np.ndarray]) -> float:
    """Largest change of any channel between consecutive line samples both in the mask."""
    worst = 0.0
    for line, mask in zip(lines, masks, strict=True):
        keep = mask[1:] & mask[:-1]
        if not keep.any():
            continue
        w = field.query(torch.from_numpy(line)).detach().cpu()
        d = (w[1:] - w[:-1]).abs().amax(1)[torch.from_numpy(keep)]
        worst = max(worst, float(d.max()))
    return worst



def check_field(field: SkinningField, body: BodyModel, band: tuple[float, float] = (0.05, 0.15)
                ) -> dict[str, Any]:
    """Measure a diffused field against its body.

    Returns a dict: ``surface_l1`` (mean over body vertices of the L1 difference between the
    field's and the body's weight vectors), ``max_jump`` (largest change of any channel
    between samples 1 mm apart on :func:`probe_lines`, over samples ``band`` metres outside
    the skin), ``max_jump_nearest`` (the same for :class:`NearestPointField`), ``value_min``,
    ``value_max``, ``sum_err`` (largest ``|channel sum - 1|`` over the grid nodes and every
    sample queried), ``resolution``, ``probe_samples``.
    """
    refuse_other_body(body, field.body_id, field.meta.get("body_shape", {}))
    canon = body_in_canonical_pose(body)
    w_surf = field.query(torch.from_numpy(canon)).detach().cpu()
    surface_l1 = float((w_surf - torch.from_numpy(body.weights)).abs().sum(1).mean())
    lines = probe_lines(body)
    dist = signed_distance(canon, body.faces, np.concatenate(lines, 0))
    masks, k = [], 0
    for line in lines:
        d = dist[k:k + len(line)]
        k += len(line)
        masks.append((d >= band[0]) & (d <= band[1]))
    jump = max_jump(field, lines, masks)
    jump_nn = max_jump(NearestPointField(body), lines, masks)
    vals = field.values
    probe_w = field.query(torch.from_numpy(np.concatenate(lines, 0))).detach().cpu()
    sums = torch.cat([vals.reshape(-1, NUM_JOINTS).sum(1).cpu(), w_surf.sum(1),
                      probe_w.sum(1)])
    return {
        "surface_l1": surface_l1,
        "max_jump": jump,
        "max_jump_nearest": jump_nn,
        "value_min": float(vals.min()),
        "value_max": float(vals.max()),
        "sum_err": float((sums.double() - 1.0).abs().max()),
        "resolution": field.resolution,
        "probe_samples": int(sum(int(m.sum()) for m in masks)),
    }
