"""``fite bench avatar``'s rows."""

from fite_core.bench.avatar import bench_avatar


def test_bench_avatar_rows():
    rows = bench_avatar(("tiny",), (200,), frames=1, reps=1)
    assert rows[0]["points"] == 200 and rows[0]["decoder_fraction_of_matmul"] > 0
