"""``fite template train`` with another skinning field, ``fite template info``."""

import numpy as np

from fite_core.cli import main as fite_main
from fite_core.template.extract import extract_run
from fite_core.template.package import ClothedTemplate
from fite_core.template.train import load_run_config
from tests.helpers import write_posed_subject


def test_field_switch_trains_and_extracts_with_the_runs_field(tmp_path, open_body, capsys):
    subj = write_posed_subject(tmp_path / "subj", open_body, 2, 0)
    run = tmp_path / "ns"
    assert fite_main(["template", "train", "--subject", str(subj), "--profile", "tiny",
                      "--out", str(run), "--field", "nearest", "--steps", "3", "--quiet",
                      "--json"]) == 0
    cfg = load_run_config(run)
    assert cfg.field == "nearest"
    tpl, _ = extract_run(run, tmp_path / "ns.npz", n_points=200)
    assert tpl.field_id.startswith("nearest")  # the run's field, nothing built
    # a coarser template mesh (the run's low_res is 32): the same points, fewer vertices
    assert fite_main(["template", "extract", str(run), "--out", str(tmp_path / "c.npz"),
                      "--points", "200", "--mesh-res", "16", "--json"]) == 0
    coarse = ClothedTemplate.load(tmp_path / "c.npz")
    assert np.array_equal(coarse.points, tpl.points)
    assert 0 < len(coarse.mesh_vertices) < len(tpl.mesh_vertices)
    assert not (run / "field.npz").exists()
    capsys.readouterr()
    assert fite_main(["template", "train", "--subject", str(subj), "--profile", "tiny",
                      "--out", str(tmp_path / "bad"), "--field", str(tmp_path / "none.npz"),
                      "--quiet"]) != 0
    err = capsys.readouterr().err
    assert "skinning field not found" in err and "none.npz" in err


def test_seed_is_kept_in_the_run_and_changes_the_run(tmp_path, open_body, capsys):
    """``--seed`` goes into the run's config; another seed trains another curve; a run folder
    of one seed is not resumed under another."""
    from fite_core.runs import RunFolder

    subj = write_posed_subject(tmp_path / "subj", open_body, 2, 0)
    curves = {}
    for seed in (3, 4):
        run = tmp_path / f"s{seed}"
        assert fite_main(["template", "train", "--subject", str(subj), "--profile", "tiny",
                          "--field", "nearest", "--out", str(run), "--steps", "3",
                          "--seed", str(seed), "--quiet", "--json"]) == 0
        assert load_run_config(run).seed == seed
        curves[seed] = [r["loss"] for r in RunFolder(run).step_records()]
    assert len(curves[3]) == 3 and curves[3] != curves[4]
    capsys.readouterr()
    assert fite_main(["template", "train", "--subject", str(subj), "--profile", "tiny",
                      "--field", "nearest", "--out", str(tmp_path / "s3"), "--steps", "3",
                      "--seed", "4", "--quiet"]) != 0
    assert "another configuration" in capsys.readouterr().err
