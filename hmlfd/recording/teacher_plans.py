"""How the scripted teacher plans: each phase of a pick or a place as one joint-space segment
from the world as it is now (IK waypoints, minimum-jerk moves), the plan ahead that a DAgger
rollout records, and the flying start of a move redone from off its path."""

from dataclasses import dataclass, field, replace

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from hmlfd.kinematics.motion import Segment, move_duration
from hmlfd.motion import primitives as motion
from hmlfd.motion.primitives import GRIP_MARGIN
from hmlfd.world.geometry import top_down_grasp
from hmlfd.world.task import TABLE, load_shape

RUNNING, DONE, FAILED = 0, 1, -1
# The plan ahead (plan_ahead port): the teacher's current move sampled at the next PLAN_AHEAD_TICKS
# recorder ticks, per tick its joints (6), gripper (1) and 1 where the move still covers that
# tick (0 past its end, where the teacher's next move is not planned yet). A DAgger rollout
# records it so that every element of an action chunk is labelled from the state it was
# predicted at, where the learner drove too.
PLAN_AHEAD_TICKS = 10
PLAN_AHEAD_WIDTH = 8


@dataclass(frozen=True)
class DemoState:
    step: int = 0  # 0..steps-1, the task's number of steps when finished
    phase: int = -1  # index into the step's phases; -1 = not started
    segment: Segment | None = None
    status: int = RUNNING
    message: str = ""
    memory: dict = field(default_factory=dict)  # waypoints carried between phases


class PlanningFailure(Exception):
    """A phase the teacher cannot plan (an unreachable pose, a fallen object), at step `step`."""

    def __init__(self, message, step=0):
        super().__init__(message)
        self.step = step


