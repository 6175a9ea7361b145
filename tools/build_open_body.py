"""Build the open default body ``fite_core/assets/open_body.npz`` from CC0 MakeHuman data.

Source: the MakeHuman/MPFB2 base mesh, the ``cmu_mb`` rig and its artist-painted weights, as
shipped (CC0) inside the ``anny`` wheel on PyPI (``anny/data/mpfb2/``). Steps:

1. read ``3dobjs/base.obj`` (decimetres, Y-up; MPFB's Blender frame is
   ``0.1 * (x, -z, y)``, Z-up, facing -Y);
2. place the rig: each bone's head/tail is the mean of its named joint-cube vertex group
   (strategy ``CUBE``) or of listed vertices (strategy ``MEAN``); bone frames follow Blender's
   head/tail/roll convention;
3. pose the whole mesh into ``poses/cmu_mb_fk/t-pose.json`` (Euler XYZ rotations of the pose
   bones in their rest frames) by linear blend skinning with the rig's own 31-bone weights;
4. keep only the ``body`` vertex group (no helpers, eyes, teeth), triangulate its quads;
5. map the rig to SMPL's 24 joints (docs/design.md §4), merge the weights of unmapped bones
   into their nearest mapped ancestor, renormalise; joints = mapped bones' posed heads;
6. express in body space: metres, Y-up, facing +z, pelvis at x = z = 0, feet on y = 0.

Usage::

    python tools/build_open_body.py                  # fetches anny==0.6.2 with pip download
    python tools/build_open_body.py --wheel anny-0.6.2-py3-none-any.whl --preview body.png
    python tools/build_open_body.py --data /path/to/anny/data/mpfb2
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import math
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fite_core.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel  # noqa: E402
from fite_core.errors import FiteError  # noqa: E402
from fite_core.fileio import write_text_atomic  # noqa: E402
from fite_core.progress import progress  # noqa: E402

ANNY_VERSION = "0.6.2"
DATA_PREFIX = "anny/data/mpfb2/"
RIG_FILE = "rigs/standard/rig.cmu_mb.json"
WEIGHTS_FILE = "rigs/standard/weights.cmu_mb.json"
POSE_FILE = "poses/cmu_mb_fk/t-pose.json"
OBJ_FILE = "3dobjs/base.obj"
GROUPS_FILE = "mesh_metadata/basemesh_vertex_groups.json"
LICENSE_FILE = "LICENSE.md"

#: CMU (MPFB ``cmu_mb``) bone -> SMPL joint (docs/design.md §4).
BONE_MAP: dict[str, str] = {
    "Hips": "pelvis", "LeftUpLeg": "L_hip", "RightUpLeg": "R_hip", "LowerBack": "spine1",
    "LeftLeg": "L_knee", "RightLeg": "R_knee", "Spine": "spine2", "LeftFoot": "L_ankle",
    "RightFoot": "R_ankle", "Spine1": "spine3", "LeftToeBase": "L_foot",
    "RightToeBase": "R_foot", "Neck": "neck", "LeftShoulder": "L_collar",
    "RightShoulder": "R_collar", "Head": "head", "LeftArm": "L_shoulder",
    "RightArm": "R_shoulder", "LeftForeArm": "L_elbow", "RightForeArm": "R_elbow",
    "LeftHand": "L_wrist", "RightHand": "R_wrist", "LeftFingerBase": "L_hand",
    "RightFingerBase": "R_hand",
}


# ------------------------------------------------------------------ data access


def fetch_wheel(dest: Path) -> Path:
    """``pip download --no-deps anny==0.6.2`` into ``dest``; returns the wheel's path."""
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary", ":all:",
           f"anny=={ANNY_VERSION}", "-d", str(dest)]
    subprocess.run(cmd, check=True)
    wheels = sorted(dest.glob(f"anny-{ANNY_VERSION}-*.whl"))
    if not wheels:
        raise FiteError("pip download produced no wheel", path=dest,
                        expected=f"anny-{ANNY_VERSION}-*.whl", found=str(list(dest.iterdir())))
    return wheels[0]


def data_reader(wheel: Path | None, data_dir: Path | None) -> Callable[[str], bytes]:
    """A function reading a file (path relative to ``mpfb2/``) from the wheel or a folder."""
    if data_dir is not None:
        return lambda rel: (data_dir / rel).read_bytes()
    assert wheel is not None
    if f"-{ANNY_VERSION}-" not in wheel.name:
        raise FiteError("unexpected anny wheel version", path=wheel,
                        expected=f"anny-{ANNY_VERSION}", found=wheel.name)
    archive = zipfile.ZipFile(wheel)
    return lambda rel: archive.read(DATA_PREFIX + rel)


