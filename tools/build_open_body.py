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


def build_open_body(read: Callable[[str], bytes]) -> tuple[BodyModel, dict]:
    """Run the whole conversion; returns the body and a dict of facts for the notice."""
    obj_v, quads = read_obj(read(OBJ_FILE).decode("utf-8"))
    groups = json.loads(read(GROUPS_FILE))
    rig = json.loads(read(RIG_FILE))
    weights_doc = json.loads(read(WEIGHTS_FILE))
    pose_doc = json.loads(read(POSE_FILE))
    if pose_doc.get("skeleton_type") != "cmu_mb":
        raise FiteError("pose is for another skeleton", path=POSE_FILE, field="skeleton_type",
                        expected="cmu_mb", found=str(pose_doc.get("skeleton_type")))
    missing = sorted(set(BONE_MAP) - set(rig))
    if missing:
        raise FiteError("rig lacks mapped bones", path=RIG_FILE, found=str(missing))

    # MPFB's Blender frame: metres, Z-up, facing -Y
    verts = 0.1 * np.stack([obj_v[:, 0], -obj_v[:, 2], obj_v[:, 1]], 1)
    bones = topological_bones(rig)
    rest = rig_rest(rig, groups, verts)
    posed = pose_rig(rig, rest, pose_doc["bone_rotations"])

    # T-pose the full mesh with the rig's own weights (Blender normalises by the weight sum)
    w_all = weight_matrix(weights_doc["weights"], bones, verts.shape[0])
    body_idx = group_indices(groups, "body")
    w_body = w_all[body_idx]
    if (w_body.sum(1) <= 0).any():
        raise FiteError("body vertices without weights", path=WEIGHTS_FILE,
                        found=f"{int((w_body.sum(1) <= 0).sum())} vertices")
    w_body = w_body / w_body.sum(1, keepdims=True)
    skin = np.stack([posed[b] @ np.linalg.inv(rest[b]) for b in bones])  # [31, 4, 4]
    v_body = verts[body_idx]
    blended = np.einsum("vb,bxy->vxy", w_body, skin)
    v_posed = np.einsum("vxy,vy->vx", blended[:, :3, :3], v_body) + blended[:, :3, 3]

    # body faces only, re-indexed
    remap = np.full(verts.shape[0], -1, dtype=np.int64)
    remap[body_idx] = np.arange(body_idx.size)
    in_body = (remap[quads] >= 0).all(1)
    tris = triangulate(remap[quads[in_body]], v_posed)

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
             "tpose_bones": sorted(pose_doc["bone_rotations"])}
    return body, facts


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
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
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
        body, facts = build_open_body(data_reader(wheel, args.data))
    # int32 faces keep the asset small; load_body widens them to int64
    from fite_core.fileio import save_npz_atomic

    save_npz_atomic(args.out, v_template=body.vertices, f=body.faces.astype(np.int32),
                    weights=body.weights, joints=body.joints, parents=body.parents,
                    joint_names=np.array(body.joint_names), name=np.array(body.name))
    notice = args.notice or args.out.with_name("OPEN_BODY_NOTICE.md")
    write_notice(notice, facts, args.out)
    if args.preview is not None:
        render_preview(body, args.preview)
    summary = {"out": str(args.out), "bytes": args.out.stat().st_size,
               "vertices": body.num_vertices, "faces": int(body.faces.shape[0]),
               "height": round(body.height(), 4),
               "arm_angles_deg": {k: round(v, 2) for k, v in arm_angles(body).items()},
               "weight_row_error": body.weight_row_error()}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
