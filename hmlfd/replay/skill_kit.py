"""What the hierarchy's controller and its skill executors share: the plan it keeps in its
context (`HierarchyState`), what it senses at an update (`Senses`), and the stateless tools the
executors plan with (`SkillKit`: the grasp skills, the arm's IK, the skills learned from the
demonstrations)."""

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from hmlfd.grasping.proposal import GraspProposal
from hmlfd.kinematics.motion import Segment
from hmlfd.kinematics.ur10_ik import Ur10Kinematics
from hmlfd.learning.places import PlaceSkills
from hmlfd.motion import primitives as motion
from hmlfd.replay.task_controller import Beliefs
from hmlfd.replay.wrist_depth import axial_grasps, locate_band, support_height
from hmlfd.world.scenario import HierarchyConfig
from hmlfd.world.task import load_shape

IDLE, SKILL, DONE = 0, 1, 2
SKILL_PHASES = ("survey", "search", "view", "approach", "descend", "close", "lift")
PLACE_PHASES = ("transit", "look", "lower", "open", "retreat")
PRIOR_SPREADS = 2.5  # what is looked for where the demonstrations had it lies this many of their spreads off
SPREAD_DEMOS = 3  # demonstrations it takes to tell a spread (from fewer, the whole first look is searched)
SAME_GUESS = 0.03  # m: two guesses of where something is this close are one look
EMPTY_OPENING = 0.01  # m: fingers closed this far hold nothing (the nut is 36 mm across its flats)


@dataclass(frozen=True)
class HierarchyState:
    mode: int = IDLE
    place: int = -1  # the learned place whose pick (grasp skill) or place (place skill) is under way
    held: str | None = None  # the object a grasp skill lifted and no place skill has let go of yet
    beliefs: Beliefs = Beliefs()
    attempts: tuple = ()  # (label, times started) of each "pick K" / "place K"
    started: int = 0  # the stand-in's picks started so far
    idle_since: float = 0.0  # s: when the last skill ended (the stand-in's timer)
    phase: int = -1  # index into SKILL_PHASES or PLACE_PHASES while mode == SKILL
    placing: bool = False  # mode SKILL: a place skill moves (phase indexes PLACE_PHASES), not a grasp skill
    setting_down: bool = False  # placing: the held object goes back where it was taken, not to its place
    backing_off: bool = False  # a grasp skill's lift without a grasp: what should lie in the object is gone
    look: int = 0  # the place skill's look at its frame: which of its guesses
    segment: Segment | None = None  # what the arm and fingers do now (idle: a hold where the last skill ended)
    floor_z: float = 0.0
    q_grasp: np.ndarray | None = None
    X_grasp: RigidTransform | None = None
    hang: float = 0.0  # m of the tcp above the held object's origin, seen at the grasp
    held_offset: tuple = (0.0, 0.0)  # m, the held object's centre less the tcp (x, y), seen at the grasp
    X_release: RigidTransform | None = None
    frame_xyz: tuple | None = None  # where the place skill found its frame
    events: tuple = ()  # (time, message) of each decision, skill start, grasp, place and failure

    def tries(self, label: str) -> int:
        return dict(self.attempts).get(label, 0)

    def tried(self, label: str) -> "HierarchyState":
        return replace(self, attempts=tuple((k, v) for k, v in self.attempts if k != label)
                       + ((label, self.tries(label) + 1),))


@dataclass(frozen=True)
class Senses:
    """What the controller reads at an update: the joints, the measured finger opening, the world
    points the wrist depth camera sees beyond the gripper (computed when asked), how far the
    camera is from the tcp and the tangent of its half field of view."""

    joints: np.ndarray
    opening: float
    seen_points: Callable[[], np.ndarray]
    camera_to_tcp: float = 0.0
    tan_half_fov: float = 1.0

    def blinded_by(self, model: str, hang: float) -> bool:
        """Whether an object of `model` held `hang` below the tcp fills the camera's view (the cup
        does: its rim is 4 cm from the lens and 7.5 cm across)."""
        shape = load_shape(model)
        distance = self.camera_to_tcp - (shape.height - hang)  # from the camera to the held object's top
        return distance <= 0 or shape.outline.extent / distance >= self.tan_half_fov

    def look(self, st: HierarchyState, bin_size: float) -> tuple[np.ndarray, float]:
        """(points, floor_z) the wrist depth camera sees now (the last floor where it sees none)."""
        points = self.seen_points()
        return points, support_height(points, bin_size) if len(points) else st.floor_z

    @property
    def empty(self) -> bool:
        return self.opening < EMPTY_OPENING


