"""Colours taken from the nearest coloured points, by inverse distance."""

import numpy as np
import pytest

from fite_core.errors import FiteError
from fite_core.geometry.colors import transfer_colors


def test_nearest_colours_by_inverse_distance():
    src = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    rgb = np.array([[255, 0, 0], [0, 0, 255]], np.uint8)
    got = transfer_colors(np.array([[0.0, 0, 0], [0.25, 0, 0], [2.0, 0, 0]]), src, rgb, k=2)
    np.testing.assert_allclose(got[0], [1, 0, 0, 1], atol=1e-6)  # on a source point
    np.testing.assert_allclose(got[1], [0.75, 0, 0.25, 1], atol=1e-6)  # weights 1/0.25, 1/0.75
    np.testing.assert_allclose(got[2], [1 / 3, 0, 2 / 3, 1], atol=1e-6)
    rgba = np.array([[0.2, 0.4, 0.6, 0.5], [0.2, 0.4, 0.6, 0.5]])
    np.testing.assert_allclose(transfer_colors(src, src, rgba, k=1), rgba, atol=1e-6)
    with pytest.raises(FiteError, match="colours do not match"):
        transfer_colors(src, src, rgb[:1])
