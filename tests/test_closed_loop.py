"""Closed-loop learning: the teacher that answers from any state, action chunks with temporal
ensembling, the privileged diagnostic kept out of every other replay diagram, and DAgger rounds
on the real simulator."""

import dataclasses
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.math import SpatialVelocity
from pydrake.systems.analysis import Simulator

from hmlfd import REPO_ROOT
from hmlfd.errors import HmlfdError
from hmlfd.learning.bundle import load_bundle
from hmlfd.learning.privileged import privileged_features
from hmlfd.world.geometry import object_locations, object_symmetries
from hmlfd.learning.action_targets import action_targets
from hmlfd.recording.demonstrator import CONTACT_ARRIVAL_TOLERANCE
from hmlfd.recording.teacher_plans import DONE
from hmlfd.world.episodes import sample_episode
from hmlfd.world.task import load_shape
from hmlfd.replay.controller import temporal_ensemble
from hmlfd.world.models import located_at
from hmlfd.world.station import set_robot_at_home

from conftest import SCRIPTS, advance_teacher_while, expert_episode, made_once, tiny_recipe


def _finish(rd, context, simulator, reasons):
    advance_teacher_while(rd, context, simulator, lambda plan: True, reasons)
    demo_context = rd.demonstrator.GetMyContextFromRoot(context)
    return rd.demonstrator.plan(demo_context), rd.monitor.final_scores(rd.monitor.GetMyContextFromRoot(context))


def test_expert_finishes_the_task_after_the_cup_was_moved_and_the_arm_pushed_off_its_path(scenario):
    """Mid-descent the cup is moved 3 cm, and later, in the transit to the box, the arm is
    pushed 0.2 rad off its path: the teacher starts the pick over from where the arm is, replans
    the transit, and still finishes every step."""
    rd, context, simulator, h, plant_context = expert_episode(scenario, seed=3)
    demo_context = rd.demonstrator.GetMyContextFromRoot(context)
    simulator.AdvanceTo(5.0)
    assert (rd.demonstrator.plan(demo_context).step, rd.demonstrator.plan(demo_context).phase) == (0, 1)  # descending
    cup = h.plant.GetBodyByName("cup")
    X = h.plant.GetFreeBodyPose(plant_context, cup)
    h.plant.SetFreeBodyPose(plant_context, cup, RigidTransform(X.rotation(), X.translation() + [0.03, -0.03, 0.0]))
    reasons = []
    advance_teacher_while(rd, context, simulator, lambda plan: plan.step < 1, reasons)
    simulator.AdvanceTo(context.get_time() + 0.6)  # carrying the cup towards the box
    q = h.plant.GetPositions(plant_context, h.arm)
    h.plant.SetPositions(plant_context, h.arm, q + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]))
    plan, scores = _finish(rd, context, simulator, reasons)
    assert plan.status == DONE and list(scores) == [1] * 6, (plan.message, scores, reasons)
    assert any("cup moved" in r for r in reasons), reasons


def test_expert_picks_again_when_the_grasp_came_up_empty(scenario):
    """While the cup is lifted, it is put back on the table out of the gripper: the teacher sees
    the grasp came up empty, goes back to the pick, and finishes."""
    rd, context, simulator, h, plant_context = expert_episode(scenario, seed=3)
    reasons = []
    advance_teacher_while(rd, context, simulator, lambda plan: plan.phase != 3, reasons)  # until the lift
    simulator.AdvanceTo(context.get_time() + 0.3)
    cup = h.plant.GetBodyByName("cup")
    h.plant.SetFreeBodyPose(plant_context, cup, RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.62, 0.05, 0.0]))
    h.plant.SetFreeBodySpatialVelocity(plant_context, cup, SpatialVelocity(np.zeros(3), np.zeros(3)))
    plan, scores = _finish(rd, context, simulator, reasons)
    assert any("came up empty" in r for r in reasons), reasons
    assert plan.status == DONE and list(scores) == [1] * 6, (plan.message, scores, reasons)


def test_expert_goes_on_with_a_cup_pinched_by_its_wall(scenario):
    """A learner's off-centre grasp pinches the cup's 4 mm wall: the fingers close to 5 mm and the
    cup comes up with them, 3.4 cm beside the tcp. The teacher takes the cup as in the gripper,
    keeps the gripper closed into the lift, and does not call the lift an empty grasp (before, it
    reopened the fingers and dropped the cup)."""
    rd, context, simulator, h, plant_context = expert_episode(scenario, seed=3)
    simulator.AdvanceTo(5.0)
    demo = rd.demonstrator
    demo_context = demo.GetMyContextFromRoot(context)
    plan = demo.plan(demo_context)
    assert (plan.step, plan.phase) == (0, 1)  # descending onto the cup
    X_WTcp = h.plant.GetFrameByName(scenario.station.gripper.tcp_frame, h.gripper).CalcPoseInWorld(plant_context)
    h.plant.SetFreeBodyPose(plant_context, h.plant.GetBodyByName("cup"),
                            RigidTransform(X_WTcp.translation() + [0.0, 0.034, -0.02]))
    h.plant.SetPositions(plant_context, h.gripper, np.full(2, 0.005 / 2))
    assert X_WTcp.translation()[2] - 0.02 > scenario.task.lifted_height  # lifted off the table
    new, _ = demo._expert_check(demo_context, plan, context.get_time())
    assert new.message == "the cup is in the gripper already"
    assert new.phase == 2 and new.segment.g1 == 0.0  # the close is done; the gripper stays shut
    assert demo._world_says(demo_context, dataclasses.replace(new, phase=3)) is None  # lifting it is no empty grasp


