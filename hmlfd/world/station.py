"""The station: one function builds plant, scene graph, cameras, arm and gripper controllers
(and optionally MeshCat) from a Scenario, as one Drake Diagram with named ports.

Input ports
  joint_command     6   rad      desired UR10 joint positions (velocities by discrete derivative)
  gripper_command   1   m        desired RG2 opening, 0 (closed) .. 0.11 (open)
Output ports
  joints            6   rad      measured UR10 joint positions
  joint_velocities  6   rad/s
  gripper           1   m        measured opening (sum of the two finger strokes)
  ee_pose           7   m, wxyz  pose of the gripper's tcp frame in the world
  body_poses        abstract     every body's RigidTransform (the teacher's view of the world)
  object_poses      7 x objects  m, wxyz  the task's objects' true poses (xyz + wxyz each, in the
                                 task's order; task 2: the cup, the nut): recorded for training
                                 and diagnostics only, never an input of a deployed policy
  landmark_poses    7 x landmarks  the task's landmarks' true poses (task 2: the box), likewise
  plant_state       nq+nv        full plant state
  query_object      abstract     SceneGraph queries (collision checks)
  <camera ports>    abstract     as named in the scenario (rgb_left, rgb_right, depth, ...)
"""

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    CollisionFilterDeclaration,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakeRenderEngineVtk,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    RenderEngineVtkParams,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import ModelDirectives, ProcessModelDirectives
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (
    Demultiplexer,
    MatrixGain,
    Multiplexer,
    StateInterpolatorWithDiscreteDerivative,
)
from pydrake.systems.sensors import RgbdSensor
from pydrake.multibody.tree import BodyIndex, JointActuatorIndex, ModelInstanceIndex, PdControllerGains

from hmlfd.errors import HmlfdError
from hmlfd.world.models import make_parser, station_directives, task_body
from hmlfd.world.scenario import Scenario

ARM_DOF = 6


class FramePoseSystem(LeafSystem):
    """body_poses -> pose (7: xyz + wxyz) of a frame fixed on one body."""

    def __init__(self, body_index, X_BF: RigidTransform):
        super().__init__()
        self._body_index = int(body_index)
        self._X_BF = X_BF
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareVectorOutputPort("pose", 7, self._calc)

    def _calc(self, context, output):
        X_WB = self.get_input_port(0).Eval(context)[self._body_index]
        X_WF = X_WB @ self._X_BF
        output.SetFromVector(np.concatenate([X_WF.translation(), X_WF.rotation().ToQuaternion().wxyz()]))


def add_frame_pose(builder, plant, frame, name: str | None = None):
    """Adds a FramePoseSystem that reads `frame`'s pose (7: xyz + wxyz, world) from the plant's
    body poses; returns its output port. The observation adapter for a controller's ee_pose."""
    system = FramePoseSystem(frame.body().index(), frame.GetFixedPoseInBodyFrame())
    system = builder.AddNamedSystem(name, system) if name else builder.AddSystem(system)
    builder.Connect(plant.get_body_poses_output_port(), system.get_input_port())
    return system.get_output_port()


def add_gripper_opening(builder, plant, gripper, name: str = "gripper_opening"):
    """Adds the RG2's measured opening (1, m: the sum of its two finger strokes) from the
    gripper's state; returns its output port."""
    if plant.num_positions(gripper) != 2:
        raise HmlfdError(f"a gripper opening is two finger strokes; model instance {plant.GetModelInstanceName(gripper)!r} "
                         f"has {plant.num_positions(gripper)} positions")
    opening = builder.AddNamedSystem(name, MatrixGain(np.array([[1.0, 1.0, 0.0, 0.0]])))
    builder.Connect(plant.get_state_output_port(gripper), opening.get_input_port())
    return opening.get_output_port()


def add_arm_joints(builder, plant, arm, name: str = "arm_state"):
    """Splits the arm's state: returns the (positions, velocities) output ports (6 each, rad)."""
    if plant.num_positions(arm) != ARM_DOF or plant.num_velocities(arm) != ARM_DOF:
        raise HmlfdError(f"the arm needs {ARM_DOF} joints; model instance {plant.GetModelInstanceName(arm)!r} has "
                         f"{plant.num_positions(arm)}")
    state = builder.AddNamedSystem(name, Demultiplexer([ARM_DOF, ARM_DOF]))
    builder.Connect(plant.get_state_output_port(arm), state.get_input_port())
    return state.get_output_port(0), state.get_output_port(1)


