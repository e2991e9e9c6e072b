"""The learned controller as Drake systems that any diagram can hold (thesis §5.4).

- `StereoDepthEncoderSystem`: rgb_left, rgb_right (RGBA images) -> features (256).
- `CombinedLstmControllerSystem`: features, ee_pose, joints, gripper -> joint_command,
  gripper_command, action_type. A 10 Hz periodic discrete update steps the LSTM once; its
  hidden and cell state, the last joints (for the velocity input), the smoothing's memory and
  the command live in the context's discrete state. Smoothing:
  - a policy that predicts one action per step (chunk 1) runs the §5.3 filter, a moving average
    (window 10) of the predictions: of the joint targets for a policy that predicts joint values,
    and of the offsets, added to the current joints, for one that predicts offsets. (Averaging
    targets that were each offsets from a different past position would put the command half a
    window behind the arm: measured, the arm then creeps.)
  - a policy that predicts action chunks runs ACT's temporal ensembling: the command for this
    tick is the mean of every stored chunk's prediction for this tick, weighted exp(-m i) with
    i = 0 for the oldest chunk (`temporal_ensemble`). Each chunk's joint targets are stored as
    joint values (its offsets added to the joints it was predicted from), so no prediction lags;
    a tcp-frame policy's as tcp poses in the world, averaged as seen from the tcp now, and the
    mean turned into joints by the closed-form IK (the nearest branch; no solution: hold still).
- `add_learned_controller(builder, bundle)`: adds both (or, for the privileged diagnostic,
  `PrivilegedFeatureSystem` in place of the encoder), wired to each other, and returns the ports
  a caller connects. A bundle trained with an object memory gets `ObjectMemorySystem`
  (learning/object_memory.py) between the encoder and the LSTM.
- `LearnedController(bundle)`: the same as one Diagram with named ports, for a diagram of your
  own: inputs rgb_left, rgb_right (vision; object_poses for the diagnostic), ee_pose, joints,
  gripper; outputs joint_command, gripper_command, action_type. It carries the cameras it was
  trained with (`cameras`, `add_cameras`); the observation adapters are in world/station.py
  (`add_frame_pose`, `add_gripper_opening`, `add_arm_joints`).
"""

from dataclasses import dataclass

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
from pydrake.math import RigidTransform
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import PassThrough
from pydrake.systems.sensors import CameraConfig, ImageRgba8U, RgbdSensor

from hmlfd.kinematics.poses import compose_relative, relative_poses, vector_poses, world_vectors
from hmlfd.kinematics.ur10_ik import Ur10Kinematics
from hmlfd.errors import HmlfdError
from hmlfd.learning.bundle import PolicyBundle
from hmlfd.learning.encoder import FEATURES, StereoDepthEncoder, located_features
from hmlfd.learning.object_memory import ObjectMemory, ObjectMemorySystem
from hmlfd.learning.privileged import PrivilegedFeatureSystem
from hmlfd.learning.recurrent import ACTION_DIM, LOCATED_SIZE
from hmlfd.learning.robot_state import state_vector

ARM_DOF = 6


class StereoDepthEncoderSystem(LeafSystem):
    """rgb_left, rgb_right -> features: the visual features, then (for a policy that reads them,
    `located` > 0) the located objects' tcp-frame positions and in-view logits."""

    def __init__(self, encoder: StereoDepthEncoder, located: int = 0, camera=()):
        super().__init__()
        self._encoder = encoder.eval()
        self._located, self._camera = located, np.asarray(camera, dtype=np.float64)
        self.DeclareAbstractInputPort("rgb_left", AbstractValue.Make(ImageRgba8U()))
        self.DeclareAbstractInputPort("rgb_right", AbstractValue.Make(ImageRgba8U()))
        self.DeclareVectorOutputPort("features", FEATURES + LOCATED_SIZE * located, self._calc)

    def _calc(self, context, output):
        images = [torch.from_numpy(np.ascontiguousarray(self.GetInputPort(name).Eval(context).data[None, :, :, :3]))
                  for name in ("rgb_left", "rgb_right")]
        with torch.no_grad():
            features = self._encoder.features(*images).numpy().astype(float)
        if self._located:
            features = np.concatenate([features, located_features(self._encoder, features, self._camera)], axis=1)
        output.SetFromVector(features[0])


