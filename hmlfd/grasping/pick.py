"""The pick-from-pile diagram: UR10 + RG2 over the bin, one grasp executed in physics.

    overhead depth camera -> GraspProposalSystem -> PickController (IK) -> station
                                                   approach, descend, close, lift, hold

A pick succeeds when some object rises at least `success_lift` above where it lay and is still
that high after `hold_time` s with the gripper closed. Baselines (random, oracle) feed the same
controller through the diagram's exported `grasp_pose` / `grasp_score` inputs instead of the GPN.
"""

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.common.value import AbstractValue
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import AddModel, ModelDirective
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem

from hmlfd import DIAGRAMS_DIR
from hmlfd.errors import HmlfdError
from hmlfd.grasping.piles import PileScenario, load_pile_scenario
from hmlfd.kinematics.motion import Segment
from hmlfd.motion import primitives as motion
from hmlfd.kinematics.ur10_ik import DrakeIk, Ur10Kinematics
from hmlfd.world.models import load_grasp_points
from hmlfd.world.scenario import GraspMotionConfig, Scenario, StationConfig, grasp_motion_problem, load_typed_yaml
from hmlfd.world.station import build_station, set_robot_configuration, station_handles

DEFAULT_PICK_SCENARIO = DIAGRAMS_DIR / "pick.yaml"
PHASES = ("above", "descend", "close", "lift", "hold")
RUNNING, DONE, FAILED = 0, 1, -1


@dataclass
class PickConfig:
    # the grasp from above; its IK within the wrist-down branch
    motion: GraspMotionConfig = field(default_factory=lambda: GraspMotionConfig(
        joint_upper=[3.1416, 0.0, 3.1416, 6.2832, 0.0, 6.2832]))
    success_lift: float = 0.10
    hold_time: float = 1.0
    max_time: float = 15.0
    # Objects whose centre lies farther than this (xy, m) from the grasp are locked where they lie
    # and stop colliding with each other and the bin: they would not move anyway, and their
    # contact surfaces are most of the simulation's cost. Neighbours, gripper contact included,
    # stay fully simulated. 0 simulates every object.
    free_radius: float = 0.12
    update_period: float = 0.02  # s between the controller's plan checks
    # Per-object grip force (N per finger) in place of station.gripper.force: the RG2's force is
    # set per job, and a cup's thin wall wants less than a nut (docs/grasping.md, "Fingers
    # through a cup wall").
    grip_force: dict[str, float] = field(default_factory=dict)


@dataclass
class PickScenario:
    pile_scenario: str = "piles.yaml"  # relative to the pick scenario file
    station: StationConfig = field(default_factory=StationConfig)
    pick: PickConfig = field(default_factory=PickConfig)
    bin_model: str = "bin"


def load_pick_scenario(path: str | Path = DEFAULT_PICK_SCENARIO) -> tuple[PickScenario, PileScenario]:
    """The pick scenario and the pile scenario it names; problems are one-line errors."""
    path = Path(path)
    scenario = load_typed_yaml(path, PickScenario, "pick scenario")
    if problem := grasp_motion_problem(scenario.pick.motion, "pick.motion"):
        raise HmlfdError(f"pick scenario {path}: {problem}")
    if scenario.pick.success_lift >= scenario.pick.motion.lift_height:
        raise HmlfdError(f"pick scenario {path}: pick.motion.lift_height must exceed pick.success_lift")
    pile_scenario = load_pile_scenario(path.parent / scenario.pile_scenario)
    if unknown := sorted(set(scenario.pick.grip_force) - set(pile_scenario.pile.counts)):
        raise HmlfdError(f"pick scenario {path}: pick.grip_force names {', '.join(unknown)}, not in the pile "
                         f"scenario's objects ({', '.join(sorted(pile_scenario.pile.counts))})")
    return scenario, pile_scenario


