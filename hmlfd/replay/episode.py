"""The replay diagram (station + learned controller [+ hierarchy] + TaskMonitor) and one
closed-loop episode, in one of the evaluation's modes:

- `lstm`: the combined LSTM alone drives the arm and the gripper;
- `hierarchical`: the task controller learned from the demonstrations chooses each skill from
  the task state it perceives, and the grasp and place skills carry it out (hierarchy.py);
- `fixed_order`: the same skills in the hand-written stand-in's order and time (the
  demonstrated order, a timer; hierarchy.py), beside the learned controller;
- `scripted`: the demonstrator that recorded the training data (the upper bound), run on the
  record diagram;
- `privileged`: a diagnostic, not a vision result: the same LSTM and action head fed the
  objects' true poses (the station's object_poses) instead of camera features, by a bundle
  trained with `--observation privileged`;
- `bc_rnn`, `act`: the peer learners, robomimic's BC-RNN and LeRobot's ACT trained by their own
  code on the same demonstrations (peers/), fed the same true poses: diagnostics like
  `privileged`. No other mode wires object_poses to a policy.

The episode's object positions come from the same sampler as the demonstrations
(`recording.demonstrator.sample_episode`), so held-out seeds are held-out initial states. The
TaskMonitor, with no step index to read, passes each step the moment its predicate holds, and
the same predicates judge every mode. A learned episode ends when all the task's steps have
passed, when for `hierarchy.stall_time` no new step has passed and no step's predicate has come
to hold or ceased to (counted again from a perturbation, replay/perturb.py), or at
max_episode_time.
"""

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus

from hmlfd.errors import HmlfdError
from hmlfd.learning.bundle import PolicyBundle
from hmlfd.peers.policies import PEER_LIBRARIES
from hmlfd.world.episodes import sample_episode, set_episode_world
from hmlfd.recording.episode import (
    add_task_monitor, advance_episode, build_record_diagram, run_episode)
from hmlfd.world.geometry import POSE_SIZE
from hmlfd.replay.controller import LearnedControllerPorts, add_learned_controller
from hmlfd.replay.perturb import Perturber
from hmlfd.replay.pose_error import ObjectPoseErrorSystem, PoseError
from hmlfd.world.predicates import TaskMonitor, object_positions, step_passed
from hmlfd.world.scenario import Scenario
from hmlfd.world.station import build_station, set_robot_at_home, station_handles

PEER_MODES = tuple(PEER_LIBRARIES)  # the peer learners, each from its library's checkpoint
MODES = ("scripted", "lstm", "hierarchical", "fixed_order", "privileged", *PEER_MODES)
LEARNED_MODES = ("lstm", "hierarchical", "fixed_order", "privileged", *PEER_MODES)
HIERARCHY_MODES = ("hierarchical", "fixed_order")  # the skills' hierarchy: a skill library, no policy bundle
WRIST_DEPTH_PORT = "depth"


@dataclass
class ReplayDiagram:
    scenario: Scenario
    mode: str
    diagram: object
    station: object = None
    controller: LearnedControllerPorts | None = None
    monitor: TaskMonitor | None = None
    hierarchy: object = None  # HierarchicalController in the hierarchy's modes
    record: object = None  # RecordDiagram in scripted mode
    meshcat: object = None
    # DAgger rollouts (replay/dagger.py): the teacher labelling every state, the mixer that lets
    # it drive with probability beta, and the recorder of observations + the teacher's labels
    expert: object = None
    mixer: object = None
    recorder: object = None
    pose_error: object = None  # ObjectPoseErrorSystem, when the privileged diagnostic sees located poses
    locating: object = None  # LocatingErrorMonitor, for a vision policy whose encoder locates objects
    remembering: object = None  # the same over every tick, of the object memory's output (if the policy has one)
    peer: object = None  # PeerPolicySystem in the peers' modes


