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
(chunk = 1 is the next action alone), each the arm's target as an offset from the current
joints (`joint_target: offset`), as joint values (`absolute`) or as the tcp pose the commanded
joints give, relative to the current tcp in its own frame (`tcp`: xyz and a rotation vector,
kinematics/poses.py; replay turns it into joints with the closed-form IK), plus the gripper
command, in normalized units; `PolicyNormalization` turns them back into radians and metres.
Replay executes chunks with temporal ensembling (replay/controller.py).

Why `tcp`: in the tcp's frame, "move to the cup" is the same action wherever the cup stands
(the observation gives the cup's position in that frame too), while the joint offsets that do
it change with the arm's configuration; 20 demonstrations do not cover that map.
"""

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from hmlfd.errors import HmlfdError
from hmlfd.learning.action_types import ACTION_TYPE_NAMES
from hmlfd.learning.encoder import FEATURES
from hmlfd.learning.privileged import PER_OBJECT
from hmlfd.learning.robot_state import STATE_SIZES
from hmlfd.world.geometry import OBJECTS

MODES = ("segmentation", "controller", "combined")
ACTION_DIM = 7  # 6 joint targets + 1 gripper command
STD_FLOOR = 1e-3  # rad, m or feature units
JOINT_TARGETS = ("offset", "absolute", "tcp")
ANCHORS = ("cup", "nut", "box")
LOCATED_SIZE = 4  # per located object: xyz in the tcp frame and the in-view logit
OBSERVATIONS = ("vision", "privileged")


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
    # the box's origin in the world (m), which box_in_tcp and the privileged features see from
    # the tcp; () when neither is used
    box: tuple = ()
    # tcp-frame policies only: points the action head may aim at (see RecurrentPolicy): the cup's
    # and the nut's positions in the tcp frame (privileged features) and box_in_tcp
    anchors: tuple = ()
    # vision: how many objects (cup, then nut) the encoder's locating head finds, whose tcp-frame
    # positions and in-view logits follow the visual features (encoder.located_features), and
    # the left camera's pose in the tcp frame (4 x 4, row-major) that turns them into it
    located: int = 0
    camera: tuple = ()
    # LSTMs (core and heads) trained alike from seeds s, s + 1, ...: the policy is their mean
    # (PolicyEnsemble). Single runs on one data set finished 5-40 % of the same held-out episodes,
    # the mean of three 40-50 %: no single run's quirks decide it
    members: int = 1
    # vision with located objects: the world-frame memory that carries them while out of view
    # (object_memory.ObjectMemory.to_vector: its prior, the camera's half field of view and its
    # process std); ()
    # when the LSTM reads the head's sightings as they are
    memory: tuple = ()
    # the models of the recording's objects, in the order of its object_poses (task 2: the cup's,
    # the nut's): the privileged features have PER_OBJECT numbers for each
    objects: tuple = OBJECTS

    def __post_init__(self):
        object.__setattr__(self, "state_inputs", tuple(self.state_inputs))  # a saved config holds a list
        object.__setattr__(self, "box", tuple(float(v) for v in self.box))  # training fills it from the scenario
        object.__setattr__(self, "anchors", tuple(self.anchors))
        object.__setattr__(self, "camera", tuple(float(v) for v in self.camera))
        object.__setattr__(self, "memory", tuple(float(v) for v in self.memory))
        object.__setattr__(self, "objects", tuple(self.objects))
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
        if not (isinstance(self.members, int) and self.members >= 1):
            raise HmlfdError(f"members must be a whole number >= 1, got {self.members!r}")
        if self.anchors and self.joint_target != "tcp":
            raise HmlfdError("anchors need tcp-frame actions (joint target tcp)")
        unknown = [a for a in self.anchors if a not in ANCHORS]
        if unknown or len(set(self.anchors)) != len(self.anchors):
            raise HmlfdError(f"anchors must be distinct names from {', '.join(ANCHORS)}, got {list(self.anchors)}")

    def check_sources(self) -> None:
        """That every anchor and located object has what it is read from; training calls it once
        the scenario has filled in the box and the camera."""
        if self.located and (self.observation != "vision" or len(self.camera) != 16):
            raise HmlfdError("located objects need the vision observation and the camera's pose in the tcp frame (16 numbers)")
        if self.memory and (not self.located or len(self.memory) not in (4 * self.located + 1, 4 * self.located + 2)):
            raise HmlfdError(f"an object memory carries the located objects: {4 * self.located + 2} numbers for "
                             f"{self.located} located, got {len(self.memory)}")
        if "box" in self.anchors and "box_in_tcp" not in self.state_inputs:
            raise HmlfdError("the box anchor needs the box_in_tcp state input")
        needed = max([ANCHORS.index(a) + 1 for a in self.anchors if a != "box"], default=0)
        if needed and self.observation != "privileged" and self.located < needed:
            raise HmlfdError("the cup and nut anchors need their positions: the privileged observation, or an "
                             "encoder that locates them (--locate-objects)")

    @property
    def feature_dim(self) -> int:
        observed = PER_OBJECT * len(self.objects) if self.observation == "privileged" else FEATURES
        return observed + LOCATED_SIZE * self.located

    @property
    def input_dim(self) -> int:
        return self.feature_dim + sum(STATE_SIZES[k] for k in self.state_inputs)

    @property
    def output_dim(self) -> int:
        return ACTION_DIM * self.chunk

    def anchor_columns(self) -> list[int]:
        """Where each anchor's tcp-frame xyz starts among the (raw) inputs."""
        if self.observation == "privileged":  # each object's position in the tcp frame first
            starts = {"cup": 0, "nut": PER_OBJECT}
        else:  # the located objects' positions follow the visual features
            starts = {"cup": FEATURES, "nut": FEATURES + 3}
        if "box_in_tcp" in self.state_inputs:
            before = self.state_inputs[:self.state_inputs.index("box_in_tcp")]
            starts["box"] = self.feature_dim + sum(STATE_SIZES[k] for k in before)
        return [starts[a] for a in self.anchors]


class RecurrentPolicy(nn.Module):
    """The LSTM core and its heads. With `cfg.anchors`, each chunk action's tcp position is aimed:
    a softmax over the anchors and the tcp itself (weights w) blends their tcp-frame positions,
    and the head adds a residual, p = sum_a w_a anchor_a + r. The teacher's moves are of that
    form (the way from here to a point beside the cup: p = s (cup + offset) for s from 0 to 1), so
    a policy that has learned where it aims follows the cup wherever it stands, with gain one,
    instead of regressing a cup-to-motion map from 20 examples that shrinks towards their mean."""

    def __init__(self, cfg: RecurrentConfig, normalization: "PolicyNormalization | None" = None):
        super().__init__()
        self.cfg = cfg
        self.dropout = nn.Dropout(cfg.input_dropout)
        self.lstm = nn.LSTM(cfg.input_dim, cfg.hidden, cfg.layers, batch_first=True)
        self.action_type_head = nn.Linear(cfg.hidden, len(ACTION_TYPE_NAMES)) if cfg.mode != "controller" else None
        aims = (len(cfg.anchors) + 1) * cfg.chunk if cfg.anchors else 0
        self.action_head = nn.Linear(cfg.hidden, cfg.output_dim + aims) if cfg.mode != "segmentation" else None
        if cfg.anchors:  # the statistics that turn inputs and targets into metres, saved with the weights
            n = normalization
            for name, size, value in (("input_mean", cfg.input_dim, n and n.input_mean), ("input_std", cfg.input_dim, n and n.input_std),
                                      ("target_mean", cfg.output_dim, n and n.target_mean),
                                      ("target_std", cfg.output_dim, n and n.target_std)):
                self.register_buffer(name, torch.zeros(size) if value is None else torch.as_tensor(value, dtype=torch.float32))

    def forward(self, inputs: torch.Tensor, state=None):
        """(B, T, input_dim) -> ({'action_type': (B, T, 3) logits, 'action': (B, T, 7 * chunk)}, (h, c))."""
        if inputs.ndim != 3 or inputs.shape[-1] != self.cfg.input_dim:
            raise HmlfdError(f"the recurrent model expects (B, T, {self.cfg.input_dim}) inputs, got {tuple(inputs.shape)}")
        core, state = self.lstm(self.dropout(inputs), state)
        out = {}
        if self.action_type_head is not None:
            out["action_type"] = self.action_type_head(core)
        if self.action_head is not None:
            head = self.action_head(core)
            out["action"] = head if not self.cfg.anchors else self._aimed(head, inputs, out)
        return out, state

    def _aimed(self, head: torch.Tensor, inputs: torch.Tensor, out: dict) -> torch.Tensor:
        B, T, _ = head.shape
        k, n = self.cfg.chunk, len(self.cfg.anchors) + 1
        action = head[..., :self.cfg.output_dim].reshape(B, T, k, ACTION_DIM)
        logits = head[..., self.cfg.output_dim:].reshape(B, T, k, n)
        weights = torch.softmax(logits, dim=-1)
        raw = inputs * self.input_std + self.input_mean
        points = torch.stack([raw[..., c:c + 3] for c in self.cfg.anchor_columns()] + [torch.zeros_like(raw[..., :3])],
                             dim=2)  # (B, T, n, 3) in the tcp frame; the last is the tcp itself
        mean = self.target_mean.reshape(k, ACTION_DIM)[:, :3]
        std = self.target_std.reshape(k, ACTION_DIM)[:, :3]
        position = torch.einsum("btka,btad->btkd", weights, points) + action[..., :3] * std
        out["aim"] = weights
        return torch.cat([(position - mean) / std, action[..., 3:]], dim=-1).reshape(B, T, -1)


class PolicyEnsemble(nn.Module):
    """`cfg.members` RecurrentPolicy members read the same inputs; the outputs are their means
    (the action, action-type logits and aims). The recurrent state is the members' states side by
    side, (layers, B, members * hidden) each for h and c, so a caller holds one state as it would
    for one LSTM."""

    def __init__(self, cfg: RecurrentConfig, members: list[RecurrentPolicy] | None = None):
        super().__init__()
        self.cfg = cfg
        single = replace(cfg, members=1)
        if members is not None and (len(members) != cfg.members or any(m.cfg != single for m in members)):
            raise HmlfdError(f"an ensemble of {cfg.members} needs that many members of its config")
        self.members = nn.ModuleList(members or [RecurrentPolicy(single) for _ in range(cfg.members)])

    def forward(self, inputs: torch.Tensor, state=None):
        n = len(self.members)
        split = [None] * n if state is None else list(zip(*(part.chunk(n, dim=-1) for part in state)))
        outs, states = [], []
        for member, member_state in zip(self.members, split):
            out, new = member(inputs, None if member_state is None else tuple(t.contiguous() for t in member_state))
            outs.append(out)
            states.append(new)
        mean = {k: torch.stack([o[k] for o in outs]).mean(dim=0) for k in outs[0]}
        return mean, (torch.cat([h for h, _ in states], dim=-1), torch.cat([c for _, c in states], dim=-1))


def make_controller(cfg: RecurrentConfig) -> nn.Module:
    """An untrained controller of `cfg` (weights to be loaded): one LSTM, or an ensemble of them."""
    return RecurrentPolicy(cfg) if cfg.members == 1 else PolicyEnsemble(cfg)


def sequence_loss(model: RecurrentPolicy, outputs: dict, batch: dict) -> torch.Tensor:
    """Masked softmax cross-entropy on action types and/or MSE on normalized actions (weighted
    per chunk element by batch['chunk_weight'] when given)."""
    mask = batch["mask"]
    loss = torch.zeros(())
    if "action_type" in outputs:
        ce = nn.functional.cross_entropy(outputs["action_type"].transpose(1, 2), batch["action_type"], reduction="none")
        loss = loss + (ce * mask).sum() / mask.sum().clamp(min=1.0)
    if "action" in outputs:
        B, T, _ = outputs["action"].shape
        se = ((outputs["action"] - batch["action"]) ** 2).reshape(B, T, model.cfg.chunk, ACTION_DIM).mean(dim=-1)
        chunk_weight = batch.get("chunk_weight", torch.ones_like(se))  # which of a chunk's actions count
        weight = chunk_weight * mask[..., None]
        loss = loss + model.cfg.action_weight * (se * weight).sum() / weight.sum().clamp(min=1.0)
    return loss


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
        the chunk's joint targets (rad), or for `tcp` its tcp poses relative to the current tcp
        (m, rad), and gripper commands (m)."""
        y = (predicted * self.target_std + self.target_mean).reshape(len(predicted), -1, ACTION_DIM)
        arm = np.asarray(joints)[:, None] + y[..., :6] if joint_target == "offset" else y[..., :6]
        return np.concatenate([arm, y[..., 6:]], axis=2)

    def to_dict(self) -> dict:
        return {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in vars(self).items()}

    @staticmethod
    def from_dict(d: dict) -> "PolicyNormalization":
        return PolicyNormalization(**{k: d[k].numpy() for k in ("input_mean", "input_std", "target_mean", "target_std")})