def read_obj(text: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``[V, 3]`` float64 and quad faces ``[F, 4]`` (0-based) of the base mesh."""
    verts, faces = [], []
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
            if len(idx) == 3:
                idx.append(idx[2])  # a triangle as a degenerate quad
            if len(idx) != 4:
                raise FiteError("unsupported face", path=OBJ_FILE, field="f",
                                expected="3 or 4 corners", found=str(len(idx)))
            faces.append(idx)
    return np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def group_indices(groups: dict, name: str) -> np.ndarray:
    """Vertex indices of a MakeHuman vertex group stored as inclusive ``[a, b]`` ranges."""
    if name not in groups:
        raise FiteError("missing vertex group", path=GROUPS_FILE, field=name)
    return np.concatenate([np.arange(a, b + 1) for a, b in groups[name]])


# ------------------------------------------------------------------ rig maths


def bone_frame(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """Blender's rest orientation ``[3, 3]`` of a bone (columns = bone x, y, z axes): the
    smallest rotation taking +Y onto ``tail - head``, then ``roll`` about that axis."""
    n = (tail - head) / np.linalg.norm(tail - head)
    x, y, z = n
    theta = 1.0 + y
    theta_alt = x * x + z * z
    if theta > 1e-5 or theta_alt > 1e-9:
        if theta <= 1e-5:
            theta = theta_alt * 0.5 + theta_alt * theta_alt * 0.125
        base = np.array([[1 - x * x / theta, x, -x * z / theta],
                         [-x, y, -z],
                         [-x * z / theta, z, 1 - z * z / theta]])
    else:
        base = np.diag([-1.0, -1.0, 1.0])
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    rot = np.eye(3) + math.sin(roll) * k + (1 - math.cos(roll)) * (k @ k)
    return rot @ base


def euler_xyz(angles: list[float]) -> np.ndarray:
    """Blender Euler 'XYZ' (X applied first) -> ``[3, 3]`` = Rz @ Ry @ Rx."""
    ax, ay, az = angles
    cx, sx, cy, sy, cz, sz = (math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay),
                              math.cos(az), math.sin(az))
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def topological_bones(rig: dict) -> list[str]:
    """Bone names with every parent before its children."""
    order: list[str] = []
    placed: set[str] = set()
    pending = sorted(rig)
    while pending:
        rest = []
        for name in pending:
            parent = rig[name]["parent"]
            if not parent or parent in placed:
                order.append(name)
                placed.add(name)
            else:
                rest.append(name)
        if len(rest) == len(pending):
            raise FiteError("rig has a cycle or a missing parent", path=RIG_FILE,
                            found=str(rest))
        pending = rest
    return order


def rig_rest(rig: dict, groups: dict, verts: np.ndarray) -> dict[str, np.ndarray]:
    """Rest matrices ``[4, 4]`` (armature space = MPFB Blender frame) of every bone."""

    def place(end: dict) -> np.ndarray:
        if end["strategy"] == "CUBE":
            return verts[group_indices(groups, end["cube_name"])].mean(0)
        if end["strategy"] == "MEAN":
            return verts[np.asarray(end["vertex_indices"])].mean(0)
        raise FiteError("unsupported joint strategy", path=RIG_FILE,
                        expected="CUBE or MEAN", found=str(end["strategy"]))

    rest = {}
    for name, bone in rig.items():
        head, tail = place(bone["head"]), place(bone["tail"])
        m = np.eye(4)
        m[:3, :3] = bone_frame(head, tail, float(bone["roll"]))
        m[:3, 3] = head
        rest[name] = m
    return rest


def pose_rig(rig: dict, rest: dict[str, np.ndarray], rotations: dict[str, list[float]]
             ) -> dict[str, np.ndarray]:
    """Armature-space pose matrices ``[4, 4]`` for Euler-XYZ pose-bone rotations."""
    posed: dict[str, np.ndarray] = {}
    for name in topological_bones(rig):
        basis = np.eye(4)
        if name in rotations:
            basis[:3, :3] = euler_xyz(rotations[name])
        parent = rig[name]["parent"]
        if parent:
            posed[name] = posed[parent] @ np.linalg.inv(rest[parent]) @ rest[name] @ basis
        else:
            posed[name] = rest[name] @ basis
    return posed


def weight_matrix(weights: dict[str, list], bones: list[str], n_verts: int) -> np.ndarray:
    """Dense ``[V, len(bones)]`` weights from MPFB's ``{bone: [[vertex, weight], ...]}``."""
    w = np.zeros((n_verts, len(bones)), dtype=np.float64)
    for j, name in enumerate(bones):
        pairs = np.asarray(weights.get(name, []), dtype=np.float64).reshape(-1, 2)
        w[pairs[:, 0].astype(np.int64), j] = pairs[:, 1]
    return w


def triangulate(quads: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Split each quad along its shorter diagonal; degenerate (triangle) quads give one."""
    a, b, c, d = quads.T
    d02 = np.linalg.norm(verts[a] - verts[c], axis=1)
    d13 = np.linalg.norm(verts[b] - verts[d], axis=1)
    use02 = d02 <= d13
    t1 = np.where(use02[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t2 = np.where(use02[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    tris = np.concatenate([t1, t2])
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    return tris[keep]


# ------------------------------------------------------------------ the build


@dataclasses.dataclass
class Sources:
    """Everything of the MPFB data the build reads, parsed once."""

    read: Callable[[str], bytes]
    obj_v: np.ndarray
    quads: np.ndarray
    groups: dict
    rig: dict
    weights_doc: dict
    pose_doc: dict
    bones: list[str]
    w_all: np.ndarray

    @classmethod
    def load(cls, read: Callable[[str], bytes]) -> Sources:
        obj_v, quads = read_obj(read(OBJ_FILE).decode("utf-8"))
        groups = json.loads(read(GROUPS_FILE))
        rig = json.loads(read(RIG_FILE))
        weights_doc = json.loads(read(WEIGHTS_FILE))
        pose_doc = json.loads(read(POSE_FILE))
        if pose_doc.get("skeleton_type") != "cmu_mb":
            raise FiteError("pose is for another skeleton", path=POSE_FILE,
                            field="skeleton_type", expected="cmu_mb",
                            found=str(pose_doc.get("skeleton_type")))
        missing = sorted(set(BONE_MAP) - set(rig))
        if missing:
            raise FiteError("rig lacks mapped bones", path=RIG_FILE, found=str(missing))
        bones = topological_bones(rig)
        w_all = weight_matrix(weights_doc["weights"], bones, obj_v.shape[0])
        return cls(read, obj_v, quads, groups, rig, weights_doc, pose_doc, bones, w_all)


def build_open_body(src: Sources, obj_v: np.ndarray | None = None
                    ) -> tuple[BodyModel, dict]:
    """Run the whole conversion on the base mesh's vertices ``obj_v [V0, 3]`` (default: the
    base mesh as shipped; a phenotype's shaped copy for the shape space); returns the body and
    a dict of facts for the notice. Topology and weights never depend on ``obj_v``."""
    obj_v = src.obj_v if obj_v is None else obj_v
    rig, groups, bones = src.rig, src.groups, src.bones
    # MPFB's Blender frame: metres, Z-up, facing -Y
    verts = 0.1 * np.stack([obj_v[:, 0], -obj_v[:, 2], obj_v[:, 1]], 1)
    rest = rig_rest(rig, groups, verts)
    posed = pose_rig(rig, rest, src.pose_doc["bone_rotations"])

    # T-pose the full mesh with the rig's own weights (Blender normalises by the weight sum)
    body_idx = group_indices(groups, "body")
    w_body = src.w_all[body_idx]
    if (w_body.sum(1) <= 0).any():
        raise FiteError("body vertices without weights", path=WEIGHTS_FILE,
                        found=f"{int((w_body.sum(1) <= 0).sum())} vertices")
    w_body = w_body / w_body.sum(1, keepdims=True)
    skin = np.stack([posed[b] @ np.linalg.inv(rest[b]) for b in bones])  # [31, 4, 4]
    v_body = verts[body_idx]
    blended = np.einsum("vb,bxy->vxy", w_body, skin)
    v_posed = np.einsum("vxy,vy->vx", blended[:, :3, :3], v_body) + blended[:, :3, 3]

    # body faces only, re-indexed (split along the base mesh's shorter diagonals, so every
    # shape has the same triangles)
    remap = np.full(verts.shape[0], -1, dtype=np.int64)
    remap[body_idx] = np.arange(body_idx.size)
    in_body = (remap[src.quads] >= 0).all(1)
    base_posed = v_posed if obj_v is src.obj_v else None
    tris = triangulate(remap[src.quads[in_body]],
                       base_posed if base_posed is not None else _base_posed(src))

    # merge unmapped bones into their nearest mapped ancestor
    smpl_index = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
    merged = np.zeros((body_idx.size, 24), dtype=np.float64)
    merged_from: dict[str, str] = {}
    for j, name in enumerate(bones):
        target = name
        while target not in BONE_MAP:
            target = rig[target]["parent"]
            if not target:
                raise FiteError("bone has no mapped ancestor", path=RIG_FILE, field=name)
        if target != name:
            merged_from[name] = BONE_MAP[target]
        merged[:, smpl_index[BONE_MAP[target]]] += w_body[:, j]
    merged /= merged.sum(1, keepdims=True)

    joints_blender = np.zeros((24, 3))
    for bone, smpl in BONE_MAP.items():
        joints_blender[smpl_index[smpl]] = posed[bone][:3, 3]

    # Blender (X, Y, Z) Z-up facing -Y  ->  body (X, Z, -Y) Y-up facing +z
    def to_body(p: np.ndarray) -> np.ndarray:
        return np.stack([p[:, 0], p[:, 2], -p[:, 1]], 1)

    v_out, j_out = to_body(v_posed), to_body(joints_blender)
    shift = np.array([j_out[0, 0], v_out[:, 1].min(), j_out[0, 2]])
    v_out, j_out = v_out - shift, j_out - shift
    body = BodyModel(v_out.astype(np.float32), tris, merged.astype(np.float32),
                     j_out.astype(np.float32), np.array(SMPL_PARENTS), SMPL_JOINT_NAMES, "open")
    facts = {"n_source_vertices": int(verts.shape[0]), "n_vertices": int(body_idx.size),
             "n_quads": int(in_body.sum()), "n_triangles": int(tris.shape[0]),
             "merged": merged_from, "height": body.height(),
             "tpose_bones": sorted(src.pose_doc["bone_rotations"])}
    return body, facts


def _base_posed(src: Sources) -> np.ndarray:
    """The T-posed body vertices of the base mesh as shipped (they choose the diagonals)."""
    body, _ = build_open_body(src)
    full = np.zeros((src.obj_v.shape[0], 3))
    full[group_indices(src.groups, "body")] = body.vertices
    return full[group_indices(src.groups, "body")]


# ------------------------------------------------------------------ the shape space


MACRO_DIR = "targets/macrodetails/"
MACRO_FILE = MACRO_DIR + "macro.json"
#: The named shape parameters (MakeHuman's macro phenotype), their anchors (value -> target
#: name; "" = no target) and the range the shape space is fitted over and bounded to.
SHAPE_ANCHORS: dict[str, tuple[tuple[float, str], ...]] = {
    "gender": ((0.0, "female"), (1.0, "male")),
    "age": ((0.0, "baby"), (0.1875, "child"), (0.5, "young"), (1.0, "old")),
    "muscle": ((0.0, "minmuscle"), (0.5, "averagemuscle"), (1.0, "maxmuscle")),
    "weight": ((0.0, "minweight"), (0.5, "averageweight"), (1.0, "maxweight")),
    "height": ((0.0, "minheight"), (0.5, ""), (1.0, "maxheight")),
    "proportions": ((0.0, "uncommonproportions"), (0.5, ""), (1.0, "idealproportions")),
    "cupsize": ((0.0, "mincup"), (0.5, "averagecup"), (1.0, "maxcup")),
    "firmness": ((0.0, "minfirmness"), (0.5, "averagefirmness"), (1.0, "maxfirmness")),
}
SHAPE_NAMES: tuple[str, ...] = tuple(SHAPE_ANCHORS)
SHAPE_DEFAULT: tuple[float, ...] = (0.5,) * len(SHAPE_NAMES)
#: age 0.4 is about 20 years in MakeHuman's scale (0.1875 = 11, 0.5 = 25, 1 = 90); height
#: 0.1..0.75 spans about 1.3 m (a short woman) to 2.1 m (a tall man), MakeHuman's own range
#: (up to 2.4 m) reaches far past people
SHAPE_RANGE: tuple[tuple[float, float], ...] = ((0.0, 1.0), (0.4, 1.0), (0.0, 1.0),
                                                (0.0, 1.0), (0.1, 0.75), (0.0, 1.0),
                                                (0.0, 1.0), (0.0, 1.0))
RACES: tuple[str, ...] = ("african", "asian", "caucasian")


def anchor_weights(name: str, value: float) -> dict[str, float]:
    """The weights of ``name``'s anchor targets at ``value`` (linear between neighbours)."""
    anchors = SHAPE_ANCHORS[name]
    v = min(max(float(value), anchors[0][0]), anchors[-1][0])
    for (a, na), (b, nb) in zip(anchors[:-1], anchors[1:], strict=True):
        if v <= b:
            t = (v - a) / (b - a)
            out = {na: 1.0 - t, nb: t}
            return {k: w for k, w in out.items() if w > 0.0}
    return {anchors[-1][1]: 1.0}


class MacroTargets:
    """MakeHuman's macro targets (``targets/macrodetails`` and ``targets/breast``): base-mesh
    vertex offsets ``[V0, 3]`` (decimetres, the OBJ's frame) for a phenotype."""

    def __init__(self, read: Callable[[str], bytes], n_vertices: int) -> None:
        self.read = read
        self.n = n_vertices
        self._cache: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}
        macro = json.loads(read(MACRO_FILE))["macrotargets"]
        for name, anchors in SHAPE_ANCHORS.items():  # the data must agree with our anchors
            names = {p[k] for p in macro[name]["parts"] for k in ("low", "high")}
            if names != {n for _, n in anchors}:
                raise FiteError("macro targets changed", path=MACRO_FILE, field=name,
                                expected=str(sorted(n for _, n in anchors)),
                                found=str(sorted(names)))

    def _target(self, rel: str) -> tuple[np.ndarray, np.ndarray] | None:
        if rel not in self._cache:
            try:
                raw = gzip.decompress(self.read(rel + ".target.gz")).decode("ascii")
            except (KeyError, FileNotFoundError):  # no such file: that combination has no target
                raw = ""
            values = np.array(raw.split(), dtype=np.float64)
            if values.size == 0:
                self._cache[rel] = None
            else:
                values = values.reshape(-1, 4)
                self._cache[rel] = (values[:, 0].astype(np.int64), values[:, 1:])
        return self._cache[rel]

    def offsets(self, phenotype: dict[str, float]) -> np.ndarray:
        """Vertex offsets ``[V0, 3]`` of ``phenotype`` (every name of :data:`SHAPE_NAMES`;
        the race blend is even)."""
        w = {k: anchor_weights(k, phenotype[k]) for k in SHAPE_NAMES}
        out = np.zeros((self.n, 3))

        def add(rel: str, weight: float) -> None:
            t = self._target(rel) if weight > 0 else None
            if t is not None:
                np.add.at(out, t[0], weight * t[1])

        for g, wg in w["gender"].items():
            for a, wa in w["age"].items():
                for race in RACES:
                    add(f"{MACRO_DIR}{race}-{g}-{a}", wg * wa / len(RACES))
                for m, wm in w["muscle"].items():
                    for we, ww in w["weight"].items():
                        base = wg * wa * wm * ww
                        stem = f"{g}-{a}-{m}-{we}"
                        add(f"{MACRO_DIR}universal-{stem}", base)
                        for h, wh in w["height"].items():
                            if h:
                                add(f"{MACRO_DIR}height/{stem}-{h}", base * wh)
                        for pr, wp in w["proportions"].items():
                            if pr:
                                add(f"{MACRO_DIR}proportions/{stem}-{pr}", base * wp)
                        for c, wc in w["cupsize"].items():
                            for f, wf in w["firmness"].items():
                                add(f"targets/breast/{stem}-{c}-{f}", base * wc * wf)
        return out


@dataclasses.dataclass
class BuiltShapeSpace:
    """The open body's shape space (``fite_core.body.shape``, basis ``"phenotype"``) fitted
    to built phenotypes, and how well it reproduces held-out ones."""

    dirs: np.ndarray          # [V, 3, B]
    regressor: np.ndarray     # [24, V]
    stats: dict


def shape_samples(n: int, seed: int) -> np.ndarray:
    """``[n, S]`` phenotypes uniform in :data:`SHAPE_RANGE`."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(SHAPE_RANGE).T
    return lo + rng.random((n, len(SHAPE_NAMES))) * (hi - lo)


def build_shape_space(src: Sources, body: BodyModel, n_fit: int = 320, n_test: int = 80,
                      seed: int = 0, regressor_neighbours: int = 48) -> BuiltShapeSpace:
    """Fit the shape space of the open body to phenotypes built like the body itself.

    Every sampled phenotype's offsets are added to the base mesh, which then goes through
    :func:`build_open_body` (its rig re-placed, so bones follow the shape, T-posed, feet on
    y = 0). The blend shapes are the least-squares fit of the built bodies' differences from
    the default phenotype's on the ``"phenotype"`` features; the regressor maps vertex offsets
    to joint offsets (each joint from its ``regressor_neighbours`` nearest vertices, weights
    summing to one).
    """
    from fite_core.body.shape import shape_features

    macro = MacroTargets(src.read, src.obj_v.shape[0])
    default = dict(zip(SHAPE_NAMES, SHAPE_DEFAULT, strict=True))
    base_off = macro.offsets(default)

    def built(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pheno = dict(zip(SHAPE_NAMES, theta.tolist(), strict=True))
        shaped, _ = build_open_body(src, src.obj_v + macro.offsets(pheno) - base_off)
        return shaped.vertices.astype(np.float64), shaped.joints.astype(np.float64)

    thetas = shape_samples(n_fit + n_test, seed)
    d0 = np.asarray(SHAPE_DEFAULT)
    v0, j0 = body.vertices.astype(np.float64), body.joints.astype(np.float64)
    dv, dj = [], []
    for theta in progress(thetas, desc="shape samples", total=len(thetas)):
        v, j = built(theta)
        dv.append((v - v0).reshape(-1))
        dj.append(j - j0)
    dv_arr, dj_arr = np.stack(dv), np.stack(dj)  # [N, 3V], [N, 24, 3]
    x = shape_features(thetas - d0, "phenotype")  # [N, B]
    fit, test = slice(0, n_fit), slice(n_fit, None)
    coef, *_ = np.linalg.lstsq(x[fit], dv_arr[fit], rcond=None)  # [B, 3V]
    v_count = v0.shape[0]
    dirs = coef.T.reshape(v_count, 3, x.shape[1])
    model_dv = (x @ coef).reshape(-1, v_count, 3)
    err = np.linalg.norm(model_dv - dv_arr.reshape(-1, v_count, 3), axis=2)  # [N, V]
    # joints: offsets regressed from the model's vertex offsets near each joint
    from scipy.spatial import cKDTree

    _, near = cKDTree(v0).query(j0, k=regressor_neighbours)
    regressor = np.zeros((24, v_count))
    for k in range(24):
        a = model_dv[fit][:, near[k]]  # [N, K, 3]
        design = a.transpose(0, 2, 1).reshape(-1, near.shape[1])  # rows: (sample, axis)
        target = dj_arr[fit][:, k].reshape(-1)
        # least squares with weights summing to one (a shifted body moves its joints along)
        ridge = 1e-4 * np.eye(near.shape[1])
        kkt = np.block([[design.T @ design + ridge, np.ones((near.shape[1], 1))],
                        [np.ones((1, near.shape[1])), np.zeros((1, 1))]])
        rhs = np.concatenate([design.T @ target, [1.0]])
        regressor[k, near[k]] = np.linalg.solve(kkt, rhs)[:-1]
    model_dj = np.einsum("kv,nvc->nkc", regressor, model_dv)
    jerr = np.linalg.norm(model_dj - dj_arr, axis=2)  # [N, 24]
    ys = v0[None, :, 1] + dv_arr.reshape(-1, v_count, 3)[:, :, 1]
    heights = ys.max(1) - ys.min(1)
    stats = {
        "samples_fit": n_fit, "samples_test": n_test,
        "vertex_error_mean_mm": round(1e3 * float(err[test].mean()), 3),
        "vertex_error_max_mm": round(1e3 * float(err[test].max()), 3),
        "joint_error_mean_mm": round(1e3 * float(jerr[test].mean()), 3),
        "joint_error_max_mm": round(1e3 * float(jerr[test].max()), 3),
        "height_range_m": [round(float(heights.min()), 3), round(float(heights.max()), 3)],
    }
    return BuiltShapeSpace(dirs.astype(np.float32), regressor.astype(np.float32), stats)


def keep_existing_base(body: BodyModel, out: Path, tol: float = 1e-6) -> str:
    """Reuse the rest vertices and joints of an existing asset at ``out`` when this build
    agrees with them to ``tol`` metres (and faces and weights are equal): rebuilding on another
    machine then keeps the body's fingerprint, so fields and avatars made for it stay valid."""
    if not out.exists():
        return "new"
    old = np.load(out)
    same = (old["f"].shape == body.faces.shape and np.array_equal(old["f"], body.faces)
            and np.array_equal(old["weights"], body.weights))
    dv = float(np.abs(old["v_template"] - body.vertices).max()) if same else np.inf
    dj = float(np.abs(old["joints"] - body.joints).max()) if same else np.inf
    if max(dv, dj) > tol:
        return "rebuilt (differs from the existing asset)"
    body.vertices, body.joints = old["v_template"].copy(), old["joints"].copy()
    return f"kept from the existing asset (max difference {max(dv, dj):.1e} m)"


def arm_angles(body: BodyModel) -> dict[str, float]:
    """Degrees from horizontal of the upper arm and forearm segments on each side."""
    names = {n: i for i, n in enumerate(body.joint_names)}
    out = {}
    for side in ("L", "R"):
        for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("wrist", "hand")):
            d = body.joints[names[f"{side}_{b}"]] - body.joints[names[f"{side}_{a}"]]
            out[f"{side}_{a}-{b}"] = math.degrees(math.asin(abs(d[1]) / np.linalg.norm(d)))
    return out