@dataclass
class ReplayResult:
    seed: int
    mode: str
    success: bool
    step_success: np.ndarray  # one per step: 1 passed, 0 failed (or skipped: TaskMonitor), -1 never reached
    sim_time: float
    wall_time: float
    message: str = ""
    events: list = field(default_factory=list)  # (time, message) of the hierarchy's skills
    final_positions: dict = field(default_factory=dict)  # object -> xyz at the end (m), to see where it went
    data: dict | None = None  # a DAgger rollout's recorder log (observations + the teacher's labels)
    expert_message: str = ""  # a DAgger rollout: the teacher's last word (why it went back, or gave up)
    locating: dict | None = None  # a locating vision policy: its head's closed-loop error (replay/locating.py)
    perturbation: str = ""  # what --perturb did, and when ("" if nothing)
    policy_latency_s: float | None = None  # a peer: the mean seconds its policy took a tick


def add_hierarchy(builder: DiagramBuilder, station, scenario: Scenario, skills: Path, controller: str = "learned"):
    """Adds the HierarchicalController of the skill library `skills`, wired to the station's
    joints, finger opening and wrist depth camera; returns it (its commands are for the caller)."""
    from hmlfd.kinematics.ur10_ik import DrakeIk, Ur10Kinematics
    from hmlfd.replay.hierarchy import hierarchical_controller

    cameras = [c for c in scenario.station.cameras if c.depth_port == WRIST_DEPTH_PORT]
    if not cameras:
        raise HmlfdError(f"the hierarchy needs the wrist depth camera (port {WRIST_DEPTH_PORT!r}) in the scenario")
    camera = cameras[0].config
    h = station_handles(station, scenario)
    kin = Ur10Kinematics.from_plant(h.plant, h.plant.CreateDefaultContext(), h.arm, h.gripper,
                                    scenario.station.gripper.tcp_frame)
    hierarchy = builder.AddNamedSystem("hierarchical_controller", hierarchical_controller(
        skills, scenario.hierarchy, kin, camera, scenario.station.gripper.max_opening,
        DrakeIk(h.plant, h.arm, h.gripper, scenario.station.gripper.tcp_frame), controller))
    _check_skills_match(hierarchy.kit.places, scenario)
    for port in ("joints", "gripper"):
        builder.Connect(station.GetOutputPort(port), hierarchy.GetInputPort(port))
    builder.Connect(station.GetOutputPort(WRIST_DEPTH_PORT), hierarchy.GetInputPort("depth"))
    builder.Connect(station.GetOutputPort(f"{camera.name}_pose"), hierarchy.GetInputPort("depth_camera_pose"))
    return hierarchy


def _check_skills_match(places, scenario: Scenario) -> None:
    scene = {n: scenario.task.model_of(n) for n in (*scenario.task.object_names, *scenario.task.landmark_names)}
    if places.models != scene:
        raise HmlfdError(f"the skill library's places.json was learned in a scene of {_scene(places.models)}, this "
                         f"task's has {_scene(scene)}: learn it from this task's demonstrations (learn_places.py)")


def _scene(models: dict) -> str:
    return ", ".join(f"{n} ({m})" for n, m in models.items())


@dataclass
class PolicyPorts:
    """The learned side of a replay diagram: the commands it gives, and its parts."""

    joint_command: object
    gripper_command: object
    controller: LearnedControllerPorts
    pose_error: object = None  # ObjectPoseErrorSystem between the true poses and the diagnostic


