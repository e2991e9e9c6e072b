"""The learned controller as Drake systems, driving the real station."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from hmlfd.learning.bundle import load_bundle
from hmlfd.replay.controller import add_learned_controller
from hmlfd.world.station import build_station, set_robot_configuration


def test_controller_system_steps_inside_a_diagram(scenario, tiny_policy):
    bundle = load_bundle(tiny_policy[0])
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    ports = add_learned_controller(builder, bundle)
    for name in ("rgb_left", "rgb_right", "ee_pose", "joints", "gripper"):
        builder.Connect(station.GetOutputPort(name), getattr(ports, name))
    builder.Connect(ports.joint_command, station.GetInputPort("joint_command"))
    builder.Connect(ports.gripper_command, station.GetInputPort("gripper_command"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    set_robot_configuration(station, station.GetMyMutableContextFromRoot(context), scenario, scenario.arm.home,
                            scenario.gripper.max_opening)
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    controller_context = ports.controller.GetMyContextFromRoot(context)
    # initialization holds the robot where it is
    assert np.allclose(ports.joint_command.Eval(controller_context), scenario.arm.home)
    lstm_before = controller_context.get_discrete_state(0).get_value().copy()
    simulator.AdvanceTo(0.55)  # samples at 0, 0.1, ..., 0.5
    state = [controller_context.get_discrete_state(i).get_value() for i in range(4)]
    assert state[3][2] == 6  # samples taken
    assert not np.allclose(state[0], lstm_before)  # the LSTM state advanced
    for port in (ports.joint_command, ports.gripper_command, ports.action_type):
        assert np.all(np.isfinite(port.Eval(controller_context)))
    assert ports.action_type.Eval(controller_context)[0] in (0, 1, 2)
    assert np.all(np.isfinite(station.GetOutputPort("joints").Eval(station.GetMyContextFromRoot(context))))


def test_short_replay_episode_scores_steps_without_a_step_index(scenario, tiny_policy):
    from hmlfd.replay.episode import build_replay_diagram, run_replay_episode

    rd = build_replay_diagram(scenario, load_bundle(tiny_policy[0]))
    result = run_replay_episode(rd, seed=5, until=0.35)
    # half a second cannot pick up the cup: no step reached, none failed, the episode not a success
    assert result.sim_time == pytest.approx(0.35)
    assert list(result.step_success) == [-1] * 6 and not result.success