# ---- the controller -------------------------------------------------------------------------
@dataclass(frozen=True)
class PickState:
    phase: int = -1  # index into PHASES; -1 = not started, len(PHASES) = finished
    segment: Segment | None = None
    status: int = RUNNING
    message: str = ""
    q_grasp: np.ndarray | None = None
    grasp: RigidTransform | None = None  # what the pick went for, as read when it started
    score: float = 0.0


class PickController(LeafSystem):
    """Inputs: joints (6, rad), grasp_pose (RigidTransform: tcp in the world, z down),
    grasp_score (1; 0 means no grasp was found). Outputs: joint_command (6), gripper_command
    (1, m), phase (1: index into PHASES, 5 when finished), status (1: 0 running, 1 done,
    -1 failed). The grasp is read once, when the pick starts; the plan lives in abstract state."""

    def __init__(self, kinematics: Ur10Kinematics, config: PickConfig, opening: float, home,
                 floor_z: float, drake_ik=None):
        super().__init__()
        self._kin, self._cfg, self._motion, self._opening = kinematics, config, config.motion, float(opening)
        self._min_z = float(floor_z) + config.motion.min_tcp_height
        self._home = np.asarray(home, float)
        self._lower, self._upper = np.asarray(config.motion.joint_lower, float), np.asarray(config.motion.joint_upper, float)
        self._drake_ik = drake_ik
        self.DeclareVectorInputPort("joints", 6)
        self.DeclareAbstractInputPort("grasp_pose", AbstractValue.Make(RigidTransform()))
        self.DeclareVectorInputPort("grasp_score", 1)
        self._plan = self.DeclareAbstractState(AbstractValue.Make(PickState()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.update_period, 0.0, self._update)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._update)
        plan = {self.abstract_state_ticket(self._plan)}
        self.DeclareVectorOutputPort("joint_command", 6, self._calc_joints, plan | {self.time_ticket()})
        self.DeclareVectorOutputPort("gripper_command", 1, self._calc_gripper, plan | {self.time_ticket()})
        self.DeclareVectorOutputPort("phase", 1, lambda c, o: o.SetFromVector([self.plan(c).phase]), plan)
        self.DeclareVectorOutputPort("status", 1, lambda c, o: o.SetFromVector([self.plan(c).status]), plan)

    def plan(self, context) -> PickState:
        return context.get_abstract_state(self._plan).get_value()

    @property
    def opening(self) -> float:
        """m: how far the gripper opens for this object (its widest grasp plus a margin)."""
        return self._opening

    def _command(self, context):
        st = self.plan(context)
        if st.segment is None:
            return self._home, self._opening
        return st.segment.at(context.get_time())

    def _calc_joints(self, context, output):
        output.SetFromVector(self._command(context)[0])

    def _calc_gripper(self, context, output):
        output.SetFromVector([self._command(context)[1]])

    def _update(self, context, state):
        st = self.plan(context)
        t = context.get_time()
        if st.status != RUNNING or (st.segment is not None and t < st.segment.t_end):
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._plan).set_value(self._next(context, st, t))
        return EventStatus.Succeeded()

    def _next(self, context, st: PickState, t: float) -> PickState:
        phase = st.phase + 1
        if phase >= len(PHASES):
            return replace(st, phase=len(PHASES), status=DONE)
        if phase == 0:
            return self._plan_approach(context, t)
        seg, speed = st.segment, self._motion.speed_fraction
        if PHASES[phase] == "descend":
            return replace(st, phase=phase, segment=motion.contact_move(seg, st.q_grasp, t, speed))
        if PHASES[phase] == "close":
            return replace(st, phase=phase, segment=motion.close(seg, t))
        if PHASES[phase] == "lift":
            q1 = self._ik(motion.raised(self._kin.tcp_pose(seg.q1), self._motion.lift_height), seg.q1)
            if q1 is None:
                return replace(st, phase=phase, status=FAILED, message="lift pose unreachable")
            return replace(st, phase=phase, segment=motion.contact_move(seg, q1, t, speed))
        return replace(st, phase=phase, segment=motion.hold(seg, self._cfg.hold_time, t))

    def _plan_approach(self, context, t) -> PickState:
        q0 = np.asarray(self.get_input_port(0).Eval(context), float)
        start = motion.here(q0, self._opening, t)
        score = float(self.get_input_port(2).Eval(context)[0])
        X_grasp = self.get_input_port(1).Eval(context)
        if score <= 0.0:
            return PickState(0, start, FAILED, "no grasp proposed", None, X_grasp, score)
        p = X_grasp.translation()
        X_grasp = RigidTransform(X_grasp.rotation(), [p[0], p[1], max(p[2], self._min_z)])
        best = motion.top_down_joints(self._ik, X_grasp, q0, self._motion.approach_height)
        if best is None:
            p = np.round(X_grasp.translation(), 3).tolist()
            return PickState(0, start, FAILED, f"grasp at {p} unreachable", None, X_grasp, score)
        q_pre, q_grasp = best
        return PickState(0, motion.free_move(start, q_pre, t, self._motion.speed_fraction), RUNNING, "", q_grasp,
                         X_grasp, score)

    def _ik(self, X, q_ref):
        return self._kin.solve(X, q_ref, self._lower, self._upper, self._drake_ik).q


