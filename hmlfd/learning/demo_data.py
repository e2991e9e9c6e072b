"""Demonstration files -> the arrays that policy training reads, with every input checked.

The split is by whole demonstrations and comes from each file's `mask/valid` (every tenth demo,
see recording/dataset.py); a file too small to hold one gives its last demo to validation.
"""

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from hmlfd.errors import HmlfdError
from hmlfd.recording.dataset import (IMAGE_KEYS, OBS_KEYS, OPTIONAL_OBS_KEYS, POSE_KEYS, held_out_demos, load_demo,
                                    read_dataset_info)


@dataclass
class Demonstration:
    source: str          # "<file>:<demo name>"
    valid: bool          # held out from training
    obs: dict            # OBS_KEYS arrays as recorded
    actions: np.ndarray  # (T, 7)
    rate_hz: float
    kind: str = "demonstration"  # or "dagger": the learner's own states, labelled by the teacher
    round: int = -1  # the DAgger round that rolled it out (-1: a demonstration)

    def __len__(self):
        return len(self.actions)


def _rate(path: Path) -> float:
    with h5py.File(path, "r") as f:
        return float(f["data"].attrs.get("rate_hz", 10.0))


def check_demonstration(demo: Demonstration, image_size: int) -> None:
    """One-line errors for what training cannot use: wrong shapes, NaN, empty or mismatched lengths."""
    length = len(demo.actions)
    if length < 2:
        raise HmlfdError(f"{demo.source} has {length} samples; a demonstration needs at least 2")
    for key, (shape, _) in OBS_KEYS.items():
        if key in OPTIONAL_OBS_KEYS and key not in demo.obs:
            continue
        value = demo.obs[key]
        if key in IMAGE_KEYS:
            shape = (image_size, image_size, shape[2])
        if key in POSE_KEYS and value.ndim == 2 and value.shape[1] % shape[0] == 0 and value.shape[1]:
            shape = value.shape[1:]  # 7 per object (landmark) of the task
        if value.shape != (length, *shape):
            raise HmlfdError(f"{demo.source}: obs/{key} has shape {value.shape}, expected {(length, *shape)}")
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            raise HmlfdError(f"{demo.source}: obs/{key} has NaN or inf")
    if demo.actions.shape != (length, 7) or not np.all(np.isfinite(demo.actions)):
        raise HmlfdError(f"{demo.source}: actions must be a finite ({length}, 7) array, got {demo.actions.shape}")


def load_demonstrations(paths, image_size: int = 128, max_demos: int | None = None) -> list[Demonstration]:
    """Every successful demonstration of every file (or the first `max_demos` of each), checked;
    raises HmlfdError with the file and demo."""
    demos = []
    for path in paths:
        path = Path(path)
        if not path.is_file():
            raise HmlfdError(f"--data {path}: no such file")
        info = read_dataset_info(path)
        if not info["demos"]:
            raise HmlfdError(f"{path} holds no demonstrations")
        names = info["demos"][:max_demos]
        valid, rate = held_out_demos(path, names), _rate(path)
        for name in names:
            raw = load_demo(path, name)
            kind = str(raw["attrs"].get("source", "demonstration"))
            # a failed demonstration teaches nothing; a DAgger rollout's labels are the teacher's
            # answers whatever the learner made of the episode
            if kind != "dagger" and not bool(raw["attrs"].get("success", True)):
                continue
            demo = Demonstration(f"{path}:{name}", name in valid, raw["obs"], raw["actions"], rate, kind,
                                 int(raw["attrs"].get("round", -1)))
            check_demonstration(demo, image_size)
            demos.append(demo)
    if not any(not d.valid for d in demos) or not any(d.valid for d in demos):
        raise HmlfdError(f"need at least one training and one held-out demonstration, got {len(demos)} in all "
                         "(record more with scripts/record_demonstrations.py)")
    rates = {d.rate_hz for d in demos}
    if len(rates) > 1:
        raise HmlfdError(f"the files were recorded at different rates ({sorted(rates)} Hz)")
    return demos
