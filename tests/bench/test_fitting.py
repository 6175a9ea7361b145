"""``fite bench --only fit``'s rows."""

import math

from fite_core.bench.fitting import bench_fit, bench_scan
from fite_core.fitting.fit import ScanFitConfig

TINY = ScanFitConfig(scan_points=800, coarse_points=400, body_points=400, yaw_deg=(0.0,),
                     align_rigid_steps=3, align_pose_steps=3, coarse_steps=4, fine_steps=3,
                     limb_steps=2)


def test_bench_scan_is_the_posed_true_body(open_body):
    scan, true, pose, transl = bench_scan(open_body)
    assert scan.vertices.shape == true.vertices.shape and scan.faces is not None
    assert true.height() > open_body.height() + 0.05  # the tall and thin shape
    assert abs(float(scan.vertices[:, 1].min())) < 0.1  # standing on the floor


def test_bench_fit_rows(open_body):
    ref, fit = bench_fit(TINY, body=open_body)
    assert ref["case"] == "reference" and ref["kdtree_queries_per_s"] > 0
    assert fit["case"] == "fit" and fit["fit_s"] > 0
    # every stage of the schedule is timed, and the stages add up to the fit
    assert set(fit["stage_s"]) == {"align", "limbs", "coarse", "fine"}
    assert sum(fit["stage_s"].values()) <= fit["fit_s"] + 0.05
    assert all(math.isfinite(fit[k]) for k in ("surface_cm", "joints_cm", "height_cm"))