def test_expert_lets_the_nut_go_where_it_drops_into_the_cup_before_its_joints_arrive(scenario):
    """Lowering the nut, the arm still a few cm above the teacher's release pose: with the cup
    right under the nut (its middle on the axis 3.5 cm above the rim, or 9 mm off it 1 cm inside the
    cup) the teacher says "open now", where the arm is; with the cup 9 mm or 2 cm aside above the
    rim it waits for the arm (a learner that lets go there hits the rim)."""
    rd, context, simulator, h, plant_context = expert_episode(scenario, seed=3)
    demo = rd.demonstrator
    demo_context = demo.GetMyContextFromRoot(context)
    advance_teacher_while(rd, context, simulator, lambda plan: (plan.step, plan.phase) != (3, 1), [])
    plan = demo.plan(demo_context)
    assert (plan.step, plan.phase) == (3, 1)  # lowering the nut towards the cup
    q = h.plant.GetPositions(plant_context, h.arm)
    assert np.max(np.abs(q - plan.segment.q1)) > CONTACT_ARRIVAL_TOLERANCE  # not there yet
    X_WNut = h.plant.GetFreeBodyPose(plant_context, h.plant.GetBodyByName("nut"))
    middle = (X_WNut @ located_at("nut")).ravel()
    cup = h.plant.GetBodyByName("cup")
    for aside, above_rim, lets_go in ((0.02, 0.035, False), (0.009, 0.035, False), (0.009, -0.01, True),
                                      (0.0, 0.035, True)):
        h.plant.SetFreeBodyPose(plant_context, cup, RigidTransform(
            middle - [aside, 0.0, load_shape("cup").height + above_rim]))
        assert demo._off_plan(demo_context, plan, context.get_time()) == lets_go  # asked at once, mid-move
        new, _ = demo._expert_check(demo_context, plan, context.get_time())
        assert (new is not None) == lets_go, (aside, above_rim)
    opening = demo._next(demo_context, new, sample_episode(scenario, 3), context.get_time())
    assert (opening.step, opening.phase, opening.segment.g1) == (3, 2, plan.memory["opening"])  # the gripper opens
    assert np.allclose(opening.segment.q1, q)  # where the arm is, not at the teacher's release pose


def test_temporal_ensembling_on_a_hand_made_sequence():
    # row j was predicted j ticks ago; its element j is its prediction for now
    chunks = np.zeros((3, 3, 2))
    chunks[0, 0] = [1.0, 10.0]
    chunks[1, 1] = [2.0, 20.0]
    chunks[2, 2] = [4.0, 40.0]
    chunks[0, 1] = chunks[1, 0] = 99.0  # predictions for other ticks never count
    assert np.allclose(temporal_ensemble(chunks, 3, 0.0), [7 / 3, 70 / 3])
    assert np.allclose(temporal_ensemble(chunks, 1, 0.5), [1.0, 10.0])  # an episode's first tick
    w = np.exp(-0.5 * np.array([2.0, 1.0, 0.0]))  # newest first; the oldest weighs exp(0)
    assert np.allclose(temporal_ensemble(chunks, 3, 0.5), (w @ np.array([[1, 10], [2, 20], [4, 40]])) / w.sum())
    with pytest.raises(ValueError):
        temporal_ensemble(chunks, 0, 0.1)


def test_action_chunk_targets_hold_still_past_the_end():
    joints = np.arange(4.0)[:, None] * np.ones((4, 6))
    actions = np.concatenate([joints + 1.0, np.full((4, 1), 0.05)], axis=1)
    y = action_targets({"joints": joints}, actions, "offset", chunk=3).reshape(4, 3, 7)
    assert np.allclose(y[0, :, 0], [1.0, 2.0, 3.0])  # actions 0, 1, 2 less joints 0
    assert np.allclose(y[3, :, 0], [1.0, 1.0, 1.0])  # the last action repeated
    assert np.allclose(y[..., 6], 0.05)
    assert np.allclose(action_targets({"joints": joints}, actions, "offset", chunk=1),
                       np.concatenate([actions[:, :6] - joints, actions[:, 6:]], axis=1))  # today's single action


