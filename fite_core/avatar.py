"""Stage two: the point avatar (paper 3.2, A.1; DESIGN.md section 8) and its inference API.

For each template point ``p`` (canonical) with skinning weights ``w`` and learned geometric
feature ``z`` (64 values per point per subject), and a pose with per-point blended LBS
transform ``(R, t)``:

    point  = R (p + 0.005 C(z)) + t + R (0.01 r) + transl
    normal = normalise(R n)

where ``(r, n) = D([pose feature, z, p])`` and the pose feature is sampled from the four
view U-Nets at the point's projected pixel. Training lives in :mod:`fite_core.avatar_train`.

A run folder (interface 7) holds ``config.toml`` (:class:`AvatarConfig`), ``checkpoint.pt``
(``torch.load(weights_only=True)``), ``log.jsonl`` and ``templates/`` (the templates it was
trained on, copied, so a run is self-contained).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.avatar_mesh import compact_faces, load_mesh_mask
from fite_core.avatar_nets import GEOM_CHANNELS, AvatarNets
from fite_core.body import BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import load_config
from fite_core.lbs import relative_transforms, rotate, skin_points
from fite_core.posmap import PosmapConfig, PosmapRenderer
from fite_core.template import ClothedTemplate

CHECKPOINT_FORMAT = "fite-avatar-1"
CORRECTION_SCALE = 0.005
OFFSET_SCALE = 0.01


@dataclasses.dataclass
class AvatarConfig:
    """Stage-two settings (saved as ``config.toml`` in the run folder).

    ``steps = 0`` means ``epochs`` x batches per epoch. ``num_points = 0``: every template
    point; ``scan_points = 0``: every scan point per frame (else a fresh random subset each
    step). ``normal_start``: fraction of training before which ``lambda_n`` is
    ``lambda_n_early`` (250 of 400 epochs in the paper). ``lr_decay``: the final fraction of
    training over which both learning rates fall (half cosine) to 5 % (0 = constant, the
    paper's). ``mesh_knn``: neighbours whose features a mesh vertex takes;
    ``mesh_smooth``: smoothing passes over the mesh output's displacements from plain LBS.
    """

    profile: str = "paper"
    resolution: int = 256
    unet_depth: int = 7
    unet_width: int = 16
    decoder_width: int = 256
    num_points: int = 0
    scan_points: int = 0
    batch_size: int = 4
    epochs: int = 400
    steps: int = 0
    lr_net: float = 3e-4
    lr_feat: float = 5e-4
    lr_decay: float = 0.0
    lambda_p: float = 1e4
    lambda_n: float = 1.0
    lambda_n_early: float = 1e-6
    normal_start: float = 0.625
    lambda_c_reg: float = 4e2
    lambda_r_reg: float = 2e3
    lambda_g_reg: float = 1.0
    feature_init_std: float = 0.01
    checkpoint_every: int = 200
    log_every: int = 10
    mesh_knn: int = 8
    mesh_smooth: int = 10
    seed: int = 0


PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    # the best one-subject avatar in about 30 minutes on 2 CPU cores
    # (posmaps 64x64 with 6 downsamplings, 2000 points, larger learning rates and an earlier
    # normal-loss switch and a cosine learning-rate tail for the short schedule; 300 steps take
    # about 7 minutes on 2 cores)
    "cpu": {"profile": "cpu", "resolution": 64, "unet_depth": 6, "num_points": 2000,
            "scan_points": 3000, "epochs": 0, "steps": 300, "lr_net": 1e-3, "lr_feat": 1e-3,
            "lr_decay": 0.5, "normal_start": 0.3, "checkpoint_every": 20, "log_every": 5},
    # seconds, for tests and smoke runs
    "tiny": {"profile": "tiny", "resolution": 32, "unet_depth": 5, "unet_width": 4,
             "decoder_width": 32, "num_points": 300, "scan_points": 400, "batch_size": 2,
             "epochs": 0, "steps": 6, "checkpoint_every": 3, "log_every": 1},
}


def profile_config(name: str, **overrides: Any) -> AvatarConfig:
    """The :class:`AvatarConfig` of profile ``paper``, ``cpu`` or ``tiny`` (plus overrides)."""
    if name not in PROFILES:
        raise FiteError("unknown profile", field="profile", expected=f"one of {list(PROFILES)}",
                        found=repr(name))
    cfg = dataclasses.replace(AvatarConfig(), **PROFILES[name])
    return dataclasses.replace(cfg, **overrides)


def _device(device: str | torch.device | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def model_point_index(template: ClothedTemplate, num_points: int, seed: int) -> np.ndarray:
    """The template points a model uses: all, or a fixed random subset (sorted) ``[N]``."""
    n = template.num_points
    if num_points <= 0 or num_points >= n:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng([seed, 7])
    return np.sort(rng.choice(n, size=num_points, replace=False)).astype(np.int64)


def idw_features(src_points: np.ndarray, src_feats: np.ndarray, dst_points: np.ndarray,
                 k: int = 16) -> np.ndarray:
    """Inverse-distance-weighted kNN transfer ``[M, C]`` of ``src_feats [N, C]`` at
    ``src_points [N, 3]`` to ``dst_points [M, 3]``."""
    from scipy.spatial import cKDTree

    k = max(1, min(k, len(src_points)))
    dist, idx = cKDTree(src_points).query(dst_points, k=k)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    w = 1.0 / np.maximum(dist, 1e-8)
    w /= w.sum(1, keepdims=True)
    return (src_feats[idx] * w[..., None]).sum(1).astype(np.float32)


class SubjectState:
    """One subject's fixed data: template, renderer, model points and their projections.

    Tensors (on ``device``): ``points [N,3]``, ``normals [N,3]``, ``weights [N,24]``,
    ``uv [4,N,2]``, ``joints [24,3]``, ``canonical_pose [72]``.
    """

    def __init__(self, name: str, template: ClothedTemplate, point_index: np.ndarray,
                 posmap_config: PosmapConfig, device: torch.device) -> None:
        self.name = name
        self.template = template
        self.device = device
        self.point_index = np.asarray(point_index, dtype=np.int64)
        self.renderer = PosmapRenderer(template, posmap_config).to(device)
        pts = np.asarray(template.points, dtype=np.float32)[self.point_index]
        self.points_np = pts
        self.points = torch.as_tensor(pts, device=device)
        self.normals = torch.as_tensor(
            np.asarray(template.normals, dtype=np.float32)[self.point_index], device=device)
        self.weights = torch.as_tensor(
            np.asarray(template.point_weights, dtype=np.float32)[self.point_index], device=device)
        self.uv = torch.as_tensor(self.renderer.project(pts), device=device)
        self.joints = torch.as_tensor(np.asarray(template.body_joints, dtype=np.float32),
                                      device=device)
        self.canonical_pose = torch.as_tensor(
            np.asarray(template.canonical_pose, dtype=np.float32), device=device)
        self.parents = np.asarray(template.parents, dtype=np.int64)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def posmaps(self, poses: torch.Tensor) -> torch.Tensor:
        """``[B, 4, 3, H, W]`` for ``poses [B, 72]`` (root rotation removed inside)."""
        return self.renderer.posmaps(poses.to(self.device))

    def transforms(self, poses: torch.Tensor) -> torch.Tensor:
        """Canonical-to-pose joint transforms ``[B, 24, 4, 4]`` (full pose, no transl)."""
        return relative_transforms(poses, self.canonical_pose, self.joints, self.parents)


def smoothing_step(faces: np.ndarray, num_vertices: int) -> Any:
    """The sparse ``[V, V]`` operator of one smoothing pass, ``v <- (v + mean of the mesh
    neighbours' v) / 2``, for ``faces [F, 3]``."""
    import scipy.sparse as sp

    faces = np.asarray(faces, dtype=np.int64)
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    n = int(num_vertices)
    adj = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    adj.data[:] = 1.0  # an edge shared by two faces counts once
    deg = np.maximum(np.asarray(adj.sum(1)).ravel(), 1.0)
    return (0.5 * (sp.identity(n, format="csr") + sp.diags(1.0 / deg) @ adj)).tocsr()


def smooth_vertex_values(values: np.ndarray, step: Any, passes: int) -> np.ndarray:
    """``passes`` applications of :func:`smoothing_step`'s ``step`` to ``values [T, V, C]``
    (per frame and vertex); returns the same shape and dtype."""
    t, n, c = values.shape
    flat = values.transpose(1, 0, 2).reshape(n, t * c).astype(np.float64)
    for _ in range(passes):
        flat = step @ flat
    return flat.reshape(n, t, c).transpose(1, 0, 2).astype(values.dtype)


def decode_points(
    nets: AvatarNets,
    subject: SubjectState,
    features: torch.Tensor,
    poses: torch.Tensor,
    transl: torch.Tensor,
    index: torch.Tensor | None = None,
    canon: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    uv: torch.Tensor | None = None,
    chunk_rows: int = 1 << 17,
) -> dict[str, torch.Tensor]:
    """Run the model for one subject.

    Args:
        features: geometric features ``[N, 64]`` of the subject's model points (or of the
            points given by ``canon``/``weights``/``uv``, e.g. mesh vertices).
        poses, transl: ``[B, 72]``, ``[B, 3]``.
        index: optional ``[K]`` subset of the points.

    Returns:
        dict with ``points [B,K,3]``, ``normals [B,K,3]`` (unit), ``offset [B,K,3]`` (the
        scaled residual ``0.01 r`` in canonical orientation) and ``correction [K,3]``
        (``0.005 C(z)``).
    """
    canon = subject.points if canon is None else canon
    weights = subject.weights if weights is None else weights
    uv = subject.uv if uv is None else uv
    if index is not None:
        canon, weights, uv, features = canon[index], weights[index], uv[:, index], features[index]
    b, n = poses.shape[0], canon.shape[0]
    posmaps = subject.posmaps(poses)
    pose_feat = nets.pose_features(posmaps, uv)  # [B,N,64]
    static = torch.cat([features, canon], 1)  # [N,67]
    rows = torch.cat([pose_feat, static[None].expand(b, -1, -1)], 2).reshape(b * n, -1)
    if rows.shape[0] <= chunk_rows or torch.is_grad_enabled():
        r, nrm = nets.decoder(rows)
    else:
        parts = [nets.decoder(rows[i:i + chunk_rows]) for i in range(0, rows.shape[0],
                                                                     chunk_rows)]
        r = torch.cat([p[0] for p in parts])
        nrm = torch.cat([p[1] for p in parts])
    r = r.view(b, n, 3) * OFFSET_SCALE
    nrm = nrm.view(b, n, 3)
    corr = nets.correction(features) * CORRECTION_SCALE  # [N,3]
    t = subject.transforms(poses)  # [B,24,4,4]
    a = (weights @ t.reshape(b, 24, 16)).reshape(b, n, 4, 4)
    rot, trn = a[..., :3, :3], a[..., :3, 3]
    base = canon + corr
    pts = rotate(rot, base[None] + r) + trn
    pts = pts + transl[:, None]
    nrm_w = rotate(rot, nrm)
    nrm_w = nrm_w / nrm_w.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return {"points": pts, "normals": nrm_w, "offset": r, "correction": corr}


def lbs_template(subject: SubjectState, poses: torch.Tensor, transl: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The LBS-posed template points alone (the baseline): ``(points, normals) [B,N,3]``."""
    b, n = poses.shape[0], subject.num_points
    t = subject.transforms(poses)
    a = (subject.weights @ t.reshape(b, 24, 16)).reshape(b, n, 4, 4)
    rot, trn = a[..., :3, :3], a[..., :3, 3]
    pts = rotate(rot, subject.points[None]) + trn + transl[:, None]
    nrm = rotate(rot, subject.normals[None])
    return pts, nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-8)


def check_motion(poses: Any, transl: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate ``poses [T,72]`` and ``transl [T,3]`` (FiteError on shape or NaN)."""
    p = np.asarray(poses, dtype=np.float32)
    t = np.asarray(transl, dtype=np.float32) if transl is not None else np.zeros(
        (len(p) if p.ndim == 2 else 1, 3), np.float32)
    if p.ndim == 1 and p.shape[0] == 72:
        p = p[None]
    if t.ndim == 1 and t.shape[0] == 3:
        t = t[None]
    if p.ndim != 2 or p.shape[1] != 72:
        raise FiteError("wrong shape", field="poses", expected="[T,72]", found=str(list(p.shape)))
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] != p.shape[0]:
        raise FiteError("wrong shape", field="transl", expected=f"[{p.shape[0]},3]",
                        found=str(list(t.shape)))
    for name, arr in (("poses", p), ("transl", t)):
        if not np.isfinite(arr).all():
            raise FiteError("non-finite values", field=name, expected="finite numbers",
                            found=f"{int((~np.isfinite(arr)).sum())} NaN/inf")
    return torch.from_numpy(p.copy()), torch.from_numpy(t.copy())


class Avatar:
    """A trained avatar (interface 9). Use :meth:`load`.

    Attributes:
        template: the subject's :class:`ClothedTemplate`.
        mesh_faces: ``[Fm, 3]`` faces of the template-topology mesh.
        subjects: names of the subjects in the run; ``subject`` the one this avatar poses.
    """

    def __init__(self, run_dir: Path, config: AvatarConfig, nets: AvatarNets,
                 states: list[SubjectState], features: list[torch.Tensor], subject: int,
                 device: torch.device, mesh_keep: np.ndarray | None = None) -> None:
        self.run_dir = run_dir
        self.config = config
        self.nets = nets.eval()
        self.states = states
        self.features = features
        self.subject_index = subject
        self.device = device
        self._mesh: tuple[torch.Tensor, ...] | None = None
        self._smoother: Any = None
        tpl = states[subject].template
        self.mesh_vertex_index, self._mesh_faces = compact_faces(
            np.asarray(tpl.mesh_faces), mesh_keep, len(tpl.mesh_vertices))
        st = states[subject]
        self._preview_order = torch.as_tensor(
            np.random.default_rng(0).permutation(st.num_points), device=device)

    @classmethod
    def load(cls, run_dir: str | Path, subject: int | str = 0,
             device: str | torch.device | None = None, mesh_mask: bool = True) -> Avatar:
        """Load a run folder (``config.toml`` + ``checkpoint.pt`` + ``templates/``, and
        ``mesh_mask.npz`` when there, unless ``mesh_mask`` is False:
        :mod:`fite_core.avatar_mesh`)."""
        run_dir = Path(run_dir)
        ck_path = run_dir / "checkpoint.pt"
        if not ck_path.exists():
            raise FiteError("no checkpoint in the run folder", path=ck_path)
        config = load_config(AvatarConfig, run_dir / "config.toml")
        dev = _device(device)
        ck = load_checkpoint(ck_path)
        nets, states, feats = build_from_checkpoint(run_dir, config, ck, dev)
        names = [s.name for s in states]
        if isinstance(subject, str):
            if subject not in names:
                raise FiteError("no such subject in the run", path=run_dir, field="subject",
                                expected=f"one of {names}", found=repr(subject))
            subject = names.index(subject)
        if not 0 <= subject < len(states):
            raise FiteError("subject index out of range", path=run_dir, field="subject",
                            expected=f"0..{len(states) - 1}", found=str(subject))
        keep = load_mesh_mask(run_dir, subject, len(states[subject].template.mesh_faces)) \
            if mesh_mask else None
        return cls(run_dir, config, nets, states, feats, subject, dev, keep)

    @property
    def state(self) -> SubjectState:
        return self.states[self.subject_index]

    @property
    def template(self) -> ClothedTemplate:
        return self.state.template

    @property
    def subjects(self) -> list[str]:
        return [s.name for s in self.states]

    @property
    def num_points(self) -> int:
        return self.state.num_points

    @property
    def mesh_faces(self) -> np.ndarray:
        """``[Fk, 3]`` faces of the posed mesh, indexing :meth:`pose_mesh`'s vertices: the
        template mesh's faces that the run's mesh mask keeps (all without one)."""
        return self._mesh_faces

    def posmaps(self, pose: Any) -> np.ndarray:
        """The four posmaps ``[4, 3, H, W]`` of one pose ``[72]``."""
        p, _ = check_motion(np.asarray(pose, dtype=np.float32).reshape(-1), None)
        return self.state.posmaps(p)[0].cpu().numpy()

    def _run(self, poses: Any, transl: Any, frame_batch: int, **kw: Any
             ) -> tuple[np.ndarray, np.ndarray]:
        p, t = check_motion(poses, transl)
        feats = self.features[self.subject_index]
        outs_p, outs_n = [], []
        with torch.inference_mode():
            for i in range(0, p.shape[0], frame_batch):
                out = decode_points(self.nets, self.state, feats, p[i:i + frame_batch].to(
                    self.device), t[i:i + frame_batch].to(self.device), **kw)
                outs_p.append(out["points"].float().cpu().numpy())
                outs_n.append(out["normals"].float().cpu().numpy())
        return np.concatenate(outs_p), np.concatenate(outs_n)

    def pose(self, poses: Any, transl: Any, points: int | None = None, frame_batch: int = 4
             ) -> tuple[np.ndarray, np.ndarray]:
        """Posed points and normals ``[T, N, 3]`` float32 in the scan world frame (Y-up).

        ``points``: a preview budget (a fixed subset of the model points, the same for every
        frame and call); None = all.
        """
        index = None
        if points is not None:
            if int(points) < 1:
                raise FiteError("point budget must be positive", field="points",
                                expected=">= 1", found=str(points))
            if int(points) < self.num_points:
                index = self._preview_order[: int(points)]
        return self._run(poses, transl, frame_batch, index=index)

    def _mesh_inputs(self) -> tuple[torch.Tensor, ...]:
        if self._mesh is None:
            st = self.state
            vi = self.mesh_vertex_index
            mv = np.asarray(self.template.mesh_vertices, dtype=np.float32)[vi]
            feats = idw_features(st.points_np, self.features[self.subject_index].cpu().numpy(),
                                 mv, k=self.config.mesh_knn)
            self._mesh = (
                torch.as_tensor(feats, device=self.device),
                torch.as_tensor(mv, device=self.device),
                torch.as_tensor(np.asarray(self.template.mesh_weights, dtype=np.float32)[vi],
                                device=self.device),
                torch.as_tensor(st.renderer.project(mv), device=self.device),
            )
        return self._mesh

    def pose_mesh(self, poses: Any, transl: Any, frame_batch: int = 4) -> np.ndarray:
        """Template-topology mesh vertices ``[T, Vk, 3]`` (faces: :attr:`mesh_faces`): the
        decoder evaluated at the template mesh vertices that a kept face uses
        (:attr:`mesh_vertex_index`), with geometric features carried over by kNN
        inverse-distance weighting; its displacements from plain LBS are then smoothed
        over the mesh (``config.mesh_smooth`` passes)."""
        feats, mv, mw, uv = self._mesh_inputs()
        p, t = check_motion(poses, transl)
        out = []
        with torch.inference_mode():
            for i in range(0, p.shape[0], frame_batch):
                o = decode_points(self.nets, self.state, feats, p[i:i + frame_batch].to(
                    self.device), t[i:i + frame_batch].to(self.device), canon=mv, weights=mw,
                    uv=uv)
                out.append(o["points"].float().cpu().numpy())
        verts = np.concatenate(out)
        if self.config.mesh_smooth > 0:
            if self._smoother is None:
                self._smoother = smoothing_step(self.mesh_faces, len(self.mesh_vertex_index))
            skinned = self.pose_mesh_lbs(poses, transl)
            verts = skinned + smooth_vertex_values(verts - skinned, self._smoother,
                                                   self.config.mesh_smooth)
        return verts

    def pose_mesh_lbs(self, poses: Any, transl: Any) -> np.ndarray:
        """The mesh vertices of :meth:`pose_mesh` posed by plain LBS with their own weights
        (no stage two) ``[T, Vk, 3]``."""
        _, mv, mw, _ = self._mesh_inputs()
        p, t = check_motion(poses, transl)
        with torch.inference_mode():
            out = skin_points(mv[None].expand(p.shape[0], -1, -1), mw,
                              self.state.transforms(p.to(self.device)), t.to(self.device))
        return out.float().cpu().numpy()

    def pose_template(self, poses: Any, transl: Any) -> tuple[np.ndarray, np.ndarray]:
        """The LBS-posed template points alone (baseline) ``[T, N, 3]`` x 2."""
        p, t = check_motion(poses, transl)
        with torch.inference_mode():
            pts, nrm = lbs_template(self.state, p.to(self.device), t.to(self.device))
        return pts.cpu().numpy(), nrm.cpu().numpy()


# ------------------------------------------------------------------- checkpoints


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True``; FiteError when it is not one of ours."""
    path = Path(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a user error here
        raise FiteError("not a readable checkpoint", path=path, expected="torch checkpoint",
                        found=f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise FiteError("not an avatar checkpoint", path=path, field="format",
                        expected=CHECKPOINT_FORMAT,
                        found=str(ck.get("format") if isinstance(ck, dict) else type(ck)))
    return ck


def make_nets(config: AvatarConfig) -> AvatarNets:
    res = int(config.resolution)
    if res % (2 ** config.unet_depth):
        raise FiteError("posmap resolution must be divisible by 2**unet_depth",
                        field="resolution", expected=f"a multiple of {2 ** config.unet_depth}",
                        found=str(res))
    return AvatarNets(config.unet_width, config.unet_depth, config.decoder_width)


def build_from_checkpoint(run_dir: Path, config: AvatarConfig, ck: dict[str, Any],
                          device: torch.device
                          ) -> tuple[AvatarNets, list[SubjectState], list[torch.Tensor]]:
    """Networks, subject states and features of a checkpoint (features as plain tensors)."""
    nets = make_nets(config)
    nets.load_state_dict(ck["nets"])
    nets.to(device)
    states, feats = [], []
    pm_cfg = PosmapConfig(resolution=config.resolution)
    for i, info in enumerate(ck["subjects"]):
        template = ClothedTemplate.load(run_dir / info["template"])
        idx = ck["point_index"][i].numpy()
        if idx.size and idx.max() >= template.num_points:
            raise FiteError("checkpoint and template disagree on the points",
                            path=run_dir / info["template"], field="points",
                            expected=f"> {int(idx.max())} points",
                            found=str(template.num_points))
        states.append(SubjectState(info["name"], template, idx, pm_cfg, device))
        f = ck["features"][i].to(device=device, dtype=torch.float32)
        if f.shape != (len(idx), GEOM_CHANNELS):
            raise FiteError("feature shape mismatch", path=run_dir / "checkpoint.pt",
                            field=f"features[{i}]", expected=f"[{len(idx)},{GEOM_CHANNELS}]",
                            found=str(list(f.shape)))
        feats.append(f)
    return nets, states, feats


# ------------------------------------------------------------------- benchmark


def _matmul_rate(n: int = 1024, reps: int = 5) -> float:
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t0)


_TOY_JOINTS = np.array([
    (0, 0, 0), (0.07, -0.09, 0), (-0.07, -0.09, 0), (0, 0.11, 0), (0.11, -0.47, 0),
    (-0.11, -0.47, 0), (0, 0.24, 0), (0.09, -0.87, -0.02), (-0.09, -0.87, -0.02), (0, 0.29, 0),
    (0.12, -0.93, 0.1), (-0.12, -0.93, 0.1), (0, 0.5, -0.01), (0.08, 0.41, 0), (-0.08, 0.41, 0),
    (0, 0.59, 0.03), (0.18, 0.43, 0), (-0.18, 0.43, 0), (0.44, 0.41, -0.02), (-0.44, 0.41, -0.02),
    (0.7, 0.42, 0), (-0.7, 0.42, 0), (0.78, 0.42, 0), (-0.78, 0.42, 0)], dtype=np.float32)


def procedural_body(subdivisions: int = 3) -> BodyModel:
    """A crude 24-joint humanoid (tubes along the SMPL bones, a head sphere) with distance-
    based skinning weights, for tests and benchmarks when no real body is at hand."""
    import trimesh

    from fite_core.body import SMPL_PARENTS

    parents = np.array(SMPL_PARENTS)
    parts = []
    radius = {0: 0.12, 3: 0.12, 6: 0.13, 9: 0.13, 1: 0.08, 2: 0.08, 4: 0.06, 5: 0.06,
              7: 0.045, 8: 0.045, 12: 0.05, 13: 0.06, 14: 0.06, 16: 0.045, 17: 0.045,
              18: 0.035, 19: 0.035, 20: 0.03, 21: 0.03}
    for child in range(1, 24):
        par = int(parents[child])
        a, b = _TOY_JOINTS[par], _TOY_JOINTS[child]
        if par not in radius or np.linalg.norm(b - a) < 1e-3:
            continue
        seg = trimesh.creation.cylinder(radius=radius[par], segment=np.stack([a, b]),
                                        sections=12)
        parts.append(seg)
    head = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.1)
    head.apply_translation(_TOY_JOINTS[15] + np.array([0, 0.06, 0]))
    parts.append(head)
    mesh = trimesh.util.concatenate(parts)
    v = np.asarray(mesh.vertices, dtype=np.float32)
    d = np.linalg.norm(v[:, None] - _TOY_JOINTS[None], axis=2)
    w = np.exp(-(d - d.min(1, keepdims=True)) / 0.03)
    w /= w.sum(1, keepdims=True)
    return BodyModel(v, np.asarray(mesh.faces), w.astype(np.float32), _TOY_JOINTS.copy(),
                     parents, name="procedural")


def bench_template(n_points: int) -> ClothedTemplate:
    """A template for benchmarks: the open body's when present, else a procedural body."""
    from fite_core.template import template_from_body

    try:
        from fite_core.body import load_body

        body = load_body("open")
    except FiteError:
        body = procedural_body()
    return template_from_body(body, n_points, seed=0)


def bench_avatar(profiles: tuple[str, ...] = ("cpu", "paper"), point_counts: tuple[int, ...] = (
        50000, 10000), frames: int = 2, reps: int = 2) -> list[dict[str, Any]]:
    """Inference benchmark, one dict per case (see ``fite avatar bench``).

    Per profile and point count: per-frame inference time, decoder FLOP/s as a fraction of the
    dense float32 matmul rate measured in the same run, posmap generation by gather vs
    rasterising again, and peak memory.
    """
    import resource

    results: list[dict[str, Any]] = []
    dev = _device(None)
    rate = _matmul_rate()
    template = bench_template(max(point_counts))
    poses = torch.as_tensor(np.random.default_rng(0).normal(0, 0.2, (frames, 72)),
                            dtype=torch.float32)
    transl = torch.zeros(frames, 3)
    for prof in profiles:
        cfg = profile_config(prof)
        torch.manual_seed(0)
        nets = make_nets(cfg).to(dev).eval()
        pm_cfg = PosmapConfig(resolution=cfg.resolution)
        # posmaps: rasterising again for every frame vs the gather (batched over 8 frames)
        pm_poses = poses[:1].expand(8, -1).contiguous()
        t0 = time.perf_counter()
        again = PosmapRenderer(template, pm_cfg)
        again.posmaps(pm_poses[:1])
        raster_s = time.perf_counter() - t0
        st = SubjectState("bench", template, np.arange(template.num_points), pm_cfg, dev)
        st.renderer.posmaps(pm_poses)
        t0 = time.perf_counter()
        for _ in range(reps):
            st.renderer.posmaps(pm_poses)
        gather_s = (time.perf_counter() - t0) / reps / len(pm_poses)
        feats_all = torch.randn(st.num_points, GEOM_CHANNELS, device=dev) * 0.01
        for npts in point_counts:
            idx = torch.arange(min(npts, st.num_points), device=dev)
            with torch.inference_mode():
                decode_points(nets, st, feats_all, poses[:1].to(dev), transl[:1].to(dev), idx)
                t0 = time.perf_counter()
                for _ in range(reps):
                    decode_points(nets, st, feats_all, poses.to(dev), transl.to(dev), idx)
                total = (time.perf_counter() - t0) / reps / frames
                rows = torch.randn(frames * len(idx), nets.decoder.in_ch, device=dev)
                nets.decoder(rows)
                t0 = time.perf_counter()
                for _ in range(reps):
                    nets.decoder(rows)
                dec = (time.perf_counter() - t0) / reps
                pm = st.posmaps(poses.to(dev))
                t0 = time.perf_counter()
                for _ in range(reps):
                    for k, unet in enumerate(nets.unets):
                        unet(pm[:, k])
                unet_s = (time.perf_counter() - t0) / reps / frames
            flops = nets.decoder.flops_per_row() * frames * len(idx)
            if dev.type == "cuda":
                peak = torch.cuda.max_memory_allocated() / 2**20
            else:
                peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            results.append({
                "bench": "avatar", "profile": prof, "points": int(len(idx)),
                "device": dev.type, "resolution": cfg.resolution,
                "frame_s": round(total, 5), "unets_frame_s": round(unet_s, 5),
                "decoder_frame_s": round(dec / frames, 5),
                "decoder_gflops": round(flops / dec / 1e9, 2),
                "matmul_gflops": round(rate / 1e9, 2),
                "decoder_fraction_of_matmul": round(flops / dec / rate, 3),
                "posmap_gather_s": round(gather_s, 6), "posmap_raster_s": round(raster_s, 4),
                "posmap_speedup": round(raster_s / max(gather_s, 1e-9), 1),
                "peak_mem_mib": round(peak, 1),
            })
    return results

