"""Demonstration datasets: HDF5 laid out like robomimic.

  data/                       attrs: scenario (YAML, the task file's contents in its `task`),
                                     total (samples), env ("hmlfd-<task name>"), hmlfd_version,
                                     rate_hz, objects and landmarks (the task's names, in the
                                     order of object_poses and landmark_poses)
  data/demo_<i>/              attrs: seed, success, step_success (one per step), num_samples, message,
                                     source ("demonstration", or "dagger" with round, mode, beta:
                                     the learner's own states, labelled by the teacher)
  data/demo_<i>/obs/<key>     ee_pose (T,7) joints (T,6) gripper (T,1) time (T,1)
                              step_index (T,1) float64; rgb_left, rgb_right (T,128,128,3) uint8;
                              depth (T,128,128,1) float32 metres; object_poses (T, 7 x
                              objects) and landmark_poses (T, 7 x landmarks) float64, their true
                              xyz + wxyz (training and the privileged diagnostic only; files
                              from before them lack them, and task 2's landmark is its box);
                              DAgger rollouts only: expert_driving (T,1) and plan_ahead (T,80)
  data/demo_<i>/actions       (T,7): next joint targets (6) + next gripper command (1)
  data/demo_<i>/dones         (T,) uint8, 1 on the last sample
  mask/train, mask/valid      demo names (every tenth demo is validation)

Each finished episode is written atomically: the file is copied, the episode added to the
copy, and the copy renamed over the original, so a run killed at any moment leaves a file
holding every episode finished before it.
"""

from pathlib import Path

import h5py
import numpy as np

from hmlfd import __version__
from hmlfd.errors import HmlfdError
from hmlfd.files import updated_hdf5
from hmlfd.recording.teacher_plans import PLAN_AHEAD_TICKS, PLAN_AHEAD_WIDTH
from hmlfd.world.geometry import POSE_SIZE

OBS_KEYS = {
    "ee_pose": ((7,), np.float64),
    "joints": ((6,), np.float64),
    "gripper": ((1,), np.float64),
    "time": ((1,), np.float64),
    "step_index": ((1,), np.float64),
    "rgb_left": ((128, 128, 3), np.uint8),
    "rgb_right": ((128, 128, 3), np.uint8),
    "depth": ((128, 128, 1), np.float32),
    "object_poses": ((POSE_SIZE,), np.float64),  # POSE_KEYS: POSE_SIZE per object (landmark)
    "landmark_poses": ((POSE_SIZE,), np.float64),
    "expert_driving": ((1,), np.float64),
    "plan_ahead": ((PLAN_AHEAD_TICKS * PLAN_AHEAD_WIDTH,), np.float64),
}
# keys that older files lack (object_poses) or only DAgger rollouts hold (expert_driving: 1 where
# the teacher drove the arm; plan_ahead: the teacher's move at the next ticks, recording/
# demonstrator.py, which older rollouts lack); whatever needs one says so when it is missing
OPTIONAL_OBS_KEYS = ("object_poses", "landmark_poses", "expert_driving", "plan_ahead")
POSE_KEYS = ("object_poses", "landmark_poses")
ROLLOUT_ONLY_OBS_KEYS = ("expert_driving", "plan_ahead")
IMAGE_KEYS = ("rgb_left", "rgb_right", "depth")
ACTION_DIM = 7
ENV_PREFIX = "hmlfd-"
VALID_EVERY = 10


def demo_name(i: int) -> str:
    return f"demo_{i}"


def episode_arrays(data: dict) -> tuple[dict, np.ndarray, np.ndarray]:
    """Recorder log -> (obs, actions, dones). actions[t] = the commands of sample t+1 (the
    next joint targets and gripper command); the last sample repeats its own."""
    obs = {key: np.asarray(data[key], dtype=dtype) for key, (_, dtype) in OBS_KEYS.items() if key in data}
    commands = np.concatenate([data["joint_command"], data["gripper_command"]], axis=1)
    actions = np.concatenate([commands[1:], commands[-1:]], axis=0)
    dones = np.zeros(len(actions), dtype=np.uint8)
    dones[-1] = 1
    return obs, actions, dones


def read_dataset_info(path: Path) -> dict:
    """Opens an existing dataset read-only and checks its layout; returns scenario YAML, demo
    names and their seeds. A file that is not a readable hmlfd dataset raises a one-line
    HmlfdError."""
    try:
        with h5py.File(path, "r") as f:
            if "data" not in f:
                raise HmlfdError(f"{path} is an HDF5 file but not an hmlfd dataset (no 'data' group)")
            data = f["data"]
            names = sorted(data.keys(), key=lambda n: int(n.split("_")[-1]))
            for name in names:
                missing = [k for k in OBS_KEYS if k not in OPTIONAL_OBS_KEYS and k not in data[name].get("obs", {})]
                if missing or "actions" not in data[name]:
                    raise HmlfdError(f"{path}: {name} is incomplete (missing {missing or ['actions']})")
            return {"scenario": data.attrs.get("scenario", ""), "demos": names,
                    "seeds": [int(data[name].attrs.get("seed", -1)) for name in names]}
    except HmlfdError:
        raise
    except (OSError, ValueError, KeyError) as e:
        raise HmlfdError(f"{path} is not a readable HDF5 dataset ({' '.join(str(e).split())})") from None


