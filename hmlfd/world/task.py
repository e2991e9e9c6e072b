"""A task is data: a YAML file in diagrams/tasks/ (docs/tasks.md) loaded into these typed
dataclasses. It names the objects the robot moves (several instances of one model allowed), the
landmarks it moves them to (fixed, or at a pose drawn per episode) and the ordered steps: `pick`
an object, `place` the held object `into` a landmark or an object, or `onto` the table.

What a task needs to know of a model comes from the model's own files in models/objects/: its
`<model>.shape.yaml` (outline, height, opening) and, for an object the robot picks,
`<model>.grasps.yaml`. `check_task` gives one line for every bad file, so nothing downstream
starts on one.
"""

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hmlfd import MODELS_DIR
from hmlfd.errors import HmlfdError

TABLE = "table"  # the support every object starts on: `onto: table`
PICK, PLACE = "pick", "place"


@dataclass
class Region:
    """An axis-aligned box in the world frame: low and high corners, metres."""

    low: list[float] = field(default_factory=lambda: [0.0, 0.0])
    high: list[float] = field(default_factory=lambda: [0.0, 0.0])


@dataclass
class TaskObject:
    """An object the robot moves: it starts on the table in `region`, at a yaw drawn from
    `yaw_deg` (low, high) per episode."""

    name: str = ""
    model: str = ""  # models/objects/<model>.sdf
    region: Region = field(default_factory=Region)
    yaw_deg: list[float] = field(default_factory=lambda: [-180.0, 180.0])


@dataclass
class Landmark:
    """A fixed part of the workcell the task refers to (the box). With a range, its pose is drawn
    per episode: x and y uniform within +-xy_range of `xy`, yaw within +-yaw_range_deg."""

    name: str = ""
    model: str = ""
    xy: list[float] = field(default_factory=lambda: [0.0, 0.0])
    yaw_deg: float = 0.0
    xy_range: float = 0.0
    yaw_range_deg: float = 0.0

    @property
    def moves(self) -> bool:
        return self.xy_range > 0 or self.yaw_range_deg > 0


@dataclass
class Step:
    """`pick: OBJECT`, or `place: OBJECT` with `into: TARGET` or `onto: TARGET`.

    into: inside a landmark or an object with an opening (its shape file says). Placed, the object
      stands upright on the target's floor, the teacher's spot drawn within +-jitter of its
      middle; with `drop: true` it is let go above the rim and lies inside at any tilt.
    onto: a landmark or an object with a flat top (no opening, wider than what goes on it):
      standing upright on its top, the teacher's spot within +-jitter of its middle; or onto:
      table: standing upright on the table, clear of every landmark, the spot drawn in `region`.
    """

    pick: str = ""
    place: str = ""
    into: str = ""
    onto: str = ""
    drop: bool = False
    jitter: float = 0.0  # m
    region: Region | None = None
    name: str = ""  # shown in plots and tables; by default made from the step

    @property
    def kind(self) -> str:
        return PICK if self.pick else PLACE

    @property
    def object(self) -> str:
        return self.pick or self.place

    @property
    def target(self) -> str:
        return self.into or self.onto

    @property
    def relation(self) -> str:
        return "into" if self.into else "onto"


