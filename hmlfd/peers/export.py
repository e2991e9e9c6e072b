"""Exports of a demonstration dataset (recording/dataset.py) for the peer learners, each checked
by the library's own reader in the tests:

- `export_robomimic(demos.h5, out.h5)`: an HDF5 that robomimic's trainer takes. Its demos keep
  their names (demo_<i>) and train/valid masks; obs/privileged, obs/robot_state (observation.py),
  obs/rgb_left and obs/rgb_right (the wrist's stereo pair); `actions` in robomimic's native
  form, a change of the joints (the next targets less the joints now) and the gripper command,
  mapped onto [-1, 1] (robomimic's heads end in tanh) by each dimension's range over the
  training demos, which `data.attrs["hmlfd_action_low"/"_high"]` keep for the way back;
  `data.attrs["env_args"]` names the task (robomimic reads it; with rollouts off it makes no
  environment).
- `export_lerobot(demos.h5, DIR)`: a LeRobot v3.0 dataset (`LeRobotDataset.create`, images as
  PNG, no video encoder) with `observation.state` (robot_state), `observation.environment_state`
  (privileged), `observation.images.left`/`.right` and `action` in ACT's native form, the
  absolute joint targets and gripper command (LeRobot normalizes them itself).
  `meta/hmlfd.json` maps each episode to its demonstration (name, seed) and holds the split.
"""

import json
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from hmlfd.errors import HmlfdError
from hmlfd.files import atomic_output
from hmlfd.peers.observation import IMAGE_KEYS, JOINTS, PeerObservation
from hmlfd.recording.dataset import held_out_demos, load_demo, read_dataset_info, recorded_scenario

ACTION_NAMES = [f"joint_{i}" for i in range(6)] + ["gripper"]
LEROBOT_REPO_ID = "hmlfd/{task}"
LEROBOT_MAP = "meta/hmlfd.json"


def _split(path: Path, max_demos: int | None) -> tuple[list[str], set[str]]:
    """The file's first `max_demos` demo names (all: None) and those of them held out, split as
    policy training splits them (recording/dataset.py held_out_demos)."""
    names = read_dataset_info(path)["demos"][:max_demos]  # not a readable dataset: one line
    with h5py.File(path, "r") as f:
        if "mask" not in f:
            raise HmlfdError(f"{path} has no train/valid masks (mask/train, mask/valid)")
    valid = held_out_demos(path, names)
    if len(valid) == len(names):
        raise HmlfdError(f"{path}: need at least one training and one held-out demonstration, got {len(names)} in all "
                         "(record more, or raise --max-demos)")
    return names, valid


def peer_demos(path: Path, names: list[str] | None = None, images: bool = True):
    """Yields (name, seed, observation dict, absolute actions (T, 7)) for every successful
    demonstration of `path` among `names` (all: None); DAgger rollouts, if any, are left out: a
    peer learns from the teacher's demos."""
    path = Path(path)
    info = read_dataset_info(path)
    observe = PeerObservation(recorded_scenario(path))
    for name, seed in zip(info["demos"], info["seeds"]):
        if names is not None and name not in names:
            continue
        demo = load_demo(path, name)
        if demo["attrs"].get("source", "demonstration") != "demonstration" or not demo["attrs"].get("success", True):
            continue
        if "object_poses" not in demo["obs"]:
            raise HmlfdError(f"{path}: {name} has no object_poses (recorded before them): a peer needs the true poses")
        obs = demo["obs"]
        out = observe(obs["object_poses"], obs["ee_pose"], obs["joints"], obs["gripper"])
        for key in IMAGE_KEYS if images else ():
            out[key] = np.asarray(obs[key], dtype=np.uint8)
        actions = np.asarray(demo["actions"], dtype=np.float64)
        if not np.all(np.isfinite(actions)) or actions.shape != (len(obs["joints"]), 7):
            raise HmlfdError(f"{path}: {name}'s actions are not a finite ({len(obs['joints'])}, 7) array")
        yield name, seed, out, actions


