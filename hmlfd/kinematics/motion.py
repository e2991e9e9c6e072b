"""Joint-space motion segments shared by the scripted controllers (demonstrator, pick)."""

from dataclasses import dataclass

import numpy as np

from hmlfd.kinematics.ur10_ik import VELOCITY_LIMITS

MIN_JERK_PEAK = 1.875  # peak speed of a minimum-jerk move, in units of distance / duration


@dataclass(frozen=True)
class Segment:
    """Minimum-jerk joint motion q0 -> q1 and a linear gripper ramp g0 -> g1 (over the first
    `ramp` fraction of the segment), from time t0 for T seconds."""

    t0: float
    T: float
    q0: np.ndarray
    q1: np.ndarray
    g0: float
    g1: float
    ramp: float = 1.0

    def at(self, t):
        s = np.clip((t - self.t0) / self.T, 0.0, 1.0) if self.T > 0 else 1.0
        blend = s**3 * (10 - 15 * s + 6 * s * s)
        r = np.clip(s / self.ramp, 0.0, 1.0)
        return self.q0 + blend * (self.q1 - self.q0), self.g0 + r * (self.g1 - self.g0)

    @property
    def t_end(self):
        return self.t0 + self.T


def move_duration(q0, q1, speed_fraction: float, min_time: float) -> float:
    """The shortest minimum-jerk duration whose peak joint speeds stay within
    `speed_fraction` of the UR10 limits, and at least `min_time`."""
    speed = speed_fraction * VELOCITY_LIMITS
    return max(min_time, float(np.max(MIN_JERK_PEAK * np.abs(np.asarray(q1) - np.asarray(q0)) / speed)))
