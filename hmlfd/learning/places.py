"""Place skills learned from the demonstrations' release segments (the segment labels of
action_types.py), for the hierarchy of replay.

The thesis learns a skill for grasp segments only and leaves the rest to the LSTM; its outlook
proposes learning the other segments apart. A place is where the held object is let go. For the
k-th release segment of every demonstration this module takes the held object's position at the
moment the fingers start to open, and expresses it in each frame it could be relative to: the
world, or an object that stayed where it was during the carry (one that moves with the held
object, such as the nut inside a carried cup, says nothing). The frame in which the
demonstrations agree best is the place's frame (as Niekum et al. cluster segments by their
coordinate frame), and the mean offset in it is the place's target. In task 2 that gives: the
cup over the box (world frame, 1 cm spread), the nut 13 cm above the cup's bottom (cup frame, 1
mm), the cup on the table (world frame, 6 cm: the teacher's targets were random there).

The objects are round (cup, nut), so offsets are taken in world axes and the yaw is ignored.

The skill library holds the result as `places.json` beside the grasp skills' folders.
"""

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np

from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.learning.action_types import RELEASE, action_types, segments
from hmlfd.recording.dataset import read_dataset_info, recorded_names

PLACES_FILE = "places.json"
PLACES_FORMAT = 1
OPEN_THRESHOLD = 0.001  # m of opening beyond the segment's start that marks the fingers starting to open
STILL_DISTANCE = 0.10  # m: an object that moved less than this during the carry may be a place's frame
MIN_DEMOS = 2
LIFTED = 0.01  # m above where it lay: the held object has left its support
CARRIED_FRACTION = 0.5  # of the farthest an object moved during the carry: it moved with the tcp


@dataclass
class Place:
    object: str  # the held object
    frame: str  # "world", or the object the target is relative to
    offset: list[float]  # m, the held object's position at release in the frame (world axes)
    spread: list[float]  # m, std per axis over the demonstrations
    spreads: dict[str, float] = field(default_factory=dict)  # candidate frame -> norm of its spread
    # where the grasp before this release took the object (world, m; mean and std): the centre
    # of that grasp skill's first look. In the world frame: task 2's objects start in regions
    # of the table, and the box they are taken from later is fixed.
    grasped_at: list[float] | None = None
    grasped_spread: list[float] | None = None


@dataclass
class PlaceSkills:
    places: list[Place]
    rest_height: dict[str, float]  # m of each object's origin above the table it starts on
    demos: int
    source: str = ""

    def save(self, library: Path) -> Path:
        library = Path(library)
        library.mkdir(parents=True, exist_ok=True)
        path = library / PLACES_FILE
        write_text_atomically(path, json.dumps({"format": PLACES_FORMAT, **asdict(self)}, indent=1))
        return path


def load_place_skills(library: Path) -> PlaceSkills:
    path = Path(library) / PLACES_FILE
    if not path.is_file():
        raise HmlfdError(f"{path}: no place skills in this library; learn them with "
                         f"learn_places.py --data <demos.h5> --out {library}")
    try:
        raw = json.loads(path.read_text())
        if raw.get("format") != PLACES_FORMAT:
            raise HmlfdError(f"{path}: place skills of format {raw.get('format')}, expected {PLACES_FORMAT}; "
                             "learn them again with learn_places.py")
        places = [Place(**p) for p in raw["places"]]
        skills = PlaceSkills(places, {k: float(v) for k, v in raw["rest_height"].items()}, int(raw["demos"]),
                             raw.get("source", ""))
    except (ValueError, KeyError, TypeError) as e:
        raise HmlfdError(f"{path}: not a place skills file ({e}); learn them again with learn_places.py") from e
    for p in skills.places:
        if len(p.offset) != 3 or not np.all(np.isfinite(p.offset)) or p.frame not in ("world", *skills.rest_height):
            raise HmlfdError(f"{path}: place of the {p.object} has a bad frame or offset")
        if p.grasped_at is not None and (len(p.grasped_at) != 3 or not np.all(np.isfinite(p.grasped_at))):
            raise HmlfdError(f"{path}: the grasp before the place of the {p.object} has a bad position")
    return skills


def release_onsets(gripper: np.ndarray) -> list[int]:
    """The sample of each release segment where the fingers start to open."""
    g = np.asarray(gripper, float).ravel()
    onsets = []
    for start, end, label in segments(action_types(g)):
        if label == RELEASE:
            i = start
            while i < end - 1 and g[i] <= g[start] + OPEN_THRESHOLD:
                i += 1
            onsets.append(i)
    return onsets


def episode_releases(gripper: np.ndarray, object_poses: np.ndarray, objects: tuple):
    """[(held object, {object: position (3,)} at the onset, {object: how far it moved since the
    release or start before (m)}, the held object's position (3,) where the grasp before took it:
    the last sample before it rose)] for each release of one episode whose object_poses hold
    `objects` (the recording's names, in its order)."""
    objects = objects
    positions = {o: np.asarray(object_poses)[:, 7 * i:7 * i + 3] for i, o in enumerate(objects)}
    out, since = [], 0
    for i in release_onsets(gripper):
        moved = {o: float(np.max(np.linalg.norm(positions[o][since:i + 1] - positions[o][since], axis=1))) for o in objects}
        # the held object moved with the tcp; what it carries (the nut in a cup) moved too, and
        # the carrier is the lower of them
        farthest = max(moved.values())
        carried = [o for o in objects if moved[o] >= CARRIED_FRACTION * farthest]
        held = min(carried, key=lambda o: positions[o][i][2])
        z = positions[held][since:i + 1, 2]
        lifted = np.flatnonzero(z > z[0] + LIFTED)
        grasped_at = positions[held][since + max(int(lifted[0]) - 1, 0) if len(lifted) else since]
        out.append((held, {o: positions[o][i] for o in objects}, moved, grasped_at))
        since = i
    return out