@dataclass
class Task:
    name: str = ""
    description: str = ""
    objects: list[TaskObject] = field(default_factory=list)
    landmarks: list[Landmark] = field(default_factory=list)
    steps: list[Step] = field(default_factory=list)
    # The predicates' thresholds (hmlfd/world/predicates.py).
    lifted_height: float = 0.05  # m the object's base must be above its support to count as picked
    held_distance: float = 0.08  # m between the object's origin and the tcp for "in the gripper"
    resting_tolerance: float = 0.012  # m between an object's base and the surface it rests on
    upright_tolerance_deg: float = 15.0

    # -- what the steps say, computed once per question --
    @property
    def object_names(self) -> tuple:
        return tuple(o.name for o in self.objects)

    @property
    def landmark_names(self) -> tuple:
        return tuple(lm.name for lm in self.landmarks)

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    def model_of(self, name: str) -> str:
        for thing in (*self.objects, *self.landmarks):
            if thing.name == name:
                return thing.model
        if name == TABLE:
            return TABLE
        raise HmlfdError(f"task {self.name!r} has no object or landmark {name!r}")

    def step_names(self) -> tuple:
        return tuple(s.name or _step_name(s, carried) for s, carried in zip(self.steps, self.carried_along()))

    def standing(self, k: int) -> dict:
        """The places done before step k that still stand: object -> its place step (an object
        picked since has left its place)."""
        out = {}
        for i, s in enumerate(self.steps[:k]):
            if s.kind == PICK:
                out.pop(s.pick, None)
            else:
                out[s.place] = i
        return out

    def carried_along(self) -> tuple:
        """Per step, the objects standing in or on the picked object (they go with it: the nut
        in the cup); () for a place."""
        out = []
        for k, s in enumerate(self.steps):
            standing = self.standing(k)
            out.append(tuple(o for o, i in standing.items() if s.kind == PICK and self.steps[i].target == s.pick))
        return tuple(out)

    def support(self, k: int, name: str) -> str:
        """What object `name` rests on before step k: the target of its standing place, else the
        table."""
        i = self.standing(k).get(name)
        return TABLE if i is None else self.steps[i].target

    def first_drop(self) -> int | None:
        """The first step that drops an object into another object (a recording's container shift
        comes after it), or None."""
        objects = set(self.object_names)
        return next((k for k, s in enumerate(self.steps) if s.kind == PLACE and s.drop and s.into in objects), None)


def _step_name(s: Step, carried: tuple) -> str:
    if s.kind == PICK:
        return f"pick_{s.pick}" + "".join(f"_with_{c}" for c in carried)
    verb = "drop" if s.drop else "place"
    return f"{verb}_{s.place}_{'in' if s.into else 'on'}_{s.target}"


# ---- what a model's files say ---------------------------------------------------------------
@dataclass
class Outline:
    """A footprint in the model's frame: a circle of `radius`, or a rectangle of `half_size`
    [x, y], centred on `centre`."""

    radius: float = 0.0
    half_size: list[float] = field(default_factory=list)
    centre: list[float] = field(default_factory=lambda: [0.0, 0.0])

    def contains(self, p_xy, margin: float = 0.0) -> bool:
        """Whether the point (model frame) is inside, `margin` clear of the edge (negative: slack)."""
        d = np.asarray(p_xy[:2], float) - np.asarray(self.centre, float)
        if self.half_size:
            return bool(np.all(np.abs(d) < np.asarray(self.half_size) - margin))
        return bool(np.hypot(*d) < self.radius - margin)

    def outside(self, p_xy, margin: float = 0.0) -> bool:
        """Whether the point is beyond the edge by more than `margin`."""
        d = np.asarray(p_xy[:2], float) - np.asarray(self.centre, float)
        if self.half_size:
            return bool(np.any(np.abs(d) > np.asarray(self.half_size) + margin))
        return bool(np.hypot(*d) > self.radius + margin)

    @property
    def extent(self) -> float:
        """The farthest the outline reaches from its centre along x or y (m)."""
        return float(max(self.half_size)) if self.half_size else float(self.radius)


@dataclass
class Shape:
    """The contents of models/objects/<model>.shape.yaml, frame at the centre of the model's base."""

    outline: Outline = field(default_factory=Outline)
    height: float = 0.0
    opening: Outline | None = None  # a container's inside: what can go into it
    floor: float = 0.0  # m: its inside floor above its base


def model_path(model: str) -> Path:
    return MODELS_DIR / "objects" / f"{model}.sdf"


@functools.lru_cache(maxsize=32)
def load_shape(model: str) -> Shape:
    from hmlfd.world.scenario import load_typed_yaml

    path = MODELS_DIR / "objects" / f"{model}.shape.yaml"
    if not path.is_file():
        raise HmlfdError(f"model {model!r} has no shape file {path}")
    shape = load_typed_yaml(path, Shape, "shape")
    if not (shape.outline.radius > 0 or len(shape.outline.half_size) == 2) or not shape.height > 0:
        raise HmlfdError(f"shape {path}: needs an outline (radius or half_size [x, y]) and a positive height")
    return shape