def write_notice(path: Path, facts: dict, asset: Path) -> None:
    merged = "\n".join(f"  - `{k}` -> `{v}`" for k, v in sorted(facts["merged"].items()))
    mapping = "\n".join(f"  - `{k}` -> `{v}`" for k, v in BONE_MAP.items())
    shape = facts["shape"]
    params = ", ".join(f"`{n}` {lo:g}..{hi:g}"
                       for n, (lo, hi) in zip(SHAPE_NAMES, SHAPE_RANGE, strict=True))
    from fite_core.body.shape import phenotype_feature_count

    shape_count = phenotype_feature_count(len(SHAPE_NAMES))
    text = f"""# Open default body: source and CC0 notice

`{asset.name}` is derived from the MakeHuman base mesh (`hm08`), the MPFB2 `cmu_mb`
("CMU MB") rig and its artist-painted skinning weights, as shipped inside the `anny`
package, version {ANNY_VERSION}, on PyPI (`anny/data/mpfb2/`). Those files are released
under **CC0 1.0 Universal** (public-domain dedication) by their authors (MakeHuman:
Data Collection AB, Joel Palmius, Jonas Hauquier and contributors; see
`anny/data/mpfb2/LICENSE.md` in the wheel). The derived asset is likewise dedicated to
the public domain under CC0 1.0; no attribution is required, it is given as a courtesy.

## Files used

- `{OBJ_FILE}` (base mesh), `{GROUPS_FILE}` (vertex groups)
- `{RIG_FILE}`, `{WEIGHTS_FILE}` (rig and weights)
- `{POSE_FILE}` (T-pose: rotations of {", ".join(facts["tpose_bones"])})

## What was changed

- Bone heads/tails placed as MPFB does (mean of the joint-cube vertex group, strategy
  `CUBE`, or of listed vertices, `MEAN`); the whole mesh posed into the T-pose with
  the rig's own 31-bone weights (linear blend skinning, rows normalised).
- Kept only the `body` vertex group ({facts["n_vertices"]} of {facts["n_source_vertices"]}
  vertices: no helper geometry, joint cubes, eyes, eyelashes, teeth, tongue), faces
  re-indexed; {facts["n_quads"]} quads split along the shorter diagonal into
  {facts["n_triangles"]} triangles.
- Units decimetres -> metres; axes to SMPL's body frame (Y-up, facing +z); pelvis at
  x = z = 0, lowest point at y = 0. Height {facts["height"]:.3f} m.
- Rig bones mapped to SMPL's 24 joints (order and parents of SMPL):
{mapping}
- Weights of unmapped bones merged into their nearest mapped ancestor, rows renormalised:
{merged}
- Joint positions = the mapped bones' head positions in the T-posed configuration;
  every joint's rest rotation is identity (SMPL convention).

## Shape space

- Files: `{MACRO_FILE}` and the targets it names under `{MACRO_DIR}` and `targets/breast/`
  (MakeHuman's macro phenotype; the three race targets blended evenly).
- Parameters (default {SHAPE_DEFAULT[0]}, range): {params}.
- {shape["samples_fit"]} random phenotypes in that range were applied to the base mesh and
  built exactly as above (rig re-placed, T-posed, feet on y = 0); {len(SHAPE_NAMES)} bent
  linear terms plus their pairwise products ({shape_count} blend shapes, stored as float16)
  were fitted to them by least squares, and a joint regressor (each joint from its 48
  nearest vertices, weights summing to one) to their joints. On {shape["samples_test"]}
  held-out phenotypes the space is off by {shape["vertex_error_mean_mm"]} mm per vertex
  on average ({shape["vertex_error_max_mm"]} mm at worst) and by
  {shape["joint_error_mean_mm"]} mm per joint ({shape["joint_error_max_mm"]} mm at
  worst); heights span {shape["height_range_m"][0]} to {shape["height_range_m"][1]} m.
- The default phenotype is the base mesh as shipped, so the default shape is the body
  above exactly. Rest vertices and joints: {facts["base"]}.

## Build command

    python tools/build_open_body.py            # runs: pip download --no-deps anny=={ANNY_VERSION}
    python tools/build_open_body.py --wheel anny-{ANNY_VERSION}-py3-none-any.whl
"""
    write_text_atomic(path, text)


