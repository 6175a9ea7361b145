"""Stage two's learning-rate schedule."""

import math

from fite_core.avatar.config import profile_config
from fite_core.avatar.losses import LR_FLOOR, lr_factor


def test_lr_schedule_decays_to_the_floor():
    cfg = profile_config("cpu")
    total = cfg.steps
    f = [lr_factor(cfg, s, total) for s in range(total + 1)]
    start = int((1 - cfg.lr_decay) * total)
    assert all(x == 1.0 for x in f[:start + 1])
    assert all(a >= b for a, b in zip(f, f[1:], strict=False))
    assert math.isclose(f[-1], LR_FLOOR)
    assert all(lr_factor(profile_config("paper"), s, 100) == 1.0 for s in range(101))