# ---- loading and checking ---------------------------------------------------------------------
def load_task(path: str | Path) -> Task:
    """Loads and checks a task file; any problem becomes a one-line HmlfdError naming the file."""
    from hmlfd.world.scenario import load_typed_yaml

    task = load_typed_yaml(path, Task, "task")
    if not task.name:
        task.name = Path(path).stem
    check_task(task, str(path))
    return task


REACH = (0.30, 1.00)  # m from the arm's base (the world origin), where a top-down grasp reaches the table


def check_task(task: Task, where: str) -> None:
    """Raises a one-line HmlfdError naming `where` for the first problem in `task`."""
    def bad(msg):
        raise HmlfdError(f"task {where}: {msg}")

    if not task.objects:
        bad("lists no objects")
    if not task.steps:
        bad("lists no steps")
    names = [TABLE]
    for kind, things in (("object", task.objects), ("landmark", task.landmarks)):
        for thing in things:
            if not thing.name:
                bad(f"a{'n' if kind == 'object' else ''} {kind} has no name")
            if not thing.model:
                bad(f"{kind} {thing.name!r} has no model")
            if thing.name in names:
                bad(f"the name {thing.name!r} is used twice")
            names.append(thing.name)
            if not model_path(thing.model).is_file():
                known = sorted(p.stem for p in (MODELS_DIR / "objects").glob("*.sdf"))
                bad(f"{kind} {thing.name!r}: unknown model {thing.model!r} (models/objects has {', '.join(known)})")
            try:
                load_shape(thing.model)
                if kind == "object":
                    from hmlfd.world.models import load_grasp_points

                    load_grasp_points(thing.model)
            except HmlfdError as e:
                bad(f"{kind} {thing.name!r}: {e}")
    table = load_shape(TABLE).outline
    for o in task.objects:
        r = o.region
        if len(r.low) != 2 or len(r.high) != 2 or any(h < lo for lo, h in zip(r.low, r.high)):
            bad(f"object {o.name!r}: region needs low and high [x, y] with low <= high")
        if len(o.yaw_deg) != 2 or o.yaw_deg[0] > o.yaw_deg[1]:
            bad(f"object {o.name!r}: yaw_deg needs [low, high] with low <= high")
        _check_area(bad, f"object {o.name!r}'s start region", r.low, r.high, table)
    for lm in task.landmarks:
        if len(lm.xy) != 2 or lm.xy_range < 0 or lm.yaw_range_deg < 0:
            bad(f"landmark {lm.name!r}: needs xy [x, y] and ranges >= 0")
        lo, hi = np.subtract(lm.xy, lm.xy_range), np.add(lm.xy, lm.xy_range)
        _check_area(bad, f"landmark {lm.name!r}", lo, hi, table)
    held = None
    for k, s in enumerate(task.steps):
        where_step = f"step {k + 1}"
        if bool(s.pick) == bool(s.place):
            bad(f"{where_step} needs exactly one of pick: OBJECT or place: OBJECT")
        if s.object not in task.object_names:
            bad(f"{where_step}: unknown object {s.object!r} (objects: {', '.join(task.object_names)})")
        if s.kind == PICK:
            if s.into or s.onto or s.region is not None or s.jitter or s.drop:
                bad(f"{where_step}: a pick takes no into, onto, region, jitter or drop")
            if held is not None:
                bad(f"{where_step} picks the {s.pick} while the {held} is held")
            support = task.support(k, s.pick)
            if support != TABLE and task.steps[task.standing(k)[s.pick]].drop:
                bad(f"{where_step} picks the {s.pick}, which lies in the {support}: no top-down grasp reaches it "
                    "(docs/tasks.md)")
            held = s.pick
            continue
        if held != s.place:
            bad(f"{where_step} places the {s.place}, which is not held" + (f" (the {held} is)" if held else ""))
        if bool(s.into) == bool(s.onto):
            bad(f"{where_step} needs exactly one of into: TARGET or onto: TARGET")
        if s.target not in names:
            bad(f"{where_step}: unknown target {s.target!r} (targets: {', '.join(names)})")
        if s.target == s.place:
            bad(f"{where_step} places the {s.place} in relation to itself")
        if s.jitter < 0:
            bad(f"{where_step}: jitter must be >= 0")
        if s.into:
            if s.into == TABLE:
                bad(f"{where_step}: nothing goes into the table (onto: table)")
            shape = load_shape(task.model_of(s.into))
            if shape.opening is None:
                bad(f"{where_step}: the {s.into} has no opening (models/objects/{task.model_of(s.into)}.shape.yaml)")
            room = shape.opening.extent - load_shape(task.model_of(s.place)).outline.extent
            if not s.drop and room < s.jitter:
                bad(f"{where_step}: the {s.place} with jitter {s.jitter} m does not fit into the {s.into}")
        elif s.onto != TABLE:
            shape = load_shape(task.model_of(s.onto))
            if shape.opening is not None:
                bad(f"{where_step}: the {s.onto} is a container, nothing stands on its rim (into: {s.onto})")
            room = shape.outline.extent - load_shape(task.model_of(s.place)).outline.extent
            if room < s.jitter:
                bad(f"{where_step}: the {s.place} with jitter {s.jitter} m does not fit onto the {s.onto}")
            if s.region is not None:
                bad(f"{where_step}: a region is for onto: table (onto the {s.onto}: jitter)")
        elif s.region is None:
            bad(f"{where_step}: onto: table needs a region")
        else:
            r = s.region
            if len(r.low) != 2 or len(r.high) != 2 or any(h < lo for lo, h in zip(r.low, r.high)):
                bad(f"{where_step}: region needs low and high [x, y] with low <= high")
            _check_area(bad, f"{where_step}'s region", r.low, r.high, table)
        held = None
    if held is not None:
        bad(f"the last step leaves the {held} in the gripper; end with a place")
    for key in ("lifted_height", "held_distance", "resting_tolerance", "upright_tolerance_deg"):
        if not getattr(task, key) > 0:
            bad(f"{key} must be positive")


