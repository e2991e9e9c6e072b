"""The scripted demonstrator of task 2 (Algorithm 1 of the thesis), as a Drake LeafSystem.

At the start of each step it queries the true pose of the object the step is about, asks IK
for the joint configurations of a few waypoints, and drives the arm there along minimum-jerk
joint-space segments whose peak speeds stay within a fraction of the UR10 limits. Injected
randomness, all drawn from the episode's seed: object start poses, the box and table targets,
a joint-limit set (which fixes the wrist branch of every IK solution), the speed, approach
and lift heights, and which of the cheapest grasp candidates is taken.

With `expert=True` the same teacher answers from any state (the expert that DAgger asks for
labels while a learner drives the arm): it replans the current phase from the measured joints
when the arm is far off its plan, waits at the end of a move until the arm has arrived, starts
a pick over when the object moved away from the planned grasp or the grasp came up empty, goes
back to the pick when the held object was dropped, and goes back to an earlier step when what
it built was undone (the cup not in the box before the nut is picked, the nut not in the cup
before the cup is picked with it). Recording uses expert=False: the plan as scheduled.
"""

from dataclasses import replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

from hmlfd.kinematics.ur10_ik import Ur10Kinematics
from hmlfd.motion import primitives as motion
from hmlfd.motion.primitives import GRIP_MARGIN
from hmlfd.recording.dart import perturbation
from hmlfd.recording.teacher_plans import (
    DONE, FAILED, PLAN_AHEAD_TICKS, PLAN_AHEAD_WIDTH, RUNNING, DemoState, PhasePlanner, PlanningFailure, flying_start,
    plan_ahead)
from hmlfd.world.episodes import EpisodeSpec, sample_episode
from hmlfd.world.models import load_grasp_points, located_at
from hmlfd.world.predicates import (
    NUM_STEPS, STEP_NAMES, TaskPoses, cup_in_box, is_upright, nut_in_cup, step_passed)
from hmlfd.world.scenario import Scenario

SETTLE_TIME = 0.6  # s held still at the very end, before the last step is scored
# The expert's tolerances (expert=True only)
RETIME_TOLERANCE = 0.1  # s: an arm this far ahead of or behind the move's clock sets the clock (one recorder sample)
REPLAN_DEVIATION = 0.1  # rad (largest joint): farther than this from the move's path, replan from where the arm is
ARRIVAL_TOLERANCE = 0.02  # rad: a move is over when the arm is this close to its end
CONTACT_ARRIVAL_TOLERANCE = 0.008  # rad: ... and this close before the gripper closes or opens
ARRIVAL_TIMEOUT = 2.0  # s past a free move's scheduled end after which the expert goes on regardless
OBJECT_MOVED = 0.015  # m the object may move from where its grasp was planned before the pick starts over
FALLEN_TILT_DEG = 30.0  # an object to pick tilted more than this has fallen over: no top-down grasp reaches it
# Where a held nut drops into the cup, whatever the joints: its middle this close to the cup's axis,
# from this far below the rim (the nut fits through the cup's opening) to this far above it (the
# teacher's own release point is drop_clearance + half the nut above it). A learner that holds
# the nut there is told to let go, not to home in on the teacher's joints first. Measured, in 12
# of 18 DAgger rollouts the learner carried the nut 0.3-1.2 cm below the rim, past the teacher's
# release pose, and let go there, and the nut fell in; every label until then said "keep it closed
# and go back up" (docs/closed_loop.md, "the teacher's let go").
RELEASE_RADIUS = 0.006  # m: the nut is 50 mm across its corners, the cup's opening 63 mm
RELEASE_RADIUS_IN_THE_OPENING = 0.012  # m, once the nut's lower half is below the rim (the wall guides it:
# measured, let go 7-9 mm off the axis there, it fell in every time)
RELEASE_HEIGHT_ABOVE_RIM = (-0.02, 0.045)  # m, of the nut's middle


