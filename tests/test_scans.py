import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from fite_core.cli import main as fite_main
from fite_core.data.occupancy import OccupancySampleConfig, occupancy_samples, outer_surface_samples
from fite_core.data.subject import (
    ScanFrame,
    SubjectInfo,
    open_subject,
    read_frame,
    write_frame,
    write_subject_info,
)
from fite_core.errors import FiteError
from fite_core.fileio import save_npz_atomic
from fite_core.geometry.mesh import winding_numbers


def sphere(radius: float = 0.5, subdiv: int = 3, center=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return np.asarray(s.vertices) + np.asarray(center), np.asarray(s.faces)


def tube(radius: float, z0: float, z1: float, sections: int = 48, rings: int = 12,
         capped: bool = False):
    """A cylinder about the z axis, outward-oriented; open ends unless ``capped``."""
    ang = np.linspace(0, 2 * math.pi, sections, endpoint=False)
    zs = np.linspace(z0, z1, rings + 1)
    v = np.array([[radius * math.cos(a), radius * math.sin(a), z] for z in zs for a in ang])
    faces = []
    for r in range(rings):
        for s in range(sections):
            a, b = r * sections + s, r * sections + (s + 1) % sections
            c, d = a + sections, b + sections
            faces += [[a, b, d], [a, d, c]]
    if capped:
        lo, hi = len(v), len(v) + 1
        v = np.vstack([v, [[0, 0, z0], [0, 0, z1]]])
        top = rings * sections
        for s in range(sections):
            faces.append([lo, (s + 1) % sections, s])
            faces.append([hi, top + s, top + (s + 1) % sections])
    return v, np.array(faces)


def merge(*meshes):
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.vstack(vs), np.vstack(fs)


def sphere_frame(name: str = "f000", n: int = 300, seed: int = 0, radius: float = 0.5):
    v, f = sphere(radius)
    pts, nrm = outer_surface_samples(v, f, n, seed=seed)
    rng = np.random.default_rng(seed)
    return ScanFrame(name, rng.normal(0, 0.2, 72), rng.normal(0, 0.1, 3), v, f, pts, nrm)


def make_subject(root: Path, frames=2, n=300) -> Path:
    write_subject_info(root, SubjectInfo(name="ball", outfit="none", betas=(0.5, -1.0)))
    for split in ("train", "test"):
        for i in range(frames):
            write_frame(root / split / f"{i:04d}.npz", sphere_frame(f"{i:04d}", n, seed=i))
    return root


# ------------------------------------------------------------------ format


def test_frame_round_trip_and_subject(tmp_path):
    root = make_subject(tmp_path / "subj")
    sub = open_subject(root)
    assert sub.info == SubjectInfo(name="ball", outfit="none", betas=(0.5, -1.0))
    paths = sub.frame_paths("train")
    assert [p.name for p in paths] == ["0000.npz", "0001.npz"]
    original = sphere_frame("0001", 300, seed=1)
    loaded = sub.load_frame(paths[1])
    assert loaded.name == "0001"
    for key in ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(original, key))
    assert loaded.scan_f.dtype == np.int64 and loaded.scan_v.dtype == np.float32
    assert [f.name for f in sub.frames("test")] == ["0000", "0001"]
    with pytest.raises(FiteError, match="split"):
        sub.frame_paths("val")


def test_open_subject_without_info(tmp_path):
    (tmp_path / "s" / "train").mkdir(parents=True)
    with pytest.raises(FiteError, match="subject.toml"):
        open_subject(tmp_path / "s")
    assert open_subject(tmp_path / "s", require_info=False).info.name == "s"


