"""``fite motion info`` and ``fite motion save``."""

import numpy as np

from fite_core.geometry.rotations import axis_angle_to_quat
from fite_core.motion.files import load_motion
from tests.helpers import cli_json


def test_motion_info_and_save(capsys, tmp_path, open_body):
    info = cli_json(capsys, ["motion", "info", "squat:45", "--json"])
    assert info == {**info, "frames": 45, "fps": 30.0, "source_format": "builtin",
                    "up_axis": "y"}
    out = tmp_path / "squat.npz"
    saved = cli_json(capsys, ["motion", "save", "squat", "--frames", "20", "--out", str(out),
                              "--json"])
    assert saved["frames"] == 20
    amass = cli_json(capsys, ["motion", "info", str(out), "--json"])
    assert (amass["frames"], amass["up_axis"], amass["source_format"]) == (20, "z", "amass")
    back = load_motion(out).retarget(open_body.joints[0])
    want = load_motion("squat:20")
    dots = np.abs((axis_angle_to_quat(back.poses.reshape(-1, 3))
                   * axis_angle_to_quat(want.poses.reshape(-1, 3))).sum(-1))
    assert dots.min() > 1 - 1e-6
    np.testing.assert_allclose(back.transl, want.transl, atol=1e-5)
    with np.load(out) as raw:
        assert raw["poses"].shape == (20, 156)
