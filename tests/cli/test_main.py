"""The CLI's errors: every bad input exits 2 with one ``fite: error:`` line naming the file,
the field, what was expected and what was found; nothing runs from a pickle."""

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from tests.helpers import cli_error, toy_body, write_amass_npz, write_body_npz


class Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def bad_files(tmp_path):
    """(argv, substrings of the one error line) for each bad input."""
    text = tmp_path / "notes.npz"
    text.write_text("just some text\n")
    trunc = tmp_path / "trunc.npz"
    toy_body().save_npz(trunc)
    trunc.write_bytes(trunc.read_bytes()[:200])
    bad_v = toy_body().vertices.copy()
    bad_v[3, 0] = np.nan
    nan_body = write_body_npz(tmp_path / "nan_body.npz", toy_body(), v_template=bad_v)
    miss = write_body_npz(tmp_path / "miss.npz", toy_body(), weights=None)
    evil = tmp_path / "evil.pkl"
    marker = tmp_path / "PWNED_cli"
    evil.write_bytes(pickle.dumps({"v_template": Evil(marker)}, protocol=2))
    p69 = write_amass_npz(tmp_path / "p69.npz", 5, poses=np.zeros((5, 69)))
    empty = write_amass_npz(tmp_path / "empty.npz", 0)
    nanm = write_amass_npz(tmp_path / "nanm.npz", 5, poses=np.full((5, 156), np.nan))
    info = ["body", "info", "--json", "--body"]
    minfo = ["motion", "info", "--json"]
    return [
        (info + [str(text)], [str(text), "not an .npz archive", "expected", "found"]),
        (info + [str(trunc)], [str(trunc), "not a readable .npz archive", "expected"]),
        (info + [str(nan_body)], [str(nan_body), "field 'v_template'", "finite", "NaN/inf"]),
        (info + [str(miss)], [str(miss), "field 'weights'", "missing key", "found keys"]),
        (info + [str(evil)], [str(evil), "refused global", "system", "expected"]),
        (minfo + [str(p69)], [str(p69), "field 'poses'", "[T,156]", "found [5, 69]"]),
        (minfo + [str(empty)], [str(empty), "field 'poses'", "at least 1 frame", "[0, 156]"]),
        (minfo + [str(nanm)], [str(nanm), "field 'poses'", "finite", "780 NaN/inf"]),
        (minfo + [str(text)], [str(text), "not an .npz archive"]),
        (minfo + [str(trunc)], [str(trunc), "not a readable .npz archive"]),
        (["pose", "--body", str(evil), "--motion", "walk", "--out", str(tmp_path / "o")],
         [str(evil), "refused global"]),
    ], marker


def test_bad_inputs_exit_2_with_one_line(capsys, tmp_path):
    cases, marker = bad_files(tmp_path)
    for argv, parts in cases:
        line = cli_error(capsys, argv)
        for part in parts:
            assert part in line, (part, line)
    assert not marker.exists()
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").iterdir())


def test_real_process_exit_code(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_text("nope")
    proc = subprocess.run([sys.executable, "-m", "fite_core.cli", "motion", "info", str(bad)],
                          capture_output=True, text=True, timeout=120,
                          env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith(f"fite: error: {bad}: not an .npz archive")


def test_options_only_by_full_name(capsys):
    """An abbreviated option is refused by name, never read as a longer one: ``fite eval`` has
    ``--seeds`` and no ``--seed``, and argparse's default read ``--seed 1`` as ``--seeds 1``.
    The same holds in a nested subcommand's parser."""
    from fite_core.cli import main

    for argv, bad in (
            (["eval", "--subjects", "s", "--out", "o", "--seed", "1"], "--seed 1"),
            (["avatar", "train", "--subjects", "s", "--template", "t", "--out", "o",
              "--prec", "fp32"], "--prec fp32")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert f"unrecognized arguments: {bad}" in capsys.readouterr().err
