"""open_with_robomimic: opens demonstration datasets with robomimic's own reader
(robomimic.utils.dataset.SequenceDataset, with our train and valid masks as its filter keys) and
prints what it sees: a check that a dataset is one robomimic trains on.

robomimic is installed by `make test`'s setup without its dependencies: its reader needs none
of them (its trainer and models need torchvision, which is another matter)."""

import json
from pathlib import Path

from hmlfd.errors import HmlfdError

LOW_DIM = ("ee_pose", "joints", "gripper", "object_poses", "landmark_poses")
RGB = ("rgb_left", "rgb_right")


def robomimic_view(path: Path, filter_key: str, low_dim=LOW_DIM, rgb=RGB, seq_length: int = 10,
                   hmlfd_dataset: bool = True) -> dict:
    """What robomimic's SequenceDataset reads from `path` under `filter_key`: its demos, its
    sequences, and the shapes of the last sequence's observations and actions (none for a mask
    that holds no demo). `hmlfd_dataset`: `path` is a demonstration dataset (checked first);
    False for a peer's export (peers/export.py), which has other keys."""
    try:
        import robomimic.utils.obs_utils as ObsUtils
        from robomimic.utils.dataset import SequenceDataset
    except ImportError as e:
        raise HmlfdError(f"robomimic's reader does not import ({e}); make test's setup installs it "
                         "(pip install --no-deps robomimic==0.3.0 termcolor)") from None
    from hmlfd.recording.dataset import read_dataset_info

    if hmlfd_dataset:
        read_dataset_info(Path(path))  # not an hmlfd dataset: one line, before robomimic's own errors
    import h5py

    with h5py.File(path, "r") as f:
        if not len(f.get(f"mask/{filter_key}", [])):  # every tenth demo is held out: a small file has none
            return {"demos": 0, "sequences": 0}
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": list(low_dim), "rgb": list(rgb)}})
    dataset = SequenceDataset(hdf5_path=str(path), obs_keys=(*low_dim, *rgb), dataset_keys=("actions",),
                              load_next_obs=False, frame_stack=1, seq_length=seq_length, pad_frame_stack=True,
                              pad_seq_length=True, get_pad_mask=False, goal_mode=None, hdf5_cache_mode=None,
                              hdf5_use_swmr=True, hdf5_normalize_obs=False, filter_by_attribute=filter_key)
    if not len(dataset):
        raise HmlfdError(f"{path}: robomimic's reader finds no sequences under the filter key {filter_key!r}")
    item = dataset[len(dataset) - 1]
    return {"demos": len(dataset.demos), "sequences": len(dataset),
            "obs": {k: list(v.shape) for k, v in item["obs"].items()}, "actions": list(item["actions"].shape)}


def main(argv=None) -> int:
    from hmlfd.cli import ArgumentParser

    p = ArgumentParser(prog="open_with_robomimic.py", description=__doc__.split("\n\n")[0].split(": ", 1)[1],
                       epilog="Prints one JSON line per file. Example: open_with_robomimic.py demos.h5")
    p.add_argument("data", type=Path, nargs="+", help="demonstration datasets (record_demonstrations.py --out)")
    args = p.parse_args(argv)
    from hmlfd.recording.dataset import recorded_names, recorded_scenario

    for path in args.data:
        objects, landmarks = recorded_names(path)
        print(json.dumps({"file": str(path), "task": recorded_scenario(path).task.name, "objects": list(objects),
                          "landmarks": list(landmarks),
                          **{key: robomimic_view(path, key) for key in ("train", "valid")}}), flush=True)
    return 0


def cli() -> None:
    from hmlfd.cli import run

    run(main)
