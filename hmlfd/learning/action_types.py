"""Action types from the gripper signal (thesis §5.1.3): the labels that segment a demonstration.

The measured gripper opening is smoothed by a trailing moving average (eq. 5.2, window 30 by
default) and differentiated. Where the derivative's magnitude exceeds a threshold the gripper is
changing: closing is a *grasp*, opening a *release*. Each such stretch starts `offset` samples
before the change (the approach that leads into it) and ends when the smoothed signal is still
again; everything else is *non-gripper*. Stretches of the same type that touch are one.

In our demonstrations the teacher also narrows the open gripper to the nut's width before
grasping it (pre-shaping): that is closing too, so it joins the nut's grasp action, and the
re-opening after the nut drop joins its release.
"""

from dataclasses import dataclass

import numpy as np

from hmlfd.errors import HmlfdError

NON_GRIPPER, GRASP, RELEASE = 0, 1, 2
ACTION_TYPE_NAMES = ("non-gripper", "grasp", "release")


@dataclass(frozen=True)
class ActionTypeConfig:
    window: int = 30               # samples of the trailing moving average
    threshold: float = 3e-4        # m per sample of the smoothed signal's derivative
    grasp_offset: int = 10         # samples a grasp action starts before the gripper closes
    release_offset: int = 10       # samples a release action starts before the gripper opens

    def __post_init__(self):
        if self.window < 1:
            raise HmlfdError(f"action types: window must be at least 1, got {self.window}")
        if self.threshold <= 0:
            raise HmlfdError(f"action types: threshold must be positive, got {self.threshold}")
        if min(self.grasp_offset, self.release_offset) < 0:
            raise HmlfdError("action types: offsets must be zero or positive")


def moving_average(signal: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` samples, same length; before the first sample the
    signal is taken to have held its first value (so a still gripper has a zero derivative)."""
    signal = np.asarray(signal, dtype=float)
    padded = np.concatenate([np.full(window, signal[0]), signal])
    cumulative = np.concatenate([[0.0], np.cumsum(padded)])
    return (cumulative[window + 1:] - cumulative[1:len(signal) + 1]) / window


def gripper_derivative(gripper: np.ndarray, config: ActionTypeConfig = ActionTypeConfig()) -> np.ndarray:
    """First difference (per sample) of the smoothed gripper signal; 0 at the first sample."""
    smoothed = moving_average(gripper, config.window)
    return np.concatenate([[0.0], np.diff(smoothed)])


def action_types(gripper, config: ActionTypeConfig = ActionTypeConfig()) -> np.ndarray:
    """(T,) int64 action type of every sample of one demonstration's gripper opening (T,) or (T, 1)."""
    gripper = np.asarray(gripper, dtype=float)
    if gripper.ndim == 2 and gripper.shape[1] == 1:
        gripper = gripper[:, 0]
    if gripper.ndim != 1 or len(gripper) == 0:
        raise HmlfdError(f"action types need a non-empty (T,) gripper signal, got shape {gripper.shape}")
    if not np.all(np.isfinite(gripper)):
        raise HmlfdError("action types: the gripper signal has NaN or inf")
    derivative = gripper_derivative(gripper, config)
    moving = np.where(derivative < -config.threshold, GRASP, np.where(derivative > config.threshold, RELEASE, NON_GRIPPER))
    labels = moving.copy()
    # the offsets: each stretch is extended backwards over the approach into it
    for start, end, kind in segments(moving):
        if kind == NON_GRIPPER:
            continue
        offset = config.grasp_offset if kind == GRASP else config.release_offset
        lead = labels[max(start - offset, 0):start]
        lead[lead == NON_GRIPPER] = kind  # never overwrite the end of another gripper action
    return labels


def segments(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs of equal labels as (start, end exclusive, label)."""
    labels = np.asarray(labels)
    if len(labels) == 0:
        return []
    change = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(labels)]])
    return [(int(s), int(e), int(labels[s])) for s, e in zip(starts, ends)]


def transitions(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """(index, from, to) of every change of label: index is the first sample of the new label."""
    return [(s, int(labels[s - 1]), kind) for s, _, kind in segments(labels)[1:]]
