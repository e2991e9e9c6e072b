"""What the hierarchy's switch and its skill executors share: the plan it keeps in its context
(`HierarchyState`), what the switch senses at an update (`Senses`), and the stateless tools the
executors plan with (`SkillKit`: the skills, the arm's IK, the place skills, where the hierarchy
let go of each object)."""

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from hmlfd.grasping.proposal import GraspProposal
from hmlfd.kinematics.motion import Segment
from hmlfd.kinematics.ur10_ik import Ur10Kinematics
from hmlfd.learning.places import PlaceSkills
from hmlfd.replay.wrist_depth import axial_grasps, support_height
from hmlfd.world.scenario import HierarchyConfig

LSTM, SKILL = 0, 1
SKILL_PHASES = ("search", "view", "approach", "descend", "close", "lift")
PLACE_PHASES = ("transit", "look", "lower", "open", "retreat")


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


@dataclass(frozen=True)
class Senses:
    """What the switch reads at an update: the joints, the LSTM's gripper command, and the world
    points the wrist depth camera sees beyond the gripper (computed when asked)."""

    joints: np.ndarray
    gripper_command: float
    seen_points: Callable[[], np.ndarray]

    def look(self, st: HierarchyState, bin_size: float) -> tuple[np.ndarray, float]:
        """(points, floor_z) the wrist depth camera sees now (the last floor where it sees none)."""
        points = self.seen_points()
        return points, support_height(points, bin_size) if len(points) else st.floor_z


class SkillKit:
    """The grasp skills (GPN proposals) by object, the hierarchy's settings, the arm's kinematics
    and IK within the skills' joint limits, each object's finger opening, and the place skills."""

    def __init__(self, skills: dict[str, GraspProposal], config: HierarchyConfig, kinematics: Ur10Kinematics,
                 openings: dict[str, float], lower, upper, drake_ik=None, places: PlaceSkills | None = None):
        self.skills, self.cfg, self.kin, self.openings, self.places = skills, config, kinematics, openings, places
        self.axial = {o: axial_grasps(o) for o in skills}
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

    def object_of(self, st: HierarchyState) -> str:
        """The object of the grasp segment under way."""
        return self.cfg.grasp_objects[st.grasps_started - 1]

    def rest_height(self, obj: str) -> float:
        """m of the object's origin above the support it stands on (from the place skills)."""
        return self.places.rest_height.get(obj, 0.0) if self.places is not None else 0.0

    def placed_at(self, st: HierarchyState, obj: str):
        """Where the hierarchy last let go of the object's origin (xyz), or None."""
        placed = [p for o, p in st.placed if o == obj]
        return np.asarray(placed[-1]) if placed else None

    def remembered(self, st: HierarchyState, obj: str):
        """Where the hierarchy last let go of the object (x, y), or None."""
        placed = self.placed_at(st, obj)
        return None if placed is None else placed[:2]

    def event(self, st: HierarchyState, t: float, message: str) -> tuple:
        return st.events + ((t, message),)

    def grasp_failed(self, st: HierarchyState, t: float, why: str) -> HierarchyState:
        """Back to the LSTM without a grasp (its grasp segment must end before the next skill)."""
        return replace(st, mode=LSTM, phase=-1, segment=None, armed=False, holding=False,
                       events=self.event(st, t, f"grasp {st.grasps_started} ({self.object_of(st)}) failed: {why}"))

    def place_failed(self, st: HierarchyState, t: float, why: str) -> HierarchyState:
        """Back to the LSTM, still holding: its own release segment lets go."""
        return replace(st, mode=LSTM, phase=-1, segment=None, placing=False, holding=True,
                       events=self.event(st, t, f"place {st.grasps_started} ({self.object_of(st)}) failed: {why}"))