def _check_area(bad, what: str, low, high, table: Outline) -> None:
    corners = [(x, y) for x in (low[0], high[0]) for y in (low[1], high[1])]
    if not all(table.contains(c) for c in corners):
        bad(f"{what} [{low[0]}, {low[1]}]..[{high[0]}, {high[1]}] is off the table")
    reach = [float(np.hypot(*c)) for c in corners]
    if max(reach) > REACH[1] or min(reach) < REACH[0]:
        bad(f"{what} [{low[0]}, {low[1]}]..[{high[0]}, {high[1]}] is out of reach "
            f"({REACH[0]}-{REACH[1]} m from the arm's base)")


# ---- the task in the plant ----------------------------------------------------------------------
def task_directives(task: Task) -> list:
    """The model directives that add the task's landmarks (a fixed one welded to the table where
    it stands, one that moves free: the episode sets and locks its pose) and then its objects,
    each a model instance of its own name."""
    from pydrake.common.yaml import yaml_load_typed
    from pydrake.multibody.parsing import ModelDirectives

    if not task.objects and not task.landmarks:  # a station without a task (the pick from a pile)
        return []
    lines = ["directives:"]
    for lm in task.landmarks:
        lines.append(f"- add_model: {{name: {lm.name}, file: 'package://hmlfd/objects/{lm.model}.sdf'}}")
        if not lm.moves:
            lines.append(f"- add_weld: {{parent: 'table::table', child: '{lm.name}::{lm.model}', X_PC: "
                         f"{{translation: [{lm.xy[0]!r}, {lm.xy[1]!r}, 0.0], rotation: !Rpy {{deg: [0, 0, {lm.yaw_deg!r}]}}}}}}")
    for o in task.objects:
        lines.append(f"- add_model: {{name: {o.name}, file: 'package://hmlfd/objects/{o.model}.sdf'}}")
    return yaml_load_typed(schema=ModelDirectives, data="\n".join(lines) + "\n").directives