def _broken_files(root: Path) -> dict[str, str]:
    """Write broken frames into ``root/train``; return file name -> expected message part."""
    good = sphere_frame("x", 300)
    arrays = {k: getattr(good, k) for k in
              ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n")}
    train = root / "train"
    cases = {}
    save_npz_atomic(train / "missing_key.npz", **{k: a for k, a in arrays.items()
                                                  if k != "scan_n"})
    cases["missing_key.npz"] = "scan_n"
    nan = dict(arrays, scan_pc=arrays["scan_pc"].copy())
    nan["scan_pc"][7, 1] = np.nan
    save_npz_atomic(train / "nan.npz", **nan)
    cases["nan.npz"] = "non-finite"
    save_npz_atomic(train / "short_pose.npz", **dict(arrays, pose=arrays["pose"][:69]))
    cases["short_pose.npz"] = "pose"
    (train / "text.npz").write_text("this is not an archive\n")
    cases["text.npz"] = "not a readable .npz"
    fewer = dict(arrays, scan_pc=arrays["scan_pc"][:250], scan_n=arrays["scan_n"][:250])
    save_npz_atomic(train / "zz_fewer_points.npz", **fewer)
    cases["zz_fewer_points.npz"] = "point count"
    return cases


def test_validator_names_file_and_field(tmp_path):
    root = make_subject(tmp_path / "subj")
    cases = _broken_files(root)
    sub = open_subject(root)
    sub.load_frame(root / "train" / "0000.npz")  # fixes the subject's N = 300
    for name, part in cases.items():
        with pytest.raises(FiteError) as info:
            sub.load_frame(root / "train" / name)
        msg = str(info.value)
        assert name in msg and part in msg, msg
    bad = sphere_frame("y", 300)
    bad.scan_n = bad.scan_n * 1.01
    with pytest.raises(FiteError, match="unit length"):
        write_frame(tmp_path / "bad.npz", bad)
    bad = sphere_frame("y", 300)
    bad.scan_f = bad.scan_f.copy()
    bad.scan_f[3, 2] = len(bad.scan_v)
    with pytest.raises(FiteError, match="scan_f"):
        write_frame(tmp_path / "bad.npz", bad)
    assert not (tmp_path / "bad.npz").exists()
    with pytest.raises(FiteError, match="file not found"):
        read_frame(tmp_path / "nothing.npz")


def test_data_check_cli(tmp_path, capsys):
    root = make_subject(tmp_path / "subj", frames=2)
    assert fite_main(["data", "check", str(root), "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    train = report["splits"]["train"]
    assert train["frames"] == 2 and train["points"] == 300 and train["nan"] == 0
    assert train["bad_files"] == []
    assert train["outer_fraction"] == pytest.approx(1.0, abs=0.01)
    poses = np.stack([f.pose for f in open_subject(root).frames("train")])
    assert train["pose_min"] == pytest.approx(float(poses.min()))
    assert train["pose_max"] == pytest.approx(float(poses.max()))

    cases = _broken_files(root)
    assert fite_main(["data", "check", str(root), "--json", "--quiet"]) == 1
    report = json.loads(capsys.readouterr().out)
    train = report["splits"]["train"]
    assert sorted(train["bad_files"]) == sorted(cases)
    assert train["frames"] == 2 + len(cases) and train["points"] == 300
    assert train["nan"] == 1
    assert report["splits"]["test"]["bad_files"] == []
    for err in train["errors"]:
        assert err["file"] in err["error"] and cases[err["file"]] in err["error"]


# ------------------------------------------------------------------ geometry


def test_winding_numbers_closed_and_open():
    v, f = sphere(0.5, subdiv=3)
    q = np.array([[0, 0, 0], [0.3, 0.1, 0], [0.7, 0, 0], [0, 2, 0]], float)
    w = winding_numbers(v, f, q)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=0.02)
    tv, tf = tube(0.3, -1.0, 1.0)  # long open tube: ~1 in its middle, ~0.5 at an open end
    w = winding_numbers(tv, tf, np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 3.0]]))
    assert w[0] > 0.85 and abs(w[1] - 0.5) < 0.05 and abs(w[2]) < 0.05


def test_outer_samples_drop_inner_closed_shell():
    big, small = sphere(0.5), sphere(0.2, center=(0.05, 0, 0))
    v, f = merge(big, small)
    pts, nrm = outer_surface_samples(v, f, 2000, seed=3)
    assert pts.shape == (2000, 3) and nrm.shape == (2000, 3)
    r = np.linalg.norm(pts, axis=1)
    assert np.all(r > 0.45), "a sample on the inner sphere was kept"
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", nrm, pts) > 0), "normals must point outward"