@dataclass
class StationHandles:
    """What a caller needs besides the ports: the plant and named subsystems."""

    plant: MultibodyPlant
    scene_graph: object
    arm: object  # ModelInstanceIndex
    gripper: object
    interpolator: StateInterpolatorWithDiscreteDerivative


def build_station(scenario: Scenario, meshcat=None, visualizer_period: float = 1 / 32) -> Diagram:
    """Builds the station Diagram. Get the plant with `station.GetSubsystemByName("plant")`."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.station.plant_config, builder)
    parser = make_parser(plant)
    try:
        ProcessModelDirectives(ModelDirectives(directives=station_directives(scenario)), parser)
    except Exception as e:
        raise HmlfdError(f"model directives: {' '.join(str(e).split())}") from None
    arm = _model_instance(plant, scenario.station.arm.model_instance)
    gripper = _model_instance(plant, scenario.station.gripper.model_instance)

    arm_actuators = _actuators(plant, arm)
    if len(arm_actuators) != ARM_DOF:
        raise HmlfdError(f"arm {scenario.station.arm.model_instance!r} has {len(arm_actuators)} actuators, need 6")
    for actuator, kp, kd in zip(arm_actuators, scenario.station.arm.kp, scenario.station.arm.kd):
        actuator.set_controller_gains(PdControllerGains(p=kp, d=kd))
    finger_actuators = _actuators(plant, gripper)
    if len(finger_actuators) != 2:
        raise HmlfdError(f"gripper {scenario.station.gripper.model_instance!r} needs 2 finger actuators")
    force = scenario.station.gripper.force
    for actuator in finger_actuators:
        actuator.set_controller_gains(PdControllerGains(p=scenario.station.gripper.kp, d=scenario.station.gripper.kd))
        if force is not None:
            if not 0 < force <= actuator.effort_limit():
                raise HmlfdError(f"station.gripper.force {force} N: need 0 < force <= the model's "
                                 f"{actuator.effort_limit():g} N")
            actuator.set_effort_limit(force)
    # Couple the fingers (equal strokes) or they close unevenly and shove the object aside.
    left, right = (a.joint() for a in finger_actuators)
    plant.AddCouplerConstraint(joint0=left, joint1=right, gear_ratio=1.0, offset=0.0)
    plant.Finalize()

    # The robot never collides with itself: its links are filtered, fingers included.
    robot_bodies = [plant.get_body(b) for m in (arm, gripper) for b in plant.GetBodyIndices(m)]
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeWithin(plant.CollectRegisteredGeometries(robot_bodies))
    )

    # Arm: joint_command -> desired state (positions + discrete-derivative velocities) for the
    # plant's implicit PD, plus gravity compensation as feed-forward torque.
    interpolator = builder.AddNamedSystem(
        "joint_command_interpolator",
        StateInterpolatorWithDiscreteDerivative(ARM_DOF, scenario.station.plant_config.time_step, True),
    )
    builder.Connect(interpolator.get_output_port(), plant.get_desired_state_input_port(arm))
    builder.ExportInput(interpolator.get_input_port(), "joint_command")
    gravity = builder.AddNamedSystem(
        "gravity_compensation",
        InverseDynamics(plant, InverseDynamics.InverseDynamicsMode.kGravityCompensation),
    )
    builder.Connect(plant.get_state_output_port(), gravity.get_input_port_estimated_state())
    arm_v = _velocity_selector(plant, arm)
    select_arm = builder.AddNamedSystem("arm_gravity_torque", MatrixGain(arm_v))
    builder.Connect(gravity.get_output_port_generalized_force(), select_arm.get_input_port())
    builder.Connect(select_arm.get_output_port(), plant.get_actuation_input_port(arm))

    # Gripper: opening -> each finger's stroke (half the opening), zero desired velocity.
    to_fingers = builder.AddNamedSystem("gripper_command_to_fingers", MatrixGain(np.array([[0.5], [0.5], [0.0], [0.0]])))
    builder.Connect(to_fingers.get_output_port(), plant.get_desired_state_input_port(gripper))
    builder.ExportInput(to_fingers.get_input_port(), "gripper_command")

    joints, joint_velocities = add_arm_joints(builder, plant, arm)
    builder.ExportOutput(joints, "joints")
    builder.ExportOutput(joint_velocities, "joint_velocities")
    builder.ExportOutput(add_gripper_opening(builder, plant, gripper), "gripper")
    tcp = plant.GetFrameByName(scenario.station.gripper.tcp_frame, gripper)
    builder.ExportOutput(add_frame_pose(builder, plant, tcp, "ee_pose"), "ee_pose")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
    task = scenario.task
    for port, names in (("object_poses", task.object_names), ("landmark_poses", task.landmark_names)):
        if names:  # the task's objects (landmarks) in its order, 7 each
            poses = builder.AddNamedSystem(port, Multiplexer([7] * len(names)))
            for i, name in enumerate(names):
                pose = builder.AddNamedSystem(f"{name}_pose", FramePoseSystem(task_body(plant, name).index(), RigidTransform()))
                builder.Connect(plant.get_body_poses_output_port(), pose.get_input_port())
                builder.Connect(pose.get_output_port(), poses.get_input_port(i))
            builder.ExportOutput(poses.get_output_port(), port)
    builder.ExportOutput(plant.get_state_output_port(), "plant_state")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")

    if scenario.station.cameras:
        render_scene = add_render_scene(builder, plant, scene_graph)
        for camera in scenario.station.cameras:
            add_camera(builder, plant, render_scene, camera)

    if meshcat is not None:
        params = MeshcatVisualizerParams(publish_period=visualizer_period, role=Role.kIllustration)
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)

    station = builder.Build()
    station.set_name("station")
    return station


def station_handles(station: Diagram, scenario: Scenario) -> StationHandles:
    plant = station.GetSubsystemByName("plant")
    return StationHandles(
        plant=plant,
        scene_graph=station.GetSubsystemByName("scene_graph"),
        arm=plant.GetModelInstanceByName(scenario.station.arm.model_instance),
        gripper=plant.GetModelInstanceByName(scenario.station.gripper.model_instance),
        interpolator=station.GetSubsystemByName("joint_command_interpolator"),
    )


def set_robot_configuration(station, station_context, scenario, q_arm, opening) -> None:
    """Puts the arm at q_arm and the gripper at `opening`, at rest, with the command filter
    primed so that the first joint command produces no velocity spike."""
    h = station_handles(station, scenario)
    plant_context = station.GetMutableSubsystemContext(h.plant, station_context)
    h.plant.SetPositions(plant_context, h.arm, np.asarray(q_arm, float))
    h.plant.SetVelocities(plant_context, h.arm, np.zeros(ARM_DOF))
    h.plant.SetPositions(plant_context, h.gripper, np.full(2, opening / 2))
    h.interpolator.set_initial_position(
        station.GetMutableSubsystemContext(h.interpolator, station_context), np.asarray(q_arm, float)
    )


def set_robot_at_home(station, station_context, scenario) -> None:
    """set_robot_configuration at the station's home joints, the gripper fully open."""
    hardware = scenario.station
    set_robot_configuration(station, station_context, scenario, hardware.arm.home, hardware.gripper.max_opening)


