"""Views: wrist-camera frames rendered without physics, for the encoder's locating heads.

A demonstration teaches the encoder where the cup and the nut are only from the few thousand
frames the teacher's own path shows, every one of them from a handful of object placements.
Perception needs far more, and needs no teacher: each view starts from a frame of a training
demonstration, moves the arm by `joint_noise` (rad, Gaussian per joint), moves every object
resting on the table or in the box up to `object_shift` (m, x and y; the cup inside the box
only as far as the box allows) and turns it about the vertical at random, keeps a held object
where it was in the fingers and a nut in the cup with the cup, sets the plant there and renders
the station's cameras. No simulation step is taken: thousands of views a minute, each labelled
with the true poses it was rendered at.

`render_views.py --data demos.h5 --num-views N --out views.h5` writes them; `train_policy.py
--views views.h5` adds them to the encoder's training (depth reconstruction and object
locations), never to the LSTM's. A view is drawn from its index and the seed alone, so the file
is the same for any number of workers.

File layout (HDF5): group `views` with `rgb_left`, `rgb_right` (N, 128, 128, 3) uint8, `depth`
(N, 128, 128, 1) float16 (m, clipped to the recorder's max_depth), `ee_pose` (N, 7),
`object_poses` (N, 14), `joints` (N, 6), `gripper` (N, 1); attributes `scenario` (the
demonstrations' YAML), `source`, `seed`, `joint_noise`, `object_shift`, `count`.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmlfd.errors import HmlfdError, require_non_negative
from hmlfd.files import read_hdf5

VIEW_KEYS = ("rgb_left", "rgb_right", "depth", "ee_pose", "object_poses", "joints", "gripper")
NUT_IN_CUP_RADIUS = 0.03  # m: a nut this close to the cup's axis, above its base, moves with the cup
BATCH = 500  # views written per atomic update of the file


@dataclass(frozen=True)
class ViewSettings:
    joint_noise: float = 0.05   # rad, std per joint around the demonstration frame's joints
    object_shift: float = 0.04  # m, the most a resting object moves in x and in y

    def __post_init__(self):
        require_non_negative(self, ("joint_noise", "object_shift"))


@dataclass
class ViewFrames:
    """Views as the encoder's training reads them (the keys of a demonstration's obs it uses)."""

    source: str
    obs: dict

    def __len__(self):
        return len(self.obs["ee_pose"])


def _pose(vector):
    from pydrake.common.eigen_geometry import Quaternion
    from pydrake.math import RigidTransform

    v = np.asarray(vector, dtype=float)
    return RigidTransform(Quaternion(v[3:] / np.linalg.norm(v[3:])), v[:3])


def _yawed(X, yaw: float, shift: np.ndarray):
    """X turned by `yaw` about the world's vertical through its origin, then moved by `shift`."""
    from pydrake.math import RigidTransform, RotationMatrix

    return RigidTransform(RotationMatrix.MakeZRotation(yaw) @ X.rotation(), X.translation() + shift)


def view_poses(rng, q, ee_pose, object_poses, kinematics, task, X_WBox, settings: ViewSettings):
    """(joints (6,), {"cup": X_WO, "nut": X_WO}) of one view from a demonstration frame (its
    joints, tcp pose (7) and object poses (14)); see the module's docstring."""
    from hmlfd.world.predicates import held
    from hmlfd.world.scenario import cup_room_in_box

    q_view = np.asarray(q, float) + rng.normal(0.0, settings.joint_noise, 6)
    X_tcp, X_tcp_view = _pose(ee_pose), kinematics.tcp_pose(q_view)
    cup, nut = _pose(object_poses[:7]), _pose(object_poses[7:])
    moved = {}
    cup_held = held(cup, X_tcp, 0.01, task)
    if cup_held:
        moved["cup"] = X_tcp_view @ X_tcp.inverse() @ cup
    else:
        shift = np.append(rng.uniform(-settings.object_shift, settings.object_shift, 2), 0.0)
        p_B = X_WBox.inverse() @ cup.translation()
        room = cup_room_in_box(task)
        if np.all(np.abs(p_B[:2]) < room + 0.005):  # in the box: stay inside it
            shift[:2] = np.clip(p_B[:2] + shift[:2], -room, room) - p_B[:2]
            shift = X_WBox.rotation().matrix() @ shift
        moved["cup"] = _yawed(cup, rng.uniform(-np.pi, np.pi), shift)
    p_nut_in_cup = cup.inverse() @ nut.translation()
    if np.hypot(p_nut_in_cup[0], p_nut_in_cup[1]) < NUT_IN_CUP_RADIUS and p_nut_in_cup[2] > -0.005:
        moved["nut"] = moved["cup"] @ cup.inverse() @ nut  # in the cup: with the cup
    elif held(nut, X_tcp, 0.01, task):
        moved["nut"] = X_tcp_view @ X_tcp.inverse() @ nut
    else:
        shift = np.append(rng.uniform(-settings.object_shift, settings.object_shift, 2), 0.0)
        moved["nut"] = _yawed(nut, rng.uniform(-np.pi, np.pi), shift)
    return q_view, moved


_WORKER = {}


