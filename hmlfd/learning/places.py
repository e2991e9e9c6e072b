"""The task's skills learned from the demonstrations alone, for the hierarchy of replay: which
object each grasp segment takes, where each release puts it and in which frame, and which skill
comes next in a given task state. Nothing here reads the task's steps: only the recorded
gripper signal and the true poses of the objects and landmarks the scene holds.

The thesis learns a skill for grasp segments only and leaves the rest to the LSTM; its outlook
proposes learning the other segments apart. For the k-th grasp and release of every
demonstration (the segment labels of action_types.py):

- **which object**: the one that moved with the tcp during the carry (what it carries, such as
  the nut in a cup, moved too, and the carrier is the lower of them);
- **where it was taken**: its position at the last sample before it rose, the centre of that
  grasp skill's first look when the hierarchy does not know better;
- **where it goes**: its position at the moment the fingers start to open, expressed in each frame
  it could be relative to (the world, every object that stayed still during the carry, every
  landmark). A frame other than the world explains the release when the demonstrations agree in
  it at most half as well as in the world, and the frame itself stood in different places in
  different demonstrations by more than twice that agreement: two demonstrations that agree by
  chance in a frame that never moved say nothing the world frame does not (Niekum et al. cluster
  segments by their coordinate frame in the same spirit). With one demonstration, the frame is
  the object or landmark whose outline the release lies over, if any;
- **where it comes to rest**: its position in that frame at the next grasp (a drop falls), and
  how far the demonstrations spread there: the relation "place k holds" is that position within
  the tolerance (three spreads, at least MIN_TOLERANCE);
- **what comes next**: at each grasp and release of every demonstration, and at its end, which
  places hold and what is held, labelled with the segment that followed (pick k, place k, done).
  The hierarchy's task controller (replay/task_controller.py) takes the label of the nearest of
  these examples to the state it perceives.

Offsets are taken in world axes (the yaw is not used). The skill library holds the result as
`places.json` beside the grasp skills' folders.
"""

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np

from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.learning.action_types import RELEASE, action_types, segments
from hmlfd.recording.dataset import read_dataset_info, recorded_scenario
from hmlfd.world.task import load_shape

PLACES_FILE = "places.json"
PLACES_FORMAT = 2
WORLD = "world"
DONE = "done"
OPEN_THRESHOLD = 0.001  # m of opening beyond the segment's start that marks the fingers starting to open
STILL_DISTANCE = 0.10  # m: an object that moved less than this during the carry may be a place's frame
LIFTED = 0.01  # m above where it lay: the held object has left its support
CARRIED_FRACTION = 0.5  # of the farthest an object moved during the carry: it moved with the tcp
CHANCE_RATIO = 0.5  # a frame's spread must be at most this fraction of the world's
MOVED_RATIO = 2.0  # ... and the frame itself must have moved between demonstrations by this many of its spreads
OVER_MARGIN = 0.02  # m beyond a frame's outline that a single demonstration's release counts as over it
MIN_TOLERANCE = 0.02  # m: the least tolerance of a relation (xy and z)
TOLERANCE_SPREADS = 3.0


@dataclass
class Place:
    object: str  # the held object
    frame: str  # "world", or the object or landmark the target is relative to
    offset: list[float]  # m, the held object's position at release in the frame (world axes)
    spread: list[float]  # m, std per axis over the demonstrations
    spreads: dict[str, float] = field(default_factory=dict)  # candidate frame -> norm of its spread
    # where the grasp before this release took the object (world, m; mean and std): the centre
    # of that grasp skill's first look when the hierarchy does not know where the object is
    grasped_at: list[float] | None = None
    grasped_spread: list[float] | None = None
    settled: list[float] | None = None  # m, where it came to rest in the frame (a drop falls)
    tolerance: list[float] | None = None  # m (xy, z): how far from `settled` the place still holds
    frame_at: list[float] | None = None  # m, world: where the frame stood at the release (mean)
    frame_spread: float = 0.0  # m, how far the frame's position spread between demonstrations