def add_policy(builder: DiagramBuilder, station, scenario: Scenario, mode: str, bundle: PolicyBundle,
               filter_window: int | None = None, pose_error: PoseError | None = None) -> PolicyPorts:
    """Adds the learned controller of `mode` (lstm or privileged), its observation inputs wired
    from `station`, and returns its command outputs for the caller to connect.
    `pose_error` (privileged only) moves the true poses by a perception stage's error first."""
    pose_error = pose_error if pose_error is not None and pose_error.any else None
    if pose_error is not None and mode != "privileged":
        raise HmlfdError(f"a pose error is for the privileged diagnostic, not mode {mode!r}")
    if bundle is None:
        raise HmlfdError(f"mode {mode!r} needs a policy bundle")
    observation = bundle.config.recurrent.observation
    if (mode == "privileged") != (observation == "privileged"):
        wanted = "a privileged bundle (train_policy.py --observation privileged)" if mode == "privileged" else "a vision bundle"
        raise HmlfdError(f"mode {mode!r} needs {wanted}; this bundle's observation is {observation!r}")
    ports = add_learned_controller(builder, bundle, filter_window=filter_window)
    error_system = None
    for name in ("rgb_left", "rgb_right", "object_poses", "ee_pose", "joints", "gripper"):
        if getattr(ports, name) is None:
            continue
        source = station.GetOutputPort(name)
        if name == "object_poses" and pose_error is not None:
            error_system = builder.AddNamedSystem("object_pose_error", ObjectPoseErrorSystem(
                source.size() // POSE_SIZE, pose_error, scenario.recorder.rate_hz))
            builder.Connect(source, error_system.get_input_port())
            source = error_system.get_output_port()
        builder.Connect(source, getattr(ports, name))
    return PolicyPorts(ports.joint_command, ports.gripper_command, ports, pose_error=error_system)


def build_replay_diagram(scenario: Scenario, mode: str, bundle: PolicyBundle | None = None,
                         skills: Path | None = None, meshcat=None, filter_window: int | None = None,
                         pose_error: PoseError | None = None, reactive_teacher: bool = False,
                         peer=None) -> ReplayDiagram:
    """One function wires the closed-loop diagram of each mode (see the module's docstring).
    `filter_window` overrides the bundle's moving-average window (1: no filter); `pose_error`
    gives the privileged diagnostic located poses instead of true ones (replay/pose_error.py);
    `reactive_teacher` makes the scripted mode the teacher that answers from any state, judged by
    the predicates alone (for perturbed episodes); `peer` is the peers' modes' policy
    (peers/policies.py `load_peer_policy`)."""
    if mode not in MODES:
        raise HmlfdError(f"unknown replay mode {mode!r} (choose from {', '.join(MODES)})")
    if mode == "scripted":
        rd = build_record_diagram(scenario, meshcat, expert=reactive_teacher, steps_from_teacher=not reactive_teacher)
        return ReplayDiagram(scenario, mode, rd.diagram, rd.station, monitor=rd.monitor, record=rd, meshcat=meshcat)
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario, meshcat))
    if mode in HIERARCHY_MODES:
        if skills is None:
            raise HmlfdError(f"mode {mode!r} needs a skill library (--skills)")
        hierarchy = add_hierarchy(builder, station, scenario, skills, "learned" if mode == "hierarchical" else "fixed")
        for port in ("joint_command", "gripper_command"):
            builder.Connect(hierarchy.GetOutputPort(port), station.GetInputPort(port))
        monitor = add_task_monitor(builder, station, scenario)
        diagram = builder.Build()
        diagram.set_name(f"replay_{mode}")
        return ReplayDiagram(scenario, mode, diagram, station, None, monitor, hierarchy, meshcat=meshcat)
    if mode in PEER_MODES:
        system = add_peer(builder, station, scenario, mode, peer)
        monitor = add_task_monitor(builder, station, scenario)
        diagram = builder.Build()
        diagram.set_name(f"replay_{mode}")
        return ReplayDiagram(scenario, mode, diagram, station, None, monitor, meshcat=meshcat, peer=system)
    policy = add_policy(builder, station, scenario, mode, bundle, filter_window, pose_error)
    builder.Connect(policy.joint_command, station.GetInputPort("joint_command"))
    builder.Connect(policy.gripper_command, station.GetInputPort("gripper_command"))
    ports = policy.controller
    monitor = add_task_monitor(builder, station, scenario)
    locating, remembering = add_locating_monitors(builder, station, scenario, bundle, ports)
    diagram = builder.Build()
    diagram.set_name(f"replay_{mode}")
    return ReplayDiagram(scenario, mode, diagram, station, ports, monitor, meshcat=meshcat,
                         pose_error=policy.pose_error, locating=locating, remembering=remembering)


