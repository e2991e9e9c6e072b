"""The scripted demonstrator of any task file (Algorithm 1 of the thesis), as a Drake LeafSystem.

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
back to the pick when the held object was dropped, goes on past a place that someone else did,
and goes back to an earlier step when what it built was undone (task 2: the cup not in the box
before the nut is picked, the nut not in the cup before the cup is picked with it). It reads all
of this from the task's relations, not from step numbers, so it answers for any task file.
Recording uses expert=False: the plan as scheduled.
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
from hmlfd.world.models import load_grasp_points, located_at, task_body_indices
from hmlfd.world.predicates import is_upright, relation_holds, step_passed, support_height
from hmlfd.world.scenario import Scenario
from hmlfd.world.task import PICK, PLACE, load_shape

SETTLE_TIME = 0.6  # s held still at the very end, before the last step is scored
# The expert's tolerances (expert=True only)
RETIME_TOLERANCE = 0.1  # s: an arm this far ahead of or behind the move's clock sets the clock (one recorder sample)
REPLAN_DEVIATION = 0.1  # rad (largest joint): farther than this from the move's path, replan from where the arm is
ARRIVAL_TOLERANCE = 0.02  # rad: a move is over when the arm is this close to its end
CONTACT_ARRIVAL_TOLERANCE = 0.008  # rad: ... and this close before the gripper closes or opens
ARRIVAL_TIMEOUT = 2.0  # s past a free move's scheduled end after which the expert goes on regardless
OBJECT_MOVED = 0.015  # m the object may move from where its grasp was planned before the pick starts over
FALLEN_TILT_DEG = 30.0  # an object to pick tilted more than this has fallen over: no top-down grasp reaches it
# Where a held object drops into its target (task 2: the nut into the cup), whatever the joints: its
# middle this close to the target's axis, from this far below the rim (the nut fits through the
# cup's opening) to this far above it (the teacher's own release point is drop_clearance + half the
# nut above it). A learner that holds it there is told to let go, not to home in on the teacher's
# joints first. Measured, in 12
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


def phases_of(step) -> tuple:
    return PICK_PHASES if step.kind == PICK else PLACE_PHASES


class ScriptedDemonstrator(LeafSystem):
    """Inputs: joints (6), body_poses (abstract). Outputs: joint_command (6, rad: the plan),
    driven_joint_command (6, rad: the plan plus the DART-style perturbation, what drives the
    arm; equal to joint_command when demonstrator.command_noise is 0), gripper_command (1, m),
    step_index (1: 0..steps-1, the task's number of steps when done), status (1: 0 running, 1 done,
    -1 failed), deviation (1, expert mode: rad off the current move's path), plan_ahead (PLAN_AHEAD_TICKS x 8: the
    current move at the next recorder ticks, see plan_ahead). The plan lives
    in the context's abstract state; set the episode's randomness with `set_episode` before
    simulating."""

    def __init__(self, plant, scenario: Scenario, kinematics: Ur10Kinematics, drake_ik=None, expert: bool = False):
        super().__init__()
        self._expert = bool(expert)
        self._scenario = scenario
        self._kin = kinematics
        self._drake_ik = drake_ik
        self._task = task = scenario.task
        self._steps = task.steps
        self._n = task.num_steps
        self._step_names = task.step_names()
        self._body = task_body_indices(plant, task)
        gripper = plant.GetModelInstanceByName(scenario.station.gripper.model_instance)
        tcp = plant.GetFrameByName(scenario.station.gripper.tcp_frame, gripper)
        self._tcp_body = int(tcp.body().index())
        self._X_BTcp = tcp.GetFixedPoseInBodyFrame()
        self._grasps = {o.name: load_grasp_points(o.model).pairs() for o in task.objects}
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
        free = st.segment is not None and st.step < self._n and st.phase in FREE_SPACE_PHASES and st.segment.T > 0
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
            new = replace(st, step=e.step, status=FAILED, message=f"step {e.step + 1} ({self._step_names[e.step]}): {e}")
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
            or self._over_drop_target(context, st)

    def _world_says(self, context, st: DemoState):
        """When the world is not what the current phase assumes: (step, phase, memory, reason),
        to go on as if that phase of that step had just ended (phase -1: start the step over);
        else None. Read from the task's relations, for any task."""
        if st.step >= self._n or st.phase < 0:
            return None
        poses = self.get_input_port(1).Eval(context)
        task, s = self._task, self._steps[st.step]
        world = self._world(poses)
        tcp = world["tcp"]
        _, g = self._measured(context)
        if s.kind == PICK:
            name, target = PICK_PHASES[st.phase], s.pick
            nxt = st.step + 1
            if name == "above":
                # a learner may be ahead of the plan: the place this pick is for holds already
                if nxt < self._n and self._steps[nxt].kind == PLACE and step_passed(task, nxt, world):
                    return nxt, len(PLACE_PHASES) - 1, {}, f"the {target} is {_relation(self._steps[nxt])} already"
                # ... or behind it: what earlier places built (but the object to pick now) must still hold
                for other, i in sorted(task.standing(st.step).items(), key=lambda kv: kv[1]):
                    if other != target and not relation_holds(task, self._steps[i], world):
                        return i - 1, -1, {}, f"the {other} is not {_relation(self._steps[i])}"
            # tilted in the gripper (a learner's off-centre grasp) is not fallen: it still lifts and
            # places; only one lying on its side is out of a top-down grasp's reach
            if not is_upright(poses[self._body[target]], FALLEN_TILT_DEG) and not self._holds(poses, tcp, target):
                raise PlanningFailure(f"the {target} fell over", st.step)
            # held is where the object is, not how far the fingers closed: a learner's grasp that
            # pinches the cup's 4 mm wall closes to a few mm and still lifts it (the place plans
            # from how the object hangs, so it goes on from there)
            closed_on_it = g < self._opening(target) - GRIP_MARGIN
            support = support_height(task, st.step, target, world)
            if name in ("above", "descend") and self._holds(poses, tcp, target) and closed_on_it \
                    and poses[self._body[target]].translation()[2] > support + task.lifted_height / 2:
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
        name = PLACE_PHASES[st.phase]
        if name in ("transit", "lower") and not self._holds(poses, tcp, s.place):
            if step_passed(task, st.step, world):  # put down where it belongs, by someone else
                return st.step, len(PLACE_PHASES) - 1, {}, f"the {s.place} is {_relation(s)} already"
            return st.step - 1, -1, {}, f"the {s.place} was dropped"
        return None

    def _world(self, poses) -> dict:
        """name -> pose of every object and landmark, and the tcp's as "tcp"."""
        return {**{name: poses[i] for name, i in self._body.items()}, "tcp": poses[self._tcp_body] @ self._X_BTcp}

    def _opening(self, name) -> float:
        width = min(float(np.linalg.norm(b - a)) for a, b in self._grasps[name])
        return min(self._scenario.station.gripper.max_opening, width + GRIP_MARGIN)

    def _holds(self, poses, tcp, name) -> bool:
        return float(np.linalg.norm(poses[self._body[name]].translation() - tcp.translation())) < self._task.held_distance

    def _over_drop_target(self, context, st: DemoState) -> bool:
        """Carrying an object to drop it into its target (task 2: the nut to the cup) or lowering
        it, and it is where it drops in when let go (RELEASE_*)."""
        if st.step >= self._n or st.phase < 0 or not self._steps[st.step].drop \
                or PLACE_PHASES[st.phase] not in ("transit", "lower"):
            return False
        s = self._steps[st.step]
        poses = self.get_input_port(1).Eval(context)
        world = self._world(poses)
        if not self._holds(poses, world["tcp"], s.place) or not is_upright(world[s.place], FALLEN_TILT_DEG):
            return False
        middle = (world[s.into].inverse() @ (world[s.place] @ located_at(self._task.model_of(s.place)))).ravel()
        above_rim = middle[2] - load_shape(self._task.model_of(s.into)).height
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
            if self._steps[step].kind == PICK and phase == PICK_PHASES.index("close"):
                here = motion.here(q, 0.0, t)  # in the gripper already: it stays closed as the lift begins
            return replace(st, step=step, phase=phase, segment=here, message=reason,
                           memory={**st.memory, **memory} if phase >= 0 else memory), False
        if self._over_drop_target(context, st):  # let go here: the release holds the arm where it is
            return replace(st, phase=PLACE_PHASES.index("lower"), segment=here), False
        if self._deviation(context, st) > REPLAN_DEVIATION:
            # redo this step's last move (a close or an open redoes the move into contact)
            phase = st.phase - 1 if (st.phase % 4) == 2 else st.phase
            return replace(st, phase=phase - 1, segment=here), True
        contact = st.step < self._n and (st.phase % 4) == 1  # the descent / the lowering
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
        if step >= self._n:  # the final settle has elapsed
            return replace(st, status=DONE)
        if phase >= len(phases_of(self._steps[step])):
            step, phase = step + 1, 0
            if step >= self._n:
                return replace(st, step=step, phase=0, segment=motion.hold(st.segment, SETTLE_TIME, t))
        s = self._steps[step]
        poses = self.get_input_port(1).Eval(context)
        rng = np.random.default_rng([spec.demo_seed, step, phase])
        plan = PhasePlanner(self, spec, poses, st.segment, dict(st.memory), rng, t)
        try:
            segment, memory = getattr(plan, f"{s.kind}_{phases_of(s)[phase]}")(step)
        except PlanningFailure as e:
            raise PlanningFailure(str(e), step) from None
        return replace(st, step=step, phase=phase, segment=segment, memory=memory)


def _relation(step) -> str:
    """How a place step's object ends up: "in the box", "on the table"."""
    return f"{'in' if step.into else 'on'} the {step.target}"
