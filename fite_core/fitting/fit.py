"""Fitting the body to clothed scans: per scan a pose and translation, one shared shape.

The objective (docs/design.md §12.2), over body vertices ``v`` posed by linear blend skinning
from the shape's rest body and scan samples ``p`` with normals:

- **scan to body** (where the clothing is tight or the skin bare): each scan sample's distance
  to its nearest body vertex, mostly along the body normal, under a Geman-McClure kernel of
  width ``sigma`` -- a dress hem 20 cm off the legs costs about as much at 20 cm as at 40 cm,
  so it pulls nothing;
- **body to scan**: each body vertex's distance to its nearest scan sample along the scan
  normal, same kernel (bare shins and tight sleeves hold the limbs);
- **inside the clothing**: a body vertex where the scan's generalized winding number
  (:class:`~fite_core.fitting.inside.InsideGrid`) is below ``inside_threshold`` sticks out of
  the clothing; it pays its squared distance to the scan (not robust: it always pulls back);
- **priors**: squared pose values weighted per joint (hands, feet, wrists and collars are hard
  to see), soft joint limits (:func:`fite_core.motion.builtin.joint_limits` widened by
  ``limit_margin_deg``), a weak pull of the shape to its default, and the shape's bounds
  (values are clamped into them after every step).

Schedule (coarse to fine; docs/design.md §12.2 gives the numbers): for every scan, one
upright start per yaw (the scan's principal horizontal axis turned by each of ``yaw_deg``,
the height value set from the scan's height, centred, feet on its floor) is turned and
shifted, its legs searched (:func:`_leg_search`), its trunk and legs fitted, all starts
together and without the arms' vertices; the best start per scan by the whole objective
continues. Then all scans together with the shared shape: the trunk and legs with the height
value, the legs searched again, each arm searched (:func:`_limb_search`), everything with
the whole shape on ``scan_points`` samples, ``sigma`` shrinking to ``sigma_end``, pairs
searched every ``fine_pairs_every`` steps; last, only when ``height_tries`` names some,
restarts at other heights (:func:`_height_search`).

Scale: the body is scaled only when the scan is taller or shorter than any body the shape
space makes (a child, a very tall person); otherwise the shape's height parameter explains
the height and the scale is 1.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from fite_core.body.lbs import joint_transforms, pose_points
from fite_core.body.model import BodyModel
from fite_core.body.shape import ShapeSpace
from fite_core.data.scans import Scan
from fite_core.errors import FiteError
from fite_core.fileio import check_field_types
from fite_core.fitting.inside import InsideGrid, point_areas
from fite_core.geometry.mesh import face_areas

#: arm poses of the initial alignments: degrees the upper arms are lowered from the T-pose
ARM_DROPS_DEG: dict[str, float] = {"T": 0.0, "A": 45.0, "down": 75.0}
#: SMPL joint indices
L_SHOULDER, R_SHOULDER = 16, 17
#: the arms (collars to hands), held at their starting pose while the alignment poses the
#: trunk and legs: early on, a scan's leg in front of the body pulls whatever body part is
#: nearest, often a hand
ARM_JOINTS: tuple[int, ...] = (13, 14, 16, 17, 18, 19, 20, 21, 22, 23)
ALL_JOINTS: tuple[int, ...] = tuple(range(24))
TRUNK_JOINTS: tuple[int, ...] = tuple(j for j in ALL_JOINTS if j not in ARM_JOINTS)
#: the limbs searched one by one (:func:`_limb_variants`): joints moved, the first two of
#: them set by each variant (hip and knee, shoulder and elbow), the rest reset to zero
LIMBS: dict[str, tuple[int, ...]] = {
    "L_leg": (1, 4, 7, 10), "R_leg": (2, 5, 8, 11),
    "L_arm": (16, 18, 20, 22), "R_arm": (17, 19, 21, 23),
}
LEGS: tuple[str, ...] = ("L_leg", "R_leg")
ARMS: tuple[str, ...] = ("L_arm", "R_arm")
#: leg variants: (hip flexion, hip abduction, knee) in degrees (flexion forward is
#: negative about x; abduction outward)
LEG_VARIANTS: tuple[tuple[float, float, float], ...] = (
    (0, 0, 0), (-45, 0, 0), (-85, 0, 0), (-80, 0, 90), (-45, 0, 90), (25, 0, 65),
    (0, 40, 0), (-30, 0, 120),
)
#: arm variants: (lowered from the T-pose, swung forward, elbow bent), degrees
ARM_VARIANTS: tuple[tuple[float, float, float], ...] = (
    (80, 0, 0), (55, 0, 0), (25, 0, 0), (0, 0, 0), (-40, 0, 0), (60, 50, 0), (10, 80, 0),
    (75, 0, 60), (45, 30, 90),
)
#: vertices (by their dominant joint) kept out of the trunk: upper arms to hands
ARM_VERTEX_JOINTS: tuple[int, ...] = (16, 17, 18, 19, 20, 21, 22, 23)
#: the trunk's and thighs' capsules, as joint pairs: pelvis-spine1-spine2-spine3-neck, hips
#: to knees
CAPSULES: tuple[tuple[int, int], ...] = ((0, 3), (3, 6), (6, 9), (9, 12), (1, 4), (2, 5))
#: depth (metres) at which reaching into a capsule costs one
SELF_DEPTH_M = 0.02
#: nearest neighbours searched for one whose normal agrees, and what "agrees" means
NEIGHBOURS = 8
NORMAL_COS = 0.3
#: pose-prior weight per joint (default 1)
PRIOR_WEIGHTS: dict[str, float] = {
    "L_foot": 10.0, "R_foot": 10.0, "L_hand": 10.0, "R_hand": 10.0, "L_wrist": 3.0,
    "R_wrist": 3.0, "L_collar": 5.0, "R_collar": 5.0, "L_ankle": 2.0, "R_ankle": 2.0,
    "head": 2.0, "neck": 2.0,
}
#: extra pose-prior weight on the axes a hinge joint barely turns about (knees bend about x,
#: elbows about y): joint name -> (x, y, z) factors
HINGE_AXES: dict[str, tuple[float, float, float]] = {
    "L_knee": (1.0, 20.0, 20.0), "R_knee": (1.0, 20.0, 20.0),
    "L_elbow": (20.0, 1.0, 20.0), "R_elbow": (20.0, 1.0, 20.0),
}


@dataclasses.dataclass
class ScanFitConfig:
    """How :func:`fit_scans` fits (saved as ``fit.toml`` beside the fit).

    Attributes:
        scan_points: scan samples per scan in the fine stage.
        coarse_points: scan samples per scan in the alignment and coarse stages.
        body_points: body vertices used in the alignment stage and the limb searches (all
            in the others).
        yaw_deg: initial turns of the scan's principal horizontal axis.
        arms: initial arm poses (keys of :data:`ARM_DROPS_DEG`); the alignment leaves the
            arms' vertices out, so more than one only repeats it (the arms' searches find
            them).
        align_rigid_steps, align_pose_steps: Adam steps of the alignment stage.
        coarse_steps, fine_steps: Adam steps of the joint stages.
        fine_pairs_every: the fine stage finds new pairs every this many steps; the steps
            between score the last pairs at the body's new positions (the body moves
            little there, and the pair searches are most of a step).
        limb_steps: Adam steps of each limb's search (:func:`_limb_search`).
        limb_keep, limb_prune_step: after ``limb_prune_step`` of those steps, each row's
            search goes on with its ``limb_keep`` best candidates only (and the one started
            from the row's own pose); ``limb_keep = 0``, or a ``limb_prune_step`` not
            below ``limb_steps``, keeps every candidate.
        height_tries: offsets of the height value tried after the fine stage
            (:func:`_height_search`; none by default: the longer fine stage does better in
            the same time); height_steps: Adam steps of each try.
        sigma_align: Geman-McClure width (metres) of the alignment's turn and shift (wide:
            a body 30 cm off the scan is still pulled).
        sigma_limbs: the width of the limb searches, the alignment's pose steps and the
            coarse stage's first half; sigma_fine: at the start of the fine stage;
            sigma_end: at its end.
        w_scan_to_body, w_body_to_scan, w_inside: data-term weights.
        w_pose, w_limits, w_shape: prior weights.
        w_self: weight of the arms reaching into the trunk or the thighs.
        inside_threshold: winding number below which a body vertex is outside the clothing.
        inside_tolerance: how far (metres) out of the clothing a vertex may be before it
            pays: the grid's winding number is smooth, and falls below the threshold on a
            bare scan's own surface at the top of the head and the soles, which would
            shrink the body.
        tangential: weight of a pair's distance along the surface against across it (1:
            point to point; small: point to plane, which lets the surfaces slide).
        limit_margin_deg: how far past the joint limits a pose may go before it pays.
        cell: voxel of the inside grid (metres).
        lr_pose, lr_transl, lr_shape: Adam learning rates.
        seed: sampling seed.
    """

    scan_points: int = 12000
    coarse_points: int = 3000
    body_points: int = 2000
    yaw_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    arms: tuple[str, ...] = ("A",)
    align_rigid_steps: int = 40
    align_pose_steps: int = 60
    coarse_steps: int = 150
    limb_steps: int = 20
    limb_keep: int = 3
    limb_prune_step: int = 6
    fine_steps: int = 450
    fine_pairs_every: int = 3
    height_tries: tuple[float, ...] = ()
    height_steps: int = 40
    sigma_align: float = 0.25
    sigma_limbs: float = 0.1
    sigma_fine: float = 0.05
    sigma_end: float = 0.03
    w_scan_to_body: float = 1.0
    w_body_to_scan: float = 0.5
    w_inside: float = 1.0
    w_pose: float = 2e-3
    w_limits: float = 10.0
    w_shape: float = 1e-3
    w_self: float = 1.0
    inside_threshold: float = 0.3
    inside_tolerance: float = 0.01
    tangential: float = 0.2
    limit_margin_deg: float = 5.0
    cell: float = 0.02
    lr_pose: float = 0.03
    lr_transl: float = 0.01
    lr_shape: float = 0.02
    seed: int = 0

    def __post_init__(self) -> None:
        check_field_types(self)
        if self.fine_pairs_every < 1:
            raise FiteError("bad pair interval", field="fine_pairs_every", expected=">= 1",
                            found=str(self.fine_pairs_every))
        if self.limb_keep < 0 or self.limb_prune_step < 1:
            raise FiteError("bad limb-search pruning", field="limb_keep/limb_prune_step",
                            expected="limb_keep >= 0, limb_prune_step >= 1",
                            found=f"{self.limb_keep}, {self.limb_prune_step}")
        for name in ("scan_points", "coarse_points", "body_points"):
            if getattr(self, name) < 100:
                raise FiteError("too few points", field=name, expected=">= 100",
                                found=str(getattr(self, name)))
        bad = [a for a in self.arms if a not in ARM_DROPS_DEG]
        if bad or not self.arms or not self.yaw_deg:
            raise FiteError("bad initial alignments", field="arms/yaw_deg",
                            expected=f"arms from {sorted(ARM_DROPS_DEG)}, >= 1 yaw",
                            found=f"{list(self.arms)}, {list(self.yaw_deg)}")
        widths = (self.sigma_end, self.sigma_fine, self.sigma_limbs, self.sigma_align)
        if not 0 < widths[0] <= widths[1] <= widths[2] <= widths[3]:
            raise FiteError("bad robust widths", field="sigma_*",
                            expected="0 < sigma_end <= sigma_fine <= sigma_limbs <= sigma_align",
                            found=str(widths))


def read_fit_config(path: str | Path) -> ScanFitConfig:
    """A :class:`ScanFitConfig` from a TOML of its values, or from a ``fit.toml`` (its
    ``[config]`` table), as ``fite scan fit --config`` takes it."""
    from fite_core.fileio import config_from_dict, read_toml

    data = read_toml(path)
    return config_from_dict(ScanFitConfig, data.get("config", data), path)


@dataclasses.dataclass
class ScanTarget:
    """What the fitter needs of one scan (body space).

    Attributes:
        name: the scan's file stem (made unique).
        points: ``[N, 3]`` outer-surface samples; normals: ``[N, 3]`` unit normals.
        inside: the scan's winding numbers on a grid.
        floor: lowest height of the scan (metres).
        height: its extent along Y.
        area: the outer surface's area (m^2; 0 for a point cloud: unknown).
    """

    name: str
    points: np.ndarray
    normals: np.ndarray
    inside: InsideGrid
    floor: float
    height: float
    area: float

    @classmethod
    def from_scan(cls, scan: Scan, name: str, n_points: int, cell: float, seed: int = 0
                  ) -> ScanTarget:
        """Samples of the scan's outer surface and its inside grid (a point cloud needs
        normals)."""
        if scan.faces is not None:
            from fite_core.data.occupancy import outer_surface_samples

            try:
                pts, nrm = outer_surface_samples(scan.vertices, scan.faces, n_points, seed=seed)
            except FiteError as exc:
                raise FiteError(exc.message, path=scan.path, field="faces",
                                expected=exc.expected, found=exc.found) from exc
            inside = InsideGrid.of_mesh(scan.vertices, scan.faces, cell=cell)
            area = float(face_areas(scan.vertices, scan.faces).sum() * _outer_share(
                scan, pts, nrm))
        else:
            if scan.normals is None:
                raise FiteError("a point cloud needs normals to be fitted (inside and "
                                "outside come from them)", path=scan.path,
                                expected="nx, ny, nz per point")
            n = min(n_points, len(scan.vertices))
            pts, nrm = scan.sample(n, seed=seed)
            inside = InsideGrid.of_points(scan.vertices, scan.normals,
                                          point_areas(scan.vertices), cell=cell)
            area = 0.0
        y = scan.vertices[:, 1]
        return cls(name, pts.astype(np.float32), nrm.astype(np.float32), inside,
                   float(y.min()), float(y.max() - y.min()), area)


def _outer_share(scan: Scan, outer: np.ndarray, normals: np.ndarray) -> float:
    """The fraction of a mesh scan's area on its outer surface (1 for a single-layer
    scan): the share of area-uniform samples that :func:`outer_surface_samples` keeps."""
    from fite_core.data.occupancy import outer_fraction
    from fite_core.geometry.mesh import face_normals, sample_mesh_surface

    assert scan.faces is not None
    pts, fidx, _ = sample_mesh_surface(scan.vertices, scan.faces, 2000, seed=1)
    return outer_fraction(scan.vertices, scan.faces, pts,
                          face_normals(scan.vertices, scan.faces)[fidx])


@dataclasses.dataclass
class ScanFit:
    """The fit of one scan: ``pose [72]``, ``transl [3]`` and how well it fits."""

    name: str
    pose: np.ndarray
    transl: np.ndarray
    mean_scan_to_body_m: float
    inside_fraction: float
    start: str


@dataclasses.dataclass
class FitResult:
    """The result of :func:`fit_scans`.

    Attributes:
        body: the fitted rest body (shape applied, scaled by ``scale``).
        shape: ``[S]`` shape values; scale: the uniform scale applied after the shape.
        scans: one :class:`ScanFit` per scan, in the order given.
        fit_s: wall seconds of the optimisation.
        config: the configuration used.
    """

    body: BodyModel
    shape: np.ndarray
    scale: float
    scans: list[ScanFit]
    fit_s: float
    config: ScanFitConfig

    @property
    def poses(self) -> np.ndarray:
        """``[K, 72]``."""
        return np.stack([s.pose for s in self.scans])

    @property
    def transls(self) -> np.ndarray:
        """``[K, 3]``."""
        return np.stack([s.transl for s in self.scans])


@dataclasses.dataclass
class FitStart:
    """A starting point given by the user (a previous fit, edited): ``shape [S]``, ``scale``,
    per scan ``pose [K, 72]`` and ``transl [K, 3]``. The alignment stage is skipped."""

    shape: np.ndarray
    scale: float
    pose: np.ndarray
    transl: np.ndarray


# ---------------------------------------------------------------------------- the model


class _BodyModel:
    """The open parameters of the fit and the posed body they give (torch, float32)."""

    def __init__(self, body: BodyModel) -> None:
        if body.shape_space is None:
            raise FiteError("the body has no shape space to fit", path=body.name,
                            field="shapedirs")
        self.body = body
        self.space = body.shape_space
        self.v0 = torch.as_tensor(body.vertices, dtype=torch.float32)
        self.j0 = torch.as_tensor(body.joints, dtype=torch.float32)
        self.values0 = torch.as_tensor(body.shape_values, dtype=torch.float32)
        self.off0 = torch.as_tensor(self.space.offsets(body.shape_values), dtype=torch.float32)
        self.dirs = torch.as_tensor(self.space.dirs, dtype=torch.float32)
        self.reg = torch.as_tensor(self.space.regressor, dtype=torch.float32)
        self.weights = torch.as_tensor(body.weights, dtype=torch.float32)
        self.faces = body.faces
        self.faces_t = torch.as_tensor(body.faces)
        self.parents = body.parents
        lo, hi = self.space.bounds.T
        self.lo = torch.as_tensor(lo, dtype=torch.float32)
        self.hi = torch.as_tensor(hi, dtype=torch.float32)
        #: the worker threads of the pair searches (:meth:`_Objective.find_pairs`), open for a
        #: whole fit (:func:`fit_scans`); None: each search starts its own
        self.search_pool: ThreadPoolExecutor | None = None
        #: the rest normals of the last shape and scale asked for (most steps hold the shape)
        self._normals_of: tuple[torch.Tensor, float] | None = None
        self._normals = torch.empty(0)

    def rest(self, shape: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices ``[V, 3]`` and joints ``[24, 3]`` of ``shape [S]``."""
        phi = self.space.features(shape)
        delta = torch.einsum("vcb,b->vc", self.dirs, phi) - self.off0
        verts = (self.v0 + delta) * scale
        joints = (self.j0 + self.reg @ delta) * scale
        return verts, joints

    def rest_normals(self, verts: torch.Tensor, shape: torch.Tensor, scale: float
                     ) -> torch.Tensor:
        """Unit normals ``[V, 3]`` (no gradient) of the rest vertices ``verts [V, 3]`` of
        ``shape`` and ``scale``; computed again only when those changed since the last call
        (the alignment and the limb searches hold the shape for hundreds of steps)."""
        key = self._normals_of
        if key is None or key[1] != scale or not torch.equal(key[0], shape):
            with torch.no_grad():
                self._normals = vertex_normals_batched(verts.detach()[None], self.faces_t)[0]
            self._normals_of = (shape.detach().clone(), scale)
        return self._normals

    def posed(self, shape: torch.Tensor, scale: float, pose: torch.Tensor,
              transl: torch.Tensor, subset: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Posed vertices ``[B, n, 3]``, their unit normals ``[B, n, 3]`` (the rest normals
        carried along, no gradient) and joints ``[B, 24, 3]`` for ``pose [B, 72]``; ``n``
        vertices: those of ``subset``, default all."""
        verts, joints = self.rest(shape, scale)
        normals = self.rest_normals(verts, shape, scale)
        w = self.weights
        if subset is not None:
            verts, normals, w = verts[subset], normals[subset], w[subset]
        tfs, posed_joints = joint_transforms(pose, joints, self.parents)
        out, nrm = pose_points(verts, w, tfs, transl, normals=normals)
        return out, nrm.detach(), posed_joints + transl[:, None]


# ---------------------------------------------------------------------------- losses


def _gm(r2: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman-McClure of squared residuals (scaled to ~r2/sigma^2 near 0, 1 far away)."""
    return r2 / (r2 + sigma * sigma)


@dataclasses.dataclass
class _RowPairs:
    """The pairs one row of :meth:`_Objective.data_terms` is scored on.

    Attributes:
        body_of_sample: ``[N]`` for each scan sample, its nearest agreeing body vertex;
            sample_paired: ``[N]`` bool, whether one agreed.
        sample_of_body: ``[n]`` for each body vertex, its nearest agreeing scan sample;
            body_paired: ``[n]`` bool, whether one agreed.
        nearest_sample: ``[n]`` each body vertex's nearest scan sample, agreeing or not.
        outside: ``[n]`` 1.0 where a body vertex is outside the clothing, else 0.0.
    """

    body_of_sample: torch.Tensor
    sample_paired: torch.Tensor
    sample_of_body: torch.Tensor
    body_paired: torch.Tensor
    nearest_sample: torch.Tensor
    outside: torch.Tensor


class _Objective:
    """The data terms and priors for a batch of (scan, start) pairs."""

    def __init__(self, model: _BodyModel, targets: Sequence[ScanTarget], cfg: ScanFitConfig,
                 n_points: int, vertex_subset: np.ndarray | None) -> None:
        from scipy.spatial import cKDTree

        self.model, self.cfg = model, cfg
        self.targets = list(targets)
        rng = np.random.default_rng(cfg.seed)
        self.points, self.normals, self.trees = [], [], []
        for t in self.targets:
            idx = rng.choice(len(t.points), size=min(n_points, len(t.points)), replace=False)
            self.points.append(torch.from_numpy(t.points[idx]))
            self.normals.append(torch.from_numpy(t.normals[idx]))
            self.trees.append(cKDTree(t.points[idx]))
        self.subset = None if vertex_subset is None else torch.as_tensor(vertex_subset)
        lo, hi = _limits(cfg.limit_margin_deg)
        self.lim_lo, self.lim_hi = lo, hi
        w = np.ones((24, 3))
        names = model.body.joint_names
        for name, val in PRIOR_WEIGHTS.items():
            if name in names:
                w[names.index(name)] *= val
        for name, axes in HINGE_AXES.items():
            if name in names:
                w[names.index(name)] *= axes
        self.prior_w = torch.as_tensor(w.reshape(72)[3:], dtype=torch.float32)  # [69]
        # self-penetration: the arm vertices (of the subset) and the trunk's capsules
        dominant = model.weights.argmax(1).numpy()
        if self.subset is not None:
            dominant = dominant[self.subset.numpy()]
        self.arm_rows = torch.from_numpy(np.flatnonzero(np.isin(dominant, ARM_VERTEX_JOINTS)))
        with torch.no_grad():
            rest_v, rest_j = model.rest(model.values0, 1.0)
        self.capsule_radii = _capsule_radii(rest_v.numpy(), rest_j.numpy(),
                                            model.weights.argmax(1).numpy())

    def self_penetration(self, verts: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        """``[B]``: how deep the arm vertices of ``verts [B, n, 3]`` reach into the trunk's
        and thighs' capsules (:data:`CAPSULES`, around posed ``joints [B, 24, 3]``), as the
        mean squared depth over ``SELF_DEPTH_M`` squared."""
        arms = verts[:, self.arm_rows]  # [B, m, 3]
        total = torch.zeros(verts.shape[0], dtype=verts.dtype)
        if len(self.arm_rows) == 0:
            return total
        for (ia, ib), r in zip(CAPSULES, self.capsule_radii, strict=True):
            a, b = joints[:, ia, None], joints[:, ib, None]  # [B, 1, 3]
            ab = b - a
            t = ((arms - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
            closest = a + t.clamp(0.0, 1.0)[..., None] * ab
            depth = torch.relu(r - (arms - closest).norm(dim=-1))
            total = total + (depth ** 2).mean(-1)
        return total / SELF_DEPTH_M ** 2

    def data_terms(self, verts: torch.Tensor, normals: torch.Tensor, sigma: float,
                   robust_inside: bool = False, pairs: list[_RowPairs | None] | None = None
                   ) -> dict[str, torch.Tensor]:
        """Scan-to-body, body-to-scan and inside terms ``[B]`` of the posed body vertices
        ``verts [B, n, 3]`` (those of ``subset``) with unit ``normals [B, n, 3]`` (element
        ``b`` is fitted to target ``owner[b]``). A pair counts only where the two
        normals agree (:data:`NORMAL_COS`), so a forearm is not matched to the torso it
        touches; a sample with no agreeing neighbour among its :data:`NEIGHBOURS` nearest
        costs as much as a far one. With ``robust_inside`` the inside term is under the
        same kernel (for ranking starts: a limb near its place but not yet in it would
        otherwise pay more than one hidden in the trunk).

        Most of the time is finding the pairs (k-d tree searches, which release the GIL):
        with torch on more than one thread, the rows' pairs are found on that many threads
        (one row's searches on all of them), outside autograd. The terms are then computed
        one row after the other, so the numbers and their gradients are the same as on one
        thread. Given ``pairs`` (:meth:`find_pairs` on the same rows, perhaps a step
        earlier), those are scored instead of searching again. A row no longer searched
        (:attr:`searched`) scores 0 on all three."""
        found = pairs if pairs is not None else self.find_pairs(verts, normals)
        s2b, b2s, ins = [], [], []
        for b, pr in enumerate(found):
            if pr is None:
                for out in (s2b, b2s, ins):
                    out.append(verts.new_zeros(()))
                continue
            k = self.owner[b]
            vs, vn = verts[b], normals[b]
            p, pn = self.points[k], self.normals[k]
            # scan -> body: nearest agreeing body vertex of each scan sample
            d = p - vs[pr.body_of_sample]
            along = (d * vn[pr.body_of_sample]).sum(-1) ** 2
            r2 = along + self.cfg.tangential * ((d * d).sum(-1) - along)
            s2b.append(torch.where(pr.sample_paired, _gm(r2, sigma), torch.ones_like(r2)).mean())
            # body -> scan: nearest agreeing scan sample of each body vertex
            e = vs - p[pr.sample_of_body]
            along_b = (e * pn[pr.sample_of_body]).sum(-1) ** 2
            r2b = along_b + self.cfg.tangential * ((e * e).sum(-1) - along_b)
            b2s.append(torch.where(pr.body_paired, _gm(r2b, sigma), torch.ones_like(r2b)).mean())
            # inside: vertices out of the clothing pay their squared distance to it
            e0 = vs - p[pr.nearest_sample]
            d0 = torch.relu((e0 * e0).sum(-1).clamp_min(1e-12).sqrt()
                            - self.cfg.inside_tolerance) ** 2
            cost = _gm(d0, sigma) if robust_inside else d0 / (sigma * sigma)
            ins.append((pr.outside * cost).mean())
        return {"scan_to_body": torch.stack(s2b), "body_to_scan": torch.stack(b2s),
                "inside": torch.stack(ins)}

    def find_pairs(self, verts: torch.Tensor, normals: torch.Tensor
                   ) -> list[_RowPairs | None]:
        """The pairs of every row of ``verts [B, n, 3]`` (normals ``[B, n, 3]``), rows side
        by side on torch's threads (see :meth:`data_terms`); None for a row no longer
        searched (:attr:`searched`)."""
        vs_np = verts.detach().numpy()
        vn_detached = normals.detach()
        todo = list(range(verts.shape[0])) if self.searched is None else \
            torch.nonzero(self.searched).flatten().tolist()
        rows, threads = len(todo), torch.get_num_threads()

        def pairs(b: int) -> _RowPairs:
            return self._row_pairs(b, vs_np[b], vn_detached[b], threads if rows == 1 else 1)

        if rows > 1 and threads > 1:
            if self.model.search_pool is not None:
                found = list(self.model.search_pool.map(pairs, todo))
            else:
                with ThreadPoolExecutor(max_workers=min(threads, rows)) as pool:
                    found = list(pool.map(pairs, todo))
        else:
            found = [pairs(b) for b in todo]
        out: list[_RowPairs | None] = [None] * verts.shape[0]
        for b, pr in zip(todo, found, strict=True):
            out[b] = pr
        return out

    def _row_pairs(self, b: int, vs: np.ndarray, vn: torch.Tensor, workers: int = 1
                   ) -> _RowPairs:
        """The pairs of row ``b`` of :meth:`data_terms` (body vertices ``vs [n, 3]``, their
        normals ``vn [n, 3]``, no gradient), its searches on ``workers`` threads."""
        from scipy.spatial import cKDTree

        k = self.owner[b]
        p, pn = self.points[k], self.normals[k]
        with torch.no_grad():
            j, ok = _agreeing(cKDTree(vs).query(p.numpy(), k=NEIGHBOURS, workers=workers)[1],
                              pn, vn)
            i_near = self.trees[k].query(vs, k=NEIGHBOURS, workers=workers)[1]
            i, okb = _agreeing(i_near, vn, pn)
            w = self.targets[k].inside.query(torch.from_numpy(vs))
            outside = (w < self.cfg.inside_threshold).float()
        return _RowPairs(j, ok, i, okb, torch.from_numpy(i_near[:, 0]), outside)

    def priors(self, pose: torch.Tensor, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        body_pose = pose[:, 3:]
        prior = (self.prior_w * body_pose ** 2).sum(-1)
        p = pose.reshape(-1, 24, 3)[:, 1:]
        excess = torch.relu(self.lim_lo[1:] - p) + torch.relu(p - self.lim_hi[1:])
        limits = (excess ** 2).sum((-1, -2))
        sh = ((shape - self.model.values0) ** 2).sum()
        return {"pose": prior, "limits": limits, "shape": sh.expand(pose.shape[0])}

    def evaluate(self, pose: torch.Tensor, transl: torch.Tensor, shape: torch.Tensor,
                 scale: float, sigma: float, robust_inside: bool = False
                 ) -> dict[str, torch.Tensor]:
        """Every term ``[B]`` of the body in ``pose [B,72]``, ``transl [B,3]``."""
        return self.evaluate_on(pose, transl, shape, scale, sigma, robust_inside)[0]

    def evaluate_on(self, pose: torch.Tensor, transl: torch.Tensor, shape: torch.Tensor,
                    scale: float, sigma: float, robust_inside: bool = False,
                    pairs: list[_RowPairs | None] | None = None
                    ) -> tuple[dict[str, torch.Tensor], list[_RowPairs | None]]:
        """:meth:`evaluate`, scored on ``pairs`` when given (else found anew); also returns
        the pairs used."""
        verts, normals, joints = self.model.posed(shape, scale, pose, transl, self.subset)
        found = pairs if pairs is not None else self.find_pairs(verts, normals)
        terms = self.data_terms(verts, normals, sigma, robust_inside, found)
        terms["self"] = self.self_penetration(verts, joints)
        terms.update(self.priors(pose, shape))
        return terms, found

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        c = self.cfg
        return (c.w_scan_to_body * terms["scan_to_body"] + c.w_body_to_scan * terms[
            "body_to_scan"] + c.w_inside * terms["inside"] + c.w_pose * terms["pose"]
            + c.w_limits * terms["limits"] + c.w_shape * terms["shape"]
            + c.w_self * terms["self"])

    owner: list[int]
    #: ``[B]`` bool, the rows still searched (:func:`_limb_search` drops its worst
    #: candidates part way); None: all of them
    searched: torch.Tensor | None = None


def _capsule_radii(verts: np.ndarray, joints: np.ndarray, dominant: np.ndarray
                   ) -> list[float]:
    """A radius per :data:`CAPSULES` segment: 0.9 times the 20th percentile of the distances
    to it of the vertices its first joint dominates (a core inside the flesh)."""
    radii = []
    for ia, ib in CAPSULES:
        p = verts[dominant == ia]
        a, b = joints[ia], joints[ib]
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
        radii.append(0.9 * float(np.percentile(d, 20)) if len(d) else 0.0)
    return radii


def _agreeing(near: np.ndarray, n_from: torch.Tensor, n_to: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """The first of each row's nearest neighbours ``near [N, k]`` whose normal ``n_to``
    agrees with the row's ``n_from`` (cosine > :data:`NORMAL_COS`): ``(index [N], found
    [N] bool)``; rows without one get their nearest and ``found`` False."""
    idx = torch.from_numpy(near)
    agree = (n_from[:, None, :] * n_to[idx]).sum(-1) > NORMAL_COS  # [N, k]
    first = torch.argmax(agree.int(), dim=1)
    return idx.gather(1, first[:, None])[:, 0], agree.any(1)


def vertex_normals_batched(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals ``[B, V, 3]`` of ``verts [B, V, 3]``."""
    tri = verts[:, faces]  # [B, F, 3, 3]
    fn = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    out = torch.zeros_like(verts)
    for c in range(3):
        out.index_add_(1, faces[:, c], fn)
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _limits(margin_deg: float) -> tuple[torch.Tensor, torch.Tensor]:
    from fite_core.motion.builtin import joint_limits

    lo, hi = joint_limits()
    m = math.radians(margin_deg)
    return (torch.as_tensor(lo - m, dtype=torch.float32),
            torch.as_tensor(hi + m, dtype=torch.float32))


# ---------------------------------------------------------------------------- alignment


def _height_value(body: BodyModel, target_height: float) -> tuple[np.ndarray, float]:
    """Shape values (default but ``height``) whose body is ``target_height`` tall, and the
    scale needed when no height value reaches it."""
    space = body.shape_space
    assert space is not None
    values = space.default.copy()
    if "height" not in space.names:
        return values, 1.0
    k = space.names.index("height")
    lo, hi = space.bounds[k]

    def height_at(x: float) -> float:
        v = values.copy()
        v[k] = x
        return body.shaped(v).height()

    h_lo, h_hi = height_at(lo), height_at(hi)
    if target_height <= h_lo:
        values[k] = lo
        return values, target_height / h_lo
    if target_height >= h_hi:
        values[k] = hi
        return values, target_height / h_hi
    a, b = lo, hi
    for _ in range(30):
        mid = 0.5 * (a + b)
        a, b = (mid, b) if height_at(mid) < target_height else (a, mid)
    values[k] = 0.5 * (a + b)
    return values, 1.0


def _initial_height(body: BodyModel, targets: Sequence[ScanTarget]) -> float:
    """A first guess of the person's standing height (the median over scans): the scan's
    height, or, where larger, the height at which the body's area matches the scan's outer
    area (area does not shrink in a lunge or a squat the way height does)."""
    area0 = float(face_areas(body.vertices, body.faces).sum())
    guesses = []
    for t in targets:
        by_area = body.height() * math.sqrt(t.area / area0) if t.area > 0 else 0.0
        guesses.append(max(t.height, by_area))
    return float(np.median(guesses))


def _trunk_vertices(model: _BodyModel, n: int, seed: int) -> np.ndarray:
    """Up to ``n`` random vertices (indices, sorted) not of the arms
    (:data:`ARM_VERTEX_JOINTS`): while the arms are held at a guess, their vertices would
    pull the trunk and the legs towards wherever the scan's arms are not."""
    dominant = model.weights.argmax(1).numpy()
    rows = np.flatnonzero(~np.isin(dominant, ARM_VERTEX_JOINTS))
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(rows, size=min(n, len(rows)), replace=False))


def _height_index(space: ShapeSpace) -> int:
    """The shape value that is most the height: ``height`` when named, else the first
    (SMPL's first beta)."""
    return space.names.index("height") if "height" in space.names else 0


def _principal_yaw(points: np.ndarray) -> float:
    """Yaw (radians about Y) that turns body X onto the scan's widest horizontal axis."""
    xz = points[:, [0, 2]] - points[:, [0, 2]].mean(0)
    _, vecs = np.linalg.eigh(xz.T @ xz)
    ax = vecs[:, -1]  # (x, z) of the widest axis
    # body X = (1, 0, 0) turned by yaw about Y goes to (cos yaw, 0, -sin yaw)
    return math.atan2(-ax[1], ax[0])


def _starts(target: ScanTarget, rest_joints: np.ndarray, rest_floor: float,
            cfg: ScanFitConfig) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Initial ``pose [C, 72]``, ``transl [C, 3]`` and labels of one scan's alignments."""
    yaw0 = _principal_yaw(target.points)
    centre = np.median(target.points, 0)
    poses, transls, labels = [], [], []
    for yaw in cfg.yaw_deg:
        for arms in cfg.arms:
            pose = np.zeros(72)
            pose[1] = yaw0 + math.radians(yaw)  # root about Y
            drop = math.radians(ARM_DROPS_DEG[arms])
            pose[3 * L_SHOULDER + 2] = -drop
            pose[3 * R_SHOULDER + 2] = drop
            transl = np.array([centre[0] - rest_joints[0, 0],
                               target.floor - rest_floor,
                               centre[2] - rest_joints[0, 2]])
            poses.append(pose)
            transls.append(transl)
            labels.append(f"yaw {yaw:g}, arms {arms}")
    return np.stack(poses), np.stack(transls), labels


# ---------------------------------------------------------------------------- the fit


def _optimise(objective: _Objective, pose: torch.Tensor, transl: torch.Tensor,
              shape: torch.Tensor, scale: float, steps: int, sigmas: tuple[float, float],
              free: Sequence[int], fit_shape: bool, cfg: ScanFitConfig,
              tick: Callable[[], None], fit_transl: bool = True, lr_scale: float = 1.0,
              shape_free: Sequence[int] | None = None, yaw_only: bool = False,
              pairs_every: int = 1) -> dict:
    """Adam over the ``free`` joints of ``pose [B,72]``, ``transl [B,3]`` (with
    ``fit_transl``) and, with ``fit_shape``, the shared ``shape`` (kept in its bounds; only
    its ``shape_free`` values when given; with ``yaw_only`` the root turns only about the
    up axis);
    ``sigma`` shrinks geometrically over the steps and the learning rates (``lr_scale``
    times the config's) fall linearly to a tenth, so the last steps settle rather than
    wander. New pairs are found every ``pairs_every`` steps; the steps between score the last
    ones. Returns the last terms ``[B]``."""
    model = objective.model
    pose.requires_grad_(True)
    transl.requires_grad_(fit_transl)
    groups = [{"params": [pose], "lr": cfg.lr_pose}]
    if fit_transl:
        groups.append({"params": [transl], "lr": cfg.lr_transl})
    if fit_shape:
        shape.requires_grad_(True)
        groups.append({"params": [shape], "lr": cfg.lr_shape})
    for g in groups:
        g["lr"] *= lr_scale
    opt = torch.optim.Adam(groups)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: 1.0 - 0.9 * min(step / max(steps - 1, 1), 1.0))
    mask = torch.zeros(24, 3)
    mask[list(free)] = 1.0
    if yaw_only:
        mask[0] = torch.tensor([0.0, 1.0, 0.0])
    mask = mask.reshape(72)
    shape_mask = torch.ones_like(shape)
    if shape_free is not None:
        shape_mask.zero_()
        shape_mask[list(shape_free)] = 1.0
    terms: dict = {}
    pairs = None
    for step in range(max(steps, 1)):
        t = step / max(steps - 1, 1)
        sigma = math.exp((1 - t) * math.log(sigmas[0]) + t * math.log(sigmas[1]))
        terms, pairs = objective.evaluate_on(
            pose, transl, shape, scale, sigma, pairs=pairs if step % pairs_every else None)
        loss = objective.total(terms).sum()
        opt.zero_grad()
        loss.backward()
        pose.grad *= mask
        if fit_shape and shape.grad is not None:
            shape.grad *= shape_mask
        opt.step()
        schedule.step()
        with torch.no_grad():
            if fit_shape:
                shape.copy_(torch.minimum(torch.maximum(shape, model.lo), model.hi))
        tick()
    pose.requires_grad_(False)
    transl.requires_grad_(False)
    shape.requires_grad_(False)
    return {k: v.detach() for k, v in terms.items()}


def _limb_variants(limb: str, pose: torch.Tensor) -> torch.Tensor:
    """``[1 + V, 72]``: ``pose [72]`` itself and with ``limb`` in each of its variants."""
    from fite_core.geometry.rotations import axis_angle_to_quat, quat_mul, quat_to_axis_angle

    joints = LIMBS[limb]
    side = 1.0 if limb.startswith("L") else -1.0
    out = [pose.clone()]
    for a, b, c in (LEG_VARIANTS if limb.endswith("leg") else ARM_VARIANTS):
        p = pose.clone().reshape(24, 3)
        p[list(joints)] = 0.0
        a, b, c = math.radians(a), math.radians(b), math.radians(c)
        if limb.endswith("leg"):
            p[joints[0]] = torch.tensor([a, 0.0, side * b])
            p[joints[1]] = torch.tensor([c, 0.0, 0.0])
        else:
            # swing forward about y, after lowering about z (for the left arm -z lowers)
            q = quat_mul(axis_angle_to_quat(np.array([0.0, -side * b, 0.0])),
                         axis_angle_to_quat(np.array([0.0, 0.0, -side * a])))
            p[joints[0]] = torch.as_tensor(quat_to_axis_angle(q), dtype=p.dtype)
            p[joints[1]] = torch.tensor([0.0, -side * c, 0.0])
        out.append(p.reshape(72))
    return torch.stack(out)


def _limb_search(model: _BodyModel, targets: Sequence[ScanTarget], cfg: ScanFitConfig,
                 limb: str, pose: torch.Tensor, transl: torch.Tensor, shape: torch.Tensor,
                 scale: float, sigmas: tuple[float, float], tick: Callable[[], None],
                 owner: Sequence[int] | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every scan's ``limb`` started from its current pose and from each variant, optimised
    alone for ``limb_steps`` at width ``sigmas[0]`` (wide enough to reach a limb 20 cm off)
    with the rest of the body held (a leg's search moves the translation too: a bent knee
    lowers the pelvis); the best by the whole objective at width ``sigmas[1]`` (the current
    pose included, so nothing gets worse) is kept. After ``limb_prune_step`` steps only the
    ``limb_keep`` best candidates of each row, by the same score, and the one from its
    current pose go on (the searches' pairs are most of a fit's time). Returns the new
    ``pose [K, 72]``, ``transl [K, 3]`` and their scores ``[K]``. Gradient descent moves a
    limb only where the scan is near it; this finds a kicked leg or a raised arm the
    alignment's candidates did not have. Row ``b`` of ``pose`` is of scan ``owner[b]``
    (default: row ``b`` of scan ``b``)."""
    k = pose.shape[0]
    owner = list(range(k)) if owner is None else list(owner)
    tries = torch.cat([_limb_variants(limb, pose[i]) for i in range(k)])  # [k * n, 72]
    n = tries.shape[0] // k
    tr = transl.repeat_interleave(n, 0).clone()
    subset = np.random.default_rng(cfg.seed).choice(
        model.v0.shape[0], size=min(cfg.body_points, model.v0.shape[0]), replace=False)
    obj = _Objective(model, targets, cfg, cfg.coarse_points, subset)
    obj.owner = [owner[i] for i in range(k) for _ in range(n)]
    legs = limb.endswith("leg")

    def ranking() -> torch.Tensor:
        """``[k, n]``: every candidate's score (inf for those no longer searched)."""
        with torch.no_grad():
            terms = obj.evaluate(tries, tr, shape, scale, sigmas[1], robust_inside=True)
            score = obj.total(terms) - cfg.w_shape * terms["shape"]
            if obj.searched is not None:
                score = torch.where(obj.searched, score, torch.inf)
        return score.reshape(k, n)

    done = [0]
    prune = cfg.limb_prune_step < cfg.limb_steps and 0 < cfg.limb_keep < n - 1

    def tick_and_prune() -> None:
        # rows are independent (Adam is elementwise and the shape is held), so a candidate
        # kept follows exactly the path it would have followed with all the others
        done[0] += 1
        if prune and done[0] == cfg.limb_prune_step:
            keep = torch.zeros(k, n, dtype=torch.bool)
            keep[:, 0] = True  # the row's own pose
            keep.scatter_(1, ranking().argsort(1)[:, :cfg.limb_keep], True)
            obj.searched = keep.reshape(-1)
        tick()

    _optimise(obj, tries, tr, shape, scale, cfg.limb_steps, (sigmas[0], sigmas[0]),
              LIMBS[limb], False, cfg, tick_and_prune, fit_transl=legs)
    score = ranking()
    rows = torch.arange(k) * n + score.argmin(1)
    return tries[rows].clone(), tr[rows].clone(), score.min(1).values


def _leg_search(model: _BodyModel, targets: Sequence[ScanTarget], cfg: ScanFitConfig,
                pose: torch.Tensor, transl: torch.Tensor, shape: torch.Tensor, scale: float,
                tick: Callable[[], None], owner: Sequence[int] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Both legs' searches (:func:`_limb_search` at ``sigma_limbs``) in both orders, the
    better kept per row: searched first, the left leg of a scan kicking with its right
    takes the kick and leaves the right nothing to find."""
    sig = (cfg.sigma_limbs, cfg.sigma_limbs)
    results = []
    for first, second in (LEGS, LEGS[::-1]):
        p, t, _ = _limb_search(model, targets, cfg, first, pose, transl, shape, scale, sig,
                               tick, owner)
        results.append(_limb_search(model, targets, cfg, second, p, t, shape, scale, sig,
                                    tick, owner))
    (p0, t0, s0), (p1, t1, s1) = results
    take = (s1 < s0)[:, None]
    return torch.where(take, p1, p0), torch.where(take, t1, t0)


def _height_search(obj: _Objective, pose: torch.Tensor, transl: torch.Tensor,
                   shape: torch.Tensor, scale: float, cfg: ScanFitConfig,
                   tick: Callable[[], None]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The fit restarted with its height value moved by each of ``cfg.height_tries`` and
    optimised for ``height_steps`` at ``sigma_end``; the best by the whole objective (the
    fit itself included) is kept. Returns ``(pose [K, 72], transl [K, 3], shape [S])``.

    A bent knee and a shorter leg explain a crouching scan about equally well to gradient
    descent, which settles on whichever it reaches first (usually the shorter: the fit
    starts from the scan's standing height, which a crouch lowers)."""
    if not cfg.height_tries:  # the default: no restart, so nothing to score
        return pose, transl, shape
    h = _height_index(obj.model.space)
    lo, hi = float(obj.model.lo[h]), float(obj.model.hi[h])

    def score(p: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> float:
        with torch.no_grad():
            return float(obj.total(obj.evaluate(p, t, s, scale, cfg.sigma_end)).sum())

    best = (score(pose, transl, shape), pose, transl, shape)
    for delta in cfg.height_tries:
        p, t, s = pose.clone(), transl.clone(), shape.clone()
        s[h] = min(max(float(s[h]) + delta, lo), hi)
        _optimise(obj, p, t, s, scale, cfg.height_steps, (cfg.sigma_end, cfg.sigma_end),
                  ALL_JOINTS, True, cfg, tick, lr_scale=0.3)
        value = score(p, t, s)
        if value < best[0]:
            best = (value, p, t, s)
    return best[1], best[2], best[3]


def scan_targets(scans: Sequence[Scan], cfg: ScanFitConfig,
                 names: Sequence[str] | None = None) -> list[ScanTarget]:
    """One :class:`ScanTarget` per scan, named ``names`` (default the file stems, made
    unique)."""
    names = list(names) if names is not None else unique_names([s.path for s in scans])
    return [ScanTarget.from_scan(s, n, cfg.scan_points, cfg.cell, cfg.seed + i)
            for i, (s, n) in enumerate(zip(scans, names, strict=True))]


def fit_scans(targets: Sequence[ScanTarget], body: BodyModel,
              cfg: ScanFitConfig | None = None, start: FitStart | None = None,
              progress: Callable[[str, int, int], None] | None = None) -> FitResult:
    """Fit ``body``'s pose per scan and one shape to all scans (body space).

    Args:
        targets: the scans' samples and inside grids (:func:`scan_targets`).
        body: a body with a shape space (the open body, an SMPL file); the fit starts from
            its shape space's default.
        cfg: the schedule and weights (default :class:`ScanFitConfig`).
        start: begin from this instead of the automatic alignment.
        progress: called as ``progress(stage, done, total)`` after every step.
    """
    cfg = cfg or ScanFitConfig()
    if not targets:
        raise FiteError("no scans to fit", field="scans", expected=">= 1 scan")
    t0 = time.perf_counter()
    if body.shape_space is None:
        raise FiteError("the body has no shape space to fit", path=body.name,
                        field="shapedirs")
    base = body.shaped(body.shape_space.default).scaled(1.0)
    model = _BodyModel(base)
    threads = torch.get_num_threads()
    # one set of worker threads for the whole fit: threads started for each search (some 300
    # of them) wait for a free core each time, which beside other jobs made the fit 3x slower
    with ThreadPoolExecutor(max_workers=threads) if threads > 1 else nullcontext() as pool:
        model.search_pool = pool
        try:
            return _fit(model, base, targets, cfg, start, progress, t0)
        finally:
            model.search_pool = None


def _fit(model: _BodyModel, base: BodyModel, targets: Sequence[ScanTarget],
         cfg: ScanFitConfig, start: FitStart | None,
         progress: Callable[[str, int, int], None] | None, t0: float) -> FitResult:
    """:func:`fit_scans` once its arguments are checked (``base``: the body at its shape
    space's default, which ``model`` poses; ``t0``: when the fit started)."""
    k = len(targets)
    if start is not None:
        _check_start(start, model, k)
    total_steps = (0 if start is not None else cfg.align_rigid_steps + cfg.align_pose_steps
                   + 4 * cfg.limb_steps) + cfg.coarse_steps + 6 * cfg.limb_steps \
        + cfg.fine_steps + len(cfg.height_tries) * cfg.height_steps
    done = [0]
    stage = ["align"]

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(stage[0], done[0], total_steps)

    if start is None:
        values, scale = _height_value(base, _initial_height(base, targets))
        shape = torch.as_tensor(values, dtype=torch.float32)
        with torch.no_grad():
            rest_v, rest_j = model.rest(shape, scale)
        rest_v, rest_j = rest_v.numpy(), rest_j.numpy()
        starts = [_starts(t, rest_j, float(rest_v[:, 1].min()), cfg) for t in targets]
        per = len(starts[0][2])
        pose = torch.as_tensor(np.concatenate([s[0] for s in starts]), dtype=torch.float32)
        transl = torch.as_tensor(np.concatenate([s[1] for s in starts]), dtype=torch.float32)
        subset = _trunk_vertices(model, cfg.body_points, cfg.seed)
        obj = _Objective(model, targets, cfg, cfg.coarse_points, subset)
        obj.owner = [i for i in range(k) for _ in range(per)]
        sig = (cfg.sigma_align, cfg.sigma_align)
        # upright first: a turn about the up axis and a shift; then every start's legs
        # searched before the trunk may bend (else it leans to fit a lunge with straight
        # legs); then the trunk and legs
        _optimise(obj, pose, transl, shape, scale, cfg.align_rigid_steps, sig, (0,), False,
                  cfg, tick, yaw_only=True)
        pose, transl = _leg_search(model, targets, cfg, pose, transl, shape, scale, tick,
                                   obj.owner)
        _optimise(obj, pose, transl, shape, scale, cfg.align_pose_steps,
                  (cfg.sigma_limbs, cfg.sigma_limbs), TRUNK_JOINTS, False, cfg, tick)
        with torch.no_grad():
            terms = obj.evaluate(pose, transl, shape, scale, cfg.sigma_limbs,
                                 robust_inside=True)
        # ranked by the whole objective: turned the wrong way round, a kick fits the
        # surface about as well, but only with a leg bent past its limits
        best = (obj.total(terms) - cfg.w_shape * terms["shape"]).reshape(k, per).argmin(1)
        rows = torch.arange(k) * per + best
        pose, transl = pose[rows].clone(), transl[rows].clone()
        labels = [starts[i][2][int(best[i])] for i in range(k)]
    else:
        shape = torch.as_tensor(start.shape, dtype=torch.float32)
        scale = float(start.scale)
        pose = torch.as_tensor(start.pose, dtype=torch.float32).clone()
        transl = torch.as_tensor(start.transl, dtype=torch.float32).clone()
        labels = ["given"] * k

    # coarse: the trunk and legs with the height first, the arms held (early on, a misfit
    # leg or hip pulls whatever hangs near it, often a hand, and the other shape values
    # absorb what the pose still gets wrong); each leg's best start; then the whole shape
    stage[0] = "coarse"
    obj = _Objective(model, targets, cfg, cfg.coarse_points,
                     _trunk_vertices(model, model.v0.shape[0], cfg.seed))
    obj.owner = list(range(k))
    half = cfg.coarse_steps // 2
    _optimise(obj, pose, transl, shape, scale, half, (cfg.sigma_limbs, cfg.sigma_limbs),
              TRUNK_JOINTS, True, cfg, tick, shape_free=(_height_index(model.space),))
    stage[0] = "limbs"
    pose, transl = _leg_search(model, targets, cfg, pose, transl, shape, scale, tick)
    stage[0] = "coarse"
    _optimise(obj, pose, transl, shape, scale, cfg.coarse_steps - half,
              (cfg.sigma_limbs, cfg.sigma_fine), TRUNK_JOINTS, True, cfg, tick,
              shape_free=(_height_index(model.space),))
    # the arms' best starts against the settled trunk, then everything, finely
    stage[0] = "limbs"
    for limb in ARMS:
        pose, transl, _ = _limb_search(model, targets, cfg, limb, pose, transl, shape,
                                       scale, (cfg.sigma_limbs, cfg.sigma_fine), tick)
    stage[0] = "fine"
    obj = _Objective(model, targets, cfg, cfg.scan_points, None)
    obj.owner = list(range(k))
    _optimise(obj, pose, transl, shape, scale, cfg.fine_steps, (cfg.sigma_fine, cfg.sigma_end),
              ALL_JOINTS, True, cfg, tick, lr_scale=0.3, pairs_every=cfg.fine_pairs_every)
    stage[0] = "height"
    pose, transl, shape = _height_search(obj, pose, transl, shape, scale, cfg, tick)

    fitted = base.shaped(shape.numpy().astype(np.float64))
    if scale != 1.0:
        fitted = fitted.scaled(scale)
    fits = []
    with torch.no_grad():
        verts, _, _ = model.posed(shape, scale, pose, transl)
    for i, t in enumerate(targets):
        dist, inside = fit_quality(verts[i].numpy(), base.faces, t)
        fits.append(ScanFit(t.name, pose[i].numpy().astype(np.float64),
                            transl[i].numpy().astype(np.float64), dist, inside, labels[i]))
    return FitResult(fitted, shape.numpy().astype(np.float64), float(scale), fits,
                     round(time.perf_counter() - t0, 3), cfg)


def fit_quality(verts: np.ndarray, faces: np.ndarray, target: ScanTarget) -> tuple[float, float]:
    """``(mean distance of the scan samples to the posed body's surface, fraction of the
    body's vertices inside the scan)``."""
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(
        target.points.astype(np.float64), verts.astype(np.float64), faces.astype(np.int64))
    w = target.inside.query(torch.from_numpy(verts.astype(np.float32))).numpy()
    return float(np.sqrt(d2).mean()), float((w > 0.5).mean())


def _check_start(start: FitStart, model: _BodyModel, k: int) -> None:
    s = model.space
    s.check(start.shape, "start.shape")
    for field, arr, want in (("start.pose", start.pose, (k, 72)),
                             ("start.transl", start.transl, (k, 3))):
        if tuple(np.shape(arr)) != want:
            raise FiteError("the start does not match the scans", field=field,
                            expected=str(list(want)), found=str(list(np.shape(arr))))
    if not 0.5 < float(start.scale) < 2.0:
        raise FiteError("bad scale", field="start.scale", expected="0.5..2",
                        found=str(start.scale))


def unique_names(paths: Sequence[str]) -> list[str]:
    """File stems, with ``_2``, ``_3``... added where two scans share one."""
    out: list[str] = []
    for p in paths:
        stem = Path(p).stem or "scan"
        name, n = stem, 2
        while name in out:
            name, n = f"{stem}_{n}", n + 1
        out.append(name)
    return out