def test_pose_arithmetic_round_trips_and_survives_half_turns():
    from pydrake.math import RollPitchYaw

    from hmlfd.kinematics.poses import compose_relative, matrix_rotvecs, relative_poses, rotvec_matrices

    rng = np.random.default_rng(0)
    R = np.stack([RotationMatrix(RollPitchYaw(rng.uniform(-np.pi, np.pi, 3))).matrix() for _ in range(200)]
                 + [RotationMatrix.MakeXRotation(np.pi).matrix(), RotationMatrix.MakeZRotation(np.pi - 1e-5).matrix(),
                    np.eye(3)])
    assert np.allclose(rotvec_matrices(matrix_rotvecs(R)), R, atol=1e-9)
    X = np.tile(np.eye(4), (len(R), 1, 1))
    X[:, :3, :3], X[:, :3, 3] = R, rng.normal(size=(len(R), 3))
    Y = X[::-1].copy()
    assert np.allclose(compose_relative(X, relative_poses(X, Y)), Y, atol=1e-9)
    assert np.allclose(relative_poses(X, X), 0.0, atol=1e-9)


def test_tcp_action_targets_solve_back_to_the_commanded_joints(scenario):
    from hmlfd.kinematics.ur10_ik import Ur10Kinematics

    kinematics = Ur10Kinematics.from_scenario(scenario)
    assert Ur10Kinematics.from_vector(kinematics.to_vector()).to_vector() == kinematics.to_vector()
    ramp = np.linspace(0.0, 0.2, 5)[:, None] * np.array([1.0, -0.5, 0.5, 0.3, 0.2, -0.4])
    joints = np.asarray(scenario.station.arm.home) + ramp
    actions = np.concatenate([joints + 0.03, np.full((5, 1), 0.05)], axis=1)
    y = action_targets({"joints": joints}, actions, "tcp", chunk=2, kinematics=kinematics).reshape(5, 2, 7)
    q, solved = kinematics.solve_relative(joints, y[:, 0, :6])
    assert solved.all() and np.allclose(q, actions[:, :6], atol=1e-6)
    q, _ = kinematics.solve_relative(joints[:-1], y[:-1, 1, :6])  # the chunk's second: the next command
    assert np.allclose(q, actions[1:, :6], atol=1e-6)
    assert np.allclose(y[..., 6], 0.05)
    far = y[:, 0, :6].copy()
    far[:, 2] += 5.0  # 5 m along the tcp's z: out of reach, so the arm holds still
    q, solved = kinematics.solve_relative(joints, far)
    assert not solved.any() and np.allclose(q, joints)
    with pytest.raises(Exception, match="kinematics"):
        action_targets({"joints": joints}, actions, "tcp")


def test_aimed_action_head_follows_its_anchor_with_gain_one():
    import torch

    from hmlfd.learning.recurrent import PolicyNormalization, RecurrentConfig, RecurrentPolicy

    cfg = RecurrentConfig(observation="privileged", joint_target="tcp", chunk=2, anchors=("cup",),
                          state_inputs=("gripper",), box=(0.6, -0.5, 0.0))
    D, O = cfg.input_dim, cfg.output_dim
    norm = PolicyNormalization(np.zeros(D), np.full(D, 0.5), np.full(O, 0.1), np.full(O, 0.2))
    model = RecurrentPolicy(cfg, norm).eval()
    with torch.no_grad():
        model.action_head.weight.zero_()
        model.action_head.bias.zero_()
        model.action_head.bias[O::2] = 20.0  # each chunk action's aim (cup, tcp): all on the cup
    x = torch.randn(1, 3, D)
    with torch.no_grad():
        out, _ = model(x)
    y = norm.actions(out["action"][0].numpy(), np.zeros((3, 6)), "tcp")  # (3, 2, 7)
    cup_in_tcp = 0.5 * x[0, :, 0:3].numpy()  # the raw input: the cup seen from the tcp
    assert np.allclose(y[..., :3], cup_in_tcp[:, None], atol=1e-4)
    assert np.allclose(y[..., 3:], 0.1, atol=1e-6)  # the rest of the action as the plain head gives it
    with pytest.raises(Exception, match="tcp"):
        RecurrentConfig(anchors=("cup",), observation="privileged")


def test_chunk_weights_teach_a_rollouts_later_actions_only_while_the_teacher_drove():
    from hmlfd.learning.action_targets import chunk_weights

    assert np.all(chunk_weights(4, 3) == 1.0)  # a demonstration: the teacher's plan throughout
    w = chunk_weights(6, 3, np.array([1, 1, 0, 1, 1, 1]))
    assert w[:, 0].tolist() == [1] * 6  # the teacher's answer at the state itself always teaches
    assert w[0].tolist() == [1, 1, 0] and w[1].tolist() == [1, 0, 0] and w[2].tolist() == [1, 0, 0]
    assert w[3].tolist() == [1, 1, 1]


