"""Up axes: the Y-up body space of fite_core and the Z-up worlds of AMASS and Blender.

Body space (all of fite_core) is Y-up, metres, facing +Z. AMASS worlds and Blender scenes
are Z-up. Both conversions are the same rotation about X: body ``(x, y, z)`` is Z-up
``(x, -z, y)`` (+90 degrees about X), so a body stands on the ground facing -Y.
"""

from __future__ import annotations

import math

import numpy as np

from fite_core.geometry.rotations import rotation_x

Y_UP_TO_Z_UP: np.ndarray = rotation_x(90.0)
"""``[3, 3]`` acting on column vectors: ``z_up = Y_UP_TO_Z_UP @ y_up``."""
Y_UP_TO_Z_UP.setflags(write=False)
Z_UP_TO_Y_UP: np.ndarray = rotation_x(-90.0)
"""The inverse, ``[3, 3]``: ``(x, y, z) -> (x, z, -y)``."""
Z_UP_TO_Y_UP.setflags(write=False)
Y_UP_TO_Z_UP_EULER: tuple[float, float, float] = (math.pi / 2.0, 0.0, 0.0)
"""The same rotation as an XYZ Euler triple (radians), for a Blender object transform."""


def y_up_to_z_up(points: np.ndarray) -> np.ndarray:
    """Body-space points ``[..., 3]`` (Y-up) -> Z-up world points ``[..., 3]``."""
    return np.asarray(points) @ Y_UP_TO_Z_UP.T


def z_up_to_y_up(points: np.ndarray) -> np.ndarray:
    """Z-up world points ``[..., 3]`` -> body-space points ``[..., 3]`` (Y-up)."""
    return np.asarray(points) @ Z_UP_TO_Y_UP.T
