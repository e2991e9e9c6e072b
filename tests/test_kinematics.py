"""FK agreement between Drake (our URDF) and ur-analytic-ik; IK round trips; the fallback."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from hmlfd.kinematics.ur10_ik import JOINT_WEIGHTS, DrakeIk, Ur10Kinematics
from hmlfd.world.station import build_station, station_handles


@pytest.fixture(scope="module")
def arm(scenario):
    station = build_station(scenario)
    h = station_handles(station, scenario)
    context = h.plant.CreateDefaultContext()
    kin = Ur10Kinematics.from_plant(h.plant, context, h.arm, h.gripper)
    return h, context, kin


def test_drake_fk_matches_ur_analytic_ik(arm):
    h, context, kin = arm
    base = h.plant.GetFrameByName("base_link", h.arm)
    tool0 = h.plant.GetFrameByName("tool0", h.arm)
    tcp = h.plant.GetFrameByName("tcp", h.gripper)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, (200, 6)):
        h.plant.SetPositions(context, h.arm, q)
        X_drake = tool0.CalcPose(context, base).GetAsMatrix4()
        assert np.abs(X_drake - kin.flange_in_base(q)).max() < 1e-9
        X_tcp = tcp.CalcPoseInWorld(context).GetAsMatrix4()
        assert np.abs(X_tcp - kin.tcp_pose(q).GetAsMatrix4()).max() < 1e-9


def test_ik_round_trip_on_random_reachable_poses(arm):
    _, _, kin = arm
    rng = np.random.default_rng(1)
    solved = 0
    for _ in range(300):
        q = rng.uniform(-np.pi, np.pi, 6)
        if np.any(kin.link_heights(q) <= kin.min_link_height):
            continue  # only poses our branch filter accepts
        X = kin.tcp_pose(q)
        ref = q + rng.normal(0, 0.05, 6)
        result = kin.solve(X, ref)
        assert result.method == "analytic"
        assert np.abs(kin.tcp_pose(result.q).GetAsMatrix4() - X.GetAsMatrix4()).max() < 1e-9
        # nearest-branch selection: nothing is nearer the reference than the answer, q included
        cost = lambda x: np.sum(JOINT_WEIGHTS * np.abs(x - ref))  # noqa: E731
        assert cost(result.q) <= cost(q) + 1e-6
        solved += 1
    assert solved > 50


def test_branch_choice_respects_joint_limit_sets(arm, scenario):
    _, _, kin = arm
    X = kin.tcp_pose(np.array(scenario.station.arm.home))
    for limits in scenario.demonstrator.joint_limit_sets:
        result = kin.solve(X, scenario.station.arm.home, limits.lower, limits.upper)
        assert result.q is not None, limits.name
        assert np.all(result.q >= np.array(limits.lower) - 1e-9) and np.all(result.q <= np.array(limits.upper) + 1e-9)


def test_unreachable_pose_reports_no_solution(arm, scenario):
    h, _, kin = arm
    far = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [3.0, 0.0, 0.5])
    result = kin.solve(far, scenario.station.arm.home, drake_fallback=DrakeIk(h.plant, h.arm, h.gripper))
    assert result.q is None and result.method == "none" and "no IK solution" in result.reason


def test_drake_fallback_solves_what_the_closed_form_is_not_asked(arm, scenario):
    h, _, kin = arm
    X = kin.tcp_pose(np.array(scenario.station.arm.home) + 0.1)
    q = DrakeIk(h.plant, h.arm, h.gripper).solve(X, scenario.station.arm.home)
    assert q is not None
    assert np.linalg.norm(kin.tcp_pose(q).translation() - X.translation()) < 2e-4


def test_motion_primitives_time_every_pick_alike(arm, scenario):
    from hmlfd.motion import primitives as motion

    _, _, kin = arm
    start = motion.here(scenario.station.arm.home, 0.1, 2.0)
    assert start.T == 0.0 and start.g1 == 0.1
    q_near = np.asarray(scenario.station.arm.home) + 0.01
    # a short move still takes its least time; into contact, the longer one
    assert motion.free_move(start, q_near, 2.0, 0.5).T == motion.MIN_SEGMENT_TIME
    descent = motion.contact_move(start, q_near, 2.0, 0.5)
    assert descent.T == motion.SLOW_SEGMENT_TIME and descent.g1 == 0.1
    closing = motion.close(descent, 3.0)
    assert closing.T == motion.CLOSE_TIME and closing.g1 == 0.0 and np.allclose(closing.q1, q_near)
    assert np.isclose(closing.at(3.0 + motion.CLOSE_RAMP * motion.CLOSE_TIME)[1], 0.0)
    opening = motion.release(closing, 0.08, 5.0)
    assert opening.T == motion.OPEN_TIME and opening.at(5.0 + motion.OPEN_RAMP * motion.OPEN_TIME)[1] == 0.08
    # a grasp from above: the pre-grasp straight over it, the nearer of the two 180-degree turns
    X = kin.tcp_pose(scenario.station.arm.home)
    X_grasp = RigidTransform(RotationMatrix.MakeXRotation(np.pi), X.translation() - [0.0, 0.0, 0.2])
    q_pre, q_grasp = motion.top_down_joints(lambda X, q: kin.solve(X, q).q, X_grasp, scenario.station.arm.home, 0.1)
    assert np.allclose(kin.tcp_pose(q_pre).translation(), X_grasp.translation() + [0.0, 0.0, 0.1], atol=1e-6)
    assert np.allclose(kin.tcp_pose(q_grasp).translation(), X_grasp.translation(), atol=1e-6)
    turned = motion.top_down_joints(lambda X, q: kin.solve(X, q).q,
                                    RigidTransform(X_grasp.rotation() @ RotationMatrix.MakeZRotation(np.pi),
                                                   X_grasp.translation()), scenario.station.arm.home, 0.1)
    assert np.allclose(turned[0], q_pre, atol=1e-6)  # the same grasp either way round