class SkillKit:
    """The grasp skills (GPN proposals) by model, the hierarchy's settings, the arm's kinematics
    and IK within the skills' joint limits, each model's finger opening, and the skills learned
    from the demonstrations (`places`)."""

    def __init__(self, skills: dict[str, GraspProposal], config: HierarchyConfig, kinematics: Ur10Kinematics,
                 openings: dict[str, float], lower, upper, places: PlaceSkills, drake_ik=None):
        self.skills, self.cfg, self.kin, self.openings, self.places = skills, config, kinematics, openings, places
        self.axial = {m: axial_grasps(m) for m in skills}
        self._lower, self._upper, self._drake_ik = np.asarray(lower), np.asarray(upper), drake_ik

    def ik(self, X, q_ref):
        return self.kin.solve(X, q_ref, self._lower, self._upper, self._drake_ik).q

    def look_from(self, q0, xy, height, yaw=None):
        """Joints that put the tcp straight down `height` above the support at `xy`, or None."""
        X_tcp = self.kin.tcp_pose(q0)
        if yaw is None:
            yaw = float(RollPitchYaw(X_tcp.rotation()).yaw_angle())
        X = RigidTransform(RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(np.pi), [xy[0], xy[1], height])
        return self.ik(X, q0), X

    def model(self, name: str) -> str:
        return self.places.models[name]

    def reach(self, name: str) -> float:
        return locate_band(self.model(name))[1]

    def prior_reach(self, name: str, spread: float) -> float:
        """How far from where the demonstrations had `name` (their spread there: `spread`) it is
        looked for when nothing else says where it is: PRIOR_SPREADS spreads beyond its own
        reach, at most search_reach; search_reach where fewer than SPREAD_DEMOS demonstrations
        could tell a spread."""
        if self.places.demos < SPREAD_DEMOS:
            return self.cfg.search_reach
        return min(self.cfg.search_reach, self.reach(name) + PRIOR_SPREADS * float(spread))

    def object_of(self, st: HierarchyState) -> str:
        """The object of the pick or place under way."""
        return self.places.places[st.place].object

    def rest_height(self, name: str) -> float:
        """m of the object's origin above the support it stands on."""
        return self.places.rest_height.get(name, 0.0)

    def event(self, st: HierarchyState, t: float, message: str) -> tuple:
        return st.events + ((t, message),)

    def idle(self, st: HierarchyState, t: float, message: str, **changes) -> HierarchyState:
        """Back to idle where the last segment left the arm (the controller decides again)."""
        return replace(st, mode=IDLE, phase=-1, segment=motion.here(st.segment.q1, st.segment.g1, t), placing=False,
                       setting_down=False, backing_off=False, look=0, idle_since=t, events=self.event(st, t, message), **changes)

    def grasp_failed(self, st: HierarchyState, t: float, why: str, lost: bool = True) -> HierarchyState:
        """No grasp: where the object is is unknown now (`lost`), the controller decides again."""
        obj = self.object_of(st)
        beliefs = st.beliefs.at(obj, None) if lost else st.beliefs
        return self.idle(st, t, f"pick {st.place + 1} ({obj}) failed: {why}", held=None, beliefs=beliefs)

    def place_failed(self, st: HierarchyState, t: float, why: str) -> HierarchyState:
        """Still holding; the controller decides again."""
        return self.idle(st, t, f"place {st.place + 1} ({self.object_of(st)}) failed: {why}")
