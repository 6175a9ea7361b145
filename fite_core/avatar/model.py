"""A trained point avatar and its inference API (:class:`Avatar`).

An avatar is a stage-two run folder (:mod:`fite_core.avatar.train`): ``config.toml``,
``checkpoint.pt`` (read with ``weights_only=True``), ``templates/`` (the templates it was
trained on, copied, so a run is self-contained) and ``mesh_mask.npz`` when fitted. It poses
the points (:func:`fite_core.avatar.decode.decode_points`) and the template-topology mesh.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.avatar.config import AvatarConfig, load_avatar_config
from fite_core.avatar.decode import SubjectState, check_motion, decode_points, lbs_template
from fite_core.avatar.features import idw_features
from fite_core.avatar.mesh_mask import load_mesh_mask
from fite_core.avatar.networks import GEOM_CHANNELS, AvatarNets, make_nets
from fite_core.avatar.posmap import PosmapConfig
from fite_core.body.lbs import skin_points
from fite_core.device import resolve_device, resolve_precision
from fite_core.errors import FiteError
from fite_core.geometry.mesh import (
    MeshSmoother,
    compact_faces,
    sample_mesh_surface,
)
from fite_core.runs import CHECKPOINT_FILE, CONFIG_FILE, load_checkpoint_file
from fite_core.template.package import ClothedTemplate

SHIPPED_AVATAR = "demo_avatar"
SHIPPED_PRIOR = "prior"


#: the most points :meth:`Avatar.pose` makes (the paper's avatars have 50 000)
MAX_POINTS = 200_000
#: neighbours whose features a new point takes (paper A.6: k = 16)
DENSE_KNN = 16


def shipped_avatar_dir() -> Path:
    """The avatar shipped with fite_core (a dress trained on the open body; ``fite demo
    --retrain`` rebuilds it), wherever fite_core is installed (a checkout, a wheel, the
    Blender extension's site-packages)."""
    from importlib import resources

    return Path(str(resources.files("fite_core") / "assets" / SHIPPED_AVATAR))


def shipped_prior_dir() -> Path:
    """The pretrained prior shipped with fite_core (stage two trained jointly on the open
    body's synthetic outfits and shapes; ``fite prior train`` rebuilds it), from which
    ``fite scan avatar`` starts a new subject (paper A.6)."""
    from importlib import resources

    return Path(str(resources.files("fite_core") / "assets" / SHIPPED_PRIOR))


CHECKPOINT_FORMAT = "fite-avatar-1"



class Avatar:
    """A trained avatar. Use :meth:`load`.

    Attributes:
        template: the subject's :class:`ClothedTemplate`.
        mesh_faces: ``[Fm, 3]`` faces of the template-topology mesh.
        subjects: names of the subjects in the run; ``subject`` the one this avatar poses.
        dtype: the precision of the U-Nets and the decoder (``precision``: ``fp32``,
            ``bf16`` or ``auto``, :func:`fite_core.device.resolve_precision`).
    """

    def __init__(self, run_dir: Path, config: AvatarConfig, nets: AvatarNets,
                 states: list[SubjectState], features: list[torch.Tensor], subject: int,
                 device: torch.device, mesh_keep: np.ndarray | None = None,
                 precision: str | torch.dtype = "fp32") -> None:
        self.run_dir = run_dir
        self.dtype = resolve_precision(precision, device)
        self.config = config
        self.nets = nets.eval()
        self.states = states
        self.features = features
        self.subject_index = subject
        self.device = device
        self._mesh: tuple[torch.Tensor, ...] | None = None
        self._dense: tuple[int, tuple[torch.Tensor, ...]] | None = None
        self._smoother: Any = None
        tpl = states[subject].template
        self.mesh_vertex_index, self._mesh_faces = compact_faces(
            np.asarray(tpl.mesh_faces), mesh_keep, len(tpl.mesh_vertices))
        st = states[subject]
        kept = kept_model_points(tpl, st.points_np, self._mesh_faces, self.mesh_vertex_index) \
            if mesh_keep is not None else np.arange(st.num_points)
        self._output_index = torch.as_tensor(kept, device=device) \
            if len(kept) < st.num_points else None
        self._preview_order = torch.as_tensor(
            kept[np.random.default_rng(0).permutation(len(kept))], device=device)

    @classmethod
    def load(cls, run_dir: str | Path, subject: int | str = 0,
             device: str | torch.device | None = None, mesh_mask: bool = True,
             precision: str = "fp32") -> Avatar:
        """Load a run folder (``config.toml`` + ``checkpoint.pt`` + ``templates/``, and
        ``mesh_mask.npz`` when there, unless ``mesh_mask`` is False:
        :mod:`fite_core.avatar.mesh_mask`)."""
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise FiteError("avatar run folder not found", path=run_dir,
                            expected="a stage-two run folder (config.toml, checkpoint.pt)")
        ck_path = run_dir / CHECKPOINT_FILE
        if not ck_path.exists():
            raise FiteError("no checkpoint in the run folder (train it first, or pick the "
                            "folder that holds checkpoint.pt)", path=ck_path)
        config = load_avatar_config(run_dir / CONFIG_FILE)
        dev = resolve_device(device)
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
        return cls(run_dir, config, nets, states, feats, subject, dev, keep, precision)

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
        """Points of :meth:`pose`'s default output: the model points, less those on the part
        of the watertight template that the mesh mask drops (where it closes a hem or a
        cuff; :func:`kept_model_points`)."""
        return int(len(self._preview_order))

    @property
    def mesh_faces(self) -> np.ndarray:
        """``[Fk, 3]`` faces of the posed mesh, indexing :meth:`pose_mesh`'s vertices: the
        template mesh's faces that the run's mesh mask keeps (all without one)."""
        return self._mesh_faces

    def posmaps(self, pose: Any) -> np.ndarray:
        """The four posmaps ``[4, 3, H, W]`` of one pose ``[72]``."""
        p, _ = check_motion(np.asarray(pose, dtype=np.float32).reshape(-1), None)
        return self.state.posmaps(p)[0].cpu().numpy()

    def _run(self, poses: Any, transl: Any, frame_batch: int,
             features: torch.Tensor | None = None, **kw: Any
             ) -> tuple[np.ndarray, np.ndarray]:
        p, t = check_motion(poses, transl)
        feats = self.features[self.subject_index] if features is None else features
        outs_p, outs_n = [], []
        with torch.inference_mode():
            for i in range(0, p.shape[0], frame_batch):
                out = decode_points(self.nets, self.state, feats, p[i:i + frame_batch].to(
                    self.device), t[i:i + frame_batch].to(self.device), dtype=self.dtype, **kw)
                outs_p.append(out["points"].float().cpu().numpy())
                outs_n.append(out["normals"].float().cpu().numpy())
        return np.concatenate(outs_p), np.concatenate(outs_n)

    def pose(self, poses: Any, transl: Any, points: int | None = None, frame_batch: int = 4
             ) -> tuple[np.ndarray, np.ndarray]:
        """Posed points and normals ``[T, N, 3]`` float32 in the scan world frame (Y-up).

        ``points``: how many, the same for every frame and call; None = the model points
        (:attr:`num_points`: those on faces the mesh mask drops are left out).
        Fewer than the model has: a fixed subset of them (a preview budget). More (up to
        :data:`MAX_POINTS`): the model points and new ones sampled on the template's kept
        mesh faces, whose geometric features are carried over from the model points by
        kNN inverse-distance weighting (``k = 16``, as paper A.6 initialises a new scan's).
        """
        if points is None:
            return self._run(poses, transl, frame_batch, index=self._output_index)
        n = int(points)
        if not 1 <= n <= MAX_POINTS:
            raise FiteError("point budget out of range", field="points",
                            expected=f"1..{MAX_POINTS}", found=str(points))
        if n <= self.num_points:
            return self._run(poses, transl, frame_batch, index=self._preview_order[:n])
        feats, canon, weights, uv = self._dense_inputs(n)
        return self._run(poses, transl, frame_batch, canon=canon, weights=weights, uv=uv,
                         features=feats)

    def _dense_inputs(self, n: int) -> tuple[torch.Tensor, ...]:
        """Features, canonical points, weights and projections of ``n`` points: the model
        points, then ``n - num_points`` samples of the kept mesh faces (seeded, so every
        call gives the same points)."""
        if self._dense is not None and self._dense[0] == n:
            return self._dense[1]
        st, tpl = self.state, self.template
        mv = np.asarray(tpl.mesh_vertices, dtype=np.float32)[self.mesh_vertex_index]
        mw = np.asarray(tpl.mesh_weights, dtype=np.float32)[self.mesh_vertex_index]
        extra, fidx, bary = sample_mesh_surface(mv, self.mesh_faces, n - self.num_points,
                                                seed=1)
        extra = extra.astype(np.float32)
        w = (mw[self.mesh_faces[fidx]] * bary[..., None]).sum(1).astype(np.float32)
        feats = idw_features(st.points_np, self.features[self.subject_index].cpu().numpy(),
                             extra, k=DENSE_KNN)
        dev = self.device
        keep = self._output_index if self._output_index is not None else \
            torch.arange(st.num_points, device=dev)
        out = (torch.cat([self.features[self.subject_index][keep],
                          torch.as_tensor(feats, device=dev)]),
               torch.cat([st.points[keep], torch.as_tensor(extra, device=dev)]),
               torch.cat([st.weights[keep], torch.as_tensor(w, device=dev)]),
               torch.cat([st.uv[:, keep],
                          torch.as_tensor(st.renderer.project(extra), device=dev)], 1))
        self._dense = (n, out)
        return out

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
        over the mesh at ``config.mesh_smooth_length`` metres."""
        return self.pose_mesh_and_lbs(poses, transl, frame_batch)[0]

    def pose_mesh_and_lbs(self, poses: Any, transl: Any, frame_batch: int = 4
                          ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pose_mesh` and :meth:`pose_mesh_lbs` of the same frames, the LBS posing
        done once: ``(mesh, lbs) [T, Vk, 3]`` x 2."""
        feats, mv, mw, uv = self._mesh_inputs()
        p, t = check_motion(poses, transl)
        out = []
        with torch.inference_mode():
            for i in range(0, p.shape[0], frame_batch):
                o = decode_points(self.nets, self.state, feats, p[i:i + frame_batch].to(
                    self.device), t[i:i + frame_batch].to(self.device), canon=mv, weights=mw,
                    uv=uv, dtype=self.dtype)
                out.append(o["points"].float().cpu().numpy())
        skinned = self.pose_mesh_lbs(p, t)
        return self.smooth_mesh(np.concatenate(out), skinned), skinned

    def smooth_mesh(self, verts: np.ndarray, skinned: np.ndarray,
                    length: float | None = None) -> np.ndarray:
        """Mesh vertices ``verts [T, Vk, 3]`` with their displacements from plain LBS
        ``skinned [T, Vk, 3]`` smoothed over ``length`` metres (default
        ``config.mesh_smooth_length``; 0 returns ``verts``)."""
        length = self.config.mesh_smooth_length if length is None else float(length)
        if length <= 0:
            return verts
        if self._smoother is None or self._smoother.length != length:
            mv = np.asarray(self.template.mesh_vertices)[self.mesh_vertex_index]
            self._smoother = MeshSmoother(mv, self.mesh_faces, length)
        return skinned + self._smoother(verts - skinned)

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



def kept_model_points(template: ClothedTemplate, points: np.ndarray, kept_faces: np.ndarray,
                      kept_vertex_index: np.ndarray) -> np.ndarray:
    """Indices (sorted) of the model ``points [N, 3]`` whose nearest template mesh vertex a
    kept face uses (``kept_faces [Fk, 3]`` index ``kept_vertex_index``, as
    :func:`fite_core.geometry.mesh.compact_faces` gives them).

    The watertight template closes hems and cuffs with surface that no scan has; the mesh
    mask drops those faces, and the points sampled there go with them (on the shipped dress
    avatar's held-out motion: 56 of 2 000 points, d_cham x1e5 9.63 -> 8.89)."""
    from scipy.spatial import cKDTree

    used = np.zeros(len(template.mesh_vertices), dtype=bool)
    used[np.asarray(kept_vertex_index)[np.unique(kept_faces)]] = True
    _, nearest = cKDTree(np.asarray(template.mesh_vertices)).query(points)
    return np.flatnonzero(used[nearest]).astype(np.int64)


# ------------------------------------------------------------------- checkpoints


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A stage-two checkpoint (``weights_only``); a :class:`FiteError` when it is not one."""
    return load_checkpoint_file(path, CHECKPOINT_FORMAT)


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
