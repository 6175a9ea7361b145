"""``fite_blender.headless.batch``: a bad input gives one error line and exit status 2, run
as a module and as the script Blender runs."""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.bpy

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("how", ["module", "script"])
def test_batch_errors_give_one_line(tmp_path, how, open_body):
    """``python -m fite_blender.headless.batch ...`` and the script form that
    ``blender -b -P fite_blender/headless/batch.py -- ...`` runs: no package, and (``-S``: no
    site-packages, so no installed project) the checkout put on sys.path by the script."""
    from fite_core.motion.builtin import procedural_motion
    from fite_core.motion.files import save_amass_npz

    motion = tmp_path / "walk_amass.npz"
    save_amass_npz(motion, procedural_motion("walk", 10, fps=30.0), root_joint=open_body.joints[0])
    batch = REPO / "fite_blender" / "headless" / "batch.py"
    entry = ["-m", "fite_blender.headless.batch"] if how == "module" else \
        ["-S", str(batch), "--"]
    r = subprocess.run([sys.executable, *entry, "--avatar", str(tmp_path / "nope"), "--motion",
                        str(motion), "--out", str(tmp_path / "x.blend")],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    err = [ln for ln in r.stderr.splitlines()
           if ln.startswith("fite_blender.headless.batch: error")]
    assert len(err) == 1 and "nope" in err[0], r.stderr
    assert not (tmp_path / "x.blend").exists()
