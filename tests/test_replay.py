"""The learned controller as Drake systems, driving the real station."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from hmlfd.learning.bundle import load_bundle
from hmlfd.replay.controller import add_learned_controller
from hmlfd.world.station import build_station, set_robot_at_home, set_robot_configuration, station_handles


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
    set_robot_at_home(station, station.GetMyMutableContextFromRoot(context), scenario)
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    controller_context = ports.controller.GetMyContextFromRoot(context)
    # initialization holds the robot where it is
    assert np.allclose(ports.joint_command.Eval(controller_context), scenario.station.arm.home)
    lstm_before = controller_context.get_discrete_state(0).get_value().copy()
    simulator.AdvanceTo(0.55)  # samples at 0, 0.1, ..., 0.5
    assert ports.controller.samples_taken(controller_context) == 6
    assert not np.allclose(controller_context.get_discrete_state(0).get_value(), lstm_before)  # the LSTM state advanced
    for port in (ports.joint_command, ports.gripper_command, ports.action_type):
        assert np.all(np.isfinite(port.Eval(controller_context)))
    assert np.all(np.isfinite(station.GetOutputPort("joints").Eval(station.GetMyContextFromRoot(context))))


def test_a_replay_diagrams_monitor_scores_steps_by_their_predicates(scenario, tiny_policy):
    """A learned policy announces no steps: the replay diagram's monitor passes the next step
    the moment its predicate holds. With the cup put between the open fingers high above the
    table at the start, step 1 (the cup held and lifted) passes at the first update and nothing
    after it; with the cup where the episode put it, no step passes. The episode runner stops
    at the time it is given."""
    from hmlfd.replay.episode import build_replay_diagram, run_replay_episode

    rd = build_replay_diagram(scenario, "lstm", load_bundle(tiny_policy[0]))
    assert not rd.monitor.GetInputPort("step_index").HasValue(rd.monitor.GetMyContextFromRoot(
        rd.diagram.CreateDefaultContext()))
    result = run_replay_episode(rd, seed=5, until=0.35)
    assert result.sim_time == pytest.approx(0.35) and list(result.step_success) == [-1] * 6 and not result.success
    context = rd.diagram.CreateDefaultContext()
    set_robot_at_home(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario)
    h = station_handles(rd.station, scenario)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    X_tcp = h.plant.CalcRelativeTransform(plant_context, h.plant.world_frame(),
                                          h.plant.GetFrameByName(scenario.station.gripper.tcp_frame, h.gripper))
    assert X_tcp.translation()[2] > scenario.task.lifted_height
    h.plant.SetFreeBodyPose(plant_context, h.plant.GetBodyByName("cup"), X_tcp)
    Simulator(rd.diagram, context).AdvanceTo(0.15)
    scores = rd.monitor.GetOutputPort("step_success").Eval(rd.monitor.GetMyContextFromRoot(context))
    assert scores.tolist() == [1, -1, -1, -1, -1, -1]


def test_the_task_controller_starts_the_grasp_skill_of_the_first_pick_and_it_lifts_the_nut(scenario, tiny_nut_skill,
                                                                                          tmp_path):
    """The controller in a diagram of its own, the arm hovering over a nut: from the task state
    it perceives (nothing placed, nothing held) the learned decisions say "pick 0", the nut's
    grasp skill takes over at once (no clock starts it), looks, grasps the located nut and lifts
    it; the pick step passes by its predicate, and the place skill takes over."""
    from pydrake.math import RigidTransform, RotationMatrix

    from conftest import hierarchy_in_a_diagram, nut_place_library
    from hmlfd.replay.skill_kit import IDLE, SKILL
    from hmlfd.world.models import task_body
    from hmlfd.world.predicates import step_passed

    library = nut_place_library(tiny_nut_skill[0], tmp_path / "library")
    nut_xy = [0.55, 0.40]
    X_hover = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [*nut_xy, 0.30])
    rig = hierarchy_in_a_diagram(scenario, library, X_hover, scenario.station.gripper.max_opening)
    diagram, context, switch, h = rig.diagram, rig.context, rig.controller, rig.handles
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    h.plant.SetFreeBodyPose(plant_context, task_body(h.plant, "nut"), RigidTransform([*nut_xy, 0.0]))
    h.plant.SetFreeBodyPose(plant_context, task_body(h.plant, "cup"), RigidTransform([0.65, -0.1, 0.0]))
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    switch_context = switch.GetMyContextFromRoot(context)
    simulator.AdvanceTo(0.05)
    st = switch.state(switch_context)
    assert st.mode == SKILL and st.place == 0 and not st.placing
    assert st.events[0][1] == "pick 1 (nut): skill takes over (decided pick 0: the places that hold [0])"
    lifted = False
    for _ in range(150):  # search, view, approach, descend, close, lift: at most 15 s
        simulator.AdvanceTo(context.get_time() + 0.1)
        assert np.all(np.isfinite(switch.GetOutputPort("joint_command").Eval(switch_context)))
        st = switch.state(switch_context)
        if st.held == "nut":
            lifted = True
            break
        assert st.mode in (IDLE, SKILL)
    assert lifted, [m for _, m in st.events]
    poses = {name: h.plant.EvalBodyPoseInWorld(plant_context, task_body(h.plant, name)) for name in ("cup", "nut")}
    poses["tcp"] = rig.kinematics.tcp_pose(h.plant.GetPositions(plant_context, h.arm))
    assert step_passed(scenario.task, 2, poses)  # task 2's step 3, "pick nut": held, lifted off the table
    assert st.mode == SKILL and st.placing and st.events[-1][1] == "place 1 (nut, world frame): skill takes over"


def test_short_hierarchical_episode(scenario, tiny_nut_skill, tmp_path):
    from conftest import nut_place_library
    from hmlfd.replay.episode import build_replay_diagram, run_replay_episode

    library = nut_place_library(tiny_nut_skill[0], tmp_path / "library")
    for mode in ("hierarchical", "fixed_order"):
        rd = build_replay_diagram(scenario, mode, skills=library)
        result = run_replay_episode(rd, seed=5, until=1.0)
        assert result.mode == mode and result.sim_time == pytest.approx(1.0)
        assert not result.success and len(result.step_success) == 6
    assert result.events == []  # the stand-in's timer has not started its first grasp yet


def test_hierarchical_controller_is_the_replay_hierarchy_as_one_system(scenario, tiny_nut_skill, tmp_path):
    """HierarchicalController, wired to the station as a diagram of your own would wire it, gives
    the same commands as the replay diagram's hierarchical mode from the same state, and reports
    what it does (mode)."""
    from conftest import nut_place_library
    from hmlfd.errors import HmlfdError
    from hmlfd.kinematics.ur10_ik import DrakeIk, Ur10Kinematics
    from hmlfd.replay.episode import WRIST_DEPTH_PORT, build_replay_diagram
    from hmlfd.replay.hierarchy import HIERARCHICAL_INPUTS, HIERARCHICAL_OUTPUTS, hierarchical_controller
    from hmlfd.replay.skill_kit import SKILL
    from hmlfd.world.station import station_handles

    library = nut_place_library(tiny_nut_skill[0], tmp_path / "library")
    depth_camera = next(c.config for c in scenario.station.cameras if c.depth_port == WRIST_DEPTH_PORT)
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    h = station_handles(station, scenario)
    kinematics = Ur10Kinematics.from_plant(h.plant, h.plant.CreateDefaultContext(), h.arm, h.gripper,
                                           scenario.station.gripper.tcp_frame)
    controller = builder.AddSystem(hierarchical_controller(
        library, scenario.hierarchy, kinematics, depth_camera, scenario.station.gripper.max_opening,
        DrakeIk(h.plant, h.arm, h.gripper, scenario.station.gripper.tcp_frame)))
    assert [controller.get_input_port(i).get_name() for i in range(controller.num_input_ports())] == list(HIERARCHICAL_INPUTS)
    assert [controller.get_output_port(i).get_name() for i in range(controller.num_output_ports())] == list(HIERARCHICAL_OUTPUTS)
    sources = {"depth": WRIST_DEPTH_PORT, "depth_camera_pose": f"{depth_camera.name}_pose"}
    for port in HIERARCHICAL_INPUTS:
        builder.Connect(station.GetOutputPort(sources.get(port, port)), controller.GetInputPort(port))
    for port in ("joint_command", "gripper_command"):
        builder.Connect(controller.GetOutputPort(port), station.GetInputPort(port))
    diagram = builder.Build()
    replay = build_replay_diagram(scenario, "hierarchical", skills=library)
    commands = []
    for d, st in ((diagram, station), (replay.diagram, replay.station)):
        context = d.CreateDefaultContext()
        set_robot_at_home(st, st.GetMyMutableContextFromRoot(context), scenario)
        Simulator(d, context).AdvanceTo(0.35)
        station_context = st.GetMyContextFromRoot(context)
        commands.append(np.concatenate([st.GetInputPort(p).Eval(station_context) for p in ("joint_command", "gripper_command")]))
        if d is diagram:
            mode = controller.GetOutputPort("mode").Eval(controller.GetMyContextFromRoot(context))
            assert mode[0] == SKILL == controller.state(controller.GetMyContextFromRoot(context)).mode
    assert np.all(np.isfinite(commands[0])) and np.allclose(commands[0], commands[1], atol=1e-9)
    with pytest.raises(HmlfdError, match="is learned or fixed"):
        hierarchical_controller(library, scenario.hierarchy, kinematics, depth_camera,
                                scenario.station.gripper.max_opening, controller="by heart")


def test_locating_monitor_scores_the_head_against_the_true_poses(scenario):
    """LocatingErrorMonitor: a head that puts the cup 1 cm to the camera's right of where it is,
    20 cm ahead, scores 1 cm of error and 1 cm of bias at every tick; the nut, behind the camera,
    is never scored."""
    from pydrake.math import RigidTransform, RollPitchYaw

    from hmlfd.learning.encoder import FEATURES
    from hmlfd.world.geometry import left_camera_in_tcp, object_locations
    from hmlfd.replay.locating import LocatingErrorMonitor

    X_TcpCamera, tan_half_fov = left_camera_in_tcp(scenario)
    X_WTcp = RigidTransform(RollPitchYaw(np.pi, 0.0, 0.3), [0.6, 0.1, 0.5])
    X_WCamera = X_WTcp @ X_TcpCamera
    ee_pose = np.concatenate([X_WTcp.translation(), X_WTcp.rotation().ToQuaternion().wxyz()])
    cup = X_WCamera @ np.array([0.0, 0.0, 0.2])
    nut = X_WCamera @ np.array([0.0, 0.0, -0.3])
    poses = np.concatenate([cup, [1, 0, 0, 0], nut, [1, 0, 0, 0]])
    truth, seen = object_locations(ee_pose[None], poses[None], X_TcpCamera, tan_half_fov)
    assert list(seen[0]) == [True, False]
    located_camera = truth[0] + [0.01, 0.0, 0.0]
    located_tcp = [X_TcpCamera @ p for p in located_camera]
    features = np.concatenate([np.zeros(FEATURES), *located_tcp, [5.0, -5.0]])
    monitor = LocatingErrorMonitor(2, X_TcpCamera.GetAsMatrix4().ravel(), tan_half_fov)
    context = monitor.CreateDefaultContext()
    for port, value in (("features", features), ("ee_pose", ee_pose), ("object_poses", poses)):
        monitor.GetInputPort(port).FixValue(context, value)
    Simulator(monitor, context).AdvanceTo(0.25)  # ticks at 0, 0.1 and 0.2 s
    summary = monitor.summary(context)
    assert summary["cup"] == {"ticks_seen": 3, "ticks_near": 3, "error_cm": 1.0, "near_error_cm": 1.0,
                              "near_bias_cm": 1.0}
    assert summary["nut"] == {"ticks_seen": 0, "ticks_near": 0, "error_cm": None, "near_error_cm": None,
                              "near_bias_cm": None}


def test_replay_modes_need_their_inputs(scenario, tiny_policy, tmp_path):
    from hmlfd.errors import HmlfdError
    from hmlfd.replay.episode import build_replay_diagram

    with pytest.raises(HmlfdError, match="unknown replay mode"):
        build_replay_diagram(scenario, "dreaming")
    with pytest.raises(HmlfdError, match="needs a policy bundle"):
        build_replay_diagram(scenario, "lstm")
    with pytest.raises(HmlfdError, match="needs a skill library"):
        build_replay_diagram(scenario, "hierarchical")
    with pytest.raises(HmlfdError, match="no place skills in this library"):
        build_replay_diagram(scenario, "fixed_order", skills=tmp_path)


def test_support_height_is_the_table_top_even_near_its_edge(scenario):
    """The wrist depth camera, 45 cm over the table's edge, sees the table top; points far below
    (the legs and sides an oblique view catches) must not pull the support estimate down."""
    from pydrake.math import RigidTransform, RotationMatrix

    from hmlfd.grasping.labels import depth_points
    from hmlfd.kinematics.ur10_ik import Ur10Kinematics
    from hmlfd.replay.episode import WRIST_DEPTH_PORT
    from hmlfd.replay.wrist_depth import support_height
    from hmlfd.world.station import station_handles

    station = build_station(scenario)
    h = station_handles(station, scenario)
    kin = Ur10Kinematics.from_plant(h.plant, h.plant.CreateDefaultContext(), h.arm, h.gripper,
                                    scenario.station.gripper.tcp_frame)
    q = kin.solve(RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.5, -0.62, 0.45]), scenario.station.arm.home).q
    context = station.CreateDefaultContext()
    set_robot_configuration(station, context, scenario, q, scenario.station.gripper.max_opening)
    camera = next(c.config for c in scenario.station.cameras if c.depth_port == WRIST_DEPTH_PORT)
    K = np.array(camera.MakeCameras()[1].core().intrinsics().intrinsic_matrix())
    depth = np.asarray(station.GetOutputPort(WRIST_DEPTH_PORT).Eval(context).data, float)[..., 0]
    X_WC = station.GetOutputPort(f"{camera.name}_pose").Eval(context)
    seen = np.isfinite(depth.ravel())
    assert 0.2 < seen.mean() < 0.95  # part table, part the void beyond its edge
    points = depth_points(np.where(np.isfinite(depth), depth, 0.0), X_WC.GetAsMatrix4(), K)[seen]
    assert abs(support_height(points)) < 0.005
    clutter = np.column_stack([points[:len(points) // 10, :2], np.linspace(-0.75, -0.3, len(points) // 10)])
    with_clutter = np.vstack([points, clutter])
    assert abs(support_height(with_clutter)) < 0.005
    assert np.percentile(with_clutter[:, 2], 2) < -0.3  # what the old estimate (2nd percentile) read


def test_the_offset_filter_averages_offsets_and_adds_the_joints_of_now(scenario, two_demos, tmp_path):
    """A chunk-1 offset policy's §5.3 filter: the command at tick k is the arm's joints at k plus
    the mean of the last 10 predicted offsets ('stay here' zeros before the first), not the mean
    of 10 targets, each an offset from a joint position the arm has left (that put the command
    half a window behind a moving arm: measured, it crept). The arm moves 10 mrad a tick here,
    so the two differ by up to 45 mrad."""
    import torch

    from conftest import tiny_recipe
    from hmlfd.learning.robot_state import state_vector
    from hmlfd.learning.train_policy import train_policy
    from hmlfd.replay.controller import CombinedLstmControllerSystem

    train_policy([two_demos], tmp_path / "offset", tiny_recipe("privileged", chunk=1, joint_target="offset", anchors=(),
                                                               members=1), make_figures=False)
    bundle = load_bundle(tmp_path / "offset")
    cfg = bundle.config
    assert (cfg.recurrent.chunk, cfg.recurrent.joint_target, cfg.filter_window) == (1, "offset", 10)
    system = CombinedLstmControllerSystem(bundle)
    context = system.CreateDefaultContext()
    features = np.random.default_rng(0).normal(size=cfg.recurrent.feature_dim) * 0.1
    ee_pose, gripper = np.array([0.6, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]), np.array([0.1])
    ticks = 14
    q = np.array(scenario.station.arm.home)[None] + 0.01 * np.arange(ticks)[:, None]  # the arm's joints at each tick
    velocity = np.vstack([np.zeros(6), np.full((ticks - 1, 6), 0.01 * cfg.rate_hz)])  # the first tick sees none
    for port, value in (("features", features), ("ee_pose", ee_pose), ("gripper", gripper), ("joints", q[0])):
        system.GetInputPort(port).FixValue(context, value)
    simulator = Simulator(system, context)
    commands, action_types = [], []
    for k in range(ticks):
        system.GetInputPort("joints").FixValue(context, q[k])
        simulator.AdvanceTo(k / cfg.rate_hz + 0.05)  # just after tick k
        commands.append(system.GetOutputPort("joint_command").Eval(context).copy())
        action_types.append(system.GetOutputPort("action_type").Eval(context)[0])
    # the model stepped by hand on the same inputs
    x = np.concatenate([np.tile(features, (ticks, 1)), state_vector(np.tile(ee_pose, (ticks, 1)), q, velocity,
                                                                       np.tile(gripper, (ticks, 1)),
                                                                       cfg.recurrent.state_inputs, cfg.recurrent.box)], 1)
    with torch.no_grad():
        out, _ = bundle.controller.eval()(torch.from_numpy(bundle.normalization.inputs(x))[None])
    assert action_types == out["action_type"][0].argmax(dim=-1).tolist()  # the most likely type, tick by tick
    offsets = bundle.normalization.actions(out["action"][0].numpy(), q, "offset")[:, 0, :6] - q
    window = np.vstack([np.zeros((9, 6)), offsets])
    expected = q + np.array([window[k:k + 10].mean(axis=0) for k in range(ticks)])
    assert np.allclose(commands, expected, atol=1e-5)
    averaged_targets = np.array([np.vstack([np.tile(q[0], (9, 1)), q + offsets])[k:k + 10].mean(axis=0)
                                 for k in range(ticks)])
    assert np.abs(np.array(commands) - averaged_targets).max() > 0.03


def test_replay_diagram_reruns_the_same_episode_in_a_reused_simulator_and_a_cloned_context(scenario, tiny_policy):
    """No state outside the Drake context: the same seed twice in one diagram gives the same
    episode, and a context cloned mid-episode goes on exactly as the original."""
    from hmlfd.replay.episode import build_replay_diagram, run_replay_episode

    rd = build_replay_diagram(scenario, "lstm", load_bundle(tiny_policy[0]))
    first, second = (run_replay_episode(rd, seed=5, until=0.45) for _ in range(2))
    assert first.final_positions == second.final_positions
    context = rd.diagram.CreateDefaultContext()
    set_robot_at_home(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario)
    simulator = Simulator(rd.diagram, context)
    simulator.AdvanceTo(0.25)
    clone = context.Clone()
    simulator.AdvanceTo(0.55)
    from pydrake.systems.analysis import InitializeParams

    going_on = Simulator(rd.diagram, clone)
    going_on.Initialize(InitializeParams(suppress_initialization_events=True))  # go on, do not start over
    going_on.AdvanceTo(0.55)
    for ctx in (context, clone):
        assert rd.controller.controller.samples_taken(rd.controller.controller.GetMyContextFromRoot(ctx)) == 6
    joints = [rd.station.GetOutputPort("joints").Eval(rd.station.GetMyContextFromRoot(c)) for c in (context, clone)]
    commands = [rd.controller.joint_command.Eval(rd.controller.controller.GetMyContextFromRoot(c)) for c in (context, clone)]
    assert np.array_equal(*joints) and np.array_equal(*commands)
    assert np.abs(commands[0] - scenario.station.arm.home).max() > 0  # the controller did command a motion
