"""The replay diagram (station + learned controller + TaskMonitor) and one closed-loop episode.

The episode's object positions come from the same sampler as the demonstrations
(`recording.demonstrator.sample_episode`), so held-out seeds are held-out initial states. The
TaskMonitor, with no step index to read, passes each step the moment its predicate holds.
"""

from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus

from hmlfd.learning.bundle import PolicyBundle
from hmlfd.recording.demonstrator import sample_episode
from hmlfd.recording.episode import advance_episode, initial_object_poses
from hmlfd.replay.controller import LearnedControllerPorts, add_learned_controller
from hmlfd.world.predicates import NUM_STEPS, TaskMonitor
from hmlfd.world.scenario import Scenario
from hmlfd.world.station import build_station, set_robot_configuration, station_handles


@dataclass
class ReplayDiagram:
    scenario: Scenario
    diagram: object
    station: object
    controller: LearnedControllerPorts
    monitor: TaskMonitor
    meshcat: object = None


@dataclass
class ReplayResult:
    seed: int
    success: bool
    step_success: np.ndarray  # (6,) 1 passed, -1 never reached
    sim_time: float
    wall_time: float


def build_replay_diagram(scenario: Scenario, bundle: PolicyBundle, meshcat=None) -> ReplayDiagram:
    """One function wires the closed-loop diagram: the learned controller drives the station."""
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario, meshcat))
    ports = add_learned_controller(builder, bundle)
    for name in ("rgb_left", "rgb_right", "ee_pose", "joints", "gripper"):
        builder.Connect(station.GetOutputPort(name), getattr(ports, name))
    builder.Connect(ports.joint_command, station.GetInputPort("joint_command"))
    builder.Connect(ports.gripper_command, station.GetInputPort("gripper_command"))
    h = station_handles(station, scenario)
    tcp = h.plant.GetFrameByName(scenario.gripper.tcp_frame, h.gripper)
    monitor = builder.AddNamedSystem(
        "task_monitor", TaskMonitor(h.plant, scenario.task, tcp.body().index(), tcp.GetFixedPoseInBodyFrame()))
    builder.Connect(station.GetOutputPort("body_poses"), monitor.GetInputPort("body_poses"))
    diagram = builder.Build()
    diagram.set_name("replay_policy")
    return ReplayDiagram(scenario, diagram, station, ports, monitor, meshcat)


def run_replay_episode(rd: ReplayDiagram, seed: int, until: float | None = None,
                       record_meshcat: bool = False) -> ReplayResult:
    """Simulates one episode from the initial state of `seed`; ends when all six steps have
    passed or at the scenario's max_episode_time (or `until`)."""
    scenario = rd.scenario
    spec = sample_episode(scenario, seed)
    context = rd.diagram.CreateDefaultContext()
    set_robot_configuration(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario,
                            scenario.arm.home, scenario.gripper.max_opening)
    plant = station_handles(rd.station, scenario).plant
    plant_context = plant.GetMyMutableContextFromRoot(context)
    for name, X in initial_object_poses(spec).items():
        plant.SetFreeBodyPose(plant_context, plant.GetBodyByName(name), X)
    simulator = Simulator(rd.diagram, context)
    monitor_context = rd.monitor.GetMyContextFromRoot(context)
    scores = rd.monitor.GetOutputPort("step_success")

    def all_passed(root_context):
        if np.all(scores.Eval(monitor_context) == 1):
            return EventStatus.ReachedTermination(rd.monitor, "all steps passed")
        return EventStatus.Succeeded()

    simulator.set_monitor(all_passed)
    wall = advance_episode(simulator, rd.meshcat if record_meshcat else None,
                           until if until is not None else scenario.max_episode_time)
    step_success = rd.monitor.final_scores(monitor_context)
    return ReplayResult(seed, bool(np.all(step_success == 1) and len(step_success) == NUM_STEPS), step_success,
                        context.get_time(), wall)
