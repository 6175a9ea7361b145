"""The comparison report: Table S5's layout, the files, JSON and plots."""

import json

import pytest

from fite_core.errors import FiteError
from fite_core.eval.report import results_tables, write_report
from fite_core.eval.variants import VARIANTS


def rows_fixture():
    rows = []
    for v_i, v in enumerate(("FITE", "POP+PPE", "LBS")):
        for o_i, o in enumerate(("dress", "skirt")):
            for kind in ("interpolation", "extrapolation"):
                if v == "LBS" and o == "skirt" and kind == "extrapolation":
                    continue  # a missing cell
                rows.append({"variant": v, "outfit": o, "split": kind,
                             "d_cham": 0.1 + v_i + 0.01 * o_i, "s_cos": 0.9 + 0.01 * v_i,
                             "uniformity_cv": 0.2 + 0.1 * v_i, "frames": 3})
    return rows


def test_results_tables_shape():
    md = results_tables(rows_fixture(), order=VARIANTS)
    lines = md.splitlines()
    heads = [i for i, line in enumerate(lines) if line.startswith("| Method")]
    assert len(heads) == 3  # interpolation, extrapolation, uniformity
    assert lines[heads[0] - 2].startswith("### Interpolation")
    assert lines[heads[1] - 2].startswith("### Extrapolation")
    head = lines[heads[0]].split("|")[1:-1]
    assert [h.strip() for h in head] == ["Method", "dress d_cham ↓", "dress S_cos ↑",
                                         "skirt d_cham ↓", "skirt S_cos ↑"]
    body = lines[heads[0] + 2: heads[0] + 5]
    # rows in Table S5's order: POP+PPE before FITE, LBS last
    assert [r.split("|")[1].strip() for r in body] == ["POP+PPE", "FITE", "LBS"]
    pop = [c.strip() for c in body[0].split("|")[1:-1]]
    assert pop == ["POP+PPE", "1.100", "0.910", "1.110", "0.910"]
    lbs_extra = [c.strip() for c in lines[heads[1] + 4].split("|")[1:-1]]
    assert lbs_extra[0] == "LBS" and lbs_extra[3:] == ["-", "-"]
    assert len(lines[heads[2]].split("|")[1:-1]) == 5  # 2 outfits x 2 kinds + method


def test_write_report_files_and_json(tmp_path):
    rows = rows_fixture()
    curve = tmp_path / "log.jsonl"
    curve.write_text("".join(json.dumps({"step": s, "total": 5, "loss": 1.0 / s, "time": s})
                             + "\n" for s in range(1, 6)) + '{"event": "done", "step": 5}\n')
    paths = write_report(tmp_path / "rep", rows, "fite eval --subjects a --out rep",
                         {"Stage one": {"dress FITE": curve}})
    md = paths["md"].read_text()
    assert md.splitlines()[0] == "# FITE evaluation"
    assert "fite eval --subjects a --out rep" in "\n".join(md.splitlines()[:8])
    doc = json.loads(paths["json"].read_text())
    assert doc["command"] == "fite eval --subjects a --out rep"
    assert len(doc["rows"]) == len(rows)
    for r in doc["rows"]:
        assert {"variant", "outfit", "split", "d_cham", "s_cos", "uniformity_cv"} <= set(r)
        assert r["split"] in ("interpolation", "extrapolation")
    for key in ("d_cham", "s_cos", "uniformity_cv", "curves_stage_one"):
        assert paths[key].exists() and paths[key].stat().st_size > 1000
        assert f"plots/{paths[key].name}" in md
    with pytest.raises(FiteError, match="s_cos"):
        write_report(tmp_path / "bad", [{"variant": "FITE", "outfit": "a", "split":
                                         "interpolation", "d_cham": 1.0}], "x")
