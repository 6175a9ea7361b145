"""``fite bench template``'s rows."""

from fite_core.bench.template import bench_template


def test_bench_template_rows(open_body):
    rows = bench_template(steps=1, threads=1, body=open_body, frames=2, points=200,
                          fps_sizes=(400,))
    cases = [r["case"] for r in rows]
    assert cases == ["reference", "broyden_train_bones", "broyden_all_bones",
                     "train_iterations", "fps"]
    it = rows[3]
    assert it["its_per_s_cached"] > 0 and it["ref_its_per_s_mlp_128x6_cached"] > 0
    assert rows[1]["valid_fraction"] > 0.5
    assert rows[4]["blocked_cv"] < rows[4]["random_cv"]