@dataclass
class PlaceSkills:
    places: list[Place]
    rest_height: dict[str, float]  # m of each object's origin above the table it starts on
    demos: int
    source: str = ""
    models: dict[str, str] = field(default_factory=dict)  # object or landmark -> model (models/objects/)
    start: dict[str, list[float]] = field(default_factory=dict)  # name -> mean start position (world, m)
    start_spread: dict[str, float] = field(default_factory=dict)  # name -> m, norm of its xy std
    # [holds (one 0/1 per place), the held object or None, label: "pick K", "place K" or "done"]
    decisions: list = field(default_factory=list)

    @property
    def landmarks(self) -> list[str]:
        objects = set(self.rest_height)
        return [n for n in self.models if n not in objects]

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
                             raw.get("source", ""), dict(raw["models"]), dict(raw["start"]),
                             dict(raw["start_spread"]), list(raw["decisions"]))
    except (ValueError, KeyError, TypeError) as e:
        raise HmlfdError(f"{path}: not a place skills file ({e}); learn them again with learn_places.py") from e
    names = set(skills.models)
    for p in skills.places:
        if (len(p.offset) != 3 or not np.all(np.isfinite(p.offset)) or p.frame not in (WORLD, *names)
                or p.object not in skills.rest_height):
            raise HmlfdError(f"{path}: place of the {p.object} has a bad object, frame or offset")
        for what in ("grasped_at", "settled", "frame_at"):
            v = getattr(p, what)
            if v is not None and (len(v) != 3 or not np.all(np.isfinite(v))):
                raise HmlfdError(f"{path}: the place of the {p.object} has a bad {what}")
    for holds, held, label in skills.decisions:
        if len(holds) != len(skills.places) or (held is not None and held not in skills.rest_height) \
                or not _valid_label(label, len(skills.places)):
            raise HmlfdError(f"{path}: a bad decision example {[holds, held, label]}")
    return skills


def _valid_label(label: str, n: int) -> bool:
    if label == DONE:
        return True
    kind, _, k = str(label).partition(" ")
    return kind in ("pick", "place") and k.isdigit() and int(k) < n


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


@dataclass
class Release:
    """One release of one demonstration, as the samples show it."""

    held: str
    onset: int  # the sample where the fingers start to open
    grasp: int  # the last sample before the held object rose
    moved: dict  # name -> how far it moved since the release (or start) before, m


def episode_releases(gripper: np.ndarray, positions: dict) -> list[Release]:
    """The releases of one episode whose object positions are `positions` (object -> (T, 3))."""
    out, since = [], 0
    for i in release_onsets(gripper):
        moved = {o: float(np.max(np.linalg.norm(p[since:i + 1] - p[since], axis=1))) for o, p in positions.items()}
        farthest = max(moved.values())
        carried = [o for o in positions if moved[o] >= CARRIED_FRACTION * farthest]
        held = min(carried, key=lambda o: positions[o][i][2])
        z = positions[held][since:i + 1, 2]
        lifted = np.flatnonzero(z > z[0] + LIFTED)
        out.append(Release(held, i, since + max(int(lifted[0]) - 1, 0) if len(lifted) else since, moved))
        since = i
    return out


@dataclass
class _Demo:
    positions: dict  # object or landmark -> (T, 3) world positions
    releases: list


