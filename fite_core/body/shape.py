"""Shape spaces: named, bounded shape parameters and the blend shapes they drive.

A body's rest vertices for shape values ``theta [S]`` are::

    v(theta) = v_default + dirs @ phi(theta)        dirs [V, 3, B], phi(theta) [B]
    j(theta) = j_default + regressor @ (v(theta) - v_default)       regressor [24, V]

Two bases (``phi``):

* ``"betas"`` (SMPL files): ``phi(theta) = theta`` with default 0; the regressor is SMPL's
  ``J_regressor`` (rows sum to one, so the offset form equals SMPL's ``J_regressor @ v``).
* ``"phenotype"`` (the open body, docs/design.md §4): ``theta`` are MakeHuman's macro
  phenotype values (gender, age, muscle, ...), ``x = theta - default``, and
  ``phi = [max(x, 0), min(x, 0), x_i * x_j (i < j)]`` -- a bend at the default for every
  parameter plus their pairwise interactions (MakeHuman blends its targets multilinearly
  and its anchors bend at the average, so a purely linear basis misses by centimetres).

Works on numpy arrays and on torch tensors alike (the scan fitter differentiates it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from fite_core.errors import FiteError

BASES = ("betas", "phenotype")
#: Bounds given to SMPL betas (they are unit-variance PCA coefficients).
SMPL_BETA_BOUND = 5.0


def phenotype_feature_count(n: int) -> int:
    """Blend shapes of the ``"phenotype"`` basis for ``n`` parameters: ``2n + n(n-1)/2``."""
    return 2 * n + n * (n - 1) // 2


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, k=1)
    return i.astype(np.int64), j.astype(np.int64)


def shape_features(x: Any, basis: str) -> Any:
    """``phi`` of centred shape values ``x [..., S]`` (numpy or torch) -> ``[..., B]``."""
    if basis == "betas":
        return x
    if basis != "phenotype":
        raise FiteError("unknown shape basis", field="shape_basis", expected=str(BASES),
                        found=basis)
    i, j = _pairs(x.shape[-1])
    parts = [(x + abs(x)) * 0.5, (x - abs(x)) * 0.5, x[..., i] * x[..., j]]
    if isinstance(x, np.ndarray):
        return np.concatenate(parts, axis=-1)
    import torch

    return torch.cat(parts, dim=-1)


@dataclasses.dataclass
class ShapeSpace:
    """The shape parameters of a body and their blend shapes.

    Attributes:
        names: parameter names ``[S]`` (``beta0``... for SMPL, ``height``... for the open body).
        default: values of the body's own vertices ``[S]``.
        bounds: ``[S, 2]`` lowest and highest allowed value of each parameter.
        basis: ``"betas"`` or ``"phenotype"`` (module docstring).
        dirs: blend shapes ``[V, 3, B]`` float32.
        regressor: joint regressor ``[24, V]`` float32 (joint offsets from vertex offsets).
    """

    names: tuple[str, ...]
    default: np.ndarray
    bounds: np.ndarray
    basis: str
    dirs: np.ndarray
    regressor: np.ndarray

    def __post_init__(self) -> None:
        self.names = tuple(str(n) for n in self.names)
        self.default = np.asarray(self.default, dtype=np.float64).reshape(-1)
        self.bounds = np.asarray(self.bounds, dtype=np.float64).reshape(-1, 2)
        self.dirs = np.ascontiguousarray(self.dirs, dtype=np.float32)
        self.regressor = np.ascontiguousarray(self.regressor, dtype=np.float32)
        s = len(self.names)
        want_b = s if self.basis == "betas" else phenotype_feature_count(s)
        if self.basis not in BASES:
            raise FiteError("unknown shape basis", field="shape_basis", expected=str(BASES),
                            found=self.basis)
        for field, got, want in (("shape_default", self.default.shape, (s,)),
                                 ("shape_range", self.bounds.shape, (s, 2)),
                                 ("shapedirs", self.dirs.shape[1:], (3, want_b))):
            if tuple(got) != want:
                raise FiteError("wrong shape", field=field, expected=str(list(want)),
                                found=str(list(got)))
        if not (self.bounds[:, 0] <= self.default).all() or not (
                self.default <= self.bounds[:, 1]).all():
            raise FiteError("shape default outside its range", field="shape_default",
                            expected=str(self.bounds.tolist()), found=str(self.default.tolist()))

    @classmethod
    def smpl(cls, dirs: np.ndarray, regressor: np.ndarray) -> ShapeSpace:
        """SMPL's betas: ``beta0..beta{B-1}``, default 0, bounds +-5."""
        b = dirs.shape[2]
        return cls(tuple(f"beta{k}" for k in range(b)), np.zeros(b),
                   np.tile([-SMPL_BETA_BOUND, SMPL_BETA_BOUND], (b, 1)), "betas", dirs,
                   regressor)

    @property
    def size(self) -> int:
        """Number of parameters ``S``."""
        return len(self.names)

    @property
    def num_blend_shapes(self) -> int:
        """Number of blend shapes ``B``."""
        return int(self.dirs.shape[2])

    def check(self, values: Any, field: str = "shape") -> np.ndarray:
        """``values [S]`` as float64, or a :class:`FiteError` naming ``field`` (length,
        finiteness, bounds). SMPL betas may be given shorter (the rest are 0)."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if self.basis == "betas" and v.size < self.size:
            v = np.concatenate([v, np.zeros(self.size - v.size)])
        if self.basis == "betas" and v.size > self.size:
            if np.abs(v[self.size:]).max() > 0:
                raise FiteError("more betas than the body has blend shapes", field=field,
                                expected=f"<= {self.size}", found=str(v.size))
            v = v[:self.size]
        if v.size != self.size:
            raise FiteError("wrong number of shape values", field=field,
                            expected=f"{self.size} ({', '.join(self.names)})", found=str(v.size))
        if not np.isfinite(v).all():
            raise FiteError("non-finite shape values", field=field, found=str(v.tolist()))
        lo, hi = self.bounds.T
        bad = np.flatnonzero((v < lo - 1e-7) | (v > hi + 1e-7))
        if bad.size:
            k = int(bad[0])
            raise FiteError("shape value outside its range", field=f"{field}.{self.names[k]}",
                            expected=f"{lo[k]:g}..{hi[k]:g}", found=f"{v[k]:g}")
        return v

    def from_names(self, named: Mapping[str, float], field: str = "shape") -> np.ndarray:
        """Values ``[S]`` from ``{name: value}``; parameters not named keep their default."""
        out = self.default.copy()
        for name, val in named.items():
            if name not in self.names:
                raise FiteError("unknown shape parameter", field=f"{field}.{name}",
                                expected=", ".join(self.names), found=name)
            try:
                out[self.names.index(name)] = float(val)
            except (TypeError, ValueError) as exc:
                raise FiteError("shape value is not a number", field=f"{field}.{name}",
                                found=repr(val)) from exc
        return self.check(out, field)

    def parse(self, text: str, field: str = "--shape") -> np.ndarray:
        """Values from ``"v1,v2,..."`` (every parameter in order) or ``"name=v,..."`` (the
        others keep their default)."""
        items = [t.strip() for t in str(text).split(",") if t.strip()]
        if items and all("=" in t for t in items):
            pairs = (t.split("=", 1) for t in items)
            return self.from_names({k.strip(): v.strip() for k, v in pairs}, field)
        try:
            return self.check([float(t) for t in items], field)
        except ValueError as exc:
            raise FiteError("shape values are not numbers", field=field, found=text) from exc

    def features(self, values: Any) -> Any:
        """``phi`` of shape values ``[..., S]`` (numpy or torch) -> ``[..., B]``."""
        if isinstance(values, np.ndarray):
            return shape_features(values - self.default, self.basis)
        import torch

        default = torch.as_tensor(self.default, dtype=values.dtype, device=values.device)
        return shape_features(values - default, self.basis)

    def offsets(self, values: Any) -> Any:
        """Vertex offsets ``[V, 3]`` from the default shape (numpy, or torch ``[S]`` ->
        ``[V, 3]`` differentiably)."""
        phi = self.features(values)
        if isinstance(phi, np.ndarray):
            return np.einsum("vcb,b->vc", self.dirs.astype(np.float64), phi)
        import torch

        dirs = torch.as_tensor(self.dirs, dtype=phi.dtype, device=phi.device)
        return torch.einsum("vcb,b->vc", dirs, phi)

    def describe(self) -> dict:
        """The facts ``fite body info`` prints."""
        return {"shape_blend_shapes": self.num_blend_shapes, "shape_names": list(self.names),
                "shape_default": [round(float(x), 6) for x in self.default],
                "shape_range": [[float(a), float(b)] for a, b in self.bounds],
                "shape_basis": self.basis}
