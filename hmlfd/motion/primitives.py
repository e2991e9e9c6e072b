"""The motion primitives, with one set of timing constants and one rule for choosing among IK
solutions. Each returns the next `Segment` (kinematics/motion.py: a minimum-jerk joint move and a
gripper ramp) from where the last one ended:

- `here`: a zero-length segment at the arm's joints, to start from or to stop at;
- `free_move`: through free space (to a pose above a grasp, carrying a held object, to a view);
- `contact_move`: into or out of contact (the descent onto a grasp, the lift, lowering onto the
  support, the retreat), at least SLOW_SEGMENT_TIME long;
- `close` and `release`: the gripper closes (to 0) or opens (to an opening) with the arm still;
- `hold`: the arm and gripper still for a while;
- `top_down_joints`: the pre-grasp and grasp joints of a grasp from straight above.

The demonstrator (recording/demonstrator.py), PickController (grasping/pick.py) and
HierarchicalController (replay/hierarchy.py) use these and no timings of their own, so the learner
sees the same close and the same descent from the teacher as from the skills.
"""

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from hmlfd.kinematics.motion import Segment, move_duration
from hmlfd.kinematics.ur10_ik import JOINT_WEIGHTS

MIN_SEGMENT_TIME = 0.5  # s, the least time for any move
SLOW_SEGMENT_TIME = 1.0  # s, the least time for a move into or out of contact
CLOSE_TIME = 1.2  # s of closing: the command ramps to closed over CLOSE_RAMP of it, the rest lets it settle
CLOSE_RAMP = 2 / 3
OPEN_TIME = 0.8  # s of opening, the command ramping over OPEN_RAMP of it
OPEN_RAMP = 0.5
GRIP_MARGIN = 0.006  # m of opening beyond the grasp points' spacing


def here(q, g: float, t: float) -> Segment:
    q = np.asarray(q, dtype=float)
    return Segment(t, 0.0, q, q, float(g), float(g))


def free_move(last: Segment, q1, t: float, speed_fraction: float, g1: float | None = None) -> Segment:
    """From where `last` ended to joints q1 (the gripper ramping to g1, or kept)."""
    T = move_duration(last.q1, q1, speed_fraction, MIN_SEGMENT_TIME)
    return Segment(t, T, last.q1, np.asarray(q1, dtype=float), last.g1, last.g1 if g1 is None else float(g1))


def contact_move(last: Segment, q1, t: float, speed_fraction: float) -> Segment:
    """A move into or out of contact: like free_move, slower, the gripper kept."""
    T = move_duration(last.q1, q1, speed_fraction, SLOW_SEGMENT_TIME)
    return Segment(t, T, last.q1, np.asarray(q1, dtype=float), last.g1, last.g1)


def close(last: Segment, t: float) -> Segment:
    return Segment(t, CLOSE_TIME, last.q1, last.q1, last.g1, 0.0, CLOSE_RAMP)


def release(last: Segment, opening: float, t: float) -> Segment:
    return Segment(t, OPEN_TIME, last.q1, last.q1, last.g1, float(opening), OPEN_RAMP)


def hold(last: Segment, T: float, t: float) -> Segment:
    return Segment(t, float(T), last.q1, last.q1, last.g1, last.g1)


def raised(X: RigidTransform, dz: float, side=(0.0, 0.0)) -> RigidTransform:
    """X moved up by dz (and sideways by `side`, x and y, m)."""
    return RigidTransform(X.rotation(), X.translation() + [side[0], side[1], dz])


def joint_cost(q, q_ref) -> float:
    """The one rule for choosing among IK solutions: weighted joint distance (a base joint costs
    more than a wrist), as Ur10Kinematics.solve picks its branch."""
    return float(np.sum(JOINT_WEIGHTS * np.abs(np.asarray(q) - np.asarray(q_ref))))


def top_down_joints(ik, X_grasp: RigidTransform, q0, approach_height: float):
    """(q_pre, q_grasp) for a grasp from straight above, `approach_height` over it, or None if
    unreachable. A parallel gripper grasps the same way turned by 180 degrees: of the two, the
    one whose pre-grasp is nearer q0 wins. `ik(X, q_ref)` returns joints or None."""
    best = None
    for turn in (0.0, np.pi):
        X = RigidTransform(X_grasp.rotation() @ RotationMatrix.MakeZRotation(turn), X_grasp.translation())
        q_pre = ik(raised(X, approach_height), q0)
        q_grasp = ik(X, q_pre) if q_pre is not None else None
        if q_grasp is not None:
            cost = joint_cost(q_pre, q0)
            if best is None or cost < best[0]:
                best = (cost, q_pre, q_grasp)
    return None if best is None else best[1:]
