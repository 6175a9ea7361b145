"""``fite eval`` end to end on a tiny subject: rows, report, plots, runs reused."""

import json
import math

from fite_core.cli import main
from tests.helpers import write_two_kind_subject


def test_fite_eval_tiny_end_to_end(tmp_path, capsys):
    subj = tmp_path / "toy"
    write_two_kind_subject(subj)
    out = tmp_path / "report"
    argv = ["eval", "--subjects", str(subj), "--variants", "FITE,LBS", "--profile", "tiny",
            "--out", str(out), "--quiet", "--json"]
    assert main(argv) == 0
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    doc = json.loads((out / "results.json").read_text())
    assert doc["rows"] == printed
    got = {(r["variant"], r["split"]) for r in doc["rows"]}
    assert got == {(v, k) for v in ("FITE", "LBS") for k in ("interpolation", "extrapolation")}
    for r in doc["rows"]:
        assert r["outfit"] == "toy" and r["frames"] == 1
        assert math.isfinite(r["d_cham"]) and r["d_cham"] > 0
        assert 0.0 <= r["s_cos"] <= 1.0 and r["uniformity_cv"] > 0
    md = (out / "results.md").read_text()
    assert "fite eval --subjects" in md and "--profile tiny" in md
    for name in ("d_cham.png", "s_cos.png", "uniformity_cv.png",
                 "curves_stage_one_implicit_template.png", "curves_stage_two_point_avatar.png"):
        assert (out / "plots" / name).exists()
    run = out / "runs" / "toy" / "fite"
    assert (run / "template.npz").exists() and (run / "avatar_run" / "checkpoint.pt").exists()
    # a second call reuses the runs: nothing is trained again
    stamp = (run / "avatar_run" / "checkpoint.pt").stat().st_mtime_ns
    tstamp = (run / "template_run" / "checkpoint.pt").stat().st_mtime_ns
    assert main(argv) == 0
    assert (run / "avatar_run" / "checkpoint.pt").stat().st_mtime_ns == stamp
    assert (run / "template_run" / "checkpoint.pt").stat().st_mtime_ns == tstamp
    again = json.loads((out / "results.json").read_text())
    assert [r["d_cham"] for r in again["rows"]] == [r["d_cham"] for r in doc["rows"]]
