"""What the action head learns from a recording: action chunks (ACT, Zhao et al. 2023), which of
their elements teach, and the arm's part in the policy's joint target (offsets, joint values, or
tcp poses relative to the tcp now; see recurrent.py)."""

import numpy as np

from hmlfd.errors import HmlfdError
from hmlfd.kinematics.poses import relative_poses
from hmlfd.learning.recurrent import ACTION_DIM


def chunk_weights(length: int, chunk: int, expert_driving: np.ndarray | None = None) -> np.ndarray:
    """(T, chunk) which of each step's chunk targets teach. A demonstration's all: its future
    actions are the teacher's plan. A DAgger rollout's (`expert_driving`, (T,) or (T, 1), 1 where
    the teacher drove): the first always, and action t + i only while the teacher drove from t
    to t + i; the learner's own stretch was labelled at states it went on to reach, not what the
    teacher would have done from t."""
    weights = np.ones((length, chunk))
    if expert_driving is None:
        return weights
    driving = np.asarray(expert_driving, dtype=float).reshape(-1) > 0.5
    ahead = driving[np.minimum(np.arange(length)[:, None] + np.arange(chunk)[None], length - 1)]  # (T, chunk)
    weights[:, 1:] = np.cumprod(ahead, axis=1)[:, 1:]
    return weights


def chunk_labels(actions: np.ndarray, chunk: int, expert_driving: np.ndarray | None = None,
                 plan_ahead: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """((T, chunk, 7) actions, (T, chunk) weights): what each step's chunk learns and which of it
    counts. Element i of step t is action t + i (the last repeated past the end), weighted by
    chunk_weights; where a DAgger rollout recorded the teacher's plan ahead ((T, ticks x 8),
    recording/demonstrator.py's plan_ahead) and that plan covers tick t + i, an element that
    chunk_weights leaves out is the plan's instead: what the teacher, answering at state t, would
    command i ticks later. So a chunk predicted where the learner drove is taught whole, as a
    demonstration's is, not its first action alone."""
    actions = np.asarray(actions, dtype=np.float64)
    ahead, weights = actions[_ahead_index(len(actions), chunk)], chunk_weights(len(actions), chunk, expert_driving)
    if plan_ahead is not None and chunk > 1:
        plan = np.asarray(plan_ahead, dtype=np.float64).reshape(len(actions), -1, ACTION_DIM + 1)[:, :chunk]
        n = plan.shape[1]  # the chunk's first n elements have a planned tick
        use = (plan[..., ACTION_DIM] > 0.5) & (weights[:, :n] == 0)
        use[:, 0] = False  # the first is the teacher's answer at the state itself, always taught
        ahead[:, :n][use], weights[:, :n][use] = plan[..., :ACTION_DIM][use], 1.0
    return ahead, weights


def _ahead_index(length: int, chunk: int) -> np.ndarray:
    """(T, chunk) the step of each chunk element: t + i, the last step past the end."""
    return np.minimum(np.arange(length)[:, None] + np.arange(chunk)[None], length - 1)


def action_targets(obs: dict, actions: np.ndarray, joint_target: str, chunk: int = 1, kinematics=None,
                   ahead: np.ndarray | None = None) -> np.ndarray:
    """(T, 7 * chunk) what the action head learns: for i < chunk, action t + i (the last action
    repeated past the end: the arm holds still; or `ahead` (T, chunk, 7), chunk_labels' actions),
    its joint targets less the current joints for `offset`, as they are for `absolute`, as the
    tcp pose they give relative to the current tcp for `tcp` (which needs `kinematics`, a
    Ur10Kinematics), and its gripper command."""
    actions = np.asarray(actions, dtype=np.float64)
    T = len(actions)
    if ahead is None:
        ahead = actions[_ahead_index(T, chunk)]  # (T, chunk, 7)
    if joint_target == "tcp":
        if kinematics is None:
            raise HmlfdError("tcp-frame action targets need the arm's kinematics")
        now = kinematics.tcp_matrices(obs["joints"])
        commanded = kinematics.tcp_matrices(ahead[..., :6].reshape(-1, 6)).reshape(T, chunk, 4, 4)
        arm = relative_poses(now[:, None], commanded)
    else:
        arm = ahead[..., :6] - np.asarray(obs["joints"])[:, None] if joint_target == "offset" else ahead[..., :6]
    return np.concatenate([arm, ahead[..., 6:]], axis=2).reshape(T, -1)
