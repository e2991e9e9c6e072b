"""The hierarchy of replay (thesis §5.4): the LSTM drives the arm, and each grasp segment it
enters is handed to the grasp skill of that segment's object.

    LSTM action_type == grasp  ->  search: the tcp goes to search_height above the support,
    (or, after a place skill,      gripper opened for the object, over where the hierarchy let
    next_grasp_wait without one)   go of it last, or where the demonstrations grasped it, or
                                   where it is; the skill's GPN searches the wrist depth image,
                                   re-rendered as its overhead camera would see it, over views
                                   +-search_reach around there
                               ->  view: the tcp goes to view_height above the best grasp found;
                                   the GPN proposes again on this closer image, and with
                                   centre_grasps the grasp moves onto the axis of the object
                                   located there (its grasps are diameters)
                               ->  approach, descend, close, lift (IK, minimum-jerk)
                               ->  with hierarchy.places "skills": the place skill of this
                                   release (places.json, learned from the demonstrations'
                                   release segments) carries the object: transit above its
                                   target (in the world frame, or over an object the hierarchy
                                   placed before, found again in the wrist depth image), lower,
                                   open, retreat; then control returns to the LSTM
                                   (with hand_back "hold" and grasps to come, the arm stays
                                   where it retreated until the next grasp skill starts)
                               ->  with "lstm": control returns to the LSTM; the gripper stays
                                   closed, and no new grasp starts, until its next release segment

Under the LSTM, the switch passes its joint command on through a rate limit (speed_fraction of
the UR10 limits), which also makes each hand-back smooth: the LSTM's command, predicted while
the skill moved the arm, can lie far from where the skill left it, and a jump there flings a
held cup out of the fingers (measured).

`HierarchicalSwitch` is that logic as a LeafSystem; its plan lives in abstract state;
`grasp_switch` makes one from a skill library. `HierarchicalController` is the vision LSTM of a
bundle and its switch as one Drake Diagram, for a diagram of your own: inputs rgb_left,
rgb_right, ee_pose, joints, gripper (as `LearnedController`), depth (the wrist depth image) and
depth_camera_pose; outputs joint_command, gripper_command, action_type and mode.
"""

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import Diagram, DiagramBuilder, EventStatus, LeafSystem
from pydrake.systems.primitives import PassThrough
from pydrake.systems.sensors import CameraConfig, ImageDepth32F

from hmlfd.grasping.labels import depth_points
from hmlfd.world.models import load_grasp_points
from hmlfd.errors import HmlfdError
from hmlfd.grasping.proposal import GraspProposal, load_skill
from hmlfd.kinematics.motion import Segment
from hmlfd.motion import primitives as motion
from hmlfd.kinematics.ur10_ik import VELOCITY_LIMITS, Ur10Kinematics
from hmlfd.learning.action_types import GRASP, RELEASE
from hmlfd.learning.bundle import PolicyBundle
from hmlfd.learning.places import PlaceSkills, load_place_skills
from hmlfd.replay.controller import TrainingCameras, add_learned_controller
from hmlfd.world.scenario import HierarchyConfig

LSTM, SKILL = 0, 1
SKILL_PHASES = ("search", "view", "approach", "descend", "close", "lift")
PLACE_PHASES = ("transit", "look", "lower", "open", "retreat")
MIN_LOCATE_POINTS = 20  # seen points an object must show to be located


def support_height(points_W: np.ndarray, bin_size: float = HierarchyConfig.support_bin) -> float:
    """Height of the surface the objects stand on: the mode of the seen points' heights (bins of
    `bin_size`). A low percentile is fooled near the table's edge, where the camera sees its sides."""
    z = points_W[:, 2]
    edges = np.arange(z.min(), z.max() + 2 * bin_size, bin_size)
    counts, edges = np.histogram(z, edges)
    k = int(np.argmax(counts))
    return float(np.median(z[(z >= edges[k]) & (z <= edges[k + 1])]))


def wrist_points(depth_image: ImageDepth32F, X_WC: RigidTransform, K: np.ndarray, X_WTcp: RigidTransform,
                 self_margin: float) -> np.ndarray:
    """(N, 3) world points the wrist depth camera sees beyond the gripper: pixels nearer than
    `self_margin` past the tcp (along the camera's axis) are the fingers themselves."""
    depth = np.asarray(depth_image.data, dtype=float)[..., 0]
    tcp_depth = (X_WC.inverse() @ X_WTcp.translation())[2]
    keep = np.isfinite(depth.ravel()) & (depth.ravel() > tcp_depth + self_margin) & (depth.ravel() < 1.5)
    return depth_points(np.where(np.isfinite(depth), depth, 0.0), X_WC.GetAsMatrix4(), K)[keep]