PICK_PHASES = ("above", "descend", "close", "lift")
PLACE_PHASES = ("transit", "lower", "open", "retreat")
FREE_SPACE_PHASES = (0, 3)  # above/transit and lift/retreat: no contact is made or broken
# (kind, object) per step: the object picked, or the object held and where it goes.
STEPS = (
    ("pick", "cup"),
    ("place", "box"),
    ("pick", "nut"),
    ("place", "cup_rim"),
    ("pick", "cup"),
    ("place", "table"),
)
assert len(STEPS) == NUM_STEPS


class ScriptedDemonstrator(LeafSystem):
    """Inputs: joints (6), body_poses (abstract). Outputs: joint_command (6, rad: the plan),
    driven_joint_command (6, rad: the plan plus the DART-style perturbation, what drives the
    arm; equal to joint_command when demonstrator.command_noise is 0), gripper_command (1, m),
    step_index (1: 0..5, 6 when done), status (1: 0 running, 1 done, -1 failed), deviation (1,
    expert mode: rad off the current move's path), plan_ahead (PLAN_AHEAD_TICKS x 8: the
    current move at the next recorder ticks, see plan_ahead). The plan lives
    in the context's abstract state; set the episode's randomness with `set_episode` before
    simulating."""

    def __init__(self, plant, scenario: Scenario, kinematics: Ur10Kinematics, drake_ik=None, expert: bool = False):
        super().__init__()
        self._expert = bool(expert)
        self._scenario = scenario
        self._kin = kinematics
        self._drake_ik = drake_ik
        task = scenario.task
        self._body = {
            "cup": int(plant.GetBodyByName(task.cup_model).index()),
            "nut": int(plant.GetBodyByName(task.nut_model).index()),
            "box": int(plant.GetBodyByName(task.box_model).index()),
        }
        gripper = plant.GetModelInstanceByName(scenario.station.gripper.model_instance)
        tcp = plant.GetFrameByName(scenario.station.gripper.tcp_frame, gripper)
        self._tcp_body = int(tcp.body().index())
        self._X_BTcp = tcp.GetFixedPoseInBodyFrame()
        self._grasps = {"cup": load_grasp_points(task.cup_model).pairs(),
                        "nut": load_grasp_points(task.nut_model).pairs()}
        self._home = np.asarray(scenario.station.arm.home, float)

        self.DeclareVectorInputPort("joints", 6)
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareVectorInputPort("gripper", 1)  # the measured opening: read by the expert only
        self._plan = self.DeclareAbstractState(AbstractValue.Make(DemoState()))
        self._spec = self.DeclareAbstractParameter(AbstractValue.Make(sample_episode(scenario, 0)))
        period = scenario.demonstrator.update_period
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._update)
        plan_ticket = {self.abstract_state_ticket(self._plan)}
        self.DeclareVectorOutputPort("joint_command", 6, self._calc_joints, plan_ticket | {self.time_ticket()})
        self.DeclareVectorOutputPort("driven_joint_command", 6, self._calc_driven_joints,
                                     plan_ticket | {self.time_ticket(), self.all_parameters_ticket()})
        self.DeclareVectorOutputPort("gripper_command", 1, self._calc_gripper, plan_ticket | {self.time_ticket()})
        self.DeclareVectorOutputPort("step_index", 1, self._calc_step, plan_ticket)
        self.DeclareVectorOutputPort("status", 1, self._calc_status, plan_ticket)
        # expert mode: how far (rad, largest joint) the arm is from the current move's path
        self.DeclareVectorOutputPort("deviation", 1, self._calc_deviation, plan_ticket | {self.all_input_ports_ticket()})
        self._tick = 1.0 / scenario.recorder.rate_hz
        self.DeclareVectorOutputPort("plan_ahead", PLAN_AHEAD_TICKS * PLAN_AHEAD_WIDTH, self._calc_plan_ahead,
                                     plan_ticket | {self.time_ticket()})

    # ---- public helpers -------------------------------------------------------------------
    def set_episode(self, context, spec: EpisodeSpec) -> None:
        context.get_mutable_abstract_parameter(self._spec).set_value(spec)

    def plan(self, context) -> DemoState:
        return context.get_abstract_state(self._plan).get_value()

    # ---- outputs --------------------------------------------------------------------------
    def _command(self, context):
        st = self.plan(context)
        if st.segment is None:
            return self._home, self._scenario.station.gripper.max_opening
        return st.segment.at(context.get_time())

    def _calc_joints(self, context, output):
        output.SetFromVector(self._command(context)[0])

    def _calc_driven_joints(self, context, output):
        q = self._command(context)[0]
        sigma = self._scenario.demonstrator.command_noise
        st = self.plan(context)
        free = st.segment is not None and st.step < NUM_STEPS and st.phase in FREE_SPACE_PHASES and st.segment.T > 0
        if sigma > 0 and free:
            t = context.get_time()
            envelope = np.sin(np.pi * np.clip((t - st.segment.t0) / st.segment.T, 0.0, 1.0))
            spec = context.get_abstract_parameter(self._spec).get_value()
            q = q + sigma * envelope * perturbation(spec.demo_seed, t)
        output.SetFromVector(q)

    def _calc_gripper(self, context, output):
        output.SetFromVector([self._command(context)[1]])

    def _calc_step(self, context, output):
        output.SetFromVector([self.plan(context).step])

    def _calc_deviation(self, context, output):
        st = self.plan(context)
        output.SetFromVector([self._deviation(context, st) if st.segment is not None and st.status == RUNNING else 0.0])

    def _calc_plan_ahead(self, context, output):
        output.SetFromVector(plan_ahead(self.plan(context), context.get_time(), self._tick).reshape(-1))

    def _calc_status(self, context, output):
        output.SetFromVector([self.plan(context).status])

    # ---- planning -------------------------------------------------------------------------
    def _update(self, context, state):
        st = self.plan(context)
        t = context.get_time()
        if st.status != RUNNING:
            return EventStatus.DidNothing()
        spec = context.get_abstract_parameter(self._spec).get_value()
        retimed = st
        if self._expert and st.segment is not None and st.segment.is_move:
            retimed = replace(st, segment=st.segment.retimed(self._measured(context)[0], t, RETIME_TOLERANCE))
        try:
            if st.segment is not None and not self._segment_over(context, retimed, t) \
                    and not (self._expert and self._off_plan(context, retimed, t)):
                if retimed.segment is st.segment:
                    return EventStatus.DidNothing()
                state.get_mutable_abstract_state(self._plan).set_value(retimed)
                return EventStatus.Succeeded()
            st = retimed
            replanned = False
            if self._expert and st.segment is not None:
                st, replanned = self._expert_check(context, st, t)
                if st is None:  # waiting for the arm to arrive
                    return EventStatus.DidNothing()
            new = self._next(context, st, spec, t)
            if replanned and new.segment is not None and new.segment.is_move:
                new = replace(new, segment=flying_start(new.segment, spec.speed_fraction))
        except PlanningFailure as e:
            new = replace(st, step=e.step, status=FAILED, message=f"step {e.step + 1} ({STEP_NAMES[e.step]}): {e}")
        state.get_mutable_abstract_state(self._plan).set_value(new)
        return EventStatus.Succeeded()

    # ---- the expert: answers from any state --------------------------------------------
    def _measured(self, context):
        q = np.asarray(self.get_input_port(0).Eval(context), float)
        g = float(self.get_input_port(2).Eval(context)[0])
        return q, g

    def _segment_over(self, context, st: DemoState, t: float) -> bool:
        """A scheduled segment is over at its end time; the expert's move when the arm is at
        its end (it waits for the arm, up to ARRIVAL_TIMEOUT, in _expert_check)."""
        if self._expert and st.segment.is_move and st.segment.progress(self._measured(context)[0])[0] > 0.999:
            return True
        return t >= st.segment.t_end

    def _deviation(self, context, st: DemoState) -> float:
        q, _ = self._measured(context)
        if st.segment.is_move:
            return st.segment.progress(q)[1]
        return float(np.max(np.abs(q - st.segment.q1)))

    def _off_plan(self, context, st: DemoState, t: float) -> bool:
        return self._deviation(context, st) > REPLAN_DEVIATION or self._world_says(context, st) is not None \
            or self._nut_over_cup(context, st)

    def _world_says(self, context, st: DemoState):
        """When the world is not what the current phase assumes: (step, phase, memory, reason),
        to go on as if that phase of that step had just ended (phase -1: start the step over);
        else None."""
        if st.step >= NUM_STEPS or st.phase < 0:
            return None
        poses = self.get_input_port(1).Eval(context)
        kind, target = STEPS[st.step]
        world = self._task_poses(poses)
        tcp = world.tcp
        _, g = self._measured(context)
        if kind == "pick":
            name = PICK_PHASES[st.phase]
            # a learner may be ahead of the plan: what the next steps build is already there
            if st.step == 0 and name == "above" and cup_in_box(world, self._scenario.task):
                return 1, len(PLACE_PHASES) - 1, {}, "the cup is in the box already"
            if st.step == 2 and name == "above" and nut_in_cup(world, self._scenario.task):
                return 3, len(PLACE_PHASES) - 1, {}, "the nut is in the cup already"
            # ... or behind it: what earlier steps built must still hold
            if st.step == 2 and name == "above" and not cup_in_box(world, self._scenario.task):
                return 0, -1, {}, "the cup is not in the box"
            if st.step == 4 and name == "above" and not nut_in_cup(world, self._scenario.task):
                return 2, -1, {}, "the nut is not in the cup"
            # tilted in the gripper (a learner's off-centre grasp) is not fallen: it still lifts and
            # places; only one lying on its side is out of a top-down grasp's reach
            if not is_upright(poses[self._body[target]], FALLEN_TILT_DEG) and not self._holds(poses, tcp, target):
                raise PlanningFailure(f"the {target} fell over", st.step)
            # held is where the object is, not how far the fingers closed: a learner's grasp that
            # pinches the cup's 4 mm wall closes to a few mm and still lifts it (the place plans
            # from how the object hangs, so it goes on from there)
            closed_on_it = g < self._opening(target) - GRIP_MARGIN
            if name in ("above", "descend") and self._holds(poses, tcp, target) and closed_on_it \
                    and poses[self._body[target]].translation()[2] > self._support(st.step, poses) + self._scenario.task.lifted_height / 2:
                return st.step, PICK_PHASES.index("close"), {"X_grasp": tcp, "opening": self._opening(target)}, \
                    f"the {target} is in the gripper already"
            X_planned = st.memory.get("X_WO")
            if name in ("descend", "close") and X_planned is not None:
                moved = np.linalg.norm(poses[self._body[target]].translation() - X_planned.translation())
                if moved > OBJECT_MOVED:
                    return st.step, -1, {}, f"the {target} moved {100 * moved:.0f} cm"
            if name == "lift" and not self._holds(poses, tcp, target):
                return st.step, -1, {}, f"the grasp of the {target} came up empty"
            return None
        held = "nut" if target == "cup_rim" else "cup"
        name = PLACE_PHASES[st.phase]
        if name in ("transit", "lower") and not self._holds(poses, tcp, held):
            if step_passed(st.step, world, self._scenario.task):  # put down where it belongs, by someone else
                return st.step, len(PLACE_PHASES) - 1, {}, f"the {held} is in place already"
            return st.step - 1, -1, {}, f"the {held} was dropped"
        return None

    def _support(self, step: int, poses) -> float:
        """Height of the surface the object of pick step `step` rests on: the box's floor for the
        cup with the nut, the table otherwise."""
        if step == 4:
            return float(poses[self._body["box"]].translation()[2]) + self._scenario.task.box_floor_height
        return 0.0

    def _task_poses(self, poses) -> TaskPoses:
        b = self._body
        return TaskPoses(poses[b["cup"]], poses[b["nut"]], poses[b["box"]], poses[self._tcp_body] @ self._X_BTcp)

    def _opening(self, name) -> float:
        width = min(float(np.linalg.norm(b - a)) for a, b in self._grasps[name])
        return min(self._scenario.station.gripper.max_opening, width + GRIP_MARGIN)

    def _holds(self, poses, tcp, name) -> bool:
        return float(np.linalg.norm(poses[self._body[name]].translation() - tcp.translation())) < self._scenario.task.held_distance

    def _nut_over_cup(self, context, st: DemoState) -> bool:
        """Carrying the nut to the cup or lowering it (step 4), and it is where it drops into the cup
        when let go (RELEASE_*)."""
        if st.step >= NUM_STEPS or st.phase < 0 or STEPS[st.step] != ("place", "cup_rim") \
                or PLACE_PHASES[st.phase] not in ("transit", "lower"):
            return False
        poses = self.get_input_port(1).Eval(context)
        world = self._task_poses(poses)
        if not self._holds(poses, world.tcp, "nut") or not is_upright(world.nut, FALLEN_TILT_DEG):
            return False
        middle = (world.cup.inverse() @ (world.nut @ located_at(self._scenario.task.nut_model))).ravel()
        above_rim = middle[2] - self._scenario.task.cup_height
        low, high = RELEASE_HEIGHT_ABOVE_RIM
        radius = RELEASE_RADIUS_IN_THE_OPENING if above_rim < 0.005 else RELEASE_RADIUS
        return bool(np.hypot(middle[0], middle[1]) < radius and low <= above_rim <= high)

    def _expert_check(self, context, st: DemoState, t: float):
        """(the plan to go on from (a phase to redo, a step to go back to), or None to wait;
        whether the arm was off its path, so the redone move starts in motion)."""
        q, g = self._measured(context)
        here = motion.here(q, st.segment.g1, t)
        says = self._world_says(context, st)
        if says is not None:  # go on from there, from where the arm is
            step, phase, memory, reason = says
            if STEPS[step][0] == "pick" and phase == PICK_PHASES.index("close"):
                here = motion.here(q, 0.0, t)  # in the gripper already: it stays closed as the lift begins
            return replace(st, step=step, phase=phase, segment=here, message=reason,
                           memory={**st.memory, **memory} if phase >= 0 else memory), False
        if self._nut_over_cup(context, st):  # let go here: the release holds the arm where it is
            return replace(st, phase=PLACE_PHASES.index("lower"), segment=here), False
        if self._deviation(context, st) > REPLAN_DEVIATION:
            # redo this step's last move (a close or an open redoes the move into contact)
            phase = st.phase - 1 if (st.phase % 4) == 2 else st.phase
            return replace(st, phase=phase - 1, segment=here), True
        contact = st.step < NUM_STEPS and (st.phase % 4) == 1  # the descent / the lowering
        tolerance = CONTACT_ARRIVAL_TOLERANCE if contact else ARRIVAL_TOLERANCE
        arrived = float(np.max(np.abs(q - st.segment.q1))) <= tolerance
        # into contact only once there; a free move goes on after a while (something in the way)
        if not arrived and (contact or t < st.segment.t_end + ARRIVAL_TIMEOUT):
            return None, False
        return st, False

    def _next(self, context, st: DemoState, spec: EpisodeSpec, t: float) -> DemoState:
        if st.segment is None:  # first call: start from home, gripper open
            q, g = np.asarray(self.get_input_port(0).Eval(context), float), self._scenario.station.gripper.max_opening
            st = replace(st, segment=motion.here(q, g, t))
        step, phase = st.step, st.phase + 1
        if step >= NUM_STEPS:  # the final settle has elapsed
            return replace(st, status=DONE)
        kind, target = STEPS[step]
        phases = PICK_PHASES if kind == "pick" else PLACE_PHASES
        if phase >= len(phases):
            step, phase = step + 1, 0
            if step >= NUM_STEPS:
                return replace(st, step=step, phase=0, segment=motion.hold(st.segment, SETTLE_TIME, t))
            kind, target = STEPS[step]
            phases = PICK_PHASES if kind == "pick" else PLACE_PHASES
        poses = self.get_input_port(1).Eval(context)
        rng = np.random.default_rng([spec.demo_seed, step, phase])
        plan = PhasePlanner(self, spec, poses, st.segment, dict(st.memory), rng, t)
        try:
            segment, memory = getattr(plan, f"{kind}_{phases[phase]}")(target)
        except PlanningFailure as e:
            raise PlanningFailure(str(e), step) from None
        return replace(st, step=step, phase=phase, segment=segment, memory=memory)


