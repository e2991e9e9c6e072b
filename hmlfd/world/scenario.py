"""A scenario is data: a YAML file in diagrams/ loaded into these typed dataclasses.

It is split by concern. `station` is the hardware, what a Drake hardware-station scenario holds
(plant config, model directives, cameras, the arm's and gripper's drivers); apart from it come
the task (regions, object geometry, predicate thresholds), the teacher (`demonstrator`), the
recorder and the replay hierarchy.

Loading goes through Drake's `yaml_load_typed`, so an unknown key or a wrong type is an error,
never silently ignored. Drake's own schema types are used where they exist
(`MultibodyPlantConfig`, `ModelDirective`, `CameraConfig`). Scenarios written before the split
(the station's keys at the top level, as datasets recorded then embed them) still load.
"""


from contextlib import contextmanager
from dataclasses import MISSING, dataclass, field, fields, make_dataclass
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.multibody.parsing import ModelDirective
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.sensors import CameraConfig

from hmlfd.errors import HmlfdError


@dataclass
class StationCamera:
    """One RgbdSensor and the names of the station ports that export its images."""

    config: CameraConfig = field(default_factory=CameraConfig)
    rgb_port: str = ""  # exported colour image port (HxWx4 uint8 RGBA), "" for none
    depth_port: str = ""  # exported depth image port (HxWx1 float32 metres), "" for none
    label_port: str = ""  # exported label image port (HxWx1 int16), "" for none


@dataclass
class ArmConfig:
    model_instance: str = "ur10"
    # Joint-space PD gains of the plant's implicit PD controllers (SAP), per joint.
    kp: list[float] = field(default_factory=lambda: [4000.0, 4000.0, 3000.0, 800.0, 800.0, 500.0])
    kd: list[float] = field(default_factory=lambda: [400.0, 400.0, 300.0, 60.0, 60.0, 40.0])
    home: list[float] = field(default_factory=lambda: [0.0, -1.9, 1.9, -1.571, -1.571, 0.0])


@dataclass
class GripperConfig:
    model_instance: str = "rg2"
    body: str = "rg2_base"
    tcp_frame: str = "tcp"
    # Per-finger PD: with kp * (half opening error) above the 40 N effort limit, a closed
    # gripper squeezes with its full rated force.
    kp: float = 2000.0
    kd: float = 20.0
    max_opening: float = 0.11
    # Per-finger force limit, N (the RG2's grip force is set per job, 3..40 N); None keeps the
    # model's effort limit (40 N in models/rg2/rg2.sdf).
    force: float | None = None


@dataclass
class Region:
    """An axis-aligned box in the world frame: low and high corners, metres."""

    low: list[float] = field(default_factory=lambda: [0.0, 0.0])
    high: list[float] = field(default_factory=lambda: [0.0, 0.0])


@dataclass
class TaskConfig:
    cup_model: str = "cup"
    nut_model: str = "nut"
    box_model: str = "box"
    cup_region: Region = field(default_factory=Region)
    nut_region: Region = field(default_factory=Region)
    place_region: Region = field(default_factory=Region)
    # Geometry the predicates need (the models' own numbers; see models/objects/*.sdf).
    cup_height: float = 0.10
    cup_inner_radius: float = 0.0315
    cup_outer_radius: float = 0.0375
    box_inner_half_size: float = 0.10
    box_outer_half_size: float = 0.11
    box_floor_height: float = 0.01
    upright_tolerance_deg: float = 15.0
    # The predicates' thresholds (hmlfd/world/predicates.py).
    lifted_height: float = 0.05  # m the object's base must be above its support to count as picked
    held_distance: float = 0.08  # m between the object's origin and the tcp for "in the gripper"
    resting_tolerance: float = 0.012  # m between an object's base and the surface it rests on


def cup_room_in_box(task: TaskConfig, clearance: float = 0.005) -> float:
    """How far (m, in the box's x or y) the cup's centre may stand from the box's centre and
    keep `clearance` from its wall."""
    return task.box_inner_half_size - task.cup_outer_radius - clearance


@dataclass
class JointLimitSet:
    """A named set of joint limits that restricts which IK branch the demonstrator takes."""

    name: str = "full"
    lower: list[float] = field(default_factory=lambda: [-6.283] * 6)
    upper: list[float] = field(default_factory=lambda: [6.283] * 6)


