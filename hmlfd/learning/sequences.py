"""A recording turned into what the LSTM trains on: its inputs at each step (the observation's
features and the robot state), padded batches of whole demonstrations with their packed targets,
and the minibatch training of one recurrent model."""

import numpy as np
import torch

from hmlfd.learning.encoder import encode_frames, located_features
from hmlfd.learning.object_memory import ObjectMemory
from hmlfd.learning.privileged import privileged_features
from hmlfd.world.geometry import object_symmetries
from hmlfd.learning.recipe import TrainingConfig
from hmlfd.learning.recurrent import ACTION_DIM, PolicyNormalization, RecurrentConfig, RecurrentPolicy, sequence_loss
from hmlfd.learning.robot_state import robot_state
from hmlfd.training import fit


def policy_inputs(recurrent: RecurrentConfig, encoder, obs: dict, rate_hz: float) -> np.ndarray:
    """(T, input_dim) what the LSTM reads at each step of a recording, before normalization:
    the observation's features (visual, plus located objects, or the privileged ones), then the
    robot state (its gripper events from the recording's `actions`)."""
    if recurrent.observation == "privileged":
        features = privileged_features(obs["object_poses"], obs["ee_pose"], object_symmetries(recurrent.objects),
                                      recurrent.box)
    else:
        features = encode_frames(encoder, obs["rgb_left"], obs["rgb_right"])
        if recurrent.located:
            located = located_features(encoder, features, recurrent.camera)
            if recurrent.memory:
                located = ObjectMemory.from_vector(recurrent.memory, recurrent.camera).remember(located, obs["ee_pose"])
            features = np.concatenate([features, located], axis=1)
    return np.concatenate([features, robot_state(obs, rate_hz, recurrent.state_inputs, recurrent.box)], axis=1)


def padded(sequences: list[np.ndarray], dtype=torch.float32) -> torch.Tensor:
    longest = max(len(s) for s in sequences)
    out = np.zeros((len(sequences), longest) + sequences[0].shape[1:], dtype=np.float64)
    for i, s in enumerate(sequences):
        out[i, :len(s)] = s
    return torch.as_tensor(out, dtype=dtype)


def sequence_batch(inputs, targets, labels) -> tuple[torch.Tensor, torch.Tensor]:
    """(inputs (B, T, D), packed targets (B, T, 8 * chunk + 2): normalized actions and chunk weights, action type, mask)."""
    masks = [np.ones((len(x), 1)) for x in inputs]
    packed = [np.concatenate([y, lab[:, None], m], axis=1) for y, lab, m in zip(targets, labels, masks)]
    return padded(inputs), padded(packed)


def unpack_targets(packed: torch.Tensor, chunk: int) -> dict:
    """Packed (B, T, 8 * chunk + 2): normalized actions (7 * chunk), chunk weights (chunk), action type, mask."""
    n = ACTION_DIM * chunk
    return {"action": packed[..., :n], "chunk_weight": packed[..., n:n + chunk], "action_type": packed[..., -2].long(),
            "mask": packed[..., -1]}


def train_recurrent(cfg: RecurrentConfig, x, y, config: TrainingConfig, seed: int,
                    normalization: PolicyNormalization | None = None) -> tuple[RecurrentPolicy, list[float]]:
    """One LSTM of `cfg` trained on the padded batch (x, y) from `seed`, on the recipe's schedule."""
    torch.manual_seed(seed)
    model = RecurrentPolicy(cfg, normalization)

    def loss(outputs, packed):
        return sequence_loss(model, outputs[0], unpack_targets(packed, cfg.chunk))

    losses = fit(model, x, y, loss, config.sequence_epochs, config.sequence_batch, config.sequence_lr,
                 f"{cfg.mode} LSTM", seed, clip_norm=1.0, cosine=True)
    return model, losses
