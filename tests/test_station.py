"""The station diagram built from the real scenario: ports, control, cameras, models."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from hmlfd.world.models import load_grasp_points
from hmlfd.world.station import build_station, set_robot_configuration, station_handles


@pytest.fixture(scope="module")
def station(scenario):
    return build_station(scenario)


def test_ports_are_named_as_in_the_design(station):
    inputs = {station.get_input_port(i).get_name() for i in range(station.num_input_ports())}
    outputs = {station.get_output_port(i).get_name() for i in range(station.num_output_ports())}
    assert inputs == {"joint_command", "gripper_command"}
    assert {"joints", "gripper", "ee_pose", "rgb_left", "rgb_right", "depth", "body_poses"} <= outputs


def test_arm_tracks_command_and_gripper_opens_and_closes(station, scenario):
    context = station.CreateDefaultContext()
    set_robot_configuration(station, context, scenario, scenario.arm.home, 0.1)
    target = np.array(scenario.arm.home) + np.array([0.2, -0.1, 0.1, 0.0, 0.1, 0.3])
    station.GetInputPort("joint_command").FixValue(context, target)
    station.GetInputPort("gripper_command").FixValue(context, [0.02])
    Simulator(station, context).AdvanceTo(1.5)
    assert np.abs(station.GetOutputPort("joints").Eval(context) - target).max() < 5e-3
    assert abs(station.GetOutputPort("gripper").Eval(context)[0] - 0.02) < 2e-3
    pose = station.GetOutputPort("ee_pose").Eval(context)
    assert pose.shape == (7,) and abs(np.linalg.norm(pose[3:]) - 1) < 1e-9


def test_wrist_cameras_render_the_scene(station, scenario):
    context = station.CreateDefaultContext()
    set_robot_configuration(station, context, scenario, scenario.arm.home, 0.1)
    h = station_handles(station, scenario)
    plant_context = station.GetMutableSubsystemContext(h.plant, context)
    h.plant.SetFreeBodyPose(plant_context, h.plant.GetBodyByName("cup"), RigidTransform([0.49, 0.16, 0.0]))
    rgb = station.GetOutputPort("rgb_left").Eval(context).data
    depth = station.GetOutputPort("depth").Eval(context).data
    assert rgb.shape == (128, 128, 4) and rgb.dtype == np.uint8
    assert depth.shape == (128, 128, 1) and depth.dtype == np.float32
    # at home the depth camera is 0.5 m above the table; the 0.1 m cup under it is nearer
    centre = depth[40:88, 40:88, 0]
    assert abs(np.max(centre) - 0.50) < 0.01 and abs(np.min(centre) - 0.40) < 0.01
    assert rgb[..., :3].std() > 5


def test_grasp_points_are_declared_for_each_graspable_object():
    for name in ("cup", "nut"):
        points = load_grasp_points(name)
        pairs = points.pairs()
        assert pairs.shape[1:] == (2, 3) and len(pairs) >= 3
        assert points.cube_size > 0
        # each pair straddles the object's axis, at one height
        assert np.allclose(pairs[:, 0, :2], -pairs[:, 1, :2]) and np.allclose(pairs[:, 0, 2], pairs[:, 1, 2])