def recorded_scenario(path: Path):
    """The scenario a dataset was recorded with, the teacher's settings included (the default
    scenario for a file that does not say)."""
    from hmlfd import DEFAULT_SCENARIO
    from hmlfd.world.scenario import load_scenario, scenario_from_yaml

    yaml = read_dataset_info(Path(path))["scenario"]
    return scenario_from_yaml(yaml) if yaml else load_scenario(DEFAULT_SCENARIO)


def recorded_names(path: Path) -> tuple[tuple, tuple]:
    """(object names, landmark names) of a dataset's task, in the order of its object_poses and
    landmark_poses (a file from before task files: task 2's cup and nut, and its box)."""
    task = recorded_scenario(path).task
    return task.object_names, task.landmark_names


def append_episode(path: Path, scenario_yaml: str, rate_hz: float, result, start_new: bool = False,
                   attrs: dict | None = None, task=None) -> str:
    """Adds one finished episode to `path` atomically (or, with start_new, replaces `path` by a
    dataset holding just this episode); returns its demo name. `attrs` are stored on the episode
    beside the standard ones (a DAgger rollout's source, round, mode and beta)."""
    with updated_hdf5(path, start_new) as (f, _):
        data = f.require_group("data")
        if "scenario" not in data.attrs:
            data.attrs["scenario"] = scenario_yaml
            data.attrs["env"] = ENV_PREFIX + (task.name if task is not None else "task2")
            if task is not None:
                data.attrs["objects"] = np.array(task.object_names, dtype="S")
                data.attrs["landmarks"] = np.array(task.landmark_names, dtype="S")
            data.attrs["hmlfd_version"] = __version__
            data.attrs["rate_hz"] = rate_hz
            data.attrs["total"] = 0
        name = demo_name(len(data.keys()))
        _write_demo(data.create_group(name), result, attrs or {})
        data.attrs["total"] = int(data.attrs["total"]) + int(result.data["time"].shape[0])
        _write_masks(f, sorted(data.keys(), key=lambda n: int(n.split("_")[-1])))
    return name


def _write_demo(group, result, attrs: dict) -> None:
    obs, actions, dones = episode_arrays(result.data)
    group.attrs["seed"] = result.seed
    for key, value in {"source": "demonstration", **attrs}.items():
        group.attrs[key] = value
    group.attrs["success"] = bool(result.success)
    group.attrs["step_success"] = np.asarray(result.step_success, dtype=np.int8)
    group.attrs["num_samples"] = int(actions.shape[0])
    group.attrs["message"] = result.message
    group.attrs["sim_time"] = float(result.sim_time)
    og = group.create_group("obs")
    for key, value in obs.items():
        if key in IMAGE_KEYS:
            og.create_dataset(key, data=value, compression="gzip", compression_opts=4,
                              chunks=(1,) + value.shape[1:])
        else:
            og.create_dataset(key, data=value)
    group.create_dataset("actions", data=actions)
    group.create_dataset("dones", data=dones)


def _write_masks(f, names) -> None:
    if "mask" in f:
        del f["mask"]
    mask = f.create_group("mask")
    valid = [n for i, n in enumerate(names) if i % VALID_EVERY == VALID_EVERY - 1]
    train = [n for n in names if n not in valid]
    mask.create_dataset("train", data=np.array(train, dtype="S"))
    mask.create_dataset("valid", data=np.array(valid, dtype="S"))


def held_out_demos(path: Path, names: list[str]) -> set[str]:
    """The demos of `names` held out from training: those in the file's mask/valid, or, when
    `names` (a file's first N demos, say) holds none of them, its last demo."""
    with h5py.File(path, "r") as f:
        valid = {n.decode() for n in f["mask/valid"][()]} if "mask/valid" in f else set()
    return (valid & set(names)) or ({names[-1]} if names else set())


def load_demo(path: Path, name: str, keys=None) -> dict:
    """Reads one demo into memory: {'obs': {key: array}, 'actions', 'dones', 'attrs'}."""
    try:
        with h5py.File(path, "r") as f:
            g = f["data"][name]
            wanted = keys or list(g["obs"].keys())
            return {
                "obs": {k: g["obs"][k][()] for k in wanted},
                "actions": g["actions"][()],
                "dones": g["dones"][()],
                "attrs": dict(g.attrs),
            }
    except KeyError:
        raise HmlfdError(f"{path} has no demo {name!r}") from None
    except OSError as e:
        raise HmlfdError(f"{path} is not a readable HDF5 dataset ({' '.join(str(e).split())})") from None