def test_chunk_labels_take_a_rollouts_later_actions_from_the_teachers_plan_where_the_learner_drove():
    from hmlfd.learning.action_targets import chunk_labels

    T, chunk = 5, 3
    actions = np.arange(T, dtype=float)[:, None] * np.ones((1, 7))  # action t: all t
    driving = np.array([1, 1, 0, 0, 1])
    plan = np.zeros((T, 4, 8))  # 4 ticks ahead; at step t, for action t + i: 100 + t + i
    plan[..., :7] = 100 + np.arange(T)[:, None, None] + np.arange(4)[None, :, None]
    plan[:, :2, 7] = 1.0  # covering 2 ticks (the move ends), 3 at step 0
    plan[0, 2, 7] = 1.0
    ahead, w = chunk_labels(actions, chunk, driving, plan.reshape(T, -1))
    assert w[:, 0].tolist() == [1] * T and np.allclose(ahead[:, 0, 0], np.arange(T))  # the label itself
    assert w[0].tolist() == [1, 1, 1] and np.allclose(ahead[0, :, 0], [0, 1, 102])  # drove to t+1, then the plan
    assert w[1].tolist() == [1, 1, 0] and ahead[1, 1, 0] == 102  # the plan covers 2 ticks only
    demo_ahead, demo_w = chunk_labels(actions, chunk)  # a demonstration: its own future actions
    assert np.all(demo_w == 1) and np.allclose(demo_ahead[3, :, 0], [3, 4, 4])
    old_ahead, old_w = chunk_labels(actions, chunk, driving)  # a rollout from before the plan was recorded
    assert old_w[1].tolist() == [1, 0, 0] and np.allclose(old_ahead, demo_ahead)


def test_privileged_features_see_the_grasp_symmetry_not_the_quaternion_sign():
    orders = object_symmetries()
    assert [s.order for s in orders] == [12, 6]  # the cup's six diameters, the nut's three flat pairs

    def poses(cup_yaw, nut_yaw, sign=1.0):
        row = []
        for yaw in (cup_yaw, nut_yaw):
            q = RotationMatrix.MakeZRotation(yaw).ToQuaternion().wxyz() * sign
            row += [0.6, 0.1, 0.0, *q]
        return np.array([row])

    # the tcp 40 cm above the objects, pointing down
    ee = np.array([[0.6, 0.1, 0.4, *RotationMatrix.MakeXRotation(np.pi).ToQuaternion().wxyz()]])
    box = (0.6, -0.5, 0.0)
    base = privileged_features(poses(0.2, 0.4), ee, orders, box)
    assert np.allclose(privileged_features(poses(0.2 + np.pi / 6, 0.4 + np.pi / 3), ee, orders, box), base)
    assert np.allclose(privileged_features(poses(0.2, 0.4, sign=-1.0), ee, orders, box), base)
    assert not np.allclose(privileged_features(poses(0.3, 0.4), ee, orders, box), base)
    assert np.allclose(base[0, :3], [0.0, 0.0, 0.4])  # seen from the gripper: straight ahead, 40 cm
    assert np.allclose(base[0, 3:6], [0.0, 0.0, 0.6])  # on the table, 60 cm from the box in y
    # the gripper turned by a cup's symmetry step sees the same cup; by half a step, another grasp
    turned = ee.copy()
    turned[0, 3:] = (RotationMatrix.MakeZRotation(np.pi / 6) @ RotationMatrix.MakeXRotation(np.pi)).ToQuaternion().wxyz()
    assert np.allclose(privileged_features(poses(0.2, 0.4), turned, orders, box)[0, 6:8], base[0, 6:8])
    turned[0, 3:] = (RotationMatrix.MakeZRotation(np.pi / 12) @ RotationMatrix.MakeXRotation(np.pi)).ToQuaternion().wxyz()
    assert not np.allclose(privileged_features(poses(0.2, 0.4), turned, orders, box)[0, 6:8], base[0, 6:8])


def _sources_of(diagram, system):
    """Names of the (system, output port) pairs feeding `system`'s inputs in `diagram`."""
    return {(src.get_name(), src.get_output_port(int(o)).get_name())
            for (dst, _), (src, o) in diagram.connection_map().items() if dst is system}


def test_no_replay_diagram_but_the_privileged_diagnostic_gives_the_policy_an_object_pose(scenario, tiny_policy,
                                                                                      tiny_nut_skill, tmp_path):
    from conftest import nut_place_library
    from hmlfd.replay.episode import build_replay_diagram

    bundle = load_bundle(tiny_policy[0])
    library = nut_place_library(tiny_nut_skill[0], tmp_path / "library")
    for mode in ("lstm", "hierarchical", "fixed_order"):
        rd = build_replay_diagram(scenario, mode, bundle if mode == "lstm" else None, library)
        learned = [rd.controller.encoder, rd.controller.controller] if mode == "lstm" else [rd.hierarchy]
        fed = set().union(*(_sources_of(rd.diagram, s) for s in learned))
        station = {port for name, port in fed if name == rd.station.get_name()}
        assert station and not station & {"object_poses", "landmark_poses", "body_poses", "plant_state"}, (mode, station)
        assert ("rgb_left" in station and "rgb_right" in station) if mode == "lstm" else "depth" in station
    # the diagnostic does read them, and says it needs a privileged bundle
    with pytest.raises(Exception, match="privileged bundle"):
        build_replay_diagram(scenario, "privileged", bundle)