def learn_places(paths: list[Path], max_demos: int | None = None) -> PlaceSkills:
    """The place skills of the successful demonstrations in `paths` (recorded with object poses)."""
    objects = _common_objects(paths)
    episodes, rest = [], {o: [] for o in objects}
    for path in paths:
        names = read_dataset_info(path)["demos"]  # in order; a file that is not a dataset fails here, in one line
        with h5py.File(path, "r") as f:
            names = [n for n in names if bool(f["data"][n].attrs.get("success", False))
                     and f["data"][n].attrs.get("source", "demonstration") == "demonstration"][:max_demos]
            for n in names:
                obs = f["data"][n]["obs"]
                if "object_poses" not in obs:
                    raise HmlfdError(f"{path}: {n} has no object_poses (recorded before they were stored); record again")
                poses = obs["object_poses"][:]
                episodes.append(episode_releases(obs["gripper"][:], poses, objects))
                for i, o in enumerate(objects):
                    rest[o].append(poses[0, 7 * i + 2])
    if len(episodes) < MIN_DEMOS:
        raise HmlfdError(f"{len(episodes)} successful demonstration(s) in {', '.join(map(str, paths))}: a place's "
                         f"frame is the one the demonstrations agree in, which takes at least {MIN_DEMOS}")
    counts = {len(e) for e in episodes}
    if len(counts) != 1:
        raise HmlfdError(f"the demonstrations release different numbers of times ({sorted(counts)}); "
                         "their segments cannot be matched")
    places = []
    for k in range(counts.pop()):
        held = {e[k][0] for e in episodes}
        if len(held) != 1:
            raise HmlfdError(f"release {k + 1} lets go of different objects in different demonstrations ({sorted(held)})")
        obj = held.pop()
        frames = ["world"] + [o for o in objects if o != obj and all(e[k][2][o] < STILL_DISTANCE for e in episodes)]
        offsets = {fr: np.array([e[k][1][obj] - (0.0 if fr == "world" else e[k][1][fr]) for e in episodes]) for fr in frames}
        spreads = {fr: float(np.linalg.norm(v.std(axis=0))) for fr, v in offsets.items()}
        best = min(frames, key=spreads.get)
        grasped = np.array([e[k][3] for e in episodes])
        places.append(Place(obj, best, offsets[best].mean(axis=0).round(4).tolist(),
                            offsets[best].std(axis=0).round(4).tolist(), {k_: round(v, 4) for k_, v in spreads.items()},
                            grasped.mean(axis=0).round(4).tolist(), grasped.std(axis=0).round(4).tolist()))
    return PlaceSkills(places, {o: round(float(np.mean(v)), 4) for o, v in rest.items()}, len(episodes),
                       ", ".join(map(str, paths)))


def _common_objects(paths) -> tuple:
    """The object names of the recordings (object_poses' order), one task's for all of them."""
    names = {tuple(recorded_names(path)[0]) for path in paths}
    if len(names) != 1:
        raise HmlfdError(f"the files record different objects ({' / '.join(', '.join(n) for n in sorted(names))}): "
                         "learn each task's places from its own demonstrations")
    return names.pop()


def main(argv=None) -> int:
    """learn_places.py / hmlfd learn-places: the place skills of a skill library."""
    from hmlfd.cli import ArgumentParser, positive_int, print_json

    p = ArgumentParser(prog="learn_places.py",
                       description="Learn the hierarchy's place skills from the demonstrations' release segments: "
                       "for each release, the frame (world or a still object) in which the demonstrations let go "
                       "of the held object most alike, and where. Writes <library>/places.json.",
                       epilog="Example: learn_places.py --data demos.h5 --out runs/demo/skills --json")
    p.add_argument("--data", type=Path, action="append", required=True,
                   help="demonstration dataset recorded with object poses (repeat for more files)")
    p.add_argument("--out", type=Path, required=True, help="skill library folder (the grasp skills' library)")
    p.add_argument("--max-demos", type=positive_int, help="use only the first N successful demonstrations of each file")
    p.add_argument("--json", action="store_true", help="print the place skills as one JSON line at the end")
    args = p.parse_args(argv)
    skills = learn_places(args.data, args.max_demos)
    path = skills.save(args.out)
    for k, place in enumerate(skills.places):
        print(f"grasp {k + 1}: the {place.object} taken at {place.grasped_at} m (spread "
              f"{np.linalg.norm(place.grasped_spread) * 100:.1f} cm)")
        print(f"release {k + 1}: the {place.object} at {place.offset} m in the {place.frame} frame "
              f"(spread {np.linalg.norm(place.spread) * 100:.1f} cm; candidates "
              + ", ".join(f"{f} {s * 100:.1f} cm" for f, s in place.spreads.items()) + ")")
    print(f"{skills.demos} demonstrations -> {path}")
    if args.json:
        print_json({"places": [asdict(pl) for pl in skills.places], "demos": skills.demos, "out": str(path)})
    return 0


def cli() -> None:
    from hmlfd.cli import run

    run(main)
