"""Trains a peer learner with its library's own trainer and recipe on our exports (export.py),
on the privileged state (observation.py), and writes beside the library's checkpoint one JSON
record, `training.json`: the library and its version, the full config, the demonstrations used,
gradient steps, wall seconds and the losses. The checkpoint kept is the last one: no selection
of checkpoints, on closed-loop success or anything else.

- robomimic BC-RNN, its paper's low-dim settings (generate_paper_configs.py, proficient-human
  datasets): an LSTM of 2 x 400 over 10-step sequences, no MLP after it, a 5-mode GMM head,
  learning rate 1e-4, batches of 100, epochs of 100 gradient steps (the paper trains 2000). Run
  by `robomimic.scripts.train.train()` (its `main()` swallows every exception and exits 0), with
  rollouts off and the terminal left alone.
- LeRobot ACT, its defaults (chunks of 100 actions, the VAE, batches of 8, AdamW 1e-5) with its
  temporal ensembling (coefficient 0.01, one action a step), run by
  `lerobot.scripts.lerobot_train.train()`, offline, no pretrained weights, the training
  episodes of the split only.
"""

import contextlib
import io
import json
import os
import re
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.peers.export import lerobot_episode_map
from hmlfd.peers.imports import import_peer
from hmlfd.peers.observation import LOW_DIM_KEYS

LIBRARIES = ("robomimic", "lerobot")
TRAINING_RECORD = "training.json"
CHECKPOINT = {"robomimic": "model.pth", "lerobot": "pretrained_model"}


def _fresh_out(out: Path) -> Path:
    out = Path(out).resolve()
    if out.exists() and any(out.iterdir()):
        raise HmlfdError(f"{out} exists and is not empty: a peer's training writes a new folder (choose another --out)")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _version(package: str) -> str:
    import importlib.metadata

    return importlib.metadata.version(package)


def bc_rnn_config(data: Path, out: Path, epochs: int, steps_per_epoch: int = 100, seed: int = 1):
    """robomimic's BC config with its paper's low-dim BC-RNN settings (see the module's docstring)."""
    config_factory = import_peer("robomimic.config").config_factory
    config = config_factory("bc")
    with config.values_unlocked():
        config.experiment.name = "bc_rnn"
        config.experiment.validate = True
        config.experiment.logging.terminal_output_to_txt = False
        config.experiment.logging.log_tb = False
        config.experiment.save.enabled = True
        config.experiment.save.every_n_epochs = None
        config.experiment.save.epochs = [epochs]
        config.experiment.save.on_best_validation = False
        config.experiment.rollout.enabled = False
        config.experiment.epoch_every_n_steps = steps_per_epoch
        config.experiment.validation_epoch_every_n_steps = 10
        config.train.data = str(data)
        config.train.output_dir = str(out)
        config.train.num_data_workers = 0
        config.train.hdf5_cache_mode = "all"
        config.train.hdf5_load_next_obs = False
        config.train.hdf5_filter_key = "train"
        config.train.hdf5_validation_filter_key = "valid"
        config.train.seq_length = 10
        config.train.batch_size = 100
        config.train.num_epochs = epochs
        config.train.seed = seed
        config.train.cuda = False
        config.algo.optim_params.policy.learning_rate.initial = 1e-4
        config.algo.actor_layer_dims = ()
        config.algo.gmm.enabled = True
        config.algo.rnn.enabled = True
        config.algo.rnn.horizon = 10
        config.algo.rnn.hidden_dim = 400
        config.observation.modalities.obs.low_dim = list(LOW_DIM_KEYS)
        config.observation.modalities.obs.rgb = []
    config.lock()
    return config


def train_robomimic(data: Path, out: Path, epochs: int = 20, steps_per_epoch: int = 100, seed: int = 1) -> dict:
    """BC-RNN on the robomimic export `data` into `out`; returns the training record."""
    import torch

    data = Path(data).resolve()
    try:
        with h5py.File(data, "r") as f:
            if "data" not in f or "env_args" not in f["data"].attrs:
                raise HmlfdError(f"{data} is not a robomimic export (no data.attrs['env_args']; export_robomimic.py "
                                 "writes one)")
            demos = {k: [n.decode() for n in f[f"mask/{k}"][()]] for k in ("train", "valid")}
            # the way back from [-1, 1], kept with the policy so that it needs no export to run
            scale = {k: [float(v) for v in f["data"].attrs[f"hmlfd_action_{k}"]] for k in ("low", "high")}
    except (OSError, KeyError) as e:
        raise HmlfdError(f"{data} is not a readable robomimic export ({' '.join(str(e).split())})") from None
    out = _fresh_out(out)
    config = bc_rnn_config(data, out, epochs, steps_per_epoch, seed)
    train = import_peer("robomimic.scripts.train").train
    log = io.StringIO()
    start = time.perf_counter()
    with open(out / "train.log", "w") as log_file, contextlib.redirect_stdout(_Tee(log, log_file)):
        train(config, device=torch.device("cpu"))
    wall = time.perf_counter() - start
    made = sorted(out.glob(f"bc_rnn/*/models/model_epoch_{epochs}.pth"))
    if not made:
        raise HmlfdError(f"robomimic's trainer finished without its last checkpoint (model_epoch_{epochs}.pth) "
                         f"under {out}/bc_rnn; see {out / 'train.log'}")
    os.replace(made[-1], out / CHECKPOINT["robomimic"])
    losses = _robomimic_losses(log.getvalue())
    record = {"library": "robomimic", "version": _version("robomimic"), "algorithm": "bc_rnn",
              "config": json.loads(config.dump()), "data": str(data), "demos": demos,
              "gradient_steps": epochs * steps_per_epoch, "wall_s": round(wall, 1),
              "losses": losses, "checkpoint": CHECKPOINT["robomimic"], "parameters": _robomimic_parameters(out),
              "action_scale": scale}
    write_text_atomically(out / TRAINING_RECORD, json.dumps(record, indent=1))
    return record


