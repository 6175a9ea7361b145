"""Built-in procedural motions (walk, run, arm raise, squat, twist, lunge, kick, arms down,
random) and joint limits."""

from __future__ import annotations

import math
from types import MappingProxyType

import numpy as np

from fite_core.errors import FiteError
from fite_core.geometry.rotations import (
    axis_angle_to_quat,
    quat_mul,
    quat_to_axis_angle,
    slerp_axis_angle,
)
from fite_core.motion.sequence import PoseSequence, smoothstep

BUILTIN_MOTIONS: tuple[str, ...] = ("walk", "run", "arm_raise", "squat", "twist", "lunge", "kick",
                                    "arms_down", "random")

DEFAULT_BUILTIN_FRAMES = 120


# Rough per-joint limits of the axis-angle components (radians, SMPL axes: x = left, y = up,
# z = forward; for the left side +z raises/abducts, for the right side -z does).
_LIMITS_DEG: tuple[tuple[tuple[float, float], ...], ...] = (
    ((-20, 20), (-30, 30), (-12, 12)),     # pelvis
    ((-95, 30), (-30, 30), (-10, 55)),     # L_hip
    ((-95, 30), (-30, 30), (-55, 10)),     # R_hip
    ((-15, 35), (-20, 20), (-15, 15)),     # spine1
    ((0, 125), (-5, 5), (-3, 3)),          # L_knee
    ((0, 125), (-5, 5), (-3, 3)),          # R_knee
    ((-10, 25), (-20, 20), (-12, 12)),     # spine2
    ((-40, 30), (-15, 15), (-15, 15)),     # L_ankle
    ((-40, 30), (-15, 15), (-15, 15)),     # R_ankle
    ((-10, 25), (-20, 20), (-12, 12)),     # spine3
    ((-20, 20), (-5, 5), (-5, 5)),         # L_foot
    ((-20, 20), (-5, 5), (-5, 5)),         # R_foot
    ((-30, 35), (-40, 40), (-25, 25)),     # neck
    ((-10, 10), (-15, 15), (-15, 20)),     # L_collar
    ((-10, 10), (-15, 15), (-20, 15)),     # R_collar
    ((-25, 30), (-35, 35), (-20, 20)),     # head
    ((-60, 60), (-80, 35), (-80, 75)),     # L_shoulder
    ((-60, 60), (-35, 80), (-75, 80)),     # R_shoulder
    ((-20, 20), (-130, 0), (-5, 5)),       # L_elbow
    ((-20, 20), (0, 130), (-5, 5)),        # R_elbow
    ((-35, 35), (-25, 25), (-40, 40)),     # L_wrist
    ((-35, 35), (-25, 25), (-40, 40)),     # R_wrist
    ((-10, 10), (-10, 10), (-10, 10)),     # L_hand
    ((-10, 10), (-10, 10), (-10, 10)),     # R_hand
)



