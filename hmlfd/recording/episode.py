"""The record diagram (station + ScriptedDemonstrator + DemonstrationRecorder + TaskMonitor)
and one demonstration run on it."""

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus

from hmlfd.kinematics.ur10_ik import DrakeIk, Ur10Kinematics
from hmlfd.recording.demonstrator import PLACE_PHASES, ScriptedDemonstrator
from hmlfd.recording.recorder import DEPTH_INPUTS, RGB_INPUTS, DemonstrationRecorder, vector_inputs
from hmlfd.recording.teacher_plans import DONE, FAILED
from hmlfd.world.episodes import EpisodeSpec, set_episode_world
from hmlfd.world.models import task_body
from hmlfd.world.predicates import CONTACT_SLACK, TaskMonitor, object_positions
from hmlfd.world.scenario import Scenario
from hmlfd.world.station import build_station, set_robot_at_home, station_handles
from hmlfd.world.task import TABLE, Task, load_shape


def container_shift_point(task: Task) -> tuple | None:
    """(step, phase) at whose start a demonstration's container shift is applied: the retreat of
    the task's first drop into an object (task 2's step 4: the nut just let go into the cup, the
    fingers above the rim); None for a task with no such drop."""
    k = task.first_drop()
    return None if k is None else (k, PLACE_PHASES.index("retreat"))


@dataclass
class RecordDiagram:
    scenario: Scenario
    diagram: object
    station: object
    demonstrator: ScriptedDemonstrator
    recorder: DemonstrationRecorder
    monitor: TaskMonitor
    meshcat: object = None


def add_teacher(builder: DiagramBuilder, station, scenario: Scenario, name: str = "scripted_demonstrator",
                expert: bool = False) -> ScriptedDemonstrator:
    """Adds the scripted teacher (in expert mode: answering from any state), reading the
    station's joints, gripper and body poses; its commands are left for the caller to connect."""
    h = station_handles(station, scenario)
    kinematics = Ur10Kinematics.from_plant(h.plant, h.plant.CreateDefaultContext(), h.arm, h.gripper,
                                           scenario.station.gripper.tcp_frame)
    ik = DrakeIk(h.plant, h.arm, h.gripper, scenario.station.gripper.tcp_frame)
    teacher = builder.AddNamedSystem(name, ScriptedDemonstrator(h.plant, scenario, kinematics, ik, expert=expert))
    for port in ("joints", "body_poses", "gripper"):
        builder.Connect(station.GetOutputPort(port), teacher.GetInputPort(port))
    return teacher


def add_recorder(builder: DiagramBuilder, station, teacher: ScriptedDemonstrator, scenario: Scenario,
                 name: str = "demonstration_recorder", extra_inputs: dict | None = None) -> DemonstrationRecorder:
    """Adds a recorder of the station's observations with the teacher's commands and step index
    as the labels (whoever drives the arm); `extra_inputs` are left for the caller to connect."""
    recorder = builder.AddNamedSystem(name, DemonstrationRecorder(scenario.recorder.rate_hz, scenario.recorder.max_depth,
                                                                  scenario.task, extra_inputs))
    for port in vector_inputs(scenario.task):
        source = teacher if port in ("step_index", "joint_command", "gripper_command") else station
        builder.Connect(source.GetOutputPort(port), recorder.GetInputPort(port))
    for port in RGB_INPUTS + DEPTH_INPUTS:
        builder.Connect(station.GetOutputPort(port), recorder.GetInputPort(port))
    return recorder


def add_task_monitor(builder: DiagramBuilder, station, scenario: Scenario, name: str = "task_monitor") -> TaskMonitor:
    """Adds the TaskMonitor, reading the station's body poses (its step_index is left unconnected)."""
    h = station_handles(station, scenario)
    tcp = h.plant.GetFrameByName(scenario.station.gripper.tcp_frame, h.gripper)
    monitor = builder.AddNamedSystem(
        name, TaskMonitor(h.plant, scenario.task, tcp.body().index(), tcp.GetFixedPoseInBodyFrame()))
    builder.Connect(station.GetOutputPort("body_poses"), monitor.GetInputPort("body_poses"))
    return monitor