class _Tee(io.TextIOBase):
    def __init__(self, *streams):
        self._streams = streams

    def write(self, text):
        for s in self._streams:
            s.write(text)
        return len(text)

    def flush(self):
        for s in self._streams:
            s.flush()


def _robomimic_losses(log: str) -> dict:
    """{'train': [...], 'valid': [...]}: each epoch's mean loss, from the trainer's own log."""
    losses = {"train": [], "valid": []}
    for kind, block in re.findall(r"^(Train|Validation) Epoch \d+\n(\{.*?\n\})", log, flags=re.S | re.M):
        value = json.loads(block).get("Loss")
        if value is not None:
            losses["train" if kind == "Train" else "valid"].append(round(float(value), 5))
    return losses


def _robomimic_parameters(out: Path) -> int:
    from hmlfd.peers.policies import load_robomimic_checkpoint

    ckpt = load_robomimic_checkpoint(out / CHECKPOINT["robomimic"])
    return int(sum(v.numel() for v in ckpt["model"].values()))


def act_config(data: Path, out: Path, steps: int, batch_size: int = 8, seed: int = 1000):
    """LeRobot's train config for ACT with its defaults and temporal ensembling (see the module's
    docstring), on the training episodes of the export `data`, low-dimensional inputs only."""
    configs = import_peer("lerobot.configs.train")
    default = import_peer("lerobot.configs.default")
    types = import_peer("lerobot.configs.types")
    ACTConfig = import_peer("lerobot.policies.act.configuration_act").ACTConfig
    meta = lerobot_episode_map(data)
    train_episodes = [e["episode_index"] for e in meta["episodes"] if e["split"] == "train"]
    info = json.loads((Path(data) / "meta/info.json").read_text())["features"]
    features = {"observation.state": types.PolicyFeature(types.FeatureType.STATE, tuple(info["observation.state"]["shape"])),
                "observation.environment_state": types.PolicyFeature(
                    types.FeatureType.ENV, tuple(info["observation.environment_state"]["shape"]))}
    policy = ACTConfig(device="cpu", push_to_hub=False, pretrained_backbone_weights=None, n_action_steps=1,
                       temporal_ensemble_coeff=0.01, input_features=features)
    return configs.TrainPipelineConfig(
        dataset=default.DatasetConfig(repo_id=f"hmlfd/{meta['task']}", root=str(data), episodes=train_episodes),
        policy=policy, output_dir=Path(out), job_name="act", seed=seed, num_workers=0, batch_size=batch_size,
        steps=steps, eval_freq=0, log_freq=max(1, min(200, steps // 10)), save_freq=steps), train_episodes


def _lerobot_losses(log: str) -> list[float]:
    """Each logged step's mean loss, from the trainer's own log lines ("step:200 ... loss:0.52")."""
    return [round(float(v), 5) for v in re.findall(r"\bstep:\S+ .*?\bloss:([-0-9.e]+)", log)]


def train_lerobot(data: Path, out: Path, steps: int = 2000, batch_size: int = 8, seed: int = 1000) -> dict:
    """ACT on the LeRobot export `data` into `out` (a new folder); returns the training record."""
    data = Path(data).resolve()
    out = _fresh_out(out)
    out.rmdir()  # LeRobot's trainer refuses a folder that exists
    cfg, train_episodes = act_config(data, out, steps, batch_size, seed)
    train = import_peer("lerobot.scripts.lerobot_train").train
    log = io.StringIO()
    argv, sys.argv = sys.argv, sys.argv[:1]  # LeRobot's config reads the command line again
    start = time.perf_counter()
    try:
        cfg.validate()
        # its logger writes to the stderr of the moment it starts: the log, and the terminal
        with contextlib.redirect_stderr(_Tee(log, sys.stderr)):
            train(cfg)
    finally:
        sys.argv = argv
        if out.exists():
            (out / "train.log").write_text(log.getvalue())
    wall = time.perf_counter() - start
    checkpoint = out / "checkpoints" / "last" / CHECKPOINT["lerobot"]
    if not (checkpoint / "model.safetensors").exists():
        raise HmlfdError(f"LeRobot's trainer finished without a checkpoint at {checkpoint}")
    meta = lerobot_episode_map(data)
    record = {"library": "lerobot", "version": _version("lerobot"), "algorithm": "act", "config": cfg.to_dict(),
              "data": str(data), "demos": {"train": [e["demo"] for e in meta["episodes"] if e["split"] == "train"],
                                           "valid": [e["demo"] for e in meta["episodes"] if e["split"] == "valid"]},
              "episodes": train_episodes, "gradient_steps": steps, "wall_s": round(wall, 1), "losses": {"train": _lerobot_losses(log.getvalue())},
              "checkpoint": str(checkpoint.relative_to(out)), "parameters": _lerobot_parameters(checkpoint)}
    write_text_atomically(out / TRAINING_RECORD, json.dumps(record, indent=1, default=str))
    return record


def _lerobot_parameters(checkpoint: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(checkpoint / "model.safetensors"), "np") as f:
        return int(sum(np.prod(f.get_slice(k).get_shape()) for k in f.keys()))