def _read_demos(paths: list[Path], max_demos: int | None):
    """(successful demonstrations, object names, landmark names, models) of the files."""
    tasks = {(recorded_scenario(p).task.object_names, recorded_scenario(p).task.landmark_names) for p in paths}
    if len(tasks) != 1:
        raise HmlfdError(f"the files record different objects ({' / '.join(', '.join(o + l) for o, l in sorted(tasks))}): "
                         "learn each task's skills from its own demonstrations")
    objects, landmarks = tasks.pop()
    task = recorded_scenario(paths[0]).task
    models = {n: task.model_of(n) for n in (*objects, *landmarks)}
    demos = []
    for path in paths:
        names = read_dataset_info(path)["demos"]  # in order; a file that is not a dataset fails here, in one line
        with h5py.File(path, "r") as f:
            names = [n for n in names if bool(f["data"][n].attrs.get("success", False))
                     and f["data"][n].attrs.get("source", "demonstration") == "demonstration"][:max_demos]
            for n in names:
                obs = f["data"][n]["obs"]
                if "object_poses" not in obs or (landmarks and "landmark_poses" not in obs):
                    raise HmlfdError(f"{path}: {n} has no object or landmark poses (recorded before they were "
                                     "stored); record again")
                poses, marks = obs["object_poses"][:], obs["landmark_poses"][:] if landmarks else None
                positions = {o: poses[:, 7 * i:7 * i + 3] for i, o in enumerate(objects)}
                positions.update({m: marks[:, 7 * i:7 * i + 3] for i, m in enumerate(landmarks)})
                demos.append(_Demo(positions, episode_releases(obs["gripper"][:], {o: positions[o] for o in objects})))
    return demos, objects, landmarks, models


def choose_frame(held: str, candidates: list[str], at_release: list[dict], models: dict) -> tuple[str, dict]:
    """(frame, {candidate: spread}) of one release over the demonstrations, whose world positions
    at the release are `at_release` (one dict per demonstration). See the module's docstring."""
    def offsets(frame):
        return np.array([d[held] - (0.0 if frame == WORLD else d[frame]) for d in at_release])

    spreads = {fr: float(np.linalg.norm(offsets(fr).std(axis=0))) for fr in [WORLD, *candidates]}
    if len(at_release) == 1:
        over = [fr for fr in candidates if load_shape(models[fr]).outline.contains(
            at_release[0][held][:2] - at_release[0][fr][:2], -OVER_MARGIN)]
        best = min(over, key=lambda fr: np.linalg.norm(at_release[0][held][:2] - at_release[0][fr][:2]), default=WORLD)
        return best, spreads
    moved = {fr: float(np.linalg.norm(np.array([d[fr] for d in at_release]).std(axis=0))) for fr in candidates}
    explaining = [fr for fr in candidates
                  if spreads[fr] <= CHANCE_RATIO * spreads[WORLD] and moved[fr] > MOVED_RATIO * spreads[fr]]
    return min(explaining, key=spreads.get, default=WORLD), spreads


def relation_holds(place: Place, positions: dict) -> bool:
    """Whether `place` holds among world `positions` (name -> xyz; a missing name is unknown)."""
    if place.object not in positions or (place.frame != WORLD and place.frame not in positions):
        return False
    p = np.asarray(positions[place.object]) - (0.0 if place.frame == WORLD else np.asarray(positions[place.frame]))
    d = p - np.asarray(place.settled)
    return bool(np.hypot(d[0], d[1]) <= place.tolerance[0] and abs(d[2]) <= place.tolerance[1])


def holds_vector(places: list[Place], positions: dict, held: str | None) -> list[int]:
    """One 0/1 per place: its relation holds (a held object's own places do not)."""
    return [int(p.object != held and relation_holds(p, positions)) for p in places]