def add_peer(builder: DiagramBuilder, station, scenario: Scenario, mode: str, peer):
    """Adds the PeerPolicySystem of `peer` (the mode's loaded policy), fed the station's true
    object poses and robot state, driving the station's joints and gripper; returns it."""
    from hmlfd.peers.observation import PeerObservation
    from hmlfd.peers.system import PeerPolicySystem

    if peer is None:
        raise HmlfdError(f"mode {mode!r} needs its peer's trained policy (evaluate_policy.py --{mode.replace('_', '-')} DIR)")
    system = builder.AddNamedSystem(f"{mode}_policy", PeerPolicySystem(peer, PeerObservation(scenario),
                                                                     scenario.recorder.rate_hz))
    for name in ("object_poses", "ee_pose", "joints", "gripper"):
        builder.Connect(station.GetOutputPort(name), system.GetInputPort(name))
    for name in ("joint_command", "gripper_command"):
        builder.Connect(system.GetOutputPort(name), station.GetInputPort(name))
    return system


def add_locating_monitors(builder: DiagramBuilder, station, scenario: Scenario, bundle: PolicyBundle,
                          ports: LearnedControllerPorts):
    """For a vision bundle whose encoder locates objects: the LocatingErrorMonitor that scores
    the head against the station's true poses (the judge's side, as the TaskMonitor; it feeds
    nothing to the policy), and for one with an object memory a second that scores what the
    memory gives the LSTM at every tick. None where there is nothing to score."""
    from hmlfd.world.geometry import left_camera_in_tcp
    from hmlfd.replay.locating import LocatingErrorMonitor

    rc = bundle.config.recurrent
    if rc.observation != "vision" or not rc.located:
        return None, None
    _, tan_half_fov = left_camera_in_tcp(scenario)

    def add(name, features, every_tick):
        monitor = builder.AddNamedSystem(name, LocatingErrorMonitor(
            rc.located, rc.camera, tan_half_fov, 1.0 / scenario.recorder.rate_hz, every_tick, rc.objects))
        builder.Connect(features, monitor.GetInputPort("features"))
        builder.Connect(station.GetOutputPort("ee_pose"), monitor.GetInputPort("ee_pose"))
        builder.Connect(station.GetOutputPort("object_poses"), monitor.GetInputPort("object_poses"))
        return monitor

    return (add("locating_monitor", ports.encoder.GetOutputPort("features"), False),
            add("remembering_monitor", ports.memory.GetOutputPort("features"), True) if rc.memory else None)