class CombinedLstmControllerSystem(LeafSystem):
    def __init__(self, bundle: PolicyBundle, filter_window: int | None = None):
        """`filter_window` overrides the bundle's (1: no filter)."""
        super().__init__()
        cfg = bundle.config
        self._model = bundle.controller.eval()
        self._norm = bundle.normalization
        self._rate = cfg.rate_hz
        self._window = max(int(cfg.filter_window if filter_window is None else filter_window), 1)
        rc = cfg.recurrent
        self._lstm_shape = (rc.layers, 1, rc.members * rc.hidden)  # an ensemble's members side by side
        self._state_inputs, self._joint_target, self._box = rc.state_inputs, rc.joint_target, rc.box
        self._chunk, self._decay = rc.chunk, cfg.ensemble_decay
        if self._chunk > 1:
            self._window = 1  # temporal ensembling smooths a chunked policy
        # a tcp-frame policy's actions become joints through the closed-form IK
        self._kinematics = Ur10Kinematics.from_vector(cfg.kinematics) if self._joint_target == "tcp" else None
        self.DeclareVectorInputPort("features", rc.feature_dim)
        self.DeclareVectorInputPort("ee_pose", 7)
        self.DeclareVectorInputPort("joints", ARM_DOF)
        self.DeclareVectorInputPort("gripper", 1)
        lstm_size = 2 * rc.layers * rc.members * rc.hidden
        self._lstm = self.DeclareDiscreteState(lstm_size)
        self._last_joints = self.DeclareDiscreteState(ARM_DOF)
        self._window_state = self.DeclareDiscreteState(self._window * ARM_DOF)  # the filter's window
        # the command at the last tick and its target for the next (the same for chunk 1), and
        # the last tick's time: between ticks the command moves from one to the other in a
        # straight line, so that the station's discrete derivative hands the arm the velocity of
        # the motion, as the teacher's continuous command did, not a spike and then zero
        self._joint_command_state = self.DeclareDiscreteState(ARM_DOF)
        self._joint_next_state = self.DeclareDiscreteState(ARM_DOF)
        self._tick_state = self.DeclareDiscreteState(1)
        # the last `chunk` chunks, newest first, as joint values + gripper (chunk x chunk x 7)
        self._chunks = self.DeclareDiscreteState(self._chunk * self._chunk * ACTION_DIM)
        # gripper command (1), action type (1), samples taken (1)
        self._command = self.DeclareDiscreteState(3)
        self.DeclareInitializationDiscreteUpdateEvent(self._start)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / self._rate, 0.0, self._step)
        self.DeclareVectorOutputPort("joint_command", ARM_DOF, self._calc_joint_command,
                                     prerequisites_of_calc={self.time_ticket(), self.xd_ticket()})
        self.DeclareVectorOutputPort("gripper_command", 1, lambda c, o: o.SetAtIndex(0, self._state(c, self._command)[0]),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._command)})
        self.DeclareVectorOutputPort("action_type", 1, lambda c, o: o.SetAtIndex(0, self._state(c, self._command)[1]),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._command)})

    def samples_taken(self, context) -> int:
        """How many 10 Hz steps the LSTM has taken in this context."""
        return int(self._state(context, self._command)[2])

    def _joints_for(self, arm: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """The joint command for an arm action: an offset from the joints, joint values, or a
        tcp pose relative to the tcp now (solved by the closed-form IK)."""
        if self._joint_target == "tcp":
            return self._kinematics.solve_relative(joints[None], arm[None])[0][0]
        return arm + (joints if self._joint_target == "offset" else 0.0)

    def _calc_joint_command(self, context, output):
        start, end = self._state(context, self._joint_command_state), self._state(context, self._joint_next_state)
        s = np.clip((context.get_time() - self._state(context, self._tick_state)[0]) * self._rate, 0.0, 1.0)
        output.SetFromVector(start + s * (end - start))

    def _state(self, context, index) -> np.ndarray:
        return context.get_discrete_state(index).get_value()

    def _start(self, context, state):
        """Hold still where the robot is: zero LSTM state, the filter filled with 'stay here'."""
        joints = self.get_input_port(2).Eval(context)
        state.get_mutable_vector(self._lstm).SetZero()
        state.get_mutable_vector(self._last_joints).SetFromVector(joints)
        stay = joints if self._joint_target == "absolute" else np.zeros(ARM_DOF)
        state.get_mutable_vector(self._window_state).SetFromVector(np.tile(stay, self._window))
        state.get_mutable_vector(self._joint_command_state).SetFromVector(joints)
        state.get_mutable_vector(self._joint_next_state).SetFromVector(joints)
        state.get_mutable_vector(self._tick_state).SetFromVector([context.get_time()])
        state.get_mutable_vector(self._chunks).SetZero()
        state.get_mutable_vector(self._command).SetFromVector([self.get_input_port(3).Eval(context)[0], 0.0, 0.0])

    def _step(self, context, state):
        features = self.get_input_port(0).Eval(context)
        ee_pose = self.get_input_port(1).Eval(context)
        joints = self.get_input_port(2).Eval(context)
        gripper = self.get_input_port(3).Eval(context)
        taken = self._state(context, self._command)[2]
        velocity = (joints - self._state(context, self._last_joints)) * self._rate if taken > 0 else np.zeros(ARM_DOF)
        state_inputs = state_vector(ee_pose[None], joints[None], velocity[None], gripper[None], self._state_inputs,
                                    self._box)
        x = self._norm.inputs(np.concatenate([features[None], state_inputs], axis=1))
        hc = torch.from_numpy(self._state(context, self._lstm).astype(np.float32)).reshape(2, *self._lstm_shape)
        with torch.no_grad():
            out, (h, c) = self._model(torch.from_numpy(x)[None], (hc[0].contiguous(), hc[1].contiguous()))
        chunk = self._norm.actions(out["action"][0].numpy(), joints[None], self._joint_target)[0]  # (chunk, 7)
        action_type = float(out["action_type"][0, -1].argmax())
        tcp_now = self._kinematics.tcp_matrices(joints[None])[0] if self._kinematics else None
        if tcp_now is not None:  # stored as world poses: they stay put while the arm moves
            chunk = np.concatenate([world_vectors(compose_relative(tcp_now, chunk[:, :6])), chunk[:, 6:]], axis=1)
        chunks = self._state(context, self._chunks).reshape(self._chunk, self._chunk, ACTION_DIM)
        chunks = np.concatenate([chunk[None], chunks[:-1]])
        seen = chunks  # what the ensemble averages: for a tcp policy, each prediction seen from the tcp now
        if tcp_now is not None:
            seen = np.concatenate([relative_poses(tcp_now, vector_poses(chunks[..., :6])), chunks[..., 6:]], axis=2)
        available = min(int(taken) + 1, self._chunk)
        action = temporal_ensemble(seen, available, self._decay)
        state.get_mutable_vector(self._chunks).SetFromVector(chunks.reshape(-1))
        prediction = action[:ARM_DOF] - joints if self._joint_target == "offset" else action[:ARM_DOF]
        window = self._state(context, self._window_state).reshape(self._window, ARM_DOF)
        window = np.concatenate([window[1:], prediction[None]])
        command = self._joints_for(window.mean(axis=0), joints)
        following = command  # chunk 1: no prediction for the next tick, hold
        if self._chunk > 1:
            ahead = temporal_ensemble(seen, min(available, self._chunk - 1), self._decay, ahead=1)
            following = self._joints_for(ahead[:ARM_DOF] - (joints if self._joint_target == "offset" else 0.0), joints)
        state.get_mutable_vector(self._joint_next_state).SetFromVector(following)
        state.get_mutable_vector(self._tick_state).SetFromVector([context.get_time()])
        state.get_mutable_vector(self._lstm).SetFromVector(torch.cat([h, c]).reshape(-1).numpy().astype(float))
        state.get_mutable_vector(self._last_joints).SetFromVector(joints)
        state.get_mutable_vector(self._window_state).SetFromVector(window.reshape(-1))
        state.get_mutable_vector(self._joint_command_state).SetFromVector(command)
        state.get_mutable_vector(self._command).SetFromVector([action[ARM_DOF], action_type, taken + 1])


def temporal_ensemble(chunks: np.ndarray, available: int, decay: float, ahead: int = 0) -> np.ndarray:
    """ACT's temporal ensembling. `chunks` (k, k, d): row j is the chunk predicted j ticks ago
    (row 0 the newest), its element i the prediction for i ticks after it was made, so
    chunks[j, j] is row j's prediction for now (chunks[j, j + ahead]: for `ahead` ticks from
    now). Only the newest `available` rows count (an episode's first ticks have fewer; at most
    k - ahead). Weights exp(-decay * i) with i = 0 for the oldest prediction; returns the
    weighted mean (d,)."""
    n = int(available)
    if not 1 <= n <= len(chunks) - ahead:
        raise ValueError(f"available must be 1..{len(chunks) - ahead}, got {available}")
    predictions = chunks[np.arange(n), np.arange(n) + ahead]  # newest first
    weights = np.exp(-decay * np.arange(n)[::-1])  # the oldest (last row) gets exp(0)
    return weights @ predictions / weights.sum()


@dataclass
class LearnedControllerPorts:
    """Where to connect the learned controller inside a caller's diagram. A vision policy has
    rgb_left and rgb_right (object_poses None); the privileged diagnostic has object_poses."""

    rgb_left: object
    rgb_right: object
    ee_pose: object
    joints: object
    gripper: object
    joint_command: object
    gripper_command: object
    action_type: object
    encoder: LeafSystem  # StereoDepthEncoderSystem, or PrivilegedFeatureSystem for the diagnostic
    controller: CombinedLstmControllerSystem
    object_poses: object = None
    memory: LeafSystem = None  # ObjectMemorySystem, for a bundle trained with an object memory


def add_learned_controller(builder: DiagramBuilder, bundle: PolicyBundle, name: str = "learned",
                           filter_window: int | None = None) -> LearnedControllerPorts:
    """Adds the encoder (or, for a privileged bundle, the true-pose features) and the
    combined-LSTM controller to `builder`, wires features between them, and returns the input
    and output ports left for the caller to connect."""
    controller = builder.AddNamedSystem(f"{name}_controller", CombinedLstmControllerSystem(bundle, filter_window))
    rc = bundle.config.recurrent
    if rc.observation == "privileged":
        encoder = builder.AddNamedSystem(f"{name}_privileged_features", PrivilegedFeatureSystem(rc.box, rc.objects))
        # the gripper's own pose, to see the objects from: the caller feeds ee_pose once, to both
        ee_pose = builder.AddNamedSystem(f"{name}_ee_pose", PassThrough(7))
        builder.Connect(ee_pose.get_output_port(), controller.GetInputPort("ee_pose"))
        builder.Connect(ee_pose.get_output_port(), encoder.GetInputPort("ee_pose"))
        inputs = {"rgb_left": None, "rgb_right": None, "object_poses": encoder.GetInputPort("object_poses"),
                  "ee_pose": ee_pose.get_input_port()}
    else:
        encoder = builder.AddNamedSystem(f"{name}_encoder", StereoDepthEncoderSystem(bundle.encoder, rc.located, rc.camera))
        inputs = {"rgb_left": encoder.GetInputPort("rgb_left"), "rgb_right": encoder.GetInputPort("rgb_right"),
                  "object_poses": None, "ee_pose": controller.GetInputPort("ee_pose")}
    features = encoder.GetOutputPort("features")
    if rc.memory:  # the located objects, carried while out of view
        memory = builder.AddNamedSystem(f"{name}_object_memory", ObjectMemorySystem(
            ObjectMemory.from_vector(rc.memory, rc.camera), 1.0 / bundle.config.rate_hz))
        ee_pose = builder.AddNamedSystem(f"{name}_ee_pose", PassThrough(7))
        builder.Connect(ee_pose.get_output_port(), controller.GetInputPort("ee_pose"))
        builder.Connect(ee_pose.get_output_port(), memory.GetInputPort("ee_pose"))
        builder.Connect(features, memory.GetInputPort("features"))
        inputs.update(ee_pose=ee_pose.get_input_port(), memory=memory)
        features = memory.GetOutputPort("features")
    builder.Connect(features, controller.GetInputPort("features"))
    return LearnedControllerPorts(
        **inputs, joints=controller.GetInputPort("joints"), gripper=controller.GetInputPort("gripper"),
        joint_command=controller.GetOutputPort("joint_command"),
        gripper_command=controller.GetOutputPort("gripper_command"), action_type=controller.GetOutputPort("action_type"),
        encoder=encoder, controller=controller)


LEARNED_INPUTS = ("rgb_left", "rgb_right", "object_poses", "ee_pose", "joints", "gripper")
LEARNED_OUTPUTS = ("joint_command", "gripper_command", "action_type")


class TrainingCameras:
    """What a controller Diagram built from a vision bundle offers beside its ports: the
    CameraSpecs it was trained with (`cameras`), `add_cameras` to place them on a gripper of your
    own, and `samples_taken`. Set `cameras` and `_lstm` (the CombinedLstmControllerSystem)."""

    cameras: tuple = ()
    _lstm: "CombinedLstmControllerSystem" = None

    def samples_taken(self, root_context) -> int:
        """How many 10 Hz steps the LSTM has taken (`root_context`: the context of the diagram
        that holds this one)."""
        return self._lstm.samples_taken(self._lstm.GetMyContextFromRoot(root_context))

    def add_cameras(self, builder: DiagramBuilder, plant, scene_graph, tcp_frame, renderer: str = "learned_cameras") -> dict:
        """Adds one RgbdSensor per training camera, fixed where it was relative to `tcp_frame`
        (the frame your gripper's tcp is; on the plant's body that carries it), rendering with a
        VTK renderer named `renderer` (added to `scene_graph` if missing). Returns {input port
        name: colour image output port}."""
        if not self.cameras:
            raise HmlfdError("this bundle records no cameras (the privileged diagnostic, or a policy trained before "
                             "bundles kept them: train it again, or place cameras yourself)")
        if not scene_graph.HasRenderer(renderer):
            scene_graph.AddRenderer(renderer, MakeRenderEngineVtk(RenderEngineVtkParams()))
        body = plant.GetBodyFrameIdOrThrow(tcp_frame.body().index())
        X_BodyTcp = tcp_frame.GetFixedPoseInBodyFrame()
        images = {}
        for spec in self.cameras:
            config = CameraConfig(width=spec.width, height=spec.height, focal=CameraConfig.FovDegrees(y=spec.fov_y_deg),
                                  clipping_near=spec.clipping_near, clipping_far=spec.clipping_far,
                                  renderer_name=renderer, depth=False)
            color, depth = config.MakeCameras()
            X_TcpCamera = RigidTransform(np.asarray(spec.X_TcpCamera).reshape(4, 4))
            sensor = builder.AddNamedSystem(f"{self.get_name()}_{spec.port}_camera",
                                            RgbdSensor(body, X_BodyTcp @ X_TcpCamera, color, depth))
            builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
            images[spec.port] = sensor.color_image_output_port()
        return images


class LearnedController(Diagram, TrainingCameras):
    """The learned controller of a bundle as one Drake system (see the module's docstring for
    its ports). `cameras` are the CameraSpecs it was trained with; `add_cameras` places them on
    the gripper of a plant of your own."""

    def __init__(self, bundle: PolicyBundle, filter_window: int | None = None, name: str = "learned_controller"):
        Diagram.__init__(self)
        builder = DiagramBuilder()
        ports = add_learned_controller(builder, bundle, filter_window=filter_window)
        for port in LEARNED_INPUTS:
            if getattr(ports, port) is not None:
                builder.ExportInput(getattr(ports, port), port)
        for port in LEARNED_OUTPUTS:
            builder.ExportOutput(getattr(ports, port), port)
        builder.BuildInto(self)
        self.set_name(name)
        self.cameras = bundle.config.cameras
        self._lstm = ports.controller