def _init_worker(scenario_yaml: str, settings: ViewSettings, seed: int) -> None:
    import torch

    from hmlfd.kinematics.ur10_ik import Ur10Kinematics
    from hmlfd.world.scenario import scenario_from_yaml
    from hmlfd.world.station import build_station, station_handles

    torch.set_num_threads(1)
    scenario = scenario_from_yaml(scenario_yaml)
    station = build_station(scenario)
    context = station.CreateDefaultContext()
    h = station_handles(station, scenario)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    _WORKER.update(scenario=scenario, station=station, context=context, plant=h.plant, plant_context=plant_context,
                   kinematics=Ur10Kinematics.from_scenario(scenario), settings=settings, seed=seed,
                   X_WBox=h.plant.EvalBodyPoseInWorld(plant_context, h.plant.GetBodyByName(scenario.task.box_model)))


def _render(job) -> dict:
    """One view: job = (index, joints (6), gripper (1), ee_pose (7), object_poses (14))."""
    from hmlfd.recording.recorder import clipped_depth
    from hmlfd.world.station import set_robot_configuration

    index, q, gripper, ee_pose, object_poses = job
    w = _WORKER
    scenario, station, context, plant = w["scenario"], w["station"], w["context"], w["plant"]
    rng = np.random.default_rng([w["seed"], 11, int(index)])
    q_view, poses = view_poses(rng, q, ee_pose, object_poses, w["kinematics"], scenario.task, w["X_WBox"], w["settings"])
    set_robot_configuration(station, context, scenario, q_view, float(gripper[0]))
    for name, model in (("cup", scenario.task.cup_model), ("nut", scenario.task.nut_model)):
        plant.SetFreeBodyPose(w["plant_context"], plant.GetBodyByName(model), poses[name])
    out = {}
    for key in ("rgb_left", "rgb_right"):
        out[key] = np.array(station.GetOutputPort(key).Eval(context).data[:, :, :3], dtype=np.uint8)
    depth = clipped_depth(station.GetOutputPort("depth").Eval(context), scenario.recorder.max_depth)
    out["depth"] = depth.astype(np.float16)
    for key in ("ee_pose", "object_poses", "joints", "gripper"):
        out[key] = np.array(station.GetOutputPort(key).Eval(context), dtype=np.float64)
    return out


def view_jobs(demos, num_views: int, seed: int, first: int = 0) -> list:
    """(index, joints, gripper, ee_pose, object_poses) of views first .. num_views - 1, each from a
    frame of a training demonstration drawn from the seed and the index."""
    frames = [(d, t) for d in demos for t in range(len(d))]
    if not frames:
        raise HmlfdError("no training demonstration frames to start views from")
    jobs = []
    for i in range(first, num_views):
        d, t = frames[int(np.random.default_rng([seed, 13, i]).integers(len(frames)))]
        jobs.append((i, d.obs["joints"][t], d.obs["gripper"][t], d.obs["ee_pose"][t], d.obs["object_poses"][t]))
    return jobs


def render_views(data: Path, out: Path, num_views: int, seed: int = 0, settings: ViewSettings = ViewSettings(),
                 workers: int = 1, append: bool = False, progress=None) -> int:
    """Renders views num_views in all into `out` (see the module's docstring), BATCH at a time,
    each batch one atomic update; with `append`, goes on from the views already there (the
    same data, seed and settings). Returns how many views the file holds."""
    import h5py

    from hmlfd.files import updated_hdf5
    from hmlfd.learning.demo_data import load_demonstrations
    from hmlfd.parallel import worker_pool
    from hmlfd.recording.dataset import recorded_scenario
    from hmlfd.world.scenario import scenario_to_yaml

    demos = [d for d in load_demonstrations([data]) if not d.valid and d.kind == "demonstration"]
    if any("object_poses" not in d.obs for d in demos):
        raise HmlfdError(f"{data} records no object poses (record it again): views are labelled from them")
    scenario_yaml = scenario_to_yaml(recorded_scenario(data))
    identity = {"source": str(data), "seed": seed, "joint_noise": settings.joint_noise,
                "object_shift": settings.object_shift}
    done = 0
    if out.exists():
        if not append:
            raise HmlfdError(f"{out} exists; pass --append to add views to it, or another --out")
        done, attrs = read_views_info(out)
        mismatch = [k for k, v in identity.items() if k != "source" and attrs.get(k) != v]
        if mismatch:
            raise HmlfdError(f"{out} was rendered with other {', '.join(mismatch)}; --append needs the same")
    jobs = view_jobs(demos, num_views, seed, first=done)

    def write(batch):
        nonlocal done
        with updated_hdf5(out, start_new=done == 0) as (f, _):
            group = f.require_group("views")
            for key in VIEW_KEYS:
                value = np.stack([v[key] for v in batch])
                if key not in group:
                    compress = {"compression": "gzip", "compression_opts": 4} if value.ndim == 4 else {}
                    group.create_dataset(key, data=value, maxshape=(None, *value.shape[1:]),
                                         chunks=(1, *value.shape[1:]) if value.ndim == 4 else True, **compress)
                else:
                    group[key].resize(len(group[key]) + len(value), axis=0)
                    group[key][-len(value):] = value
            f.attrs.update({"scenario": scenario_yaml, **identity})
            done += len(batch)
            f.attrs["count"] = done

    batch = []

    def finished(view):
        batch.append(view)
        if progress is not None:
            progress(1)
        if len(batch) == BATCH:
            write(batch)
            batch.clear()

    try:
        if workers > 1 and jobs:
            with worker_pool(workers, _init_worker, (scenario_yaml, settings, seed)) as pool:
                for view in pool.imap(_render, jobs, chunksize=8):
                    finished(view)
        else:
            _init_worker(scenario_yaml, settings, seed)
            for job in jobs:
                finished(_render(job))
    finally:  # a stopped run keeps the views it finished
        if batch:
            write(batch)
    with h5py.File(out, "r") as f:
        return int(f.attrs["count"])