@pytest.fixture(scope="module")
def privileged_policy(two_demos, tmp_path_factory):
    from hmlfd.learning.train_policy import train_policy

    root, _ = made_once(tmp_path_factory, "privileged_policy", lambda root: train_policy(
        [two_demos], root / "bundle", tiny_recipe("privileged", chunk=4, members=1), make_figures=False))
    return root / "bundle"


def test_an_ensemble_policy_is_its_members_mean_and_runs_in_replay(scenario, two_demos, tmp_path):
    """Two LSTMs trained from seeds 0 and 1: the saved policy's outputs are their means, step by
    step with the state carried, and the controller system runs it in a replay diagram."""
    import torch

    from hmlfd.learning.recurrent import PolicyEnsemble
    from hmlfd.learning.train_policy import train_policy
    from hmlfd.replay.episode import build_replay_diagram, run_replay_episode

    train_policy([two_demos], tmp_path / "ensemble", tiny_recipe("privileged", sequence_epochs=2, chunk=3, members=2),
                 make_figures=False)
    bundle = load_bundle(tmp_path / "ensemble")
    model = bundle.controller
    assert isinstance(model, PolicyEnsemble) and len(model.members) == 2
    a, b = model.members
    assert not torch.allclose(a.lstm.weight_ih_l0, b.lstm.weight_ih_l0)  # two seeds, two runs
    x = torch.randn(1, 5, model.cfg.input_dim)
    with torch.no_grad():
        whole, _ = model(x)
        by_member = [m(x)[0] for m in model.members]
        state, steps = None, []
        for t in range(5):
            out, state = model(x[:, t:t + 1], state)
            steps.append(out["action"])
    for key in ("action", "action_type"):
        assert torch.allclose(whole[key], (by_member[0][key] + by_member[1][key]) / 2, atol=1e-6)
    assert torch.allclose(torch.cat(steps, dim=1), whole["action"], atol=1e-5)
    assert state[0].shape == (1, 1, 2 * model.cfg.hidden)
    # the controller system holds the members' states side by side (a wrong size would raise)
    result = run_replay_episode(build_replay_diagram(scenario, "privileged", bundle), seed=5, until=0.45)
    assert result.sim_time == pytest.approx(0.45) and not result.success


def test_privileged_bundle_runs_its_diagnostic_mode(scenario, privileged_policy):
    from hmlfd.replay.episode import build_replay_diagram, run_replay_episode

    bundle = load_bundle(privileged_policy)
    assert bundle.encoder is None and bundle.config.recurrent.chunk == 4 and bundle.config.filter_window == 1
    rd = build_replay_diagram(scenario, "privileged", bundle)
    fed = _sources_of(rd.diagram, rd.controller.encoder)
    assert (rd.station.get_name(), "object_poses") in fed
    result = run_replay_episode(rd, seed=5, until=0.45)
    assert result.sim_time == pytest.approx(0.45) and not result.success
    with pytest.raises(Exception, match="vision bundle"):
        build_replay_diagram(scenario, "lstm", bundle)
    # as one system: the diagnostic's inputs, and no cameras to place
    from hmlfd.replay.controller import LearnedController

    controller = LearnedController(bundle)
    assert controller.cameras == () and controller.HasInputPort("object_poses")
    assert not controller.HasInputPort("rgb_left") and controller.HasOutputPort("action_type")
    with pytest.raises(HmlfdError, match="records no cameras"):
        controller.add_cameras(None, None, None, None)


def test_tcp_frame_bundle_keeps_its_kinematics_and_commands_joints_near_the_arm(two_demos, scenario, tmp_path):
    from hmlfd.learning.train_policy import train_policy
    from hmlfd.replay.episode import build_replay_diagram

    metrics = train_policy([two_demos], tmp_path / "tcp", tiny_recipe("privileged", chunk=3, members=1, anchors=()),
                           make_figures=False)
    assert metrics["joint_target"] == "tcp" and np.isfinite(metrics["joint_rmse"]["combined"])
    bundle = load_bundle(tmp_path / "tcp")
    assert len(bundle.config.kinematics) == 32
    rd = build_replay_diagram(scenario, "privileged", bundle)
    context = rd.diagram.CreateDefaultContext()
    set_robot_at_home(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario)
    Simulator(rd.diagram, context).AdvanceTo(0.45)
    command = rd.controller.joint_command.Eval(rd.controller.controller.GetMyContextFromRoot(context))
    joints = rd.station.GetOutputPort("joints").Eval(rd.station.GetMyContextFromRoot(context))
    assert rd.controller.controller.samples_taken(rd.controller.controller.GetMyContextFromRoot(context)) == 5
    assert np.all(np.isfinite(command)) and np.max(np.abs(command - joints)) < 0.5  # the nearest IK branch


