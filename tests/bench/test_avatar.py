from __future__ import annotations

from fite_core.bench.avatar import bench_avatar


def test_bench_avatar_rows_per_precision():
    rows = bench_avatar(("tiny",), (200,), frames=1, reps=1, precisions=("fp32", "bf16"))
    assert [r["precision"] for r in rows] == ["fp32", "bf16"]
    for r in rows:
        assert r["points"] == 200 and r["decoder_fraction_of_matmul"] > 0
        assert r["matmul_fp32_gflops"] > 0 and r["matmul_bf16_gflops"] > 0
    # bf16 is compared with float32 in the same run: untrained offsets are ~1 cm, so the
    # rounding moves points by far less than a millimetre
    assert 0 <= rows[1]["max_point_diff_mm_vs_fp32"] < 1.0
    assert rows[1]["frame_s_ratio_to_fp32"] > 0


def test_bench_avatar_training_rows():
    from fite_core.bench.avatar import bench_avatar_training

    rows = bench_avatar_training("tiny", points=200, steps=1, precisions=("fp32", "bf16"))
    assert [r["precision"] for r in rows] == ["fp32", "bf16"]
    assert all(r["steps_per_s"] > 0 and r["loss"] == r["loss"] for r in rows)  # not NaN
    assert rows[0]["speedup_vs_fp32"] == 1.0 and rows[1]["speedup_vs_fp32"] > 0