def read_views_info(path: Path) -> tuple[int, dict]:
    """(count, attributes) of a views file; a file that is not one is a one-line error."""
    with read_hdf5(path, "views file") as f:
        if "views" not in f or "count" not in f.attrs:
            raise HmlfdError(f"{path} is not a views file (render one with scripts/render_views.py)")
        attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
        lengths = {key: len(f["views"][key]) for key in VIEW_KEYS if key in f["views"]}
    count = int(attrs["count"])
    if set(lengths) != set(VIEW_KEYS) or set(lengths.values()) != {count}:
        raise HmlfdError(f"{path} is truncated or damaged: views {lengths}, count {count}")
    return count, attrs


def load_views(path: Path, image_size: int = 128) -> ViewFrames:
    """A views file as the encoder's training reads it, every array checked."""
    import h5py

    from hmlfd.recording.dataset import IMAGE_KEYS, OBS_KEYS

    count, _ = read_views_info(path)
    with h5py.File(path, "r") as f:
        obs = {key: f["views"][key][()] for key in VIEW_KEYS}
    obs["depth"] = obs["depth"].astype(np.float32)
    for key in VIEW_KEYS:  # the shapes a demonstration's obs have
        shape = OBS_KEYS[key][0]
        if key in IMAGE_KEYS:
            shape = (image_size, image_size, shape[2])
        if obs[key].shape != (count, *shape):
            raise HmlfdError(f"{path}: views/{key} has shape {obs[key].shape}, expected {(count, *shape)}")
        if obs[key].dtype.kind == "f" and not np.all(np.isfinite(obs[key])):
            raise HmlfdError(f"{path}: views/{key} has NaN or inf")
    return ViewFrames(str(path), obs)


def make_parser():
    from hmlfd.cli import ArgumentParser, non_negative_float, non_negative_int, positive_int
    from hmlfd.parallel import add_fanout_arguments

    p = ArgumentParser(
        prog="render_views.py",
        description="Render wrist-camera views without physics, labelled with the true object poses, from the "
        "frames of training demonstrations with the arm and the objects moved (see hmlfd/recording/views.py): "
        "data for the encoder's locating heads (train_policy.py --views).",
        epilog="Example: render_views.py --data demos.h5 --num-views 10000 --out views.h5 --workers 2 --json")
    p.add_argument("--data", type=Path, required=True, help="demonstrations (record_demonstrations.py): the views "
                   "start from frames of its training split and are rendered in its scenario")
    p.add_argument("--num-views", type=positive_int, required=True, help="views the file should hold")
    p.add_argument("--out", type=Path, required=True, help="HDF5 file to write")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the draws (default 0)")
    p.add_argument("--joint-noise", type=non_negative_float, default=ViewSettings.joint_noise, metavar="RAD",
                   help="std of the arm's move from each frame, per joint (default %(default)s)")
    p.add_argument("--object-shift", type=non_negative_float, default=ViewSettings.object_shift, metavar="M",
                   help="the most a resting object moves in x and y (default %(default)s)")
    add_fanout_arguments(p, what="rendering processes")
    p.add_argument("--append", action="store_true", help="go on with an existing file (the same seed and settings)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


def main(argv=None) -> int:
    import time

    from tqdm import tqdm

    from hmlfd.cli import print_json
    from hmlfd.files import check_writable

    args = make_parser().parse_args(argv)
    if not args.data.is_file():
        raise HmlfdError(f"--data {args.data}: no such file")
    check_writable(args.out, "--out")
    settings = ViewSettings(args.joint_noise, args.object_shift)
    start, before = time.perf_counter(), (read_views_info(args.out)[0] if args.append and args.out.exists() else 0)
    with tqdm(total=args.num_views, desc="views", unit="view", dynamic_ncols=True) as bar:
        count = render_views(args.data, args.out, args.num_views, args.seed, settings, args.workers, args.append,
                             bar.update)
    wall = time.perf_counter() - start
    print(f"{args.out}: {count} views ({wall:.0f} s)")
    if args.json:
        print_json({"out": str(args.out), "count": count, "wall_s": round(wall, 1),
                    "views_per_minute": round(60 * (count - before) / max(wall, 1e-9), 1)})
    return 0


def cli() -> None:
    from hmlfd.cli import run

    run(main)
