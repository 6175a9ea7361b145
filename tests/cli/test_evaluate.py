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


def test_fite_eval_seeds_and_paper_protocol(tmp_path, capsys):
    """Two seeds: each cell is their mean with a spread, the second seed's runs live apart;
    the paper protocol adds its own columns (screened Poisson surfaces of both sides)."""
    subj = tmp_path / "toy"
    write_two_kind_subject(subj)
    out = tmp_path / "report"
    argv = ["eval", "--subjects", str(subj), "--variants", "LBS", "--profile", "tiny",
            "--seeds", "2", "--protocol", "paper", "--out", str(out), "--quiet", "--json"]
    assert main(argv) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 2
    doc = json.loads((out / "results.json").read_text())
    for r in rows:
        assert r["seeds"] == [0, 1] and r["d_cham_std"] >= 0 and "s_cos_std" in r
        seeds = [doc["per_frame"]["toy/LBS"], doc["per_frame"]["toy/LBS/seed1"]]
        per = [[f["d_cham"] for f in fs if f["split"] == r["split"]] for fs in seeds]
        assert math.isclose(r["d_cham"], (per[0][0] + per[1][0]) / 2, rel_tol=1e-9)
        assert math.isfinite(r["d_cham_paper"]) and r["d_cham_paper"] > 0
        assert 0.0 <= r["s_cos_paper"] <= 1.0
    assert (out / "runs" / "toy" / "seed1" / "fite" / "template.npz").exists()
    md = (out / "results.md").read_text()
    assert "paper protocol" in md and " ± " in md and "--seeds 2 --protocol paper" in md