def run_replay_episode(rd: ReplayDiagram, seed: int, until: float | None = None,
                       record_meshcat: bool = False, beta: float = 0.0, perturb: str | None = None) -> ReplayResult:
    """Simulates one episode from the initial state of `seed` in the diagram's mode (in a DAgger
    rollout diagram, the teacher drives with probability `beta`), perturbed by `perturb`
    (replay/perturb.py) if given."""
    scenario = rd.scenario
    spec = replace(sample_episode(scenario, seed), container_shift=(0.0, 0.0))  # a recording knob: replay is the plain task
    end_time = until if until is not None else scenario.max_episode_time
    if rd.mode == "scripted":
        r = run_episode(rd.record, spec, record_meshcat=record_meshcat, until=end_time, perturb=perturb)
        return ReplayResult(seed, rd.mode, r.success, r.step_success, r.sim_time, r.wall_time,
                            "" if r.success else r.message, final_positions=r.final_positions,
                            perturbation=r.perturbation)
    context = rd.diagram.CreateDefaultContext()
    set_robot_at_home(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario)
    plant = station_handles(rd.station, scenario).plant
    plant_context = plant.GetMyMutableContextFromRoot(context)
    set_episode_world(plant, plant_context, scenario.task, spec)
    if rd.expert is not None:
        rd.expert.set_episode(rd.expert.GetMyMutableContextFromRoot(context), spec)
        rd.mixer.set_episode(rd.mixer.GetMyMutableContextFromRoot(context), seed, beta)
    if rd.pose_error is not None:
        rd.pose_error.set_episode(rd.pose_error.GetMyMutableContextFromRoot(context), seed)
    if rd.peer is not None:
        rd.peer.set_episode(rd.peer.GetMyMutableContextFromRoot(context), seed)
    simulator = Simulator(rd.diagram, context)
    perturber = Perturber(perturb, scenario.task, plant, rd.monitor, context, seed) if perturb else None
    monitor_context = rd.monitor.GetMyContextFromRoot(context)
    scores = rd.monitor.GetOutputPort("step_success")
    # the runner's own bookkeeping, not system state
    progress = {"passed": 0, "since": 0.0, "next_look": 0.0, "holding": ()}
    stall = scenario.hierarchy.stall_time
    expert_context = rd.expert.GetMyContextFromRoot(context) if rd.expert is not None else None

    def watch(root_context):
        if root_context.get_time() < progress["next_look"]:  # called every physics step: stay cheap
            return EventStatus.Succeeded()
        progress["next_look"] = root_context.get_time() + rd.monitor.period / 2
        s = scores.Eval(monitor_context)
        passed = int(np.sum(s == 1))
        if passed == scenario.task.num_steps:
            return EventStatus.ReachedTermination(rd.monitor, "all steps passed")
        if rd.expert is not None and rd.expert.GetOutputPort("status").Eval(expert_context)[0] != 0:
            return EventStatus.ReachedTermination(rd.expert, "the teacher finished or gave up")
        t = root_context.get_time()
        if perturber is not None and perturber.due(t):
            return EventStatus.ReachedTermination(rd.monitor, "perturbed")
        # progress: a new step passed, or the world changed in a way the task's steps tell (an
        # object lifted or set down), as a recovery that does some steps again does
        poses = rd.monitor.poses(monitor_context)
        holding = tuple(step_passed(scenario.task, k, poses) for k in range(scenario.task.num_steps))
        if passed > progress["passed"] or holding != progress["holding"]:
            progress.update(passed=passed, since=t, holding=holding)
        elif t - progress["since"] > stall:
            return EventStatus.ReachedTermination(rd.monitor, "stalled")
        return EventStatus.Succeeded()

    simulator.set_monitor(watch)
    def perturb_now(root_context) -> bool:
        applied = perturber.apply(root_context)
        if applied:  # the world changed: the stall clock starts again
            progress["since"] = root_context.get_time()
        return applied

    wall = advance_episode(simulator, rd.meshcat if record_meshcat else None, end_time,
                           resume=perturb_now if perturber is not None else None)
    step_success = rd.monitor.final_scores(monitor_context)
    success = bool(np.all(step_success == 1) and len(step_success) == scenario.task.num_steps)
    t = context.get_time()
    if success:
        message = ""
    elif t - progress["since"] > stall:
        message = f"nothing the steps tell changed for {stall:.0f} s after step {progress['passed']}"
    else:
        message = f"stopped at {t:.0f} s after step {progress['passed']}"
    events = (list(rd.hierarchy.state(rd.hierarchy.GetMyContextFromRoot(context)).events)
              if rd.hierarchy is not None else [])
    data = expert_message = None
    if rd.recorder is not None:
        data = rd.recorder.log(rd.recorder.GetMyContextFromRoot(context)).arrays()
        expert_message = rd.expert.plan(expert_context).message
    locating = rd.locating.summary(rd.locating.GetMyContextFromRoot(context)) if rd.locating is not None else None
    if rd.remembering is not None:  # the memory, every tick: "cup_remembered", ...
        locating.update({f"{name}_remembered": v for name, v in
                         rd.remembering.summary(rd.remembering.GetMyContextFromRoot(context)).items()})
    latency = rd.peer.latency(rd.peer.GetMyContextFromRoot(context))[1] if rd.peer is not None else None
    return ReplayResult(seed, rd.mode, success, step_success, t, wall, message, events,
                        object_positions(plant, plant_context, scenario.task), data, expert_message or "", locating,
                        _perturbation_text(perturber), latency)


def _perturbation_text(perturber) -> str:
    record = None if perturber is None else perturber.record
    return "" if record is None else f"{record.time:.2f} s: {record.message}"