# ---- the diagram ----------------------------------------------------------------------------
@dataclass
class PickDiagram:
    scenario: PickScenario
    pile_scenario: PileScenario
    object_name: str
    station_scenario: Scenario  # the station alone (no task), the pile's objects added: what the station helpers take
    diagram: object
    station: object
    controller: PickController
    objects: list  # body of each pile object
    X_WBin: RigidTransform
    uses_skill: bool  # GPN wired in; else grasp_pose / grasp_score are diagram inputs
    meshcat: object = None


def build_pick_diagram(scenario: PickScenario, pile_scenario: PileScenario, object_name: str,
                       skill: Path | None = None, meshcat=None) -> PickDiagram:
    """One function wires the pick diagram. With `skill` (a library or one skill folder) the overhead depth image feeds
    the object's GraspProposalSystem; without, the grasp is a diagram input (the baselines)."""
    if object_name not in pile_scenario.pile.counts:
        known = ", ".join(sorted(pile_scenario.pile.counts))
        raise HmlfdError(f"unknown object {object_name!r} (the pile scenario knows: {known})")
    gripper = scenario.station.gripper
    if object_name in scenario.pick.grip_force:
        gripper = replace(gripper, force=scenario.pick.grip_force[object_name])
    station_scenario = Scenario(station=replace(scenario.station, gripper=gripper, directives=list(scenario.station.directives) + [
        ModelDirective(add_model=AddModel(name=f"{object_name}_{k}", file=f"package://hmlfd/objects/{object_name}.sdf"))
        for k in range(pile_scenario.pile.counts[object_name])
    ]))
    hardware = station_scenario.station
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", build_station(station_scenario, meshcat))
    h = station_handles(station, station_scenario)
    plant = h.plant
    kin = Ur10Kinematics.from_plant(plant, plant.CreateDefaultContext(), h.arm, h.gripper,
                                    hardware.gripper.tcp_frame)
    # The fingers open as wide as the pile's labels assumed when they checked the fingers' way down.
    opening = pile_scenario.fingers.opening(load_grasp_points(object_name).pairs())
    if opening > hardware.gripper.max_opening + 1e-9:
        raise HmlfdError(f"the pile labels assume the fingers open {opening * 1000:.0f} mm, more than the station's "
                         f"gripper ({hardware.gripper.max_opening * 1000:.0f} mm): fix fingers.max_opening")
    X_WBin = plant.EvalBodyPoseInWorld(plant.CreateDefaultContext(), plant.GetBodyByName(scenario.bin_model))
    floor_z = X_WBin.translation()[2] + pile_scenario.bin_floor_height
    controller = builder.AddNamedSystem("pick_controller", PickController(
        kin, scenario.pick, opening, hardware.arm.home, floor_z,
        DrakeIk(plant, h.arm, h.gripper, hardware.gripper.tcp_frame)))
    builder.Connect(station.GetOutputPort("joints"), controller.GetInputPort("joints"))
    builder.Connect(controller.GetOutputPort("joint_command"), station.GetInputPort("joint_command"))
    builder.Connect(controller.GetOutputPort("gripper_command"), station.GetInputPort("gripper_command"))
    if skill is not None:
        from hmlfd.grasping.proposal import GraspProposalSystem

        camera = hardware.cameras[0]
        gpn = builder.AddNamedSystem("grasp_proposal", GraspProposalSystem(skill, object_name))
        builder.Connect(station.GetOutputPort(camera.depth_port), gpn.GetInputPort("depth"))
        builder.Connect(station.GetOutputPort(f"{camera.config.name}_pose"), gpn.GetInputPort("camera_pose"))
        builder.Connect(gpn.GetOutputPort("grasp_pose"), controller.GetInputPort("grasp_pose"))
        builder.Connect(gpn.GetOutputPort("grasp_score"), controller.GetInputPort("grasp_score"))
    else:
        builder.ExportInput(controller.GetInputPort("grasp_pose"), "grasp_pose")
        builder.ExportInput(controller.GetInputPort("grasp_score"), "grasp_score")
    for name in ("phase", "status"):
        builder.ExportOutput(controller.GetOutputPort(name), name)
    for name in ("body_poses", "ee_pose", "gripper"):
        builder.ExportOutput(station.GetOutputPort(name), name)
    diagram = builder.Build()
    diagram.set_name("pick_from_pile")
    objects = [plant.GetBodyByName(object_name, plant.GetModelInstanceByName(f"{object_name}_{k}"))
               for k in range(pile_scenario.pile.counts[object_name])]
    return PickDiagram(scenario, pile_scenario, object_name, station_scenario, diagram, station, controller, objects,
                       X_WBin, skill is not None, meshcat)