def axial_grasps(object_name: str) -> float | None:
    """The height of the grasps above the object's origin (m) if every user-defined grasp of the
    object is a diameter at one height (its fingertips' midpoint on the object's z axis: then a
    grasp centred on the located axis at that height is one of them), else None."""
    grasps = load_grasp_points(object_name).grasps
    middles = np.array([(np.asarray(g.fingertip_a) + np.asarray(g.fingertip_b)) / 2 for g in grasps])
    if np.all(np.hypot(middles[:, 0], middles[:, 1]) < 1e-3) and np.ptp(middles[:, 2]) < 1e-3:
        return float(middles[:, 2].mean())
    return None


def locate_round(points_W: np.ndarray, near_xy, reach: float, low_z: float, high_z: float = np.inf, rounds: int = 3):
    """(centre xy, top z) of a round object (cup, nut) seen from above: the circle fitted (Kasa's
    algebraic fit) to the points between low_z and high_z within `reach` of near_xy, re-centred
    `rounds` times; or None when fewer than MIN_LOCATE_POINTS are there. A circle, not the
    points' mean, since a camera beside the axis sees more of the wall on its own side."""
    centre = np.asarray(near_xy, float)[:2]
    band = points_W[(points_W[:, 2] > low_z) & (points_W[:, 2] < high_z)]
    for _ in range(rounds):
        near = band[np.linalg.norm(band[:, :2] - centre, axis=1) < reach]
        if len(near) < MIN_LOCATE_POINTS:
            return None
        x, y = near[:, 0] - centre[0], near[:, 1] - centre[1]
        A = np.column_stack([x, y, np.ones_like(x)])
        (a, b, _), *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
        shift = np.array([a / 2, b / 2])
        if not np.all(np.isfinite(shift)) or np.linalg.norm(shift) > reach:
            return None
        centre = centre + shift
    return centre, float(np.percentile(near[:, 2], 95))


@dataclass(frozen=True)
class HierarchyState:
    mode: int = LSTM
    grasps_started: int = 0  # grasp segments handed to a skill so far
    armed: bool = True  # the LSTM has left its last grasp segment
    holding: bool = False  # a skill grasped; keep the gripper closed until the LSTM releases
    phase: int = -1  # index into SKILL_PHASES while mode == SKILL
    segment: Segment | None = None
    floor_z: float = 0.0
    q_grasp: np.ndarray | None = None
    X_grasp: RigidTransform | None = None
    events: tuple = ()  # (time, message) of each skill's start, grasp and failure
    command: np.ndarray | None = None  # the rate-limited joint command under the LSTM
    placing: bool = False  # mode SKILL: a place skill moves (phase indexes PLACE_PHASES), not a grasp skill
    hang: float = 0.0  # m of the tcp above the held object's origin, seen at the grasp
    held_offset: tuple = (0.0, 0.0)  # m, the held object's centre less the tcp (x, y), seen at the grasp
    placed: tuple = ()  # (object, xyz) where each place skill let go of its object
    X_release: RigidTransform | None = None
    handed_back_at: float | None = None  # s: when the last place skill gave control back to the LSTM


