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
    set_robot_configuration(station, context, scenario, scenario.station.arm.home, 0.1)
    target = np.array(scenario.station.arm.home) + np.array([0.2, -0.1, 0.1, 0.0, 0.1, 0.3])
    station.GetInputPort("joint_command").FixValue(context, target)
    station.GetInputPort("gripper_command").FixValue(context, [0.02])
    Simulator(station, context).AdvanceTo(1.5)
    assert np.abs(station.GetOutputPort("joints").Eval(context) - target).max() < 5e-3
    assert abs(station.GetOutputPort("gripper").Eval(context)[0] - 0.02) < 2e-3
    pose = station.GetOutputPort("ee_pose").Eval(context)
    assert pose.shape == (7,) and abs(np.linalg.norm(pose[3:]) - 1) < 1e-9


def test_wrist_cameras_render_the_scene(station, scenario):
    context = station.CreateDefaultContext()
    set_robot_configuration(station, context, scenario, scenario.station.arm.home, 0.1)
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


def test_render_scene_shows_what_the_plant_scene_graph_would(scenario):
    """The cameras render from a copy of the plant's perception geometry (see add_render_scene).
    The same camera on a renderer of the plant's own SceneGraph, after the arm and the cup have
    moved, must see the same image, pixel for pixel."""
    from pydrake.geometry import ColorRenderCamera, MakeRenderEngineVtk, RenderCameraCore, RenderEngineVtkParams

    station = build_station(scenario)
    h = station_handles(station, scenario)
    h.scene_graph.AddRenderer("direct", MakeRenderEngineVtk(RenderEngineVtkParams()))
    config = next(c.config for c in scenario.station.cameras if c.rgb_port == "rgb_left")
    frame = h.plant.GetFrameByName("rg2_base", h.gripper)
    context = station.CreateDefaultContext()
    q = np.array(scenario.station.arm.home) + [0.3, 0.2, -0.2, 0.1, 0.2, 0.5]
    set_robot_configuration(station, context, scenario, q, 0.05)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    h.plant.SetFreeBodyPose(plant_context, h.plant.GetBodyByName("cup"), RigidTransform([0.55, 0.05, 0.0]))
    station.GetInputPort("joint_command").FixValue(context, q + 0.2)
    station.GetInputPort("gripper_command").FixValue(context, [0.09])
    Simulator(station, context).AdvanceTo(0.3)  # the arm and the fingers move under their commands
    mirrored = station.GetOutputPort("rgb_left").Eval(context).data
    assert mirrored[..., :3].std() > 5
    query = h.scene_graph.get_query_output_port().Eval(h.scene_graph.GetMyContextFromRoot(context))
    X_WB = h.plant.EvalBodyPoseInWorld(plant_context, frame.body())
    X_WC = X_WB @ frame.GetFixedPoseInBodyFrame() @ config.X_PB.GetDeterministicValue()
    assert np.allclose(station.GetOutputPort("wrist_left_pose").Eval(context).GetAsMatrix4(),
                       X_WC.GetAsMatrix4())
    core = config.MakeCameras()[0].core()
    camera = ColorRenderCamera(RenderCameraCore("direct", core.intrinsics(), core.clipping(),
                                                core.sensor_pose_in_camera_body()), False)
    direct = query.RenderColorImage(camera, h.scene_graph.world_frame_id(), X_WC @ core.sensor_pose_in_camera_body())
    assert np.array_equal(mirrored, direct.data)


def test_grasp_points_are_declared_for_each_graspable_object():
    for name in ("cup", "nut"):
        points = load_grasp_points(name)
        pairs = points.pairs()
        assert pairs.shape[1:] == (2, 3) and len(pairs) >= 3
        assert points.cube_size > 0
        # each pair straddles the object's axis, at one height
        assert np.allclose(pairs[:, 0, :2], -pairs[:, 1, :2]) and np.allclose(pairs[:, 0, 2], pairs[:, 1, 2])


@pytest.mark.parametrize("frame, says", [
    ("nowhere", "camera 'wrist_left': no frame named 'nowhere'"),
    ("rg2::nowhere", "camera 'wrist_left': model instance 'rg2' has no frame named 'nowhere'"),
    ("nobody::rg2_base", "camera 'wrist_left': no model instance named 'nobody' (in 'nobody::rg2_base')"),
])
def test_a_camera_on_a_frame_the_plant_lacks_says_which(scenario, frame, says):
    import copy

    from hmlfd.errors import HmlfdError

    bad = copy.deepcopy(scenario)
    bad.station.cameras[0].config.X_PB.base_frame = frame
    with pytest.raises(HmlfdError) as e:
        build_station(bad)
    assert str(e.value) == says
