"""The hierarchy of replay: a task controller learned from the demonstrations chooses each skill
from the task state it perceives, and the skills carry it out (thesis §5.4, with the LSTM's part
learned apart: docs/closed_loop.md).

    idle  ->  the task controller (task_controller.py) turns what the hierarchy believes of the
              world (where each object and landmark was seen or let go, what lies in what, what
              is held) into the state the demonstrations were labelled in, and takes the label
              of the nearest demonstrated state: "pick K", "place K" or "done"
    pick K -> the grasp skill of that object's model (grasp_executor.py): search from
              search_height over where the object is believed to be (else where the
              demonstrations took it); the GPN searches the wrist depth image, re-rendered as its
              overhead camera would see it; view from view_height over the best grasp found,
              onto the axis of the object located there (where its grasps are diameters);
              approach, descend, close, lift (IK, minimum-jerk). Fingers closed on nothing, or
              an object believed to lie in it not seen there: the controller decides again
    place K -> the learned place (place_executor.py, places.json): transit above its target,
              in the world frame or over the object or landmark it is relative to, found in the
              wrist depth image; lower, open, retreat. The held object gone from the fingers on
              the way: the controller decides again; the frame found moved: it decides there
    set down -> the held object back where it was taken, where none of its places may be done
              now (their preconditions, learned: places that held whenever the demonstrations
              did them, no longer hold)

With `controller="fixed"` the hand-written stand-in decides instead (mode fixed_order): the
demonstrated order, each grasp started `next_grasp_wait` after the last skill ended, a failed one
not tried again, no check of the fingers or of what lies in what.

`HierarchicalController` is that logic as one LeafSystem, for the replay diagram and for a
diagram of your own; its plan (skill_kit.HierarchyState) lives in abstract state.
`hierarchical_controller` makes one from a skill library (the grasp skills and places.json).
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.sensors import CameraConfig, ImageDepth32F

from hmlfd.errors import HmlfdError
from hmlfd.grasping.proposal import GraspProposal, load_skill
from hmlfd.kinematics.ur10_ik import Ur10Kinematics
from hmlfd.learning.places import DONE as DONE_LABEL
from hmlfd.learning.places import PlaceSkills, load_place_skills
from hmlfd.motion import primitives as motion
from hmlfd.replay.grasp_executor import next_grasp_phase, start_grasp
from hmlfd.replay.place_executor import next_place_phase, start_place, start_set_down
from hmlfd.replay.skill_kit import DONE, SKILL, HierarchyState, Senses, SkillKit
from hmlfd.replay.task_controller import FIXED, LEARNED, SET_DOWN, decide, fixed_next, perceived_holds
from hmlfd.replay.wrist_depth import wrist_points
from hmlfd.world.scenario import HierarchyConfig

HIERARCHICAL_INPUTS = ("joints", "gripper", "depth", "depth_camera_pose")
HIERARCHICAL_OUTPUTS = ("joint_command", "gripper_command", "mode", "skill_phase", "place_phase")


class HierarchicalController(LeafSystem):
    """Inputs: joints (6), gripper (1, the measured finger opening, m), depth (ImageDepth32F, the
    wrist depth camera), depth_camera_pose (its RigidTransform X_WC).
    Outputs: joint_command (6, rad), gripper_command (1, m), mode (1: 0 idle, 1 a skill moves,
    2 done or given up), skill_phase (1: index into SKILL_PHASES while a grasp skill moves, else
    -1), place_phase (1: index into PLACE_PHASES while a place skill moves, else -1)."""

    def __init__(self, skills: dict[str, GraspProposal], places: PlaceSkills, config: HierarchyConfig,
                 kinematics: Ur10Kinematics, depth_K: np.ndarray, openings: dict[str, float], lower, upper,
                 drake_ik=None, controller: str = LEARNED, update_period: float = 0.02):
        super().__init__()
        if controller not in (LEARNED, FIXED):
            raise HmlfdError(f"the hierarchy's controller is {LEARNED} or {FIXED}, not {controller!r}")
        missing = sorted({places.models[p.object] for p in places.places} - set(skills))
        if missing:
            raise HmlfdError(f"no grasp skill given for {', '.join(missing)}")
        self.kit = SkillKit(skills, config, kinematics, openings, lower, upper, places, drake_ik)
        self._cfg, self._K, self._learned = config, np.asarray(depth_K), controller == LEARNED
        self._tan_half_fov = float(self._K[0, 2] / self._K[0, 0])  # half the image width over the focal length
        for name in HIERARCHICAL_INPUTS[:2]:
            self.DeclareVectorInputPort(name, 6 if name == "joints" else 1)
        self.DeclareAbstractInputPort("depth", AbstractValue.Make(ImageDepth32F()))
        self.DeclareAbstractInputPort("depth_camera_pose", AbstractValue.Make(RigidTransform()))
        self._plan = self.DeclareAbstractState(AbstractValue.Make(HierarchyState()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(update_period, 0.0, self._update)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._start)
        plan = {self.abstract_state_ticket(self._plan), self.time_ticket()}
        self.DeclareVectorOutputPort("joint_command", 6, lambda c, o: o.SetFromVector(
            self.state(c).segment.at(c.get_time())[0]), plan)
        self.DeclareVectorOutputPort("gripper_command", 1, lambda c, o: o.SetFromVector(
            [self.state(c).segment.at(c.get_time())[1]]), plan)
        self.DeclareVectorOutputPort("mode", 1, lambda c, o: o.SetFromVector([self.state(c).mode]), plan)
        self.DeclareVectorOutputPort("skill_phase", 1, lambda c, o: o.SetFromVector(
            [self.state(c).phase if self.state(c).mode == SKILL and not self.state(c).placing else -1]), plan)
        self.DeclareVectorOutputPort("place_phase", 1, lambda c, o: o.SetFromVector(
            [self.state(c).phase if self.state(c).mode == SKILL and self.state(c).placing else -1]), plan)

    def state(self, context) -> HierarchyState:
        return context.get_abstract_state(self._plan).get_value()

    def _start(self, context, state):
        q = np.asarray(self.get_input_port(0).Eval(context), float)
        opening = float(self.get_input_port(1).Eval(context)[0])
        state.get_mutable_abstract_state(self._plan).set_value(HierarchyState(segment=motion.here(q, opening, 0.0)))
        return EventStatus.Succeeded()

    def _senses(self, context) -> Senses:
        q = np.asarray(self.get_input_port(0).Eval(context), float)
        X_WC, X_WTcp = self.get_input_port(3).Eval(context), self.kit.kin.tcp_pose(q)
        return Senses(q, float(self.get_input_port(1).Eval(context)[0]), lambda: wrist_points(
            self.get_input_port(2).Eval(context), X_WC, self._K, X_WTcp, self._cfg.self_margin),
            float(np.linalg.norm(X_WC.translation() - X_WTcp.translation())), self._tan_half_fov)

    def _update(self, context, state):
        st, t = self.state(context), context.get_time()
        if st.mode == DONE or (st.mode == SKILL and t < st.segment.t_end):
            return EventStatus.DidNothing()
        senses = self._senses(context)
        if st.mode == SKILL and st.placing:
            new = next_place_phase(self.kit, senses, st, t, self._learned)
        elif st.mode == SKILL:
            new, lifted = next_grasp_phase(self.kit, senses, st, t, self._learned)
            if lifted:
                new = self._choose(new, senses, t)
        else:
            new = self._choose(st, senses, t)
        state.get_mutable_abstract_state(self._plan).set_value(new)
        return EventStatus.Succeeded()

    def _choose(self, st: HierarchyState, senses: Senses, t: float) -> HierarchyState:
        """The next skill, from idle or just lifted (held)."""
        kit = self.kit
        if not self._learned:
            if st.held is not None and st.mode == SKILL:  # lifted: the place of this pick
                return start_place(kit, senses, st, st.place, t)
            if t - st.idle_since < self._cfg.next_grasp_wait:
                return st
            label = fixed_next(kit.places, st.started)
            if label == DONE_LABEL:
                return replace(st, mode=DONE, events=kit.event(st, t, "the demonstrated order is through"))
            return start_grasp(kit, senses, replace(st, started=st.started + 1), int(label.split()[1]), t,
                               f"{self._cfg.next_grasp_wait:g} s after the last skill")
        label = decide(kit.places, st.beliefs, st.held)
        perceived = f"the places that hold {perceived_holds(kit.places, st.beliefs, st.held)}" + (
            f", holding the {st.held}" if st.held else "")
        if label == DONE_LABEL:
            return replace(st, mode=DONE, events=kit.event(st, t, f"done ({perceived})"))
        if st.tries(label) >= self._cfg.max_attempts:
            return replace(st, mode=DONE, events=kit.event(st, t, f"gave up: {label} tried {st.tries(label)} times"))
        if label == SET_DOWN:
            return start_set_down(kit, st, t, f"no place of the {st.held} may be done now: {perceived}")
        kind, k = label.split()
        if kind == "place":
            return start_place(kit, senses, st, int(k), t)
        if st.held is not None:  # the demonstrations never picked while holding: nothing better to do
            return replace(st, mode=DONE, events=kit.event(st, t, f"gave up: {label} while holding the {st.held}"))
        return start_grasp(kit, senses, st, int(k), t, f"decided {label}: {perceived}")


def hierarchical_controller(library: Path, config: HierarchyConfig, kinematics: Ur10Kinematics,
                            depth_camera: CameraConfig, max_opening: float, drake_ik=None,
                            controller: str = LEARNED) -> HierarchicalController:
    """The HierarchicalController of the skill library `library`: its places.json (learn_places.py)
    and the grasp skill of each model it picks, seeing through the depth camera `depth_camera`
    (its intrinsics). Each skill opens the fingers as far as they were open when its grasps were
    labelled, at most `max_opening`."""
    places = load_place_skills(Path(library))
    models = sorted({places.models[p.object] for p in places.places})
    proposals = {m: GraspProposal(*load_skill(Path(library), m)) for m in models}
    openings = {m: min(float(proposals[m].meta["opening"]), max_opening) for m in models}
    K = np.array(depth_camera.MakeCameras()[1].core().intrinsics().intrinsic_matrix())
    return HierarchicalController(proposals, places, config, kinematics, K, openings,
                                  np.asarray(config.motion.joint_lower), np.asarray(config.motion.joint_upper),
                                  drake_ik, controller)
