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

from fite_core.avatar.config import AvatarConfig
from fite_core.avatar.decode import SubjectState, check_motion, decode_points, lbs_template
from fite_core.avatar.features import idw_features
from fite_core.avatar.mesh_mask import load_mesh_mask
from fite_core.avatar.networks import GEOM_CHANNELS, AvatarNets, make_nets
from fite_core.avatar.posmap import PosmapConfig
from fite_core.body.lbs import skin_points
from fite_core.device import resolve_device
from fite_core.errors import FiteError
from fite_core.fileio import load_config
from fite_core.geometry.mesh import compact_faces, smooth_vertex_values, smoothing_step
from fite_core.runs import CHECKPOINT_FILE, CONFIG_FILE, load_checkpoint_file
from fite_core.template.package import ClothedTemplate

SHIPPED_AVATAR = "demo_avatar"


def shipped_avatar_dir() -> Path:
    """The avatar shipped with fite_core (a dress trained on the open body; ``fite demo
    --retrain`` rebuilds it), wherever fite_core is installed (a checkout, a wheel, the
    Blender extension's site-packages)."""
    from importlib import resources

    return Path(str(resources.files("fite_core") / "assets" / SHIPPED_AVATAR))


CHECKPOINT_FORMAT = "fite-avatar-1"



class Avatar:
    """A trained avatar. Use :meth:`load`.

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
        :mod:`fite_core.avatar.mesh_mask`)."""
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise FiteError("avatar run folder not found", path=run_dir,
                            expected="a stage-two run folder (config.toml, checkpoint.pt)")
        ck_path = run_dir / CHECKPOINT_FILE
        if not ck_path.exists():
            raise FiteError("no checkpoint in the run folder (train it first, or pick the "
                            "folder that holds checkpoint.pt)", path=ck_path)
        config = load_config(AvatarConfig, run_dir / CONFIG_FILE)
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