class PhasePlanner:
    """Computes one phase's segment from the world as it is now, for the teacher `demo` (a
    ScriptedDemonstrator: its scenario, bodies, grasps and kinematics). Short-lived helper; each
    phase's method takes the index of its step in the task."""

    def __init__(self, demo, spec, poses, last: Segment, memory, rng, t):
        self.d, self.spec, self.poses, self.last, self.memory, self.rng, self.t = demo, spec, poses, last, memory, rng, t
        limits = demo._scenario.demonstrator.joint_limit_sets[spec.joint_limit_set]
        self.lower, self.upper = np.asarray(limits.lower), np.asarray(limits.upper)
        self.cfg = demo._scenario.demonstrator

    # -- helpers --
    def pose(self, name) -> RigidTransform:
        return self.poses[self.d._body[name]]

    def tcp(self) -> RigidTransform:
        return self.poses[self.d._tcp_body] @ self.d._X_BTcp

    def ik(self, X_WTcp, q_ref, what):
        result = self.d._kin.solve(X_WTcp, q_ref, self.lower, self.upper, self.d._drake_ik)
        if result.q is None:
            p = np.round(X_WTcp.translation(), 3)
            raise PlanningFailure(f"unreachable {what} pose at {p.tolist()}: {result.reason}")
        return result.q

    def free_move(self, q1, g1=None):
        return motion.free_move(self.last, q1, self.t, self.spec.speed_fraction, g1)

    def contact_move(self, q1):
        return motion.contact_move(self.last, q1, self.t, self.spec.speed_fraction)

    def approached_from(self, X: RigidTransform, dz: float) -> RigidTransform:
        """The pose `dz` above X, moved sideways by up to approach_jitter (the phase's own draw)."""
        j = self.cfg.approach_jitter
        return motion.raised(X, dz, self.rng.uniform(-j, j, 2) if j > 0 else (0.0, 0.0))

    # -- pick --
    def pick_above(self, k):
        obj = self.d._steps[k].pick
        X_WO = self.pose(obj)
        grasps = self.d._grasps[obj]
        candidates = []
        for a, b in grasps:
            for fa, fb in ((a, b), (b, a)):
                X = top_down_grasp(X_WO, fa, fb)
                r = self.d._kin.solve(X, self.last.q1, self.lower, self.upper, None)
                if r.q is not None:
                    cost = motion.joint_cost(r.q, self.last.q1)
                    candidates.append((cost, X, r.q, float(np.linalg.norm(fb - fa))))
        if not candidates:
            raise PlanningFailure(f"no reachable grasp of the {obj} at {np.round(X_WO.translation(), 3).tolist()}")
        candidates.sort(key=lambda c: c[0])
        _, X_grasp, q_grasp, width = candidates[int(self.rng.integers(min(self.cfg.grasp_choices, len(candidates))))]
        X_pre = self.approached_from(X_grasp, self.spec.approach_height)
        q_pre = self.ik(X_pre, q_grasp, "pre-grasp")
        opening = min(self.d._scenario.station.gripper.max_opening, width + GRIP_MARGIN)
        self.memory.update(X_grasp=X_grasp, q_grasp=q_grasp, opening=opening, X_WO=X_WO)
        return self.free_move(q_pre, opening), self.memory

    def pick_descend(self, k):
        return self.contact_move(self.memory["q_grasp"]), self.memory

    def pick_close(self, k):
        return motion.close(self.last, self.t), self.memory

    def pick_lift(self, k):
        X_lift = motion.raised(self.memory["X_grasp"], self.spec.lift_height)
        q_lift = self.ik(X_lift, self.last.q1, "lift")
        return self.contact_move(q_lift), self.memory

    # -- place --
    def place_transit(self, k):
        step = self.d._steps[k]
        X_WO = self.pose(step.place)
        X_OTcp = X_WO.inverse() @ self.tcp()  # how the object hangs in the gripper now
        yaw = float(RollPitchYaw(X_WO.rotation()).yaw_angle())
        where = step.target
        if step.onto == TABLE:
            p = np.array([*self.spec.place_targets[k], self.cfg.place_clearance])
        elif step.drop:  # above the target's rim, on its axis
            shape = load_shape(self.d._task.model_of(where))
            p = self.pose(where) @ np.array([0.0, 0.0, shape.height + self.cfg.drop_clearance])
        else:  # onto the target's floor (into) or its top (onto), at the episode's spot
            shape = load_shape(self.d._task.model_of(where))
            surface = shape.floor if step.into else shape.height
            p = self.pose(where) @ np.array([*self.spec.place_targets[k], surface + self.cfg.place_clearance])
        X_WTarget = RigidTransform(RotationMatrix.MakeZRotation(yaw), np.ravel(p))
        X_release = X_WTarget @ X_OTcp
        q_release = self.ik(X_release, self.last.q1, f"release over the {where}")
        X_above = self.approached_from(X_release, self.spec.approach_height)
        q_above = self.ik(X_above, q_release, f"approach to the {where}")
        self.memory.update(q_release=q_release, q_above=q_above)
        return self.free_move(q_above), self.memory

    def place_lower(self, k):
        return self.contact_move(self.memory["q_release"]), self.memory

    def place_open(self, k):
        return motion.release(self.last, self.memory["opening"], self.t), self.memory

    def place_retreat(self, k):
        return self.contact_move(self.memory["q_above"]), self.memory


FLYING_START = 0.25  # time fraction of its profile at which a move redone from off the path starts


def plan_ahead(st: DemoState, t: float, tick: float, ticks: int = PLAN_AHEAD_TICKS) -> np.ndarray:
    """(ticks, PLAN_AHEAD_WIDTH) the current segment at t + tick, ..., t + ticks * tick: joints,
    gripper and whether the segment still covers that time (all 0 once the teacher is done)."""
    out = np.zeros((ticks, PLAN_AHEAD_WIDTH))
    if st.segment is None or st.status != RUNNING:
        return out
    for i in range(ticks):
        ti = t + (i + 1) * tick
        q, g = st.segment.at(ti)
        out[i, :6], out[i, 6], out[i, 7] = q, g, float(ti <= st.segment.t_end + 1e-9)
    return out


def flying_start(segment: Segment, speed_fraction: float) -> Segment:
    """The move `segment` (from where the arm is to its goal) as the tail of a longer one, so it
    starts at FLYING_START of its profile, in motion, instead of from rest: an arm that a learner
    drove off the path is told to go on at the teacher's pace, not to start over slowly."""
    b = FLYING_START**3 * (10 - 15 * FLYING_START + 6 * FLYING_START**2)
    q0 = (segment.q0 - b * segment.q1) / (1 - b)
    T = move_duration(q0, segment.q1, speed_fraction, segment.T)
    return replace(segment, t0=segment.t0 - FLYING_START * T, T=T, q0=q0)
