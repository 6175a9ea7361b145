"""How far a stage-one template's limb ends reach against the scans."""

import dataclasses

import numpy as np
import pytest

from fite_core.data.subject import open_subject
from fite_core.eval.template import REACHES, evaluate_template
from fite_core.template.package import template_from_body
from tests.helpers import write_posed_subject


def _long_left_hand(body, extra: float):
    """``body`` with its left hand (the vertices past the wrist along +x in the T-pose)
    pushed ``extra`` metres farther out."""
    v = body.vertices.copy()
    past = v[:, 0] > body.joints[20, 0] + 0.02
    v[past, 0] += extra * np.clip((v[past, 0] - body.joints[20, 0] - 0.02) / 0.03, 0, 1)
    return dataclasses.replace(body, vertices=v)


@pytest.mark.parametrize("extra", [0.0, 0.03])
def test_limb_ends_of_the_body_against_scans_of_a_longer_hand(tmp_path, open_body, extra):
    """The body as its own template reaches as far as scans of itself (every limb within
    1 mm); against scans whose left hand is 3 cm longer, the left hand shows that much
    short and the other limbs stay."""
    root = write_posed_subject(tmp_path / "s", _long_left_hand(open_body, extra), 1, 2,
                               points=500, pose_scale=0.2)
    sub = open_subject(root)  # names the open body: the template is the unchanged body's
    rep = evaluate_template(template_from_body(open_body, 500), sub)
    err = rep["limb_end_mm"]
    assert set(err) == set(REACHES)
    # the reach is measured along the wrist-to-hand bone, which the +x shift meets obliquely
    # (at 38 degrees in the open body): between half the shift and all of it
    assert -extra * 1e3 - 1.0 < err["L_hand"] < -extra * 1e3 / 2 + 1.0, err
    assert all(abs(err[k]) < 1.0 for k in REACHES if k != "L_hand"), err