def _model_instance(plant, name):
    if not plant.HasModelInstanceNamed(name):
        raise HmlfdError(f"the scenario's directives add no model named {name!r}")
    return plant.GetModelInstanceByName(name)


def _actuators(plant, model_instance):
    # GetJointActuatorIndices(model_instance) is empty until Finalize(); gains must come before.
    everything = (plant.get_joint_actuator(JointActuatorIndex(i)) for i in range(plant.num_actuators()))
    return [a for a in everything if a.model_instance() == model_instance]


def _velocity_selector(plant, model_instance) -> np.ndarray:
    """Matrix (6 x nv) that picks one model instance's velocities out of the full vector."""
    nv = plant.num_velocities()
    index = np.arange(nv, dtype=float)
    picked = plant.GetVelocitiesFromArray(model_instance, index).astype(int)
    selector = np.zeros((len(picked), nv))
    selector[np.arange(len(picked)), picked] = 1.0
    return selector


class RenderPoses(LeafSystem):
    """body_poses -> the poses of the render scene's frames, one per plant body."""

    def __init__(self, frames: dict[int, object]):
        super().__init__()
        self._frames = list(frames.items())  # (body index, FrameId in the render scene)
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareAbstractOutputPort("frame_poses", lambda: AbstractValue.Make(FramePoseVector()), self._calc)

    def _calc(self, context, output):
        X_WB = self.get_input_port(0).Eval(context)
        poses = output.get_mutable_value()
        for body, frame in self._frames:
            poses.set_value(frame, X_WB[body])


