"""Joint-space motion segments shared by the scripted controllers (demonstrator, pick)."""

from dataclasses import dataclass, replace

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

    @property
    def is_move(self) -> bool:
        return self.T > 0 and float(np.max(np.abs(self.q1 - self.q0))) > 1e-9

    def progress(self, q) -> tuple[float, float]:
        """Where joints `q` are along the move: (the fraction b of the way, 0..1, of the nearest
        point of the straight joint-space path, and the largest joint distance to that point)."""
        d = self.q1 - self.q0
        b = float(np.clip(np.dot(np.asarray(q) - self.q0, d) / max(float(np.dot(d, d)), 1e-12), 0.0, 1.0))
        return b, float(np.max(np.abs(np.asarray(q) - (self.q0 + b * d))))

    def retimed(self, q, t: float, tolerance: float) -> "Segment":
        """This move with its clock set to where joints `q` are along its path, when at time `t`
        the two differ by more than `tolerance` seconds (else itself): the expert keeps pace with
        an arm that someone else drove slower or faster than the plan."""
        b, _ = self.progress(q)
        s_arm = float(np.interp(b, _BLEND, _S))
        s_clock = float(np.clip((t - self.t0) / self.T, 0.0, 1.0))
        if abs(s_arm - s_clock) * self.T <= tolerance:
            return self
        return replace(self, t0=t - s_arm * self.T)


# the minimum-jerk profile tabulated, to invert it: s (time fraction) for a blend b (path fraction)
_S = np.linspace(0.0, 1.0, 2001)
_BLEND = _S**3 * (10 - 15 * _S + 6 * _S * _S)


def move_duration(q0, q1, speed_fraction: float, min_time: float) -> float:
    """The shortest minimum-jerk duration whose peak joint speeds stay within
    `speed_fraction` of the UR10 limits, and at least `min_time`."""
    speed = speed_fraction * VELOCITY_LIMITS
    return max(min_time, float(np.max(MIN_JERK_PEAK * np.abs(np.asarray(q1) - np.asarray(q0)) / speed)))