def test_a_nut_turned_over_is_the_same_nut_to_the_features_and_the_locating_labels():
    # closed loop, a learner's drop left the nut face down in the cup in 15 of 16 episodes lost
    # at step 5: read at its bottom face, with a signed up axis, it was a nut no demonstration had
    symmetries = object_symmetries()
    X_WCup = RigidTransform([0.6, -0.5, 0.01])
    X_WNut = RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.601, -0.498, 0.018])
    # the same body lying on its other face: turned about its own x axis (which maps its flats
    # onto themselves), the frame's origin now on the top face, 20 mm up
    X_WTurned = X_WNut @ RigidTransform([0.0, 0.0, 0.02]) @ RigidTransform(RotationMatrix.MakeXRotation(np.pi))

    def row(X_nut):
        return np.array([[*X_WCup.translation(), *X_WCup.rotation().ToQuaternion().wxyz(),
                          *X_nut.translation(), *X_nut.rotation().ToQuaternion().wxyz()]])

    ee = np.array([[0.62, -0.47, 0.3, *RotationMatrix.MakeXRotation(np.pi).ToQuaternion().wxyz()]])
    box = (0.6, -0.5, 0.0)
    upright, turned = privileged_features(row(X_WNut), ee, symmetries, box), privileged_features(row(X_WTurned), ee, symmetries, box)
    assert np.allclose(turned, upright)
    assert np.isclose(upright[0, 9 + 3], 0.018 + 0.01)  # the nut's height is its middle's
    # the cup does not turn over: upside down it reads so
    X_WCupDown = X_WCup @ RigidTransform(RotationMatrix.MakeXRotation(np.pi))
    cup_down = np.array([[*X_WCupDown.translation(), *X_WCupDown.rotation().ToQuaternion().wxyz(), *row(X_WNut)[0, 7:]]])
    assert np.isclose(privileged_features(cup_down, ee, symmetries, box)[0, 8], -1.0)
    X_TcpCamera = RigidTransform([0.0, 0.05, 0.0])
    (at_upright, _), (at_turned, _) = (object_locations(ee, row(X), X_TcpCamera, 0.5) for X in (X_WNut, X_WTurned))
    assert np.allclose(at_turned, at_upright)


def test_a_privileged_bundle_of_an_older_format_is_refused(privileged_policy, tmp_path):
    import torch

    blob = torch.load(privileged_policy / "policy.pt", weights_only=True)
    blob["format"] = 4  # it read the nut at its bottom face then
    (tmp_path / "old").mkdir()
    torch.save(blob, tmp_path / "old" / "policy.pt")
    with pytest.raises(Exception, match="train it again"):
        load_bundle(tmp_path / "old")


def test_dagger_labels_with_the_teacher_who_recorded_the_demonstrations(two_demos, tmp_path):
    import shutil

    from hmlfd.recording.dataset import recorded_scenario
    from hmlfd.world.scenario import scenario_from_yaml, scenario_to_yaml

    path = tmp_path / "narrowed.h5"
    shutil.copyfile(two_demos, path)
    with h5py.File(path, "r+") as f:
        scenario = scenario_from_yaml(f["data"].attrs["scenario"])
        demo = dataclasses.replace(scenario.demonstrator, grasp_choices=1, approach_jitter=0.03,
                                   joint_limit_sets=scenario.demonstrator.joint_limit_sets[:1])
        f["data"].attrs["scenario"] = scenario_to_yaml(dataclasses.replace(scenario, demonstrator=demo))
    teacher = recorded_scenario(path).demonstrator
    assert (teacher.grasp_choices, teacher.approach_jitter, len(teacher.joint_limit_sets)) == (1, 0.03, 1)