@dataclass
class RenderScene:
    scene_graph: SceneGraph
    frame_of_body: dict  # plant body index -> FrameId in scene_graph (the world body's: its world frame)


def add_render_scene(builder, plant, scene_graph) -> RenderScene:
    """A second SceneGraph, for the cameras alone, holding a copy of every perception geometry
    of the plant's, posed from the plant's body poses. SceneGraph moves every geometry of its
    render engines at each pose update, and the plant's updates at every physics step (2 ms):
    measured, that cost the station 20 ms per simulated 100 ms, against 13 ms for the rest of
    the physics. Here the render poses are updated only when a camera renders (10 Hz)."""
    inspector = scene_graph.model_inspector()
    render = builder.AddNamedSystem("render_scene_graph", SceneGraph())
    render.AddRenderer("default", MakeRenderEngineVtk(RenderEngineVtkParams()))
    source = render.RegisterSource("plant_bodies")
    world = int(plant.world_body().index())
    moving = {}  # body index -> its frame in the render scene; the world's geometry is anchored
    for i in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(i))
        if i != world:
            moving[i] = render.RegisterFrame(source, GeometryFrame(str(body.scoped_name())))
        for geometry in inspector.GetGeometries(plant.GetBodyFrameIdOrThrow(body.index()), Role.kPerception):
            original = inspector.CloneGeometryInstance(geometry)
            mirrored = GeometryInstance(original.pose(), original.shape(), original.name())
            mirrored.set_perception_properties(original.perception_properties())
            if i == world:
                render.RegisterAnchoredGeometry(source, mirrored)
            else:
                render.RegisterGeometry(source, moving[i], mirrored)
    poses = builder.AddNamedSystem("render_poses", RenderPoses(moving))
    builder.Connect(plant.get_body_poses_output_port(), poses.get_input_port())
    builder.Connect(poses.get_output_port(), render.get_source_pose_port(source))
    return RenderScene(render, {**moving, world: render.world_frame_id()})


def add_camera(builder, plant, render_scene: RenderScene, camera) -> None:
    """Adds one scenario camera (an RgbdSensor on its parent frame) and exports its ports."""
    config = camera.config
    frame_name = config.X_PB.base_frame or "world"
    frame = _frame_named(plant, frame_name, f"camera {config.name!r}")
    X_PB = config.X_PB.GetDeterministicValue()
    color, depth = config.MakeCameras()
    parent = render_scene.frame_of_body[int(frame.body().index())]
    sensor = builder.AddNamedSystem(
        f"camera_{config.name}",
        RgbdSensor(parent_id=parent, X_PB=frame.GetFixedPoseInBodyFrame() @ X_PB, color_camera=color, depth_camera=depth),
    )
    builder.Connect(render_scene.scene_graph.get_query_output_port(), sensor.query_object_input_port())
    if camera.rgb_port:
        builder.ExportOutput(sensor.color_image_output_port(), camera.rgb_port)
    if camera.depth_port:
        builder.ExportOutput(sensor.depth_image_32F_output_port(), camera.depth_port)
    if camera.label_port:
        builder.ExportOutput(sensor.label_image_output_port(), camera.label_port)
    builder.ExportOutput(sensor.body_pose_in_world_output_port(), f"{config.name}_pose")


def _frame_named(plant, name: str, what: str):
    """The plant's frame `name` ("frame" or "model_instance::frame"); a missing or ambiguous one is
    a one-line error about `what` wants it (checked, so that no other failure reads as this one)."""
    if "::" in name:
        instance_name, frame_name = name.rsplit("::", 1)
        if not plant.HasModelInstanceNamed(instance_name):
            raise HmlfdError(f"{what}: no model instance named {instance_name!r} (in {name!r})")
        instance = plant.GetModelInstanceByName(instance_name)
        if not plant.HasFrameNamed(frame_name, instance):
            raise HmlfdError(f"{what}: model instance {instance_name!r} has no frame named {frame_name!r}")
        return plant.GetFrameByName(frame_name, instance)
    owners = [plant.GetModelInstanceName(i) for i in map(ModelInstanceIndex, range(plant.num_model_instances()))
              if plant.HasFrameNamed(name, i)]
    if not owners:
        raise HmlfdError(f"{what}: no frame named {name!r}")
    if len(owners) > 1:
        raise HmlfdError(f"{what}: frame {name!r} is in {', '.join(owners)}; name one as 'instance::{name}'")
    return plant.GetFrameByName(name)