def pile_in_pick_world(pd: PickDiagram, poses7: np.ndarray, X_WBin_pile: RigidTransform) -> list[RigidTransform]:
    """A pile's object poses (N, 7: xyz + wxyz, pile world) moved with its bin onto the pick
    station's bin."""
    X = pd.X_WBin @ X_WBin_pile.inverse()
    return [X @ RigidTransform(Quaternion(p[3:] / np.linalg.norm(p[3:])), p[:3]) for p in poses7]


@dataclass
class PickResult:
    success: bool
    message: str  # why it failed ("" on success)
    grasp_pose: np.ndarray  # 4x4 tcp pose the controller went for
    score: float
    lifted_object: int  # index of the object held up, -1 if none
    sim_time: float
    wall_time: float


def pick_start_context(pd: PickDiagram, object_poses: list[RigidTransform]):
    """A fresh context of the pick diagram as a pick starts: the pile as given, the arm at home,
    the gripper open for the object."""
    context = pd.diagram.CreateDefaultContext()
    h = station_handles(pd.station, pd.station_scenario)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    for body, X in zip(pd.objects, object_poses):
        h.plant.SetFreeBodyPose(plant_context, body, X)
    set_robot_configuration(pd.station, pd.station.GetMyMutableContextFromRoot(context), pd.station_scenario,
                            pd.scenario.station.arm.home, pd.controller.opening)
    return context


