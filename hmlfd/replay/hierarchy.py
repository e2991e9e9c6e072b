"""The hierarchy of replay (thesis §5.4): the LSTM drives the arm, and each grasp segment it
enters is handed to the grasp skill of that segment's object.

    LSTM action_type == grasp  ->  search: the tcp goes to search_height above the support,
    (or, after a place skill,      gripper opened for the object, over where the hierarchy let
    next_grasp_wait without one)   go of it last, or where the demonstrations grasped it, or
                                   where it is; the skill's GPN searches the wrist depth image,
                                   re-rendered as its overhead camera would see it, over views
                                   +-search_reach around there
                               ->  view: the tcp goes to view_height above the best grasp found;
                                   the GPN proposes again on this closer image, and the grasp
                                   moves onto the axis of the object located there (where its
                                   grasps are diameters)
                               ->  approach, descend, close, lift (IK, minimum-jerk)
                               ->  with hierarchy.places "skills": the place skill of this
                                   release (places.json, learned from the demonstrations'
                                   release segments) carries the object: transit above its
                                   target (in the world frame, or over an object the hierarchy
                                   placed before, found again in the wrist depth image), lower,
                                   open, retreat; then control returns to the LSTM (with
                                   grasps to come, the arm stays where it retreated until the
                                   next grasp skill starts)
                               ->  with "lstm": control returns to the LSTM; the gripper stays
                                   closed, and no new grasp starts, until its next release segment

Under the LSTM, the switch passes its joint command on through a rate limit (speed_fraction of
the UR10 limits), which also makes each hand-back smooth: the LSTM's command, predicted while
the skill moved the arm, can lie far from where the skill left it, and a jump there flings a
held cup out of the fingers (measured).

`HierarchicalSwitch` is that logic as a LeafSystem; its plan (skill_kit.HierarchyState) lives in
abstract state, and the skills' phases are planned by grasp_executor.py and place_executor.py;
`grasp_switch` makes one from a skill library. `HierarchicalController` is the vision LSTM of a
bundle and its switch as one Drake Diagram, for a diagram of your own: inputs rgb_left,
rgb_right, ee_pose, joints, gripper (as `LearnedController`), depth (the wrist depth image) and
depth_camera_pose; outputs joint_command, gripper_command, action_type and mode.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Diagram, DiagramBuilder, EventStatus, LeafSystem
from pydrake.systems.primitives import PassThrough
from pydrake.systems.sensors import CameraConfig, ImageDepth32F

from hmlfd.errors import HmlfdError
from hmlfd.grasping.proposal import GraspProposal, load_skill
from hmlfd.kinematics.ur10_ik import VELOCITY_LIMITS, Ur10Kinematics
from hmlfd.learning.action_types import GRASP, RELEASE
from hmlfd.learning.bundle import PolicyBundle
from hmlfd.learning.places import PlaceSkills, load_place_skills
from hmlfd.replay.controller import TrainingCameras, add_learned_controller
from hmlfd.replay.grasp_executor import next_grasp_phase, start_grasp
from hmlfd.replay.place_executor import next_place_phase
from hmlfd.replay.skill_kit import LSTM, SKILL, HierarchyState, Senses, SkillKit
from hmlfd.replay.wrist_depth import wrist_points
from hmlfd.world.scenario import HierarchyConfig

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
        self.kit = SkillKit(skills, config, kinematics, openings, lower, upper, drake_ik, places)
        self._cfg, self._K = config, np.asarray(depth_K)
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

    def _senses(self, context) -> Senses:
        q = np.asarray(self.get_input_port(3).Eval(context), float)
        return Senses(q, float(self.get_input_port(2).Eval(context)[0]), lambda: wrist_points(
            self.get_input_port(4).Eval(context), self.get_input_port(5).Eval(context), self._K,
            self.kit.kin.tcp_pose(q), self._cfg.self_margin))

    def _update(self, context, state):
        st, t = self.state(context), context.get_time()
        if st.mode == SKILL:
            if t < st.segment.t_end:
                return EventStatus.DidNothing()
            step = next_place_phase if st.placing else next_grasp_phase
            new = step(self.kit, self._senses(context), st, t)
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
                new = start_grasp(self.kit, self._senses(context), st, t, late)
            elif not (more and st.handed_back_at is not None):
                # after a place skill, with grasps to come, the arm holds where the skill retreated
                # (the LSTM's moves there knocked over the cup the nut had just gone into, traced)
                target = np.asarray(self.get_input_port(1).Eval(context), float)
                new = replace(new, command=st.command + np.clip(target - st.command, -self._max_step, self._max_step))
        state.get_mutable_abstract_state(self._plan).set_value(new)
        return EventStatus.Succeeded()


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