def delta_actions(actions: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Absolute actions -> robomimic's form before scaling: joint targets less the joints now."""
    out = np.array(actions, dtype=np.float64)
    out[:, :6] -= np.asarray(joints, dtype=np.float64)
    return out


def export_robomimic(data: Path, out: Path, progress: bool = True, max_demos: int | None = None) -> dict:
    """Writes the robomimic HDF5 (see the module's docstring) of the file's demos (or its first
    `max_demos`) atomically; returns its summary."""
    data, out = Path(data), Path(out)
    names, held_out = _split(data, max_demos)
    demos = list(tqdm(peer_demos(data, names), desc="reading demos", unit="demo", disable=not progress))
    if not demos:
        raise HmlfdError(f"{data} holds no demonstrations to export")
    exported = [n for n, *_ in demos]  # a failed demo is not exported: the masks name only these
    train, valid = [n for n in exported if n not in held_out], [n for n in exported if n in held_out]
    deltas = {name: delta_actions(a, obs["robot_state"][:, JOINTS]) for name, _, obs, a in demos}
    fitted = np.concatenate([deltas[n] for n in train] or list(deltas.values()))
    low, high = fitted.min(axis=0), fitted.max(axis=0)
    high = np.where(high - low < 1e-9, low + 1e-9, high)
    scenario = recorded_scenario(data)
    with atomic_output(out) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group("data")
        total = 0
        for name, seed, obs, _ in demos:
            d = g.create_group(name)
            scaled = np.clip(2.0 * (deltas[name] - low) / (high - low) - 1.0, -1.0, 1.0)
            d.create_dataset("actions", data=scaled)
            d.create_dataset("rewards", data=np.zeros(len(scaled)))
            dones = np.zeros(len(scaled), dtype=np.uint8)
            dones[-1] = 1
            d.create_dataset("dones", data=dones)
            for key, value in obs.items():
                kw = {"compression": "gzip", "compression_opts": 4, "chunks": (1,) + value.shape[1:]} if value.ndim == 4 else {}
                d.create_dataset(f"obs/{key}", data=value, **kw)
            d.attrs.update(num_samples=len(scaled), seed=seed, hmlfd_demo=name)
            total += len(scaled)
        g.attrs["total"] = total
        g.attrs["env_args"] = json.dumps({"env_name": f"hmlfd-{scenario.task.name}", "type": 1,
                                          "env_kwargs": {"rate_hz": scenario.recorder.rate_hz}})
        g.attrs["hmlfd_action_low"], g.attrs["hmlfd_action_high"] = low, high
        g.attrs["hmlfd_action_form"] = "joint change (6, rad) + gripper command (1, m), scaled to [-1, 1]"
        g.attrs["hmlfd_source"] = str(data)
        g.attrs["scenario"] = read_dataset_info(data)["scenario"]
        f.create_dataset("mask/train", data=np.array(train, dtype="S"))
        f.create_dataset("mask/valid", data=np.array(valid, dtype="S"))
    return {"out": str(out), "demos": len(demos), "train": len(train), "valid": len(valid), "samples": total}


def unscale_robomimic_action(action: np.ndarray, low: np.ndarray, high: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """A robomimic action in [-1, 1] -> absolute joint targets (6) + gripper command (1)."""
    a = low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)
    a[:6] += joints
    return a


def lerobot_features(privileged_size: int, image_shape=(128, 128, 3)) -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": (11,), "names": ["box_x", "box_y", "box_z", "tcp_height",
                                                                         "gripper", *ACTION_NAMES[:6]]},
        "observation.environment_state": {"dtype": "float32", "shape": (privileged_size,), "names": None},
        "observation.images.left": {"dtype": "image", "shape": image_shape, "names": ["height", "width", "channels"]},
        "observation.images.right": {"dtype": "image", "shape": image_shape, "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
    }


def export_lerobot(data: Path, out: Path, progress: bool = True, max_demos: int | None = None) -> dict:
    """Writes the LeRobot v3.0 dataset (see the module's docstring) of the file's demos (or its
    first `max_demos`) into the new folder `out`, built beside it and moved into place when
    complete; returns its summary."""
    from hmlfd.peers.imports import import_peer

    LeRobotDataset = import_peer("lerobot.datasets.lerobot_dataset").LeRobotDataset
    data, out = Path(data), Path(out)
    if out.exists():
        raise HmlfdError(f"{out} exists: the LeRobot export writes a new folder (remove it or choose another --out)")
    out.parent.mkdir(parents=True, exist_ok=True)
    names, valid = _split(data, max_demos)
    scenario = recorded_scenario(data)
    observe = PeerObservation(scenario)
    building = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    shutil.rmtree(building)  # LeRobot creates the folder itself
    try:
        ds = LeRobotDataset.create(LEROBOT_REPO_ID.format(task=scenario.task.name), fps=int(round(scenario.recorder.rate_hz)),
                                   features=lerobot_features(observe.privileged_size), root=building,
                                   robot_type="ur10_rg2", use_videos=False)
        episodes = []
        for name, seed, obs, actions in tqdm(peer_demos(data, names), desc="exporting demos", unit="demo", disable=not progress):
            for t in range(len(actions)):
                ds.add_frame({"observation.state": obs["robot_state"][t],
                              "observation.environment_state": obs["privileged"][t],
                              "observation.images.left": obs["rgb_left"][t], "observation.images.right": obs["rgb_right"][t],
                              "action": actions[t].astype(np.float32), "task": scenario.task.name})
            ds.save_episode()
            episodes.append({"episode_index": len(episodes), "demo": name, "seed": seed,
                             "split": "valid" if name in valid else "train"})
        ds.finalize()
        if not episodes:
            raise HmlfdError(f"{data} holds no demonstrations to export")
        (building / LEROBOT_MAP).write_text(json.dumps({"source": str(data), "task": scenario.task.name,
                                                        "episodes": episodes}, indent=1))
        building.rename(out)
    finally:
        shutil.rmtree(building, ignore_errors=True)
    return {"out": str(out), "demos": len(episodes), "train": sum(e["split"] == "train" for e in episodes),
            "valid": sum(e["split"] == "valid" for e in episodes), "samples": int(ds.meta.total_frames)}


def lerobot_episode_map(root: Path) -> dict:
    path = Path(root) / LEROBOT_MAP
    if not path.exists():
        raise HmlfdError(f"{root} is not an hmlfd LeRobot export (no {LEROBOT_MAP}; export_lerobot.py writes one)")
    return json.loads(path.read_text())