@dataclass
class DemonstratorConfig:
    joint_limit_sets: list[JointLimitSet] = field(default_factory=lambda: [JointLimitSet()])
    speed_fraction: list[float] = field(default_factory=lambda: [0.35, 0.5])  # of UR10 limits
    approach_height: list[float] = field(default_factory=lambda: [0.08, 0.14])  # m above grasp
    lift_height: list[float] = field(default_factory=lambda: [0.18, 0.26])  # m above grasp
    box_target_jitter: float = 0.015  # m, where in the box the cup goes
    drop_clearance: float = 0.03  # m between the nut and the cup rim when it is released
    place_clearance: float = 0.01  # m above the support when an object is released
    grasp_choices: int = 3  # pick at random among this many cheapest grasp candidates
    update_period: float = 0.02  # s, how often the demonstrator checks its plan
    # DART-style perturbation (rad, std per joint): the arm is driven by the plan plus a smooth
    # random offset during free-space moves (zero at their ends, so every contact phase starts on
    # plan), while the recorder stores the clean plan. A policy trained on it sees how the
    # teacher steers back. 0 records the plan as is.
    command_noise: float = 0.0
    # m: the point above each grasp and each release is moved sideways by up to this much (x and
    # y, uniform), so the descent onto it comes in at a slant. A learner that arrives beside the
    # cup then has seen the teacher steer in while going down; 0 descends straight.
    approach_jitter: float = 0.0
    # m: once the nut is in the cup (step 4's retreat starts), the cup and the nut are moved
    # together sideways in the box by cup_shift/2 to cup_shift in a random direction, as if
    # knocked, so step 5's pick is seen to follow the cup and not the place the nut was let go
    # (a learner's drop pushes the cup that far). Recording only; 0 leaves the cup where it is.
    cup_shift: float = 0.0


@dataclass
class GraspMotionConfig:
    """How a grasp skill takes a grasp from above with hmlfd/motion/primitives.py: the pick from a
    pile (grasping/pick.py) and the replay hierarchy's skill executor (replay/hierarchy.py) each
    hold one."""

    approach_height: float = 0.10  # m above the grasp, where the descent starts
    lift_height: float = 0.20  # m above the grasp, lifted to after closing
    speed_fraction: float = 0.5  # of the UR10 joint speed limits
    min_tcp_height: float = 0.012  # m above the support: the fingertips reach 10 mm below the tcp
    # the joint limits its IK solves within (rad); by default both of the teacher's wrist branches
    joint_lower: list[float] = field(default_factory=lambda: [-3.1416, -3.1416, -3.1416, -6.2832, -3.1416, -6.2832])
    joint_upper: list[float] = field(default_factory=lambda: [3.1416, 0.0, 3.1416, 6.2832, 3.1416, 6.2832])


def grasp_motion_problem(m: GraspMotionConfig, block: str) -> str | None:
    """What is wrong with `m`, named by its `block` of a scenario file, or None."""
    for key in ("approach_height", "lift_height", "speed_fraction"):
        if not getattr(m, key) > 0:
            return f"{block}.{key} must be positive"
    if len(m.joint_lower) != 6 or len(m.joint_upper) != 6 or any(lo >= hi for lo, hi in zip(m.joint_lower, m.joint_upper)):
        return f"{block}.joint_lower and joint_upper need 6 values each, lower < upper"
    return None


@dataclass
class HierarchyConfig:
    """The hierarchy of replay: which grasp skill takes each grasp segment, and how it moves."""

    grasp_objects: list[str] = field(default_factory=lambda: ["cup", "nut", "cup"])  # skill per grasp segment, in order
    search_height: float = 0.45  # m of the tcp above the support for the wide first look
    search_reach: float = 0.30  # m around the tcp (x and y) that the first look searches
    view_height: float = 0.25  # m of the tcp above the support for the close look the grasp comes from
    # the grasp itself; control returns to the LSTM at its lift_height
    motion: GraspMotionConfig = field(default_factory=lambda: GraspMotionConfig(speed_fraction=0.4))
    stall_time: float = 20.0  # s: an episode with no new step passed for this long has failed
    support_bin: float = 0.01  # m: the support is the most populated height bin of the seen points
    self_margin: float = 0.015  # m beyond the tcp along the camera axis: nearer points are the gripper itself
    # "skills": after each grasp the place skill of that release (the library's places.json,
    # learn_places.py) carries the object and lets it go; "lstm": the LSTM carries, and its
    # release segment lets go (the thesis' hierarchy)
    places: str = "skills"
    # how an object is found in the wrist depth image (a circle fitted to the points that rise
    # above the support by locate_rise, within locate_reach of where it should be)
    locate_rise: dict[str, float] = field(default_factory=lambda: {"cup": 0.06, "nut": 0.01})
    locate_reach: dict[str, float] = field(default_factory=lambda: {"cup": 0.07, "nut": 0.035})
    # with place skills: after one hands back, the LSTM has this long to enter its next grasp
    # segment before the hierarchy starts it (the demonstrations went from a release to the
    # next grasp segment in 3-5 s)
    next_grasp_wait: float = 8.0


