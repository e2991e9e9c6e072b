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
from dataclasses import dataclass, field, replace
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.multibody.parsing import ModelDirective
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.sensors import CameraConfig

from hmlfd.errors import HmlfdError
from hmlfd.world.task import Task, check_task, load_task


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
    drop_clearance: float = 0.03  # m between a dropped object and the rim it drops into when released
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
    # m: once the task's first drop into an object is done (its retreat starts; task 2: the nut
    # into the cup), that container and what is in it are moved together sideways by
    # container_shift/2 to container_shift in a random direction, as if knocked (kept inside
    # whatever holds the container), so the next pick is seen to follow the container and not the
    # place the drop went (a learner's drop pushes it that far). Recording only; 0 leaves it.
    container_shift: float = 0.0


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
    """The hierarchy of replay: how its skills look and move. What it does (which object each
    grasp takes, where each goes, what comes next) is learned from the demonstrations
    (learning/places.py); how an object is found comes from its model's shape file."""

    search_height: float = 0.45  # m of the tcp above the support for the wide first look
    search_reach: float = 0.30  # m around the tcp (x and y) that the first look searches
    view_height: float = 0.25  # m of the tcp above the support for the close look the grasp comes from
    # the grasp itself, up to its lift_height
    motion: GraspMotionConfig = field(default_factory=GraspMotionConfig)
    stall_time: float = 20.0  # s: an episode in which nothing its steps tell changed for this long has failed
    support_bin: float = 0.01  # m: the support is the most populated height bin of the seen points
    self_margin: float = 0.015  # m beyond the tcp along the camera axis: nearer points are the gripper itself
    max_attempts: int = 3  # grasps of one pick before the task controller gives up on it
    # the hand-written stand-in (mode fixed_order): the demonstrated order of skills, each grasp
    # started this long after the last skill ended (the demonstrations went from a release to
    # the next grasp segment in 3-5 s), a failed one not tried again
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
    # the task file (relative to diagrams/, or absolute) that load_scenario reads into `task`;
    # a dataset's copy of the scenario holds the task itself
    task_file: str = ""
    task: Task = field(default_factory=Task)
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


def load_scenario(path: str | Path, task: str | Path | None = None) -> Scenario:
    """Loads a scenario YAML file and its task: `task` (a task file) when given, else the file its
    `task_file` names (relative to diagrams/); any problem becomes a one-line HmlfdError."""
    path = Path(path)
    if not path.is_file():
        raise HmlfdError(f"scenario file not found: {path}")
    with _one_line_yaml_errors(f"scenario {path}"):
        scenario = scenario_from_yaml(path.read_text())
    if task is not None:
        scenario = with_task(scenario, task)
    elif scenario.task_file and not scenario.task.steps:
        from hmlfd import DIAGRAMS_DIR

        scenario = replace(with_task(scenario, DIAGRAMS_DIR / scenario.task_file), task_file=scenario.task_file)
    check_scenario(scenario, str(path))
    return scenario


def with_task(scenario: Scenario, task_file: str | Path) -> Scenario:
    """The scenario doing the task of the file `task_file`."""
    return replace(scenario, task_file=str(task_file), task=load_task(task_file))


def add_scenario_arguments(parser) -> None:
    """--scenario and --task, as every script that builds the workcell takes them."""
    from hmlfd import DEFAULT_SCENARIO

    parser.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO,
                        help="the workcell's scenario YAML (default diagrams/workcell.yaml)")
    parser.add_argument("--task", type=Path, metavar="FILE",
                        help="the task file (docs/tasks.md; default: the scenario's task_file, "
                        "diagrams/tasks/task2.yaml)")


def scenario_from_args(args) -> Scenario:
    return load_scenario(args.scenario, args.task)


def scenario_to_yaml(scenario: Scenario) -> str:
    return yaml_dump_typed(scenario)


def scenario_from_yaml(text: str) -> Scenario:
    """A scenario from its YAML, as written now or by an earlier version (legacy_scenario.py)."""
    from hmlfd.world.legacy_scenario import upgraded

    return upgraded(text)


def check_scenario(s: Scenario, where: str) -> None:
    """Raises a one-line HmlfdError naming `where` (a file, or what changed it) for a bad value."""
    def bad(msg):
        raise HmlfdError(f"scenario {where}: {msg}")

    if len(s.station.arm.kp) != 6 or len(s.station.arm.kd) != 6 or len(s.station.arm.home) != 6:
        bad("station.arm.kp, kd and home need 6 values each")
    if not s.demonstrator.joint_limit_sets:
        bad("demonstrator.joint_limit_sets is empty")
    for js in s.demonstrator.joint_limit_sets:
        if len(js.lower) != 6 or len(js.upper) != 6:
            bad(f"joint limit set {js.name!r} needs 6 lower and 6 upper values")
    for key in ("speed_fraction", "approach_height", "lift_height"):
        lo_hi = getattr(s.demonstrator, key)
        if len(lo_hi) != 2 or lo_hi[0] > lo_hi[1] or lo_hi[0] <= 0:
            bad(f"demonstrator.{key} needs [low, high] with 0 < low <= high")
    for key in ("command_noise", "approach_jitter", "container_shift"):
        if getattr(s.demonstrator, key) < 0:
            bad(f"demonstrator.{key} must be >= 0")
    if s.recorder.rate_hz <= 0:
        bad("recorder.rate_hz must be positive")
    if s.task.steps:
        check_task(s.task, s.task_file or where)
    h = s.hierarchy
    for key in ("support_bin", "self_margin", "next_grasp_wait"):
        if getattr(h, key) <= 0:
            bad(f"hierarchy.{key} must be positive")
    if problem := grasp_motion_problem(h.motion, "hierarchy.motion"):
        bad(problem)
    if h.max_attempts < 1:
        bad("hierarchy.max_attempts must be at least 1")
    ports = [p for c in s.station.cameras for p in (c.rgb_port, c.depth_port, c.label_port) if p]
    if len(ports) != len(set(ports)):
        bad("two cameras export the same port name")