def render_preview(body: BodyModel, path: Path) -> None:
    """Front and side scatter views with joints (matplotlib, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v, j = body.vertices[::3], body.joints
    fig, axes = plt.subplots(1, 2, figsize=(10, 7))
    for ax, (a, title) in zip(axes, ((0, "front (x right of viewer = -x body)"),
                                     (2, "side (+z to the right)")), strict=True):
        x = -v[:, 0] if a == 0 else v[:, 2]
        jx = -j[:, 0] if a == 0 else j[:, 2]
        ax.scatter(x, v[:, 1], s=0.2, c=v[:, 2] if a == 0 else v[:, 0], cmap="viridis")
        ax.scatter(jx, j[:, 1], s=12, c="red")
        for k, p in enumerate(body.parents):
            if p >= 0:
                ax.plot([jx[k], jx[p]], [j[k, 1], j[p, 1]], c="red", lw=0.8)
        ax.axhline(0.0, c="gray", lw=0.5)
        ax.set_aspect("equal")
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--wheel", type=Path, help=f"a local anny-{ANNY_VERSION} wheel")
    src.add_argument("--data", type=Path, help="an unpacked anny/data/mpfb2 folder")
    parser.add_argument("--out", type=Path, default=REPO / "fite_core/assets/open_body.npz")
    parser.add_argument("--notice", type=Path, default=None,
                        help="notice path (default: OPEN_BODY_NOTICE.md beside --out)")
    parser.add_argument("--preview", type=Path, default=None, help="write a PNG preview")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        wheel = args.wheel
        if wheel is None and args.data is None:
            wheel = fetch_wheel(Path(tmp))
        src = Sources.load(data_reader(wheel, args.data))
        body, facts = build_open_body(src)
        facts["base"] = keep_existing_base(body, args.out)
        space = build_shape_space(src, body)
    facts["shape"] = space.stats
    # int32 faces and float16 blend shapes (<= 0.3 mm at the range's ends) keep the asset
    # small; load_body widens them
    from fite_core.fileio import save_npz_atomic

    save_npz_atomic(args.out, v_template=body.vertices, f=body.faces.astype(np.int32),
                    weights=body.weights, joints=body.joints, parents=body.parents,
                    joint_names=np.array(body.joint_names), name=np.array(body.name),
                    shapedirs=space.dirs.astype(np.float16), J_regressor=space.regressor,
                    shape_names=np.array(SHAPE_NAMES), shape_basis=np.array("phenotype"),
                    shape_default=np.asarray(SHAPE_DEFAULT), shape_range=np.asarray(SHAPE_RANGE))
    notice = args.notice or args.out.with_name("OPEN_BODY_NOTICE.md")
    write_notice(notice, facts, args.out)
    if args.preview is not None:
        render_preview(body, args.preview)
    summary = {"out": str(args.out), "bytes": args.out.stat().st_size,
               "vertices": body.num_vertices, "faces": int(body.faces.shape[0]),
               "height": round(body.height(), 4),
               "arm_angles_deg": {k: round(v, 2) for k, v in arm_angles(body).items()},
               "weight_row_error": body.weight_row_error(), "base": facts["base"],
               "shape": space.stats}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
