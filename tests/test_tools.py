"""The development tools under tools/: argument checks that need no long run."""

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("flag, value, bad, known", [
    ("--shapes", "tall,default", "tall", "tall-thin, short-heavy, default"),
    ("--outfits", "bare,dres", "dres", "bare, dress, gown, skirt, shirt, tight"),
])
def test_scan_fit_accuracy_names_an_unknown_shape_or_outfit(tmp_path, flag, value, bad, known):
    """A misspelt name stops the tool before any simulation, naming the option, the name and
    the names it knows (it used to fail with a bare KeyError after the simulations)."""
    out = subprocess.run([sys.executable, str(REPO / "tools" / "scan_fit_accuracy.py"),
                          "--work", str(tmp_path / "work"), flag, value],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert f"{flag}: unknown '{bad}'; known: {known}" in out.stderr
    assert not (tmp_path / "work").exists()