def run_pick(pd: PickDiagram, object_poses: list[RigidTransform], grasp: RigidTransform | None = None,
             score: float = 1.0, record_meshcat: bool = False) -> PickResult:
    """One pick from a fresh context: arm at home, gripper open, the pile as given. With the
    GPN wired in, `grasp` must be None; otherwise it is the grasp to execute."""
    if pd.uses_skill != (grasp is None):
        raise HmlfdError("run_pick: give a grasp exactly when the diagram has no grasp skill")
    wall0 = time.perf_counter()
    context = pick_start_context(pd, object_poses)
    h = station_handles(pd.station, pd.station_scenario)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    if grasp is not None:
        pd.diagram.GetInputPort("grasp_pose").FixValue(context, grasp)
        pd.diagram.GetInputPort("grasp_score").FixValue(context, [score])
    cfg = pd.scenario.pick
    if cfg.free_radius > 0:
        target = grasp if grasp is not None else _proposed_grasp(pd, context)
        _lock_far_objects(pd, context, object_poses, target.translation(), cfg.free_radius)
    start_z = np.array([X.translation()[2] for X in object_poses])
    simulator = Simulator(pd.diagram, context)
    recording = record_meshcat and pd.meshcat is not None
    if recording:
        pd.meshcat.Delete()
        pd.meshcat.DeleteRecording()
        pd.meshcat.StartRecording(frames_per_second=32, set_visualizations_while_recording=False)
    simulator.Initialize()
    controller_context = pd.controller.GetMyContextFromRoot(context)
    lifted_at_hold = None
    while context.get_time() < cfg.max_time:
        simulator.AdvanceTo(context.get_time() + 0.05)
        st = pd.controller.plan(controller_context)
        if st.status != RUNNING:
            break
        if st.phase == PHASES.index("hold") and lifted_at_hold is None:
            lifted_at_hold = _lifted(h.plant, plant_context, pd.objects, start_z, cfg.success_lift)
    if recording:
        pd.meshcat.StopRecording()
        pd.meshcat.PublishRecording()
    st = pd.controller.plan(controller_context)
    lifted_now = _lifted(h.plant, plant_context, pd.objects, start_z, cfg.success_lift)
    held = sorted(set(lifted_now) & set(lifted_at_hold or []))
    if st.status == FAILED:
        message = st.message
    elif st.status == RUNNING:
        message = f"not finished after {cfg.max_time:.0f} s"
    elif not lifted_at_hold:
        message = "nothing lifted"
    elif not held:
        message = "dropped during the hold"
    else:
        message = ""
    X_grasp = st.grasp if st.grasp is not None else RigidTransform()
    return PickResult(not message, message, X_grasp.GetAsMatrix4(), st.score, held[0] if held else -1,
                      float(context.get_time()), time.perf_counter() - wall0)


def _proposed_grasp(pd: PickDiagram, context) -> RigidTransform:
    gpn = pd.diagram.GetSubsystemByName("grasp_proposal")
    return gpn.GetOutputPort("grasp_pose").Eval(gpn.GetMyContextFromRoot(context))


def _lock_far_objects(pd: PickDiagram, context, object_poses, p_grasp, radius) -> None:
    h = station_handles(pd.station, pd.station_scenario)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    far = [b for b, X in zip(pd.objects, object_poses)
           if np.linalg.norm((X @ b.default_com())[:2] - p_grasp[:2]) > radius]
    for body in far:
        for j in h.plant.GetJointIndices(body.model_instance()):
            h.plant.get_joint(j).Lock(plant_context)
    still = [g for body in far + [h.plant.GetBodyByName(pd.scenario.bin_model)]
             for g in h.plant.GetCollisionGeometriesForBody(body)]
    manager = h.scene_graph.collision_filter_manager(h.scene_graph.GetMyMutableContextFromRoot(context))
    manager.Apply(CollisionFilterDeclaration().ExcludeWithin(GeometrySet(still)))


def _lifted(plant, plant_context, bodies, start_z, min_lift) -> list[int]:
    return [k for k, b in enumerate(bodies)
            if plant.EvalBodyPoseInWorld(plant_context, b).translation()[2] - start_z[k] >= min_lift]