def build_record_diagram(scenario: Scenario, meshcat=None, expert: bool = False,
                         steps_from_teacher: bool = True) -> RecordDiagram:
    """One function wires the whole record diagram; MeshCat is optional. `expert` makes the
    demonstrator answer from any state (see ScriptedDemonstrator); without `steps_from_teacher`
    the monitor scores each step by its predicate alone, as for a learned controller (where the
    world is changed under the teacher, its own step count says less)."""
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario, meshcat))
    demonstrator = add_teacher(builder, station, scenario, expert=expert)
    builder.Connect(demonstrator.GetOutputPort("driven_joint_command"), station.GetInputPort("joint_command"))
    builder.Connect(demonstrator.GetOutputPort("gripper_command"), station.GetInputPort("gripper_command"))
    recorder = add_recorder(builder, station, demonstrator, scenario)
    monitor = add_task_monitor(builder, station, scenario)
    if steps_from_teacher:
        builder.Connect(demonstrator.GetOutputPort("step_index"), monitor.GetInputPort("step_index"))
    diagram = builder.Build()
    diagram.set_name("record_demonstrations")
    return RecordDiagram(scenario, diagram, station, demonstrator, recorder, monitor, meshcat)


def kept_inside(plant, plant_context, task: Task, container: str, offset: np.ndarray) -> np.ndarray:
    """`offset` (world, m) for the `container`, mirrored in the x or y of whatever it stands in
    (task 2: the box) where it would take the container into that one's wall (5 mm clear of it)."""
    k = task.first_drop()
    holder = task.support(k, container)
    if holder == TABLE:
        return offset
    X_WH = plant.EvalBodyPoseInWorld(plant_context, task_body(plant, holder))
    p_H = X_WH.inverse() @ plant.EvalBodyPoseInWorld(plant_context, task_body(plant, container)).translation()
    d_H = X_WH.rotation().inverse() @ offset
    shape = load_shape(task.model_of(holder))
    area = shape.opening or shape.outline  # what it stands in, or on
    limit = area.extent - load_shape(task.model_of(container)).outline.extent - CONTACT_SLACK
    for i in (0, 1):
        if abs(p_H[i] + d_H[i]) > limit:
            d_H[i] = -d_H[i]
    return X_WH.rotation() @ d_H


@dataclass
class EpisodeResult:
    spec: EpisodeSpec
    success: bool
    step_success: np.ndarray  # (steps,) int: 1 passed, 0 failed, -1 never reached
    message: str
    sim_time: float
    wall_time: float
    data: dict  # key -> array (samples first); see recorder.py
    recorded_meshcat: bool = False  # whether this run is the one in the MeshCat recording
    final_positions: dict = field(default_factory=dict)  # object -> xyz at the end (m)
    perturbation: str = ""  # what a perturbation did, and when ("" if none)

    @property
    def seed(self) -> int:
        return self.spec.seed


def advance_episode(simulator, meshcat, end_time: float, resume=None) -> float:
    """Initializes `simulator` and advances it to end_time (or until its monitor stops it),
    recording the MeshCat playback when `meshcat` is given; returns the wall seconds taken.
    When the monitor stops it early, `resume(context)` (if given) may change the context and
    return True to go on."""
    if meshcat is not None:
        meshcat.Delete()
        meshcat.DeleteRecording()
        meshcat.StartRecording(frames_per_second=32, set_visualizations_while_recording=False)
    start = time.perf_counter()
    simulator.Initialize()
    simulator.AdvanceTo(end_time)
    while resume is not None and simulator.get_context().get_time() < end_time and resume(simulator.get_mutable_context()):
        simulator.AdvanceTo(end_time)
    wall = time.perf_counter() - start
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    return wall