@dataclass
class RecorderConfig:
    rate_hz: float = 10.0
    max_depth: float = 2.0  # m; depth pixels beyond range are stored as this value


@dataclass
class StationConfig:
    """The hardware: plant, the models it holds, cameras, and the arm's and gripper's drivers."""

    plant_config: MultibodyPlantConfig = field(default_factory=MultibodyPlantConfig)
    directives: list[ModelDirective] = field(default_factory=list)
    cameras: list[StationCamera] = field(default_factory=list)
    arm: ArmConfig = field(default_factory=ArmConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)


@dataclass
class Scenario:
    station: StationConfig = field(default_factory=StationConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    demonstrator: DemonstratorConfig = field(default_factory=DemonstratorConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    hierarchy: HierarchyConfig = field(default_factory=HierarchyConfig)
    max_episode_time: float = 90.0  # s of simulated time before an episode is called failed


def load_typed_yaml(path: str | Path, schema, what: str):
    """`yaml_load_typed` of a file into `schema`; a missing file or any problem in it becomes a
    one-line HmlfdError naming `what` it is ("scenario", "grasp points", ...)."""
    path = Path(path)
    if not path.is_file():
        raise HmlfdError(f"{what} file not found: {path}")
    with _one_line_yaml_errors(f"{what} {path}"):
        return yaml_load_typed(schema=schema, filename=str(path))


@contextmanager
def _one_line_yaml_errors(where: str):
    try:
        yield
    except Exception as e:  # Drake raises RuntimeError with a multi-line message
        detail = " ".join(str(e).split()) or type(e).__name__
        raise HmlfdError(f"{where}: {detail}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Loads a scenario YAML file; any problem becomes a one-line HmlfdError."""
    path = Path(path)
    text = path.read_text() if path.is_file() else ""
    if path.is_file() and (_is_unsplit(text) or _nest_grasp_motion(text) is not text):  # written before a split
        with _one_line_yaml_errors(f"scenario {path}"):
            scenario = scenario_from_yaml(text)
    else:
        scenario = load_typed_yaml(path, Scenario, "scenario")
    check_scenario(scenario, str(path))
    return scenario


def scenario_to_yaml(scenario: Scenario) -> str:
    return yaml_dump_typed(scenario)


def _unsplit_schema():
    """The scenario as written before the station was split off (datasets recorded then embed
    it): the station's fields at the top level, then the others."""
    def copy(f):
        default = {"default_factory": f.default_factory} if f.default is MISSING else {"default": f.default}
        return f.name, f.type, field(**default)

    others = [f for f in fields(Scenario) if f.name != "station"]
    return make_dataclass("UnsplitScenario", [copy(f) for f in (*fields(StationConfig), *others)])


_UnsplitScenario = _unsplit_schema()
_STATION_KEYS = tuple(f.name for f in fields(StationConfig))


def _split(old) -> Scenario:
    station = StationConfig(**{k: getattr(old, k) for k in _STATION_KEYS})
    return Scenario(station=station, **{f.name: getattr(old, f.name) for f in fields(Scenario) if f.name != "station"})


def _is_unsplit(text: str) -> bool:
    return any(line.split(":", 1)[0] in _STATION_KEYS for line in text.splitlines() if line[:1].isalpha())


# the hierarchy's keys that GraspMotionConfig took over: a file written before held them in the
# hierarchy block itself
_GRASP_MOTION_KEYS = tuple(f.name for f in fields(GraspMotionConfig))


def _nest_grasp_motion(text: str) -> str:
    """`text` with a flat hierarchy block's grasp-motion keys moved into `motion:` (block-style
    YAML as yaml_dump_typed writes it and our files are); `text` itself when there are none."""
    out, moved, nested, in_hierarchy = [], [], False, False
    for line in [*text.splitlines(), "end:"]:
        if line[:1].isalpha():  # a top-level key ends the block before it
            if moved:
                out += ["  motion:", *("  " + m for m in moved)]
                moved, nested = [], True
            in_hierarchy = line.startswith("hierarchy:")
        elif in_hierarchy and line[:2] == "  " and line[2:3].isalpha() and line[2:].split(":", 1)[0] in _GRASP_MOTION_KEYS:
            moved.append(line)
            continue
        out.append(line)
    return "\n".join(out[:-1]) + "\n" if nested else text


# hierarchy options taken out (docs/experiments.md), with the value every run since kept: a file
# written before may still hold them at that value
_RETIRED_HIERARCHY_KEYS = {"centre_grasps": "true", "hand_back": "hold"}


def _drop_retired_keys(text: str) -> str:
    out, in_hierarchy = [], False
    for line in text.splitlines():
        if line[:1].isalpha():
            in_hierarchy = line.startswith("hierarchy:")
        key, _, value = line.strip().partition(":")
        if in_hierarchy and line[:2] == "  " and line[2:3].isalpha() and key in _RETIRED_HIERARCHY_KEYS:
            if value.strip() != _RETIRED_HIERARCHY_KEYS[key]:
                raise HmlfdError(f"hierarchy.{key}: {value.strip()} is an option this version of hmlfd no longer has "
                                 "(docs/experiments.md)")
            continue
        out.append(line)
    return "\n".join(out) + "\n"


def scenario_from_yaml(text: str) -> Scenario:
    text = _drop_retired_keys(_nest_grasp_motion(text))
    if _is_unsplit(text):
        return _split(yaml_load_typed(schema=_UnsplitScenario, data=text))
    return yaml_load_typed(schema=Scenario, data=text)


def check_scenario(s: Scenario, where: str) -> None:
    """Raises a one-line HmlfdError naming `where` (a file, or what changed it) for a bad value."""
    def bad(msg):
        raise HmlfdError(f"scenario {where}: {msg}")

    if len(s.station.arm.kp) != 6 or len(s.station.arm.kd) != 6 or len(s.station.arm.home) != 6:
        bad("station.arm.kp, kd and home need 6 values each")
    for name in ("cup_region", "nut_region", "place_region"):
        r = getattr(s.task, name)
        if len(r.low) != 2 or len(r.high) != 2 or any(h < lo for lo, h in zip(r.low, r.high)):
            bad(f"task.{name} needs low and high [x, y] with low <= high")
    if not s.demonstrator.joint_limit_sets:
        bad("demonstrator.joint_limit_sets is empty")
    for js in s.demonstrator.joint_limit_sets:
        if len(js.lower) != 6 or len(js.upper) != 6:
            bad(f"joint limit set {js.name!r} needs 6 lower and 6 upper values")
    for key in ("speed_fraction", "approach_height", "lift_height"):
        lo_hi = getattr(s.demonstrator, key)
        if len(lo_hi) != 2 or lo_hi[0] > lo_hi[1] or lo_hi[0] <= 0:
            bad(f"demonstrator.{key} needs [low, high] with 0 < low <= high")
    for key in ("command_noise", "approach_jitter", "cup_shift", "box_target_jitter"):
        if getattr(s.demonstrator, key) < 0:
            bad(f"demonstrator.{key} must be >= 0")
    room = cup_room_in_box(s.task)
    if s.demonstrator.box_target_jitter > room:
        bad(f"demonstrator.box_target_jitter {s.demonstrator.box_target_jitter} m puts the cup into the box's wall "
            f"(at most {room:.4f} m)")
    if s.recorder.rate_hz <= 0:
        bad("recorder.rate_hz must be positive")
    for key in ("lifted_height", "held_distance", "resting_tolerance"):
        if getattr(s.task, key) <= 0:
            bad(f"task.{key} must be positive")
    h = s.hierarchy
    for key in ("support_bin", "self_margin", "next_grasp_wait"):
        if getattr(h, key) <= 0:
            bad(f"hierarchy.{key} must be positive")
    if problem := grasp_motion_problem(h.motion, "hierarchy.motion"):
        bad(problem)
    if h.places not in ("skills", "lstm"):
        bad(f"hierarchy.places must be skills or lstm, not {h.places!r}")
    for key in ("locate_rise", "locate_reach"):
        values = getattr(h, key)
        if any(o not in values for o in h.grasp_objects) or any(not v > 0 for v in values.values()):
            bad(f"hierarchy.{key} needs a positive value for each of {sorted(set(h.grasp_objects))}")
    ports = [p for c in s.station.cameras for p in (c.rgb_port, c.depth_port, c.label_port) if p]
    if len(ports) != len(set(ports)):
        bad("two cameras export the same port name")