# ---------------------------------------------------------------- procedural motions


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Per-joint axis-angle component limits ``(low [24,3], high [24,3])`` in radians, the box
    the ``random`` motion stays inside."""
    lim = np.radians(np.asarray(_LIMITS_DEG, dtype=np.float64))
    return lim[..., 0].copy(), lim[..., 1].copy()



# (poses [T,24,3], translation eased in from the origin [T,3], progression [T,3] | None)
_Motion = tuple[np.ndarray, np.ndarray, np.ndarray | None]



def _qx(a: np.ndarray) -> np.ndarray:
    return axis_angle_to_quat(np.stack([a, 0 * a, 0 * a], -1))



def _qy(a: np.ndarray) -> np.ndarray:
    return axis_angle_to_quat(np.stack([0 * a, a, 0 * a], -1))



def _qz(a: np.ndarray) -> np.ndarray:
    return axis_angle_to_quat(np.stack([0 * a, 0 * a, a], -1))



def _arms(p: np.ndarray, lower: np.ndarray, swing: np.ndarray, elbow: np.ndarray) -> None:
    """Lower both arms from the T-pose by ``lower`` rad, then swing them about X (positive =
    backwards; the right arm swings opposite), elbows flexed forward by ``elbow``."""
    for j, side in ((16, 1.0), (17, -1.0)):
        q = quat_mul(_qx(side * swing), _qz(-side * lower))
        p[:, j] = quat_to_axis_angle(q)
    p[:, 18, 1] = -elbow
    p[:, 19, 1] = elbow



def _gait(t: np.ndarray, tau: np.ndarray, period: float, hip: float, hip_bias: float,
          knee_base: float, knee: float, arm_lower: float, arm_swing: float, elbow: float,
          lean: float,
          speed: float, bounce: float) -> _Motion:
    phi = 2 * np.pi * t / period
    p = np.zeros((len(t), 24, 3))
    for j_hip, j_knee, j_ankle, off in ((1, 4, 7, 0.0), (2, 5, 8, np.pi)):
        ph = phi + off
        p[:, j_hip, 0] = hip_bias - hip * np.sin(ph)
        p[:, j_knee, 0] = knee_base + knee * np.maximum(0.0, np.cos(ph + 0.3)) ** 2
        p[:, j_ankle, 0] = 0.15 * np.sin(ph) - 0.05
    p[:, 0, 1] = -0.08 * np.sin(phi)           # pelvis yaw follows the forward leg
    p[:, 3, 0] = lean
    p[:, 9, 1] = 0.1 * np.sin(phi)             # chest counter-rotates
    p[:, 12, 1] = -0.03 * np.sin(phi)
    _arms(p, np.full(len(t), arm_lower), arm_swing * np.sin(phi),
          elbow + 0.1 * elbow * np.sin(phi))
    tr = np.stack([0.01 * np.sin(phi), bounce * np.cos(2 * phi) - bounce, 0 * t], -1)
    prog = np.stack([0 * t, 0 * t, speed * tau], -1)
    return p, tr, prog



def _walk(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    return _gait(t, tau, 1.1, 0.42, -0.05, 0.08, 0.6, 1.25, 0.28, 0.25, 0.03, 1.2, 0.015)



def _run(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    return _gait(t, tau, 0.72, 0.62, -0.2, 0.3, 1.2, 1.3, 0.5, 1.3, 0.15, 3.0, 0.035)



def _arm_raise(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    a = np.sin(2 * np.pi * t / 3.0)
    p = np.zeros((len(t), 24, 3))
    p[:, 1, 2], p[:, 2, 2] = 0.12, -0.12
    p[:, 16, 2], p[:, 17, 2] = 1.15 * a, -1.15 * a
    p[:, 13, 2], p[:, 14, 2] = 0.15 * np.maximum(a, 0), -0.15 * np.maximum(a, 0)
    bend = 0.2 * (1 - np.cos(2 * np.pi * t / 3.0)) / 2
    p[:, 18, 1], p[:, 19, 1] = -bend, bend
    p[:, 15, 0] = -0.1 * np.maximum(a, 0)
    return p, np.zeros((len(t), 3)), None



def _squat(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    s = 0.5 - 0.5 * np.cos(2 * np.pi * t / 3.2)
    hip, shin = -1.45 * s, 0.55 * s            # thigh and shin angles about X
    p = np.zeros((len(t), 24, 3))
    for j_hip, j_knee, j_ankle, side in ((1, 4, 7, 1.0), (2, 5, 8, -1.0)):
        p[:, j_hip, 0] = hip
        p[:, j_hip, 2] = side * 0.2
        p[:, j_knee, 0] = shin - hip
        p[:, j_ankle, 0] = -shin
    p[:, 3, 0], p[:, 6, 0] = 0.35 * s, 0.1 * s
    p[:, 16, 1], p[:, 17, 1] = -1.3 * s, 1.3 * s  # arms reach forward
    thigh, shank = 0.40 * math.cos(0.2), 0.42 * math.cos(0.2)
    drop = thigh * (1 - np.cos(hip)) + shank * (1 - np.cos(shin))
    back = thigh * np.sin(hip) + shank * np.sin(shin)  # keep the feet under the body
    return p, np.stack([0 * s, -drop, back], -1), None



def _twist(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    a = np.sin(2 * np.pi * t / 2.5)
    p = np.zeros((len(t), 24, 3))
    p[:, 1, 2], p[:, 2, 2] = 0.2, -0.2
    p[:, 0, 1] = -0.12 * a
    for j in (3, 6, 9):
        p[:, j, 1] = 0.2 * a
    p[:, 12, 1] = 0.1 * a
    _arms(p, np.full(len(t), 1.0), 0.0 * a, np.full(len(t), 0.5))
    return p, np.zeros((len(t), 3)), None



# The open body's leg segments (m): hip to knee, knee to ankle (rest hip, knee and ankle
# joints 0.878, 0.457, 0.078 m high); the held poses below keep a foot on the ground with them.
_THIGH, _SHANK = 0.42, 0.38



def _ease_seconds(t: np.ndarray) -> float:
    """How long a motion eases in from the canonical pose: a second, at most a third of the
    sequence (:func:`procedural_motion`)."""
    return min(1.0, float(t[-1]) / 3.0)



def _ease_in(t: np.ndarray) -> np.ndarray:
    """The ease-in ``s [T]`` from 0 (the canonical pose) to 1 (the motion) of
    :func:`procedural_motion`."""
    ramp = _ease_seconds(t)
    return smoothstep(t / ramp) if ramp > 0 else np.zeros_like(t)



def _sway(t: np.ndarray, period: float, phase: float = 0.0) -> np.ndarray:
    """A slow sine ``[T]`` of unit amplitude (the small sway of a held pose)."""
    return np.sin(2 * np.pi * t / period + phase)



def _lunge(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    """Left leg forward (hip flexed 80 degrees, knee 90: thigh about level, shin upright),
    right leg back (hip extended 25 degrees, knee 67, on its toes), torso upright, arms at
    the sides; the pelvis drops so the front foot stays on the ground and moves forward so the
    back foot stays near where it started. Held with a small sway of the torso and arms."""
    p = np.zeros((len(t), 24, 3))
    a, b = _sway(t, 2.4), _sway(t, 3.1, 1.0)
    front_hip, front_knee = math.radians(80.0), math.radians(90.0)
    back_hip, back_knee = math.radians(25.0), math.radians(67.0)
    p[:, 1, 0], p[:, 1, 2] = -front_hip, 0.05
    p[:, 4, 0] = front_knee
    p[:, 7, 0] = front_hip - front_knee        # front foot flat
    p[:, 2, 0], p[:, 2, 2] = back_hip, -0.05
    p[:, 5, 0] = back_knee
    p[:, 8, 0], p[:, 11, 0] = -0.3, -0.3       # back foot on its toes
    p[:, 3, 0] = 0.03 + 0.02 * a               # torso upright, breathing
    p[:, 6, 1] = 0.05 * b
    p[:, 12, 0] = -0.03 * a
    _arms(p, np.full(len(t), 1.25), 0.06 * b, 0.35 + 0.05 * a)
    # the translation follows the eased legs (procedural_motion scales it by the ease s):
    # the front foot stays on the ground, the back foot near where it started
    s = _ease_in(t)
    reach = _THIGH * np.cos(s * front_hip) + _SHANK * np.cos(s * (front_hip - front_knee))
    back = _THIGH * np.sin(s * back_hip) + _SHANK * np.sin(s * (back_hip + back_knee))
    inv = np.where(s > 1e-6, 1.0 / np.maximum(s, 1e-6), 0.0)
    tr = np.stack([0 * t, (reach - _THIGH - _SHANK) * inv, back * inv], -1)
    return p, tr, None



def _kick(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    """A right front kick: the thigh comes up with the knee bent (chamber, hip 75 degrees,
    knee 100) while the motion eases in, then the knee extends (hip 83, knee 11, toes
    pointed) and the kick is held, the standing knee soft, the torso leaning back a little,
    the arms out to the sides and forward for balance, with a small sway."""
    p = np.zeros((len(t), 24, 3))
    ease = _ease_seconds(t)
    k = smoothstep((t - ease) / (0.6 * ease)) if ease > 0 else np.zeros_like(t)
    a, b = _sway(t, 1.9), _sway(t, 2.7, 0.5)
    hip = math.radians(75.0) + math.radians(8.0) * k + 0.04 * a * k
    knee = math.radians(100.0) - math.radians(89.0) * k + 0.05 * a * k
    p[:, 2, 0], p[:, 2, 2] = -hip, -0.05
    p[:, 5, 0] = knee
    p[:, 8, 0] = 0.35                          # toes pointed
    p[:, 1, 0], p[:, 1, 2] = -0.06, 0.05       # standing leg, knee soft, foot flat
    p[:, 4, 0] = 0.12
    p[:, 7, 0] = -0.06
    p[:, 3, 0], p[:, 6, 0] = -0.1 - 0.02 * a, -0.05
    p[:, 9, 1] = 0.04 * b
    p[:, 12, 0] = 0.08                         # eyes on the target
    for j, side in ((16, 1.0), (17, -1.0)):    # arms out, a little forward
        fwd = 0.35 + 0.05 * b * side
        q = quat_mul(_qy(-side * fwd), _qz(-side * (0.35 + 0.04 * a)))
        p[:, j] = quat_to_axis_angle(q)
    p[:, 18, 1], p[:, 19, 1] = -0.4, 0.4
    drop = (_THIGH + _SHANK) * (1 - math.cos(0.06))
    tr = np.stack([0 * t, np.full(len(t), -drop), 0 * t], -1)
    return p, tr, None



def _arms_down(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    """Standing with the arms hanging at the sides, 77 degrees down from the T-pose, elbows
    bent a little (9 degrees more than the open body's rest arm), the legs closer together
    than in the canonical pose; held with a small
    sway (weight shift, torso, arms)."""
    p = np.zeros((len(t), 24, 3))
    a, b = _sway(t, 2.6), _sway(t, 3.3, 0.7)
    p[:, 1, 2], p[:, 2, 2] = 0.06 + 0.015 * a, -0.06 + 0.015 * a   # weight shift
    p[:, 0, 2] = -0.015 * a
    p[:, 3, 1], p[:, 9, 1] = 0.03 * b, 0.02 * b
    p[:, 12, 0], p[:, 15, 1] = 0.03 * a, 0.05 * b
    _arms(p, np.full(len(t), math.radians(77.0)), 0.05 * b, 0.15 + 0.03 * a)
    return p, np.zeros((len(t), 3)), None



def _random(t: np.ndarray, tau: np.ndarray, rng: np.random.Generator) -> _Motion:
    """Smooth random trajectories: keys every ~0.8 s uniform in 55% of each joint's range,
    joined by monotone cubic (PCHIP) interpolation, which never leaves the keys' range."""
    from scipy.interpolate import PchipInterpolator

    lo, hi = joint_limits()
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    span = max(float(t[-1]), 1e-6)
    n_keys = max(2, int(math.ceil(span / 0.8)) + 1)
    key_t = np.linspace(0.0, span, n_keys)
    keys = mid + 0.55 * half * rng.uniform(-1.0, 1.0, size=(n_keys, 24, 3))
    if len(t) == 1:
        return keys[:1], np.zeros((1, 3)), None
    p = PchipInterpolator(key_t, keys, axis=0)(t)
    return np.clip(p, lo, hi), np.zeros((len(t), 3)), None



_MOTIONS = MappingProxyType({"walk": _walk, "run": _run, "arm_raise": _arm_raise,
                             "squat": _squat, "twist": _twist, "lunge": _lunge,
                             "kick": _kick, "arms_down": _arms_down, "random": _random})



def procedural_motion(name: str, frames: int, fps: float = 30.0, seed: int = 0) -> PoseSequence:
    """A built-in motion, Y-up, facing +Z.

    ``walk`` (1.1 s gait cycle, 1.2 m/s), ``run`` (0.72 s, 3 m/s), ``arm_raise`` (arms up and
    down, 3 s), ``squat`` (3.2 s), ``twist`` (torso twist, 2.5 s), ``lunge`` (left leg
    forward, knee at 90 degrees, right leg back), ``kick`` (a right front kick: chamber, then
    the knee extends), ``arms_down`` (standing, arms hanging 77 degrees below the T-pose),
    ``random`` (smooth random joint trajectories inside :func:`joint_limits`, seeded). Frame 0
    is exactly FITE's canonical pose at the origin; the motion eases in over the first second
    (at most a third of the sequence), so a cloth simulation dressed in the canonical pose
    starts at rest. The lunge, kick and arms-down ease into their pose that way and then hold
    it with a small sway (the kick's knee extends over the next 0.6 of the ease).
    """
    if name not in _MOTIONS:
        raise FiteError("unknown built-in motion", field="name",
                        expected=f"one of {list(BUILTIN_MOTIONS)}", found=repr(name))
    if int(frames) < 1:
        raise FiteError("bad frame count", field="frames", expected=">= 1", found=str(frames))
    if not (math.isfinite(fps) and fps > 0):
        raise FiteError("bad frame rate", field="fps", expected="> 0", found=str(fps))
    from fite_core.body.lbs import canonical_pose

    frames = int(frames)
    t = np.arange(frames, dtype=np.float64) / fps
    rng = np.random.default_rng(seed)
    ramp = _ease_seconds(t)
    s = _ease_in(t)
    # eased time: the integral of the ease-in s, so forward progression accelerates smoothly
    x = np.clip(t / ramp, 0.0, 1.0) if ramp > 0 else np.zeros_like(t)
    tau = ramp * (x**3 - x**4 / 2) + np.maximum(t - ramp, 0.0)
    aa, tr, prog = _MOTIONS[name](t, tau, rng)
    canon = np.broadcast_to(canonical_pose().numpy().astype(np.float64).reshape(24, 3),
                            aa.shape)
    aa = slerp_axis_angle(canon, aa, s[:, None])
    tr = tr * s[:, None] + (0.0 if prog is None else prog)
    if name == "random":
        aa = np.clip(aa, *joint_limits())
    return PoseSequence(aa.reshape(frames, 72), tr, fps, "y", f"builtin:{name}", None, None,
                        "builtin")
