"""A peer's trained policy, loaded from its library's checkpoint by the library's own loader, as
one interface: `act(observation) -> action` (7: absolute joint targets and gripper command),
`reset(seed)` at an episode's start, and `memory()` / `restore(memory)`, the policy's episode state
(BC-RNN's LSTM state and step count; ACT's temporal ensemble; torch's random state for both), so that the replay's LeafSystem
keeps it in the Drake context rather than in the library's object.

- robomimic: `FileUtils.policy_from_checkpoint` on the checkpoint dict, which we read with
  `torch.load(weights_only=True)`; a `RolloutPolicy` that steps without any environment.
- LeRobot: `ACTPolicy.from_pretrained` (safetensors) and the pre/post-processor pipelines saved
  beside the weights (normalization lives there).
"""

import copy
import json
from collections import deque
from pathlib import Path

import numpy as np

from hmlfd.errors import HmlfdError
from hmlfd.peers.export import unscale_robomimic_action
from hmlfd.peers.imports import import_peer
from hmlfd.peers.observation import JOINTS
from hmlfd.peers.train import CHECKPOINT, TRAINING_RECORD

PEER_LIBRARIES = {"bc_rnn": "robomimic", "act": "lerobot"}  # evaluate_policy.py's mode -> library


def _copied(value):
    """A copy of a policy's episode state that shares nothing with the library's object."""
    import torch

    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, (tuple, list, deque)):
        items = [_copied(v) for v in value]
        return deque(items, maxlen=value.maxlen) if isinstance(value, deque) else type(value)(items)
    return copy.copy(value)


def _with_random_state(state: tuple) -> tuple:
    """The episode state and torch's random state (the GMM head samples): both belong to the
    episode, so a context cloned mid-episode draws what the original draws."""
    import torch

    return (torch.random.get_rng_state(), *_copied(state))


def _restored_random_state(memory: tuple) -> tuple:
    import torch

    torch.random.set_rng_state(memory[0])
    return _copied(memory[1:])


def load_robomimic_checkpoint(path: Path) -> dict:
    import torch

    try:
        return torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise HmlfdError(f"{path}: no robomimic checkpoint there (train_peer.py --library robomimic writes one)") from None
    except Exception as e:  # a truncated file or a pickle that is more than weights
        raise HmlfdError(f"{path} is not a loadable robomimic checkpoint ({' '.join(str(e).split())[:200]})") from None


def training_record(folder: Path) -> dict:
    path = Path(folder) / TRAINING_RECORD
    if not path.exists():
        raise HmlfdError(f"{folder} is not a peer's training folder (no {TRAINING_RECORD}; train_peer.py writes one)")
    return json.loads(path.read_text())


class PeerPolicy:
    """What both libraries' policies share: the training folder of `library` they load from,
    and a reset that seeds torch first. A subclass loads its policy (`_load`), starts its
    episode (`_start`), names its episode state (`_state`, `_set_state`) and acts (`act`)."""

    library = ""

    def __init__(self, folder: Path):
        folder = Path(folder)
        record = training_record(folder)
        if record.get("library") != self.library:
            raise HmlfdError(f"{folder} holds a {record.get('library')} policy, not {self.library}'s")
        self._load(folder, record)
        self.reset()

    def reset(self, seed: int = 0):
        import torch

        torch.manual_seed(seed)  # BC-RNN's GMM head samples; ACT's VAE prior is its mean, seeded all the same
        self._start()

    def memory(self):
        return _with_random_state(self._state())

    def restore(self, memory):
        self._set_state(_restored_random_state(memory))


class RobomimicPolicy(PeerPolicy):
    library = "robomimic"

    def _load(self, folder: Path, record: dict):
        FileUtils = import_peer("robomimic.utils.file_utils")
        ckpt = load_robomimic_checkpoint(folder / CHECKPOINT["robomimic"])
        self._policy, _ = FileUtils.policy_from_checkpoint(ckpt_dict=ckpt, device="cpu", verbose=False)
        scale = record.get("action_scale", {})
        try:
            self._low, self._high = (np.asarray(scale[k], dtype=np.float64).reshape(7) for k in ("low", "high"))
        except (KeyError, ValueError):
            raise HmlfdError(f"{folder}: its {TRAINING_RECORD} has no action scale (7 lows and highs), so its "
                             "[-1, 1] actions cannot be turned back into joint targets; train it again") from None

    def _start(self):
        self._policy.start_episode()

    def _state(self) -> tuple:
        algo = self._policy.policy
        return algo._rnn_hidden_state, algo._rnn_counter

    def _set_state(self, state: tuple):
        algo = self._policy.policy
        algo._rnn_hidden_state, algo._rnn_counter = state

    def act(self, obs: dict) -> np.ndarray:
        import torch

        with torch.no_grad():
            action = np.asarray(self._policy({k: np.asarray(v, dtype=np.float32) for k, v in obs.items()}), dtype=np.float64)
        return unscale_robomimic_action(action, self._low, self._high, np.asarray(obs["robot_state"][JOINTS], dtype=np.float64))


class LerobotPolicy(PeerPolicy):
    library = "lerobot"

    def _load(self, folder: Path, record: dict):
        checkpoint = folder / record["checkpoint"]
        if not (checkpoint / "model.safetensors").exists():
            raise HmlfdError(f"{checkpoint}: no LeRobot checkpoint there (model.safetensors)")
        ACTPolicy = import_peer("lerobot.policies.act.modeling_act").ACTPolicy
        factory = import_peer("lerobot.policies.factory")
        self._policy = ACTPolicy.from_pretrained(str(checkpoint)).eval()
        self._pre, self._post = factory.make_pre_post_processors(self._policy.config, pretrained_path=str(checkpoint))

    def _start(self):
        self._policy.reset()

    def _holder(self):
        p = self._policy
        return (p.temporal_ensembler, ("ensembled_actions", "ensembled_actions_count")) \
            if p.config.temporal_ensemble_coeff is not None else (p, ("_action_queue",))

    def _state(self) -> tuple:
        holder, names = self._holder()
        return tuple(getattr(holder, n) for n in names)

    def _set_state(self, state: tuple):
        holder, names = self._holder()
        for n, v in zip(names, state):
            setattr(holder, n, v)

    def act(self, obs: dict) -> np.ndarray:
        import torch

        batch = {"observation.state": torch.as_tensor(obs["robot_state"], dtype=torch.float32)[None],
                 "observation.environment_state": torch.as_tensor(obs["privileged"], dtype=torch.float32)[None]}
        with torch.no_grad():
            action = self._post(self._policy.select_action(self._pre(batch)))
        return np.asarray(action, dtype=np.float64).reshape(-1)[:7]


def load_peer_policy(mode: str, folder: Path | None) -> PeerPolicy:
    if mode not in PEER_LIBRARIES:
        raise HmlfdError(f"unknown peer mode {mode!r} (choose from {', '.join(PEER_LIBRARIES)})")
    if folder is None:
        raise HmlfdError(f"mode {mode} needs its trained policy (evaluate_policy.py --{mode.replace('_', '-')} DIR, "
                         "from train_peer.py --out)")
    return (RobomimicPolicy if PEER_LIBRARIES[mode] == "robomimic" else LerobotPolicy)(folder)