def test_outer_samples_under_open_garment():
    body = tube(0.15, -0.6, 0.6, capped=True)   # closed body-like cylinder
    skirt = tube(0.22, -0.2, 0.4)               # open tube over its middle
    v, f = merge(body, skirt)
    pts, _ = outer_surface_samples(v, f, 6000, seed=1)
    r = np.hypot(pts[:, 0], pts[:, 1])
    on_body_side = r < 0.18
    z = pts[:, 2]
    under = on_body_side & (z > -0.1) & (z < 0.3)
    assert under.sum() == 0, f"{under.sum()} samples hidden under the tube were kept"
    below = on_body_side & (z < -0.35)
    above = on_body_side & (z > 0.55)
    assert below.sum() > 100 and above.sum() > 100
    assert (r > 0.2).sum() > 500  # the garment itself is sampled
    # with no garment the body's middle is visible (the rule is about the layer, not z)
    bp, _ = outer_surface_samples(*body, 2000, seed=1)
    assert ((bp[:, 2] > -0.1) & (bp[:, 2] < 0.3)).sum() > 300


def test_outer_samples_inside_out_mesh_is_an_error():
    v, f = sphere(0.5, subdiv=2)
    with pytest.raises(FiteError, match="inside out"):
        outer_surface_samples(v, f[:, ::-1], 500, max_rounds=3)


def test_occupancy_of_sphere_matches_analytic(tmp_path):
    frame = sphere_frame("ball_07", 1000, seed=2)
    frame.transl = np.array([0.05, -0.02, 0.0], np.float32)
    cfg = OccupancySampleConfig(n_surface=800, n_focus=200)
    focus = np.array([[0.5, 0.0, 0.0]], np.float32)
    pts, occ = occupancy_samples(frame, cfg, seed=5, focus_points=focus, cache_dir=tmp_path)
    assert pts.shape == (800 + 100 + 200, 3) and occ.shape == (1100,)
    assert pts.dtype == np.float32 and occ.dtype == np.float32
    assert set(np.unique(occ)) <= {0.0, 1.0}
    r = np.linalg.norm(pts.astype(np.float64), axis=1)
    clear = np.abs(r - 0.5) > 0.01  # icosphere faceting is under 1 cm at this size
    np.testing.assert_array_equal(occ[clear], (r[clear] < 0.5).astype(np.float32))
    assert 0.2 < occ.mean() < 0.8
    uni = pts[800:900]
    assert np.all(np.abs(uni - frame.transl) <= 1.8 + 1e-6)
    assert np.abs(uni - frame.transl).max() > 1.0  # they fill the box, not the surface band
    focus_d = np.linalg.norm(pts[900:] - focus, axis=1)
    assert focus_d.max() < 0.1
    # cached: same result from disk, a new seed makes a new entry
    cached = sorted(tmp_path.glob("ball_07-*.npz"))
    assert len(cached) == 1
    pts2, occ2 = occupancy_samples(frame, cfg, seed=5, focus_points=focus, cache_dir=tmp_path)
    np.testing.assert_array_equal(pts2, pts)
    np.testing.assert_array_equal(occ2, occ)
    occupancy_samples(frame, cfg, seed=6, focus_points=focus, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("ball_07-*.npz"))) == 2
    cached[0].write_text("garbage")  # a damaged entry is recomputed
    pts3, _ = occupancy_samples(frame, cfg, seed=5, focus_points=focus, cache_dir=tmp_path)
    np.testing.assert_array_equal(pts3, pts)


def test_subject_body_resolution(tmp_path):
    from fite_core.body.files import load_body

    root = tmp_path / "s"
    write_subject_info(root, SubjectInfo(name="s"))
    assert open_subject(root).load_body().name == "open"
    body = load_body("open")
    body.name = "mine"
    body.save_npz(root / "bodies" / "mine.npz")
    write_subject_info(root, SubjectInfo(name="s", body="bodies/mine.npz"))
    sub = open_subject(root)
    assert sub.body_path() == root / "bodies" / "mine.npz"
    assert sub.load_body().fingerprint() == body.fingerprint()
    write_subject_info(root, SubjectInfo(name="s", betas=(1.0,)))
    with pytest.raises(FiteError, match="shape blend shapes"):
        open_subject(root).load_body()
    (root / "subject.toml").write_text('name = "s"\ncolour = "red"\n')
    with pytest.raises(FiteError, match="colour"):
        open_subject(root)