def run_episode(rd: RecordDiagram, spec: EpisodeSpec, record_meshcat: bool = False, until: float | None = None,
                perturb: str | None = None) -> EpisodeResult:
    """Simulates one demonstration from a fresh context. Ends when the demonstrator is done
    or fails, or at the scenario's max_episode_time (or `until` seconds, for a partial run).
    `perturb` (replay/perturb.py, drawn from the episode's seed) changes the world once on the way."""
    from hmlfd.replay.perturb import Perturber

    scenario = rd.scenario
    context = rd.diagram.CreateDefaultContext()
    station_context = rd.station.GetMyMutableContextFromRoot(context)
    set_robot_at_home(rd.station, station_context, scenario)
    plant = station_handles(rd.station, scenario).plant
    plant_context = plant.GetMyMutableContextFromRoot(context)
    set_episode_world(plant, plant_context, scenario.task, spec)
    rd.demonstrator.set_episode(rd.demonstrator.GetMyMutableContextFromRoot(context), spec)

    simulator = Simulator(rd.diagram, context)
    perturber = Perturber(perturb, scenario.task, plant, rd.monitor, context, spec.seed) if perturb else None
    demo_context = rd.demonstrator.GetMyContextFromRoot(context)
    status_port = rd.demonstrator.GetOutputPort("status")

    task = scenario.task
    shift_point = container_shift_point(task)
    shift_pending = [any(spec.container_shift) and shift_point is not None]

    def at_shift_point():  # called every physics step: read the plan only while a shift is pending
        if not shift_pending[0]:
            return False
        plan = rd.demonstrator.plan(demo_context)
        return (plan.step, plan.phase) == shift_point

    def monitor(root_context):
        status = status_port.Eval(demo_context)[0]
        if status != 0:
            return EventStatus.ReachedTermination(rd.demonstrator, "demonstrator finished")
        if at_shift_point():
            return EventStatus.ReachedTermination(rd.demonstrator, "the container is to be shifted")
        if perturber is not None and perturber.due(root_context.get_time()):
            return EventStatus.ReachedTermination(rd.monitor, "perturbed")
        return EventStatus.Succeeded()

    def shift_container(root_context):
        if perturber is not None and perturber.apply(root_context):
            return True
        if not at_shift_point():
            return False
        shift_pending[0] = False
        k = shift_point[0]
        container = task.steps[k].into
        offset = kept_inside(plant, plant_context, task, container, np.array([*spec.container_shift, 0.0]))
        inside = [o for o, i in task.standing(k + 1).items() if task.steps[i].target == container]
        for name in (container, *inside):  # together: what is in it stays where it lies
            body = task_body(plant, name)
            X = plant.GetFreeBodyPose(plant_context, body)
            plant.SetFreeBodyPose(plant_context, body, RigidTransform(X.rotation(), X.translation() + offset))
        return True

    simulator.set_monitor(monitor)
    wall = advance_episode(simulator, rd.meshcat if record_meshcat else None,
                           until if until is not None else scenario.max_episode_time, resume=shift_container)

    plan = rd.demonstrator.plan(demo_context)
    step_success = rd.monitor.final_scores(rd.monitor.GetMyContextFromRoot(context))
    names = task.step_names()
    failed = [f"{i + 1} ({names[i]})" for i in range(task.num_steps) if step_success[i] == 0]
    if plan.status == FAILED:
        message = plan.message
    elif plan.status != DONE:
        message = f"stopped at {context.get_time():.0f} s in step {plan.step + 1}"
    elif failed:
        message = f"step predicate failed for step {', '.join(failed)}"
    else:
        message = "ok"
    success = bool(plan.status == DONE and np.all(step_success == 1))
    data = rd.recorder.log(rd.recorder.GetMyContextFromRoot(context)).arrays()
    return EpisodeResult(spec, success, step_success, message, context.get_time(), wall, data,
                         recorded_meshcat=bool(record_meshcat and rd.meshcat is not None),
                         final_positions=object_positions(plant, plant_context, scenario.task),
                         perturbation="" if perturber is None or perturber.record is None else
                         f"{perturber.record.time:.2f} s: {perturber.record.message}")