def test_dagger_run_killed_mid_round_keeps_its_rollouts_and_last_policy(two_demos, privileged_policy, tmp_path):
    """Two rounds of two rollouts, each at most 8 s long (--seconds); the run is stopped (SIGTERM)
    once round 1 has stored a rollout. The aggregated file loads in training with each episode's
    source and round, and round 0's policy loads."""
    from hmlfd.learning.demo_data import load_demonstrations
    from hmlfd.recording.dataset import read_dataset_info

    out = tmp_path / "dagger"
    proc = subprocess.Popen(
        [sys.executable, str(SCRIPTS / "dagger.py"), "--data", two_demos, "--policy", privileged_policy,
         "--modes", "privileged", "--rounds", "2", "--episodes", "2", "--eval-episodes", "1", "--sequence-epochs", "2",
         "--seconds", "8", "--seed", "300000", "--out", out], cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 900
    try:
        while time.time() < deadline and proc.poll() is None:
            if (out / "round_0" / "policy" / "policy.pt").exists() and (out / "dagger.h5").exists() \
                    and len(read_dataset_info(out / "dagger.h5")["demos"]) > 2:
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.stdout.read()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    names = read_dataset_info(out / "dagger.h5")["demos"]
    assert len(names) >= 3
    demos = load_demonstrations([two_demos, out / "dagger.h5"])
    kinds = [(d.kind, d.round) for d in demos]
    assert ("demonstration", -1) in kinds and ("dagger", 0) in kinds and ("dagger", 1) in kinds
    with h5py.File(out / "dagger.h5", "r") as f:
        a = f["data/demo_0"].attrs
        assert a["source"] == "dagger" and a["mode"] == "privileged" and a["round"] == 0 and a["beta"] == 0.5
        assert f["data/demo_0/obs/object_poses"].shape[1] == 14
        assert all(f[f"data/{name}/actions"].shape[0] <= 81 for name in names)  # 8 s at 10 Hz
        driving = f["data/demo_0/obs/expert_driving"][()]
        assert driving.shape[1] == 1 and set(np.unique(driving)) <= {0.0, 1.0}
        # the teacher's plan ahead: where the teacher drove on, its first tick is the next label
        # (but where it retimed or replanned between two ticks)
        plan = f["data/demo_0/obs/plan_ahead"][()].reshape(len(driving), -1, 8)
        actions = f["data/demo_0/actions"][()]
        covered = plan[:-1, 0, 7] > 0.5
        assert covered.mean() > 0.5
        followed = covered & (driving[:-1, 0] > 0.5) & (driving[1:, 0] > 0.5)
        agree = np.max(np.abs(plan[:-1, 0, :7] - actions[:-1]), axis=1) < 1e-6
        assert followed.sum() > 10 and agree[followed].mean() > 0.8
    bundle = load_bundle(out / "round_0" / "policy")
    assert bundle.config.recurrent.observation == "privileged"
    summary = (out / "dagger.json").read_text()
    assert '"round": 0' in summary and '"labelled_steps"' in summary and '"seconds": 8.0' in summary


@pytest.mark.parametrize("locator", ["linear", "keypoints"])
def test_encoder_locates_objects_and_replay_never_feeds_it_their_poses(two_demos, tmp_path, scenario, locator):
    """An encoder with the object-locating heads (either locator), trained with random shifts:
    training reports the held-out position error from the recorded true poses, and the replay
    diagram of its bundle reads images only. The keypoint policy reads them through the object
    memory, whose prior comes from the demonstrations and which is scored at every tick."""
    from hmlfd.learning.train_policy import train_policy
    from hmlfd.replay.episode import build_replay_diagram

    recipe = tiny_recipe(sequence_epochs=2, chunk=3, locator=locator, object_memory=locator == "keypoints")
    metrics = train_policy([two_demos], tmp_path / "bundle", recipe, make_figures=False)
    assert metrics["encoder"]["locator"] == locator
    located = metrics["encoder"]["held_out_locations"]
    assert set(located["position_error_cm"]) == {"cup", "nut"}
    assert set(located["near_position_error_cm"]) == set(located["near_episode_bias_cm"]) == {"cup", "nut"}
    for name in ("cup", "nut"):  # one held-out episode: its mean error is never longer than its errors' mean
        near, bias = located["near_position_error_cm"][name], located["near_episode_bias_cm"][name]
        assert (near is None) == (bias is None) and (near is None or 0 < bias <= near + 1e-9)
    assert all(v is None or (np.isfinite(v) and v > 0) for v in located["position_error_cm"].values())
    assert 0.0 <= located["in_view_accuracy"] <= 1.0
    bundle = load_bundle(tmp_path / "bundle")
    assert bundle.config.encoder.locate_objects == 2 and bundle.encoder.locator is not None
    assert bundle.config.encoder.locator == locator and len(bundle.config.encoder.stereo) == (
        20 if locator == "keypoints" else 0)
    rc = bundle.config.recurrent  # the LSTM aims with what the head locates, seen from the tcp
    assert rc.located == 2 and len(rc.camera) == 16 and rc.feature_dim == 256 + 8
    remembers = locator == "keypoints"
    assert len(rc.memory) == (10 if remembers else 0)  # prior (3 n + n), fov, process std
    rd = build_replay_diagram(scenario, "lstm", bundle)
    assert (rd.controller.memory is not None) == remembers == (rd.remembering is not None)
    fed = _sources_of(rd.diagram, rd.controller.encoder) | _sources_of(rd.diagram, rd.controller.controller)
    if remembers:
        fed |= _sources_of(rd.diagram, rd.controller.memory)
    assert not {port for _, port in fed} & {"object_poses", "body_poses"}
    context = rd.diagram.CreateDefaultContext()
    set_robot_at_home(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario)
    Simulator(rd.diagram, context).AdvanceTo(0.25)
    encoder_context = rd.controller.encoder.GetMyContextFromRoot(context)
    assert rd.controller.encoder.GetOutputPort("features").Eval(encoder_context).shape == (264,)
    # the judge's side scores the head against the true poses (replay/locating.py), reading
    # object_poses for itself, never for the policy
    assert rd.locating is not None and set(rd.locating.summary(rd.locating.GetMyContextFromRoot(context))) == {"cup", "nut"}
    from hmlfd.replay.episode import run_replay_episode
    from hmlfd.replay.evaluate import episode_record, summarize

    result = run_replay_episode(rd, seed=100000, until=0.35)  # ticks at 0 .. 0.3 s
    assert 0 <= result.locating["cup"]["ticks_near"] <= result.locating["cup"]["ticks_seen"] <= 4
    if remembers:  # every tick counts for the memory, seen or not
        assert result.locating["cup_remembered"]["ticks_seen"] == result.locating["nut_remembered"]["ticks_seen"] == 4
    record = episode_record(result)
    assert record["locating"] == result.locating
    located = summarize([record], ["lstm"], 6)["lstm"]["locating"]
    assert set(located) == ({"cup", "nut", "cup_remembered", "nut_remembered"} if remembers else {"cup", "nut"})
    assert set(located["cup"]) == {"error_cm", "near_error_cm", "near_bias_cm"}
    assert np.all(np.isfinite(rd.controller.joint_command.Eval(rd.controller.controller.GetMyContextFromRoot(context))))
    with pytest.raises(Exception, match="locate"):  # anchors on objects no one locates
        train_policy([two_demos], tmp_path / "unlocated", dataclasses.replace(recipe, locate_objects=False,
                                                                               object_memory=False),
                     make_figures=False)


def test_diagnose_grasps_reports_each_seed(privileged_policy):
    from conftest import last_json, run_in_process, run_script

    proc = run_script("diagnose_grasps.py", "--policy", privileged_policy, "--mode", "privileged", "--episodes", 1,
                      "--seconds", 2, "--json", check=True)
    out = last_json(proc.stdout)
    assert len(out["episodes"]) == 1 and out["episodes"][0]["seed"] == 100000
    assert out["closed"] in (0, 1)
    bad = run_in_process("diagnose_grasps.py", "--policy", privileged_policy, "--mode", "lstm")
    assert bad.returncode == 2 and "vision bundle" in bad.stderr


def test_the_privileged_diagnostic_can_see_located_poses_with_a_bias_and_a_jitter(scenario, privileged_policy):
    """--pose-bias/--pose-noise: the features read the station's true poses moved by one draw per
    episode and object plus one per tick; positions only, the same by seed, other by seed."""
    from hmlfd.replay.episode import build_replay_diagram
    from hmlfd.replay.pose_error import PoseError

    bundle = load_bundle(privileged_policy)
    assert build_replay_diagram(scenario, "privileged", bundle, pose_error=PoseError()).pose_error is None
    rd = build_replay_diagram(scenario, "privileged", bundle, pose_error=PoseError(bias=0.02, noise=0.002))
    assert _sources_of(rd.diagram, rd.controller.encoder) >= {("object_pose_error", "object_poses")}
    assert (rd.station.get_name(), "object_poses") not in _sources_of(rd.diagram, rd.controller.encoder)

    def errors(seed, times=(0.05, 0.25, 0.45)):
        context = rd.diagram.CreateDefaultContext()
        rd.pose_error.set_episode(rd.pose_error.GetMyMutableContextFromRoot(context), seed)
        simulator = Simulator(rd.diagram, context)
        out = []
        for t in times:
            simulator.AdvanceTo(t)
            system_context = rd.pose_error.GetMyContextFromRoot(context)
            seen = rd.pose_error.get_output_port().Eval(system_context).reshape(-1, 7)
            true = rd.pose_error.get_input_port().Eval(system_context).reshape(-1, 7)
            assert np.allclose(seen[:, 3:], true[:, 3:])  # orientations untouched
            out.append(seen[:, :3] - true[:, :3])
        return np.array(out)

    a = errors(seed=3)
    assert np.allclose(a, errors(seed=3)) and not np.allclose(a, errors(seed=4))
    jitter = a - a.mean(axis=0)
    assert 0 < np.abs(jitter).max() < 0.01  # a new tick draws new noise around the episode's bias
    assert np.abs(a.mean(axis=0)).max() > 0.005  # the bias (std 2 cm) is there all episode
    with pytest.raises(HmlfdError, match="privileged diagnostic"):
        build_replay_diagram(scenario, "lstm", load_bundle(privileged_policy), pose_error=PoseError(noise=0.01))
    with pytest.raises(HmlfdError, match="pose error .m. bias must be a finite number"):
        PoseError(bias=-0.01)


def test_round_figure_draws_rounds_whose_evaluation_was_stopped(tmp_path):
    """A run stopped while it evaluated round 1 has no success figure for it: the figure still
    draws round 0 and leaves round 1 blank instead of failing."""
    from PIL import Image

    from hmlfd.replay.dagger import save_round_figure

    rounds = [{"round": 0, "success_rate": {"lstm": 0.25}, "step_success": {"lstm": [0.5] + [0.25] * 5}},
              {"round": 1, "success_rate": {"lstm": None}, "step_success": {"lstm": [None] * 6}}]
    path = tmp_path / "success_by_round.png"
    save_round_figure({"modes": ["lstm"], "rounds": rounds, "eval_episodes": 20}, path)
    assert Image.open(path).size[0] > 300 and not list(tmp_path.glob("*.tmp.png"))