class HierarchicalSwitch(LeafSystem):
    """Inputs: action_type (1, from the LSTM), lstm_joint_command (6), lstm_gripper_command (1),
    joints (6), depth (ImageDepth32F, wrist), depth_camera_pose (RigidTransform X_WC).
    Outputs: joint_command (6, rad), gripper_command (1, m), mode (1: 0 LSTM, 1 skill),
    skill_phase (1: index into SKILL_PHASES while a grasp skill moves, else -1), place_phase (1:
    index into PLACE_PHASES while a place skill moves, else -1)."""

    def __init__(self, skills: dict[str, GraspProposal], config: HierarchyConfig, kinematics: Ur10Kinematics,
                 depth_K: np.ndarray, openings: dict[str, float], lower, upper, drake_ik=None,
                 update_period: float = 0.02, places: PlaceSkills | None = None):
        super().__init__()
        missing = [o for o in config.grasp_objects if o not in skills]
        if missing:
            raise ValueError(f"no grasp skill given for {', '.join(missing)}")
        if places is not None:
            held = [p.object for p in places.places]
            if held != list(config.grasp_objects[:len(held)]):
                raise HmlfdError(f"the place skills let go of {held}, but the hierarchy grasps "
                                 f"{list(config.grasp_objects)}: learn them from this task's demonstrations")
        self._places = places
        self._axial = {o: axial_grasps(o) for o in skills}
        self._skills, self._cfg, self._kin = skills, config, kinematics
        self._K, self._openings = np.asarray(depth_K), openings
        self._lower, self._upper, self._drake_ik = np.asarray(lower), np.asarray(upper), drake_ik
        self._max_step = config.motion.speed_fraction * VELOCITY_LIMITS * update_period  # rad per update
        self.DeclareVectorInputPort("action_type", 1)
        self.DeclareVectorInputPort("lstm_joint_command", 6)
        self.DeclareVectorInputPort("lstm_gripper_command", 1)
        self.DeclareVectorInputPort("joints", 6)
        self.DeclareAbstractInputPort("depth", AbstractValue.Make(ImageDepth32F()))
        self.DeclareAbstractInputPort("depth_camera_pose", AbstractValue.Make(RigidTransform()))
        self._plan = self.DeclareAbstractState(AbstractValue.Make(HierarchyState()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(update_period, 0.0, self._update)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._start)
        plan = {self.abstract_state_ticket(self._plan)}
        self.DeclareVectorOutputPort("joint_command", 6, self._calc_joints, plan | {self.time_ticket()})
        self.DeclareVectorOutputPort("gripper_command", 1, self._calc_gripper,
                                     plan | {self.time_ticket(), self.input_port_ticket(self.get_input_port(2).get_index())})
        self.DeclareVectorOutputPort("mode", 1, lambda c, o: o.SetFromVector([self.state(c).mode]), plan)
        self.DeclareVectorOutputPort("skill_phase", 1, lambda c, o: o.SetFromVector(
            [self.state(c).phase if self.state(c).mode == SKILL and not self.state(c).placing else -1]), plan)
        self.DeclareVectorOutputPort("place_phase", 1, lambda c, o: o.SetFromVector(
            [self.state(c).phase if self.state(c).mode == SKILL and self.state(c).placing else -1]), plan)

    def state(self, context) -> HierarchyState:
        return context.get_abstract_state(self._plan).get_value()

    # ---- outputs --------------------------------------------------------------------------
    def _calc_joints(self, context, output):
        st = self.state(context)
        if st.mode == SKILL:
            output.SetFromVector(st.segment.at(context.get_time())[0])
        else:
            output.SetFromVector(st.command)

    def _calc_gripper(self, context, output):
        st = self.state(context)
        if st.mode == SKILL:
            output.SetFromVector([st.segment.at(context.get_time())[1]])
        elif st.holding:
            output.SetFromVector([0.0])
        else:
            output.SetFromVector(self.get_input_port(2).Eval(context))

    # ---- the plan -------------------------------------------------------------------------
    def _start(self, context, state):
        q = np.asarray(self.get_input_port(3).Eval(context), float)
        state.get_mutable_abstract_state(self._plan).set_value(HierarchyState(command=q))
        return EventStatus.Succeeded()

    def _update(self, context, state):
        st, t = self.state(context), context.get_time()
        if st.mode == SKILL:
            if t < st.segment.t_end:
                return EventStatus.DidNothing()
            new = self._next_place_phase(context, st, t) if st.placing else self._next_phase(context, st, t)
            if new.mode == LSTM:  # the LSTM's command is rate-limited from where the skill left the arm
                new = replace(new, command=np.asarray(st.segment.at(t)[0], float))
        else:
            action_type = int(round(self.get_input_port(0).Eval(context)[0]))
            new = st
            if action_type != GRASP and not st.armed:
                new = replace(new, armed=True)
            if action_type == RELEASE and st.holding:
                new = replace(new, holding=False)
            # a new grasp only after a release: a grasp segment the LSTM predicts while it carries is spurious
            more = not new.holding and st.grasps_started < len(self._cfg.grasp_objects)
            late = st.handed_back_at is not None and t - st.handed_back_at > self._cfg.next_grasp_wait
            if more and ((action_type == GRASP and new.armed) or late):
                new = self._start_skill(context, st, t, late)
            elif not (more and st.handed_back_at is not None and self._cfg.hand_back == "hold"):
                target = np.asarray(self.get_input_port(1).Eval(context), float)
                new = replace(new, command=st.command + np.clip(target - st.command, -self._max_step, self._max_step))
        state.get_mutable_abstract_state(self._plan).set_value(new)
        return EventStatus.Succeeded()

    def _object(self, st: HierarchyState) -> str:
        return self._cfg.grasp_objects[st.grasps_started - 1]

    def _fail(self, st: HierarchyState, t: float, why: str) -> HierarchyState:
        """Back to the LSTM without a grasp (its grasp segment must end before the next skill)."""
        return replace(st, mode=LSTM, phase=-1, segment=None, armed=False, holding=False,
                       events=st.events + ((t, f"grasp {st.grasps_started} ({self._object(st)}) failed: {why}"),))

    def _ik(self, X, q_ref):
        return self._kin.solve(X, q_ref, self._lower, self._upper, self._drake_ik).q

    def _seen_points(self, context) -> np.ndarray:
        q = self.get_input_port(3).Eval(context)
        return wrist_points(self.get_input_port(4).Eval(context), self.get_input_port(5).Eval(context), self._K,
                            self._kin.tcp_pose(q), self._cfg.self_margin)

    def _look_from(self, q0, xy, height, yaw=None):
        """Joints that put the tcp straight down `height` above the support at `xy`, or None."""
        X_tcp = self._kin.tcp_pose(q0)
        if yaw is None:
            yaw = float(RollPitchYaw(X_tcp.rotation()).yaw_angle())
        X = RigidTransform(RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(np.pi), [xy[0], xy[1], height])
        return self._ik(X, q0), X

    def _start_skill(self, context, st: HierarchyState, t: float, late: bool = False) -> HierarchyState:
        st = replace(st, mode=SKILL, grasps_started=st.grasps_started + 1, armed=False, holding=False, phase=0,
                     handed_back_at=None)
        obj = self._object(st)
        q0 = np.asarray(self.get_input_port(3).Eval(context), float)
        points = self._seen_points(context)
        p = self._kin.tcp_pose(q0).translation()
        # With no support below the tcp in sight (the camera looks up or sideways), search above
        # the surface the robot itself stands on.
        floor_z = support_height(points, self._cfg.support_bin) if len(points) else p[2]
        if floor_z >= p[2]:
            floor_z = float(self._kin.X_WBase.translation()[2])
        centre, support = self._search_centre(st, obj, p[:2])
        if support is not None:  # what the camera sees from here is not what is under the search
            floor_z = support
        q_search, X = self._look_from(q0, centre, floor_z + self._cfg.search_height)
        if q_search is None:
            return self._fail(st, t, f"search pose {np.round(X.translation(), 3).tolist()} unreachable")
        g0 = float(self.get_input_port(2).Eval(context)[0])
        search = motion.free_move(motion.here(q0, g0, t), q_search, t, self._cfg.motion.speed_fraction, self._openings[obj])
        why = f" (no grasp segment from the LSTM in {self._cfg.next_grasp_wait:g} s)" if late else ""
        return replace(st, segment=search, floor_z=floor_z,
                       events=st.events + ((t, f"grasp {st.grasps_started} ({obj}): skill takes over{why}"),))

    def _located_grasp(self, points, obj: str, X_tcp: RigidTransform, floor_z: float, reach: float):
        """A grasp of the object found nearest below the tcp, from straight above at its grasp
        points' height, or None: where the GPN proposes nothing, an object whose grasps are all
        diameters can still be taken across its located axis."""
        cfg = self._cfg
        rising = points[points[:, 2] > floor_z + cfg.locate_rise[obj]]
        distance = np.linalg.norm(rising[:, :2] - X_tcp.translation()[:2], axis=1)
        if not np.any(distance < reach):
            return None
        nearest = rising[np.argmin(distance), :2]
        found = locate_round(points, nearest, cfg.locate_reach[obj], floor_z + cfg.locate_rise[obj])
        if found is None:
            return None
        yaw = float(RollPitchYaw(X_tcp.rotation()).yaw_angle())
        return RigidTransform(RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(np.pi),
                              [found[0][0], found[0][1], floor_z + self._rest_height(obj) + self._axial[obj]])

    def _rest_height(self, obj: str) -> float:
        """m of the object's origin above the support it stands on (from the place skills)."""
        return self._places.rest_height.get(obj, 0.0) if self._places is not None else 0.0

    def _placed_at(self, st: HierarchyState, obj: str):
        """Where the hierarchy last let go of the object's origin (xyz), or None."""
        placed = [p for o, p in st.placed if o == obj]
        return np.asarray(placed[-1]) if placed else None

    def _remembered(self, st: HierarchyState, obj: str):
        """Where the hierarchy last let go of the object (x, y), or None."""
        placed = self._placed_at(st, obj)
        return None if placed is None else placed[:2]

    def _search_centre(self, st: HierarchyState, obj: str, tcp_xy):
        """(xy, support z or None) where the first look of a grasp is centred: where the hierarchy
        let go of this object last; else, with place skills, where the demonstrations' grasp took
        it; else under the tcp (the support there is what the camera sees)."""
        remembered = self._remembered(st, obj)
        if remembered is not None:
            return remembered, None  # let go of in the air: the support is seen on the way
        if self._places is not None and st.grasps_started <= len(self._places.places):
            grasped_at = self._places.places[st.grasps_started - 1].grasped_at
            if grasped_at is not None:
                return np.asarray(grasped_at[:2]), float(grasped_at[2] - self._rest_height(obj))
        return np.asarray(tcp_xy), None

    def _search_reach(self, st: HierarchyState, obj: str) -> float:
        """How far around the search's centre the GPN may look: near where the hierarchy let go of
        the object, if it did (another object's edge nearby must not outscore it), else search_reach."""
        if self._remembered(st, obj) is not None:
            return min(self._cfg.search_reach, 2 * self._cfg.locate_reach[obj])
        return self._cfg.search_reach

    def _look(self, context, st: HierarchyState):
        """(points, floor_z) the wrist depth camera sees now."""
        points = self._seen_points(context)
        floor_z = support_height(points, self._cfg.support_bin) if len(points) else st.floor_z
        return points, floor_z

    def _next_phase(self, context, st: HierarchyState, t: float) -> HierarchyState:
        seg, phase = st.segment, st.phase + 1
        cfg = self._cfg
        if phase >= len(SKILL_PHASES):  # lifted: a place skill carries the object, or the LSTM (gripper closed)
            if self._places is not None and st.grasps_started <= len(self._places.places):
                return self._start_place(context, st, t)
            return replace(st, mode=LSTM, phase=-1, segment=None, holding=True)
        name = SKILL_PHASES[phase]
        obj = self._object(st)
        skill = self._skills[obj]
        if name == "view":
            points, floor_z = self._look(context, st)
            here, reach = self._kin.tcp_pose(seg.q1), self._search_reach(st, obj)
            X_found, score = skill.search(points, here.translation()[:2], floor_z, reach)
            fallback = ""
            if X_found is None and cfg.centre_grasps and self._axial[obj] is not None:
                X_found = self._located_grasp(points, obj, here, floor_z, reach)
                fallback = " (the GPN found none over its threshold: the object located nearest)"
            if X_found is None:
                return self._fail(st, t, "the skill found no grasp")
            xy = found_xy = X_found.translation()[:2]
            remembered, where = self._remembered(st, obj), ""
            if remembered is not None:  # the GPN never saw a cup in a box: where the hierarchy let go of it is surer
                xy, where = remembered, f"; looking again where it was let go, {np.round(remembered, 3).tolist()}"
            q_view, X = self._look_from(seg.q1, xy, floor_z + cfg.view_height)
            if q_view is None:
                return self._fail(st, t, f"view pose {np.round(X.translation(), 3).tolist()} unreachable")
            return replace(st, phase=phase, segment=motion.free_move(seg, q_view, t, cfg.motion.speed_fraction), floor_z=floor_z,
                           X_grasp=X_found, events=st.events + ((t, f"grasp {st.grasps_started} ({obj}): found, score "
                                                                  f"{score:.2f} at {np.round(found_xy, 3).tolist()}"
                                                                  f"{fallback}{where}"),))
        if name == "approach":
            points, floor_z = self._look(context, st)
            image, X_WV = skill.virtual_view(points, self._kin.tcp_pose(seg.q1).translation()[:2], floor_z)
            X_grasp, score = skill.propose(image, X_WV)
            if X_grasp is None:  # the close look found nothing: go for what the search found
                X_grasp, score = st.X_grasp, 0.0
            p = X_grasp.translation()
            centred = ""
            if cfg.centre_grasps and self._axial[obj] is not None:
                reach = cfg.locate_reach[obj]
                remembered = self._remembered(st, obj)
                found = locate_round(points, p[:2] if remembered is None else remembered, reach,
                                     floor_z + cfg.locate_rise[obj])
                if found is not None:  # onto the axis, at the grasp points' height above the support around it
                    ring = np.linalg.norm(points[:, :2] - found[0], axis=1)
                    ring = points[(ring > reach) & (ring < 1.5 * reach)]
                    floor_z = support_height(ring, cfg.support_bin) if len(ring) >= MIN_LOCATE_POINTS else floor_z
                    centred = f", centred {np.linalg.norm(found[0] - p[:2]) * 100:.1f} cm onto the {obj}'s axis"
                    p = np.array([found[0][0], found[0][1], floor_z + self._rest_height(obj) + self._axial[obj]])
            X_grasp = RigidTransform(X_grasp.rotation(), [p[0], p[1], max(p[2], floor_z + cfg.motion.min_tcp_height)])
            best = motion.top_down_joints(self._ik, X_grasp, seg.q1, cfg.motion.approach_height)
            if best is None:
                return self._fail(st, t, f"grasp at {np.round(X_grasp.translation(), 3).tolist()} unreachable")
            q_pre, q_grasp = best
            hang, held_offset = self._held_geometry(points, obj, X_grasp, floor_z)
            return replace(st, phase=phase, segment=motion.free_move(seg, q_pre, t, cfg.motion.speed_fraction), floor_z=floor_z,
                           q_grasp=q_grasp, X_grasp=X_grasp, hang=hang, held_offset=held_offset,
                           events=st.events + ((t, f"grasp {st.grasps_started} ({obj}): score {score:.2f} at "
                                                   f"{np.round(X_grasp.translation(), 3).tolist()}{centred}"),))
        if name == "descend":
            return replace(st, phase=phase, segment=motion.contact_move(seg, st.q_grasp, t, cfg.motion.speed_fraction))
        if name == "close":
            return replace(st, phase=phase, segment=motion.close(seg, t))
        q_lift = self._ik(motion.raised(st.X_grasp, cfg.motion.lift_height), seg.q1)
        if q_lift is None:
            return self._fail(st, t, "lift pose unreachable")
        return replace(st, phase=phase, segment=motion.contact_move(seg, q_lift, t, cfg.motion.speed_fraction))

    # ---- the place skills ---------------------------------------------------------------------
    def _held_geometry(self, points, obj: str, X_grasp: RigidTransform, floor_z: float):
        """(hang, held_offset) of a grasp about to be taken: how far the tcp will be above the
        object's origin, and where the object's centre lies from the tcp (x, y; zero where it is
        not found in the image)."""
        hang = float(X_grasp.translation()[2] - (floor_z + self._rest_height(obj)))
        found = locate_round(points, X_grasp.translation()[:2], self._cfg.locate_reach[obj],
                             floor_z + self._cfg.locate_rise[obj])
        offset = (0.0, 0.0) if found is None else tuple(float(v) for v in found[0] - X_grasp.translation()[:2])
        return hang, offset

    def _release_pose(self, st: HierarchyState, X_tcp: RigidTransform, p_object) -> RigidTransform:
        """The tcp pose, turned as it is now, that holds the object's origin at p_object."""
        p = np.asarray(p_object, float) + [-st.held_offset[0], -st.held_offset[1], st.hang]
        return RigidTransform(X_tcp.rotation(), p)

    def _place(self, st: HierarchyState):
        """The place skill of the object the last grasp skill took (one release per grasp)."""
        return self._places.places[st.grasps_started - 1]

    def _place_failed(self, st: HierarchyState, t: float, why: str) -> HierarchyState:
        """Back to the LSTM, still holding: its own release segment lets go."""
        return replace(st, mode=LSTM, phase=-1, segment=None, placing=False, holding=True,
                       events=st.events + ((t, f"place {st.grasps_started} ({self._object(st)}) failed: {why}"),))

    def _start_place(self, context, st: HierarchyState, t: float) -> HierarchyState:
        place = self._place(st)
        st = replace(st, placing=True, phase=0)
        seg, cfg = st.segment, self._cfg
        X_tcp = self._kin.tcp_pose(seg.q1)
        if place.frame == "world":
            X_release = self._release_pose(st, X_tcp, place.offset)
            X_goal, what = motion.raised(X_release, cfg.motion.approach_height), "release"
        else:  # look at where the frame's object was let go, from view_height above it
            guess = self._placed_at(st, place.frame)
            if guess is None:
                return self._place_failed(st, t, f"its frame, the {place.frame}, was not placed by the hierarchy")
            X_release = None
            X_goal, what = RigidTransform(X_tcp.rotation(), [guess[0], guess[1], guess[2] + cfg.view_height]), "view"
        q_goal = self._ik(X_goal, seg.q1)
        if q_goal is None:
            return self._place_failed(st, t, f"{what} pose {np.round(X_goal.translation(), 3).tolist()} unreachable")
        return replace(st, segment=motion.free_move(seg, q_goal, t, cfg.motion.speed_fraction), X_release=X_release,
                       events=st.events + ((t, f"place {st.grasps_started} ({place.object}, {place.frame} frame): "
                                               "skill takes over"),))

    def _next_place_phase(self, context, st: HierarchyState, t: float) -> HierarchyState:
        seg, phase, cfg = st.segment, st.phase + 1, self._cfg
        place = self._place(st)
        if phase >= len(PLACE_PHASES):  # retreated: the LSTM goes on to the next grasp
            p = st.X_release.translation() + [st.held_offset[0], st.held_offset[1], -st.hang]
            return replace(st, mode=LSTM, phase=-1, segment=None, placing=False, holding=False, armed=False,
                           placed=st.placed + ((place.object, tuple(float(v) for v in p)),), handed_back_at=t)
        name = PLACE_PHASES[phase]
        X_tcp = self._kin.tcp_pose(seg.q1)
        if name == "look":
            if st.X_release is not None:  # a world-frame place: nothing to look at
                return replace(st, phase=phase, segment=motion.hold(seg, 0.0, t))
            points, floor_z = self._look(context, st)
            guess = self._placed_at(st, place.frame)
            below_held = X_tcp.translation()[2] - st.hang - 0.01  # the held object itself is not the frame
            found = locate_round(points, guess[:2], cfg.locate_reach[place.frame],
                                 floor_z + cfg.locate_rise[place.frame], below_held)
            if found is None:
                return self._place_failed(st, t, f"the {place.frame} is not in sight")
            p_frame = np.array([found[0][0], found[0][1], guess[2]])
            X_release = self._release_pose(st, X_tcp, p_frame + np.asarray(place.offset))
            q_above = self._ik(motion.raised(X_release, cfg.motion.approach_height), seg.q1)
            if q_above is None:
                return self._place_failed(st, t, f"release over the {place.frame} at "
                                                 f"{np.round(X_release.translation(), 3).tolist()} unreachable")
            return replace(st, phase=phase, segment=motion.free_move(seg, q_above, t, cfg.motion.speed_fraction),
                           X_release=X_release, events=st.events + ((t, f"place {st.grasps_started}: the {place.frame} "
                                                                         f"found at {np.round(found[0], 3).tolist()}"),))
        if name == "lower":
            q_release = self._ik(st.X_release, seg.q1)
            if q_release is None:
                return self._place_failed(st, t, f"release pose {np.round(st.X_release.translation(), 3).tolist()} unreachable")
            return replace(st, phase=phase, segment=motion.contact_move(seg, q_release, t, cfg.motion.speed_fraction))
        if name == "open":
            return replace(st, phase=phase, segment=motion.release(seg, self._openings[place.object], t))
        # up to lift_height, not approach_height: the LSTM's first moves after a hand-back sank
        # the open fingers onto the cup the nut had just gone into, and knocked it over (traced)
        q_above = self._ik(motion.raised(st.X_release, cfg.motion.lift_height), seg.q1)
        if q_above is None:  # let go already: stay, and hand back to the LSTM
            q_above = seg.q1
        return replace(st, phase=phase, segment=motion.contact_move(seg, q_above, t, cfg.motion.speed_fraction))


def grasp_switch(skills: Path, config: HierarchyConfig, kinematics: Ur10Kinematics, depth_camera: CameraConfig,
                 max_opening: float, drake_ik=None) -> HierarchicalSwitch:
    """The HierarchicalSwitch with the grasp skills of `config.grasp_objects` from the skill
    library `skills`, seeing through the depth camera `depth_camera` (its intrinsics). Each
    skill opens the fingers as far as they were open when its grasps were labelled, at most
    `max_opening`."""
    objects = sorted(set(config.grasp_objects))
    proposals = {o: GraspProposal(*load_skill(Path(skills), o)) for o in objects}
    openings = {o: min(float(proposals[o].meta["opening"]), max_opening) for o in objects}
    K = np.array(depth_camera.MakeCameras()[1].core().intrinsics().intrinsic_matrix())
    places = load_place_skills(Path(skills)) if config.places == "skills" else None
    return HierarchicalSwitch(proposals, config, kinematics, K, openings, np.asarray(config.motion.joint_lower),
                              np.asarray(config.motion.joint_upper), drake_ik, places=places)


HIERARCHICAL_INPUTS = ("rgb_left", "rgb_right", "ee_pose", "joints", "gripper", "depth", "depth_camera_pose")
HIERARCHICAL_OUTPUTS = ("joint_command", "gripper_command", "action_type", "mode")


class HierarchicalController(Diagram, TrainingCameras):
    """The hierarchy of replay as one Drake system: the vision LSTM of `bundle`, and the switch
    that hands each grasp segment it enters to a grasp skill of the library `skills`.

    Inputs: rgb_left, rgb_right, ee_pose, joints, gripper (as LearnedController's), depth
    (ImageDepth32F, the wrist depth camera `depth_camera`) and depth_camera_pose (its
    RigidTransform in the world). Outputs: joint_command, gripper_command (the switch's),
    action_type (the LSTM's), mode (0: the LSTM drives, 1: a skill). `kinematics` is your arm's
    (`Ur10Kinematics.from_plant`); `drake_ik` (DrakeIk) is the skills' fallback where the
    closed-form IK finds no branch within `hierarchy`'s joint limits."""

    def __init__(self, bundle: PolicyBundle, skills: Path, hierarchy: HierarchyConfig, kinematics: Ur10Kinematics,
                 depth_camera: CameraConfig, max_opening: float, drake_ik=None, filter_window: int | None = None,
                 name: str = "hierarchical_controller"):
        Diagram.__init__(self)
        if bundle.config.recurrent.observation != "vision":
            raise HmlfdError("the hierarchy drives a vision bundle; this one is the privileged diagnostic")
        builder = DiagramBuilder()
        ports = add_learned_controller(builder, bundle, filter_window=filter_window)
        switch = builder.AddNamedSystem("hierarchical_switch", grasp_switch(
            skills, hierarchy, kinematics, depth_camera, max_opening, drake_ik))
        joints = builder.AddNamedSystem("joints", PassThrough(6))  # the LSTM and the switch both read them
        builder.Connect(joints.get_output_port(), ports.joints)
        builder.Connect(joints.get_output_port(), switch.GetInputPort("joints"))
        builder.Connect(ports.action_type, switch.GetInputPort("action_type"))
        builder.Connect(ports.joint_command, switch.GetInputPort("lstm_joint_command"))
        builder.Connect(ports.gripper_command, switch.GetInputPort("lstm_gripper_command"))
        inputs = {"rgb_left": ports.rgb_left, "rgb_right": ports.rgb_right, "ee_pose": ports.ee_pose,
                  "joints": joints.get_input_port(), "gripper": ports.gripper, "depth": switch.GetInputPort("depth"),
                  "depth_camera_pose": switch.GetInputPort("depth_camera_pose")}
        for port in HIERARCHICAL_INPUTS:
            builder.ExportInput(inputs[port], port)
        outputs = {"joint_command": switch.GetOutputPort("joint_command"),
                   "gripper_command": switch.GetOutputPort("gripper_command"), "action_type": ports.action_type,
                   "mode": switch.GetOutputPort("mode")}
        for port in HIERARCHICAL_OUTPUTS:
            builder.ExportOutput(outputs[port], port)
        builder.BuildInto(self)
        self.set_name(name)
        self.cameras = bundle.config.cameras
        self.switch = switch
        self._lstm = ports.controller