def learn_places(paths: list[Path], max_demos: int | None = None) -> PlaceSkills:
    """The task's skills from the successful demonstrations in `paths` (recorded with object and
    landmark poses)."""
    demos, objects, landmarks, models = _read_demos(paths, max_demos)
    if not demos:
        raise HmlfdError(f"no successful demonstration in {', '.join(map(str, paths))}")
    counts = {len(d.releases) for d in demos}
    if len(counts) != 1:
        raise HmlfdError(f"the demonstrations release different numbers of times ({sorted(counts)}); "
                         "their segments cannot be matched")
    n = counts.pop()
    places = []
    for k in range(n):
        held = {d.releases[k].held for d in demos}
        if len(held) != 1:
            raise HmlfdError(f"release {k + 1} lets go of different objects in different demonstrations ({sorted(held)})")
        obj = held.pop()
        still = [o for o in objects if o != obj and all(d.releases[k].moved[o] < STILL_DISTANCE for d in demos)]
        at_release = [{name: p[d.releases[k].onset] for name, p in d.positions.items()} for d in demos]
        frame, spreads = choose_frame(obj, still + list(landmarks), at_release, models)

        def in_frame(d, i):
            return d.positions[obj][i] - (0.0 if frame == WORLD else d.positions[frame][i])

        offsets = np.array([in_frame(d, d.releases[k].onset) for d in demos])
        rest = [d.releases[k + 1].grasp if k + 1 < n else len(d.positions[obj]) - 1 for d in demos]
        settled = np.array([in_frame(d, i) for d, i in zip(demos, rest)])
        spread = settled.std(axis=0)
        tolerance = [max(TOLERANCE_SPREADS * float(np.hypot(spread[0], spread[1])), MIN_TOLERANCE),
                     max(TOLERANCE_SPREADS * float(spread[2]), MIN_TOLERANCE)]
        grasped = np.array([d.positions[obj][d.releases[k].grasp] for d in demos])
        frame_at = None if frame == WORLD else np.array([a[frame] for a in at_release])
        places.append(Place(
            obj, frame, _round(offsets.mean(axis=0)), _round(offsets.std(axis=0)),
            {f: round(v, 4) for f, v in spreads.items()}, _round(grasped.mean(axis=0)), _round(grasped.std(axis=0)),
            _round(settled.mean(axis=0)), [round(v, 4) for v in tolerance],
            None if frame_at is None else _round(frame_at.mean(axis=0)),
            0.0 if frame_at is None else round(float(np.linalg.norm(frame_at[:, :2].std(axis=0))), 4)))
    decisions = []
    for d in demos:
        def at(i):
            return {name: p[i] for name, p in d.positions.items()}

        for k, r in enumerate(d.releases):
            decisions.append([holds_vector(places, at(r.grasp), None), None, f"pick {k}"])
            decisions.append([holds_vector(places, at(r.onset), r.held), r.held, f"place {k}"])
        decisions.append([holds_vector(places, at(len(d.positions[objects[0]]) - 1), None), None, DONE])
    first = {name: np.array([d.positions[name][0] for d in demos]) for name in (*objects, *landmarks)}
    return PlaceSkills(
        places, {o: round(float(first[o][:, 2].mean()), 4) for o in objects}, len(demos),
        ", ".join(map(str, paths)), models, {name: _round(v.mean(axis=0)) for name, v in first.items()},
        {name: round(float(np.linalg.norm(v[:, :2].std(axis=0))), 4) for name, v in first.items()},
        decisions)


def _round(v) -> list[float]:
    return np.asarray(v, float).round(4).tolist()


def main(argv=None) -> int:
    """learn_places.py / hmlfd learn-places: the task's skills of a skill library."""
    from hmlfd.cli import ArgumentParser, positive_int, print_json

    p = ArgumentParser(prog="learn_places.py",
                       description="Learn the hierarchy's task from the demonstrations alone: which object each grasp "
                       "takes and where, the frame (world, a still object or a landmark) and offset of each release, "
                       "and which skill follows which task state. Writes <library>/places.json.",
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
        print(f"release {k + 1}: the {place.object} at {place.offset} m in the {place.frame} frame, at rest at "
              f"{place.settled} m (spread {np.linalg.norm(place.spread) * 100:.1f} cm; candidates "
              + ", ".join(f"{f} {s * 100:.1f} cm" for f, s in place.spreads.items()) + ")")
    print(f"{skills.demos} demonstrations, {len(skills.decisions)} decision examples -> {path}")
    if args.json:
        print_json({"places": [asdict(pl) for pl in skills.places], "sequence": [pl.object for pl in skills.places],
                    "frames": [pl.frame for pl in skills.places], "demos": skills.demos, "out": str(path)})
    return 0


def cli() -> None:
    from hmlfd.cli import run

    run(main)
