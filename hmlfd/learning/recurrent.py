"""The recurrent models of thesis §5.1.3-5.3: one LSTM core with an action-type head, an action
head, or both.

- `segmentation`: action-type logits (softmax cross-entropy), figure 5.10;
- `controller`: the recorded action, i.e. the next joint targets and gripper command (MSE), figure 5.12;
- `combined`: the shared core with both heads, figure 5.14: the policy that replay runs.

Inputs per step: the observation's features and the robot state named by `state_inputs`, by
default the end-effector pose, the joint positions, their change since the last step (rad/s)
and the gripper opening, normalized with training statistics. The observation is the encoder's
visual features (`observation: vision`, all the robot has, never an object pose) or, for the
privileged diagnostic only, the objects' true poses (`privileged`, see privileged.py).

The action head predicts an action chunk (ACT, Zhao et al. 2023): the next `chunk` actions
(chunk = 1 is the next action alone), each the joint targets as an offset from the current
joints (`joint_target: offset`) or as joint values (`absolute`), plus the gripper command, in
normalized units; `PolicyNormalization` turns them back into radians and metres. Replay
executes chunks with temporal ensembling (replay/controller.py).
"""

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from hmlfd.errors import HmlfdError
from hmlfd.learning.action_types import ACTION_TYPE_NAMES
from hmlfd.learning.encoder import FEATURES
from hmlfd.learning.privileged import PRIVILEGED_FEATURES

MODES = ("segmentation", "controller", "combined")
ACTION_DIM = 7  # 6 joint targets + 1 gripper command
STD_FLOOR = 1e-3  # rad, m or feature units
STATE_SIZES = {"ee_pose": 7, "joints": 6, "joint_velocity": 6, "gripper": 1}
JOINT_TARGETS = ("offset", "absolute")
OBSERVATIONS = {"vision": FEATURES, "privileged": PRIVILEGED_FEATURES}


@dataclass(frozen=True)
class RecurrentConfig:
    mode: str = "combined"
    state_inputs: tuple = ("ee_pose", "joints", "joint_velocity", "gripper")
    joint_target: str = "offset"
    hidden: int = 128
    layers: int = 1
    input_dropout: float = 0.1
    action_weight: float = 1.0  # weight of the action MSE beside the action-type cross-entropy
    observation: str = "vision"  # or "privileged": true object poses, a diagnostic
    chunk: int = 1  # actions predicted per step (ACT's k)
    # 0: train on whole demonstrations; W: on W-step windows from a zero state (robomimic's RNN
    # horizon), and replay resets the LSTM state every W steps, so no step count can be memorized
    horizon: int = 0
    input_noise: float = 0.0  # std of Gaussian noise on the normalized inputs in training

    def __post_init__(self):
        object.__setattr__(self, "state_inputs", tuple(self.state_inputs))  # a saved config holds a list
        if self.mode not in MODES:
            raise HmlfdError(f"unknown recurrent mode {self.mode!r} (choose from {', '.join(MODES)})")
        unknown = [k for k in self.state_inputs if k not in STATE_SIZES]
        if unknown or len(set(self.state_inputs)) != len(self.state_inputs):
            raise HmlfdError(f"state inputs must be distinct names from {', '.join(STATE_SIZES)}, got {list(self.state_inputs)}")
        if self.joint_target not in JOINT_TARGETS:
            raise HmlfdError(f"joint target must be one of {', '.join(JOINT_TARGETS)}, got {self.joint_target!r}")
        if self.observation not in OBSERVATIONS:
            raise HmlfdError(f"observation must be one of {', '.join(OBSERVATIONS)}, got {self.observation!r}")
        if not (isinstance(self.chunk, int) and self.chunk >= 1):
            raise HmlfdError(f"chunk must be a whole number >= 1, got {self.chunk!r}")
        if not (isinstance(self.horizon, int) and self.horizon >= 0):
            raise HmlfdError(f"horizon must be a whole number >= 0, got {self.horizon!r}")

    @property
    def feature_dim(self) -> int:
        return OBSERVATIONS[self.observation]

    @property
    def input_dim(self) -> int:
        return self.feature_dim + sum(STATE_SIZES[k] for k in self.state_inputs)

    @property
    def output_dim(self) -> int:
        return ACTION_DIM * self.chunk


class RecurrentPolicy(nn.Module):
    def __init__(self, cfg: RecurrentConfig):
        super().__init__()
        self.cfg = cfg
        self.dropout = nn.Dropout(cfg.input_dropout)
        self.lstm = nn.LSTM(cfg.input_dim, cfg.hidden, cfg.layers, batch_first=True)
        self.action_type_head = nn.Linear(cfg.hidden, len(ACTION_TYPE_NAMES)) if cfg.mode != "controller" else None
        self.action_head = nn.Linear(cfg.hidden, cfg.output_dim) if cfg.mode != "segmentation" else None

    def forward(self, inputs: torch.Tensor, state=None):
        """(B, T, input_dim) -> ({'action_type': (B, T, 3) logits, 'action': (B, T, 7 * chunk)}, (h, c))."""
        if inputs.ndim != 3 or inputs.shape[-1] != self.cfg.input_dim:
            raise HmlfdError(f"the recurrent model expects (B, T, {self.cfg.input_dim}) inputs, got {tuple(inputs.shape)}")
        if self.training and self.cfg.input_noise > 0:
            inputs = inputs + self.cfg.input_noise * torch.randn_like(inputs)
        core, state = self.lstm(self.dropout(inputs), state)
        out = {}
        if self.action_type_head is not None:
            out["action_type"] = self.action_type_head(core)
        if self.action_head is not None:
            out["action"] = self.action_head(core)
        return out, state


def sequence_loss(model: RecurrentPolicy, outputs: dict, batch: dict) -> torch.Tensor:
    """Masked softmax cross-entropy on action types and/or MSE on normalized actions (weighted
    per chunk element by batch['chunk_weight'] when given)."""
    mask = batch["mask"]
    loss = torch.zeros(())
    if "action_type" in outputs:
        ce = nn.functional.cross_entropy(outputs["action_type"].transpose(1, 2), batch["action_type"], reduction="none")
        loss = loss + (ce * mask).sum() / mask.sum()
    if "action" in outputs:
        B, T, _ = outputs["action"].shape
        se = ((outputs["action"] - batch["action"]) ** 2).reshape(B, T, model.cfg.chunk, ACTION_DIM).mean(dim=-1)
        chunk_weight = batch.get("chunk_weight", torch.ones_like(se))  # which of a chunk's actions count
        weight = chunk_weight * mask[..., None]
        loss = loss + model.cfg.action_weight * (se * weight).sum() / weight.sum().clamp(min=1.0)
    return loss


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


def state_vector(ee_pose, joints, joint_velocity, gripper, keys) -> np.ndarray:
    """(T, n) the robot-state inputs named by `keys`, in that order, from (T, k) arrays."""
    parts = {"ee_pose": ee_pose, "joints": joints, "joint_velocity": joint_velocity, "gripper": gripper}
    return np.concatenate([np.asarray(parts[k], dtype=np.float64) for k in keys], axis=1)


def robot_state(obs: dict, rate_hz: float, keys) -> np.ndarray:
    """A demonstration's state inputs; the joint velocity is the finite difference (0 at the first step)."""
    joints = np.asarray(obs["joints"], dtype=np.float64)
    velocity = np.concatenate([np.zeros((1, joints.shape[1])), np.diff(joints, axis=0)]) * rate_hz
    return state_vector(obs["ee_pose"], joints, velocity, obs["gripper"], keys)


def action_targets(obs: dict, actions: np.ndarray, joint_target: str, chunk: int = 1) -> np.ndarray:
    """(T, 7 * chunk) what the action head learns: for i < chunk, action t + i (the last action
    repeated past the end: the arm holds still), its joint targets less the current joints for
    `offset`, and its gripper command."""
    actions = np.asarray(actions, dtype=np.float64)
    T = len(actions)
    ahead = actions[np.minimum(np.arange(T)[:, None] + np.arange(chunk)[None], T - 1)]  # (T, chunk, 7)
    joints = ahead[..., :6] - np.asarray(obs["joints"])[:, None] if joint_target == "offset" else ahead[..., :6]
    return np.concatenate([joints, ahead[..., 6:]], axis=2).reshape(T, -1)


@dataclass
class PolicyNormalization:
    input_mean: np.ndarray
    input_std: np.ndarray
    target_mean: np.ndarray
    target_std: np.ndarray

    @staticmethod
    def fit(inputs: list[np.ndarray], targets: list[np.ndarray]) -> "PolicyNormalization":
        # the floor keeps a channel that hardly moves (wrist 2 stays at -pi/2 in our demonstrations)
        # from turning the head's small errors into large ones
        x, y = np.concatenate(inputs), np.concatenate(targets)
        return PolicyNormalization(x.mean(0), np.maximum(x.std(0), STD_FLOOR), y.mean(0), np.maximum(y.std(0), STD_FLOOR))

    def inputs(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.input_mean) / self.input_std).astype(np.float32)

    def targets(self, y: np.ndarray) -> np.ndarray:
        return ((y - self.target_mean) / self.target_std).astype(np.float32)

    def actions(self, predicted: np.ndarray, joints: np.ndarray, joint_target: str) -> np.ndarray:
        """Normalized action-head output (T, 7 * chunk) + current joints (T, 6) -> (T, chunk, 7):
        the chunk's joint targets (rad) and gripper commands (m)."""
        y = (predicted * self.target_std + self.target_mean).reshape(len(predicted), -1, ACTION_DIM)
        arm = np.asarray(joints)[:, None] + y[..., :6] if joint_target == "offset" else y[..., :6]
        return np.concatenate([arm, y[..., 6:]], axis=2)

    def to_dict(self) -> dict:
        return {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in vars(self).items()}

    @staticmethod
    def from_dict(d: dict) -> "PolicyNormalization":
        return PolicyNormalization(**{k: d[k].numpy() for k in ("input_mean", "input_std", "target_mean", "target_std")})
