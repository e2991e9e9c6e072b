"""The learned controller as Drake systems that any diagram can hold (thesis §5.4).

- `StereoDepthEncoderSystem`: rgb_left, rgb_right (RGBA images) -> features (256).
- `CombinedLstmControllerSystem`: features, ee_pose, joints, gripper -> joint_command,
  gripper_command, action_type. A 10 Hz periodic discrete update steps the LSTM once; its
  hidden and cell state, the last joints (for the velocity input), the last `filter_window`
  predictions and the command live in the context's discrete state. The §5.3 filter is a
  moving average (window 10) of the predictions: of the joint targets for a policy that
  predicts joint values, and of the offsets, added to the current joints, for one that predicts
  offsets. (Averaging targets that were each offsets from a different past position would put
  the command half a window behind the arm: measured, the arm then creeps.)
- `add_learned_controller(builder, bundle)`: adds both, wired to each other, and returns the
  ports a caller connects.
"""

from dataclasses import dataclass

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from hmlfd.learning.bundle import PolicyBundle
from hmlfd.learning.encoder import FEATURES, StereoDepthEncoder
from hmlfd.learning.recurrent import state_vector

ARM_DOF = 6


class StereoDepthEncoderSystem(LeafSystem):
    def __init__(self, encoder: StereoDepthEncoder):
        super().__init__()
        self._encoder = encoder.eval()
        self.DeclareAbstractInputPort("rgb_left", AbstractValue.Make(ImageRgba8U()))
        self.DeclareAbstractInputPort("rgb_right", AbstractValue.Make(ImageRgba8U()))
        self.DeclareVectorOutputPort("features", FEATURES, self._calc)

    def _calc(self, context, output):
        images = [torch.from_numpy(np.ascontiguousarray(self.GetInputPort(name).Eval(context).data[None, :, :, :3]))
                  for name in ("rgb_left", "rgb_right")]
        with torch.no_grad():
            output.SetFromVector(self._encoder.features(*images)[0].numpy().astype(float))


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
        self._lstm_shape = (rc.layers, 1, rc.hidden)
        self._state_inputs, self._joint_target = rc.state_inputs, rc.joint_target
        self.DeclareVectorInputPort("features", FEATURES)
        self.DeclareVectorInputPort("ee_pose", 7)
        self.DeclareVectorInputPort("joints", ARM_DOF)
        self.DeclareVectorInputPort("gripper", 1)
        lstm_size = 2 * rc.layers * rc.hidden
        self._lstm = self.DeclareDiscreteState(lstm_size)
        self._last_joints = self.DeclareDiscreteState(ARM_DOF)
        self._window_state = self.DeclareDiscreteState(self._window * ARM_DOF)  # the filter's window
        self._joint_command_state = self.DeclareDiscreteState(ARM_DOF)
        # gripper command (1), action type (1), samples taken (1)
        self._command = self.DeclareDiscreteState(3)
        self.DeclareInitializationDiscreteUpdateEvent(self._start)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / self._rate, 0.0, self._step)
        self.DeclareVectorOutputPort("joint_command", ARM_DOF,
                                     lambda c, o: o.SetFromVector(self._state(c, self._joint_command_state)),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._joint_command_state)})
        self.DeclareVectorOutputPort("gripper_command", 1, lambda c, o: o.SetAtIndex(0, self._state(c, self._command)[0]),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._command)})
        self.DeclareVectorOutputPort("action_type", 1, lambda c, o: o.SetAtIndex(0, self._state(c, self._command)[1]),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._command)})

    def samples_taken(self, context) -> int:
        """How many 10 Hz steps the LSTM has taken in this context."""
        return int(self._state(context, self._command)[2])

    def _state(self, context, index) -> np.ndarray:
        return context.get_discrete_state(index).get_value()

    def _start(self, context, state):
        """Hold still where the robot is: zero LSTM state, the filter filled with 'stay here'."""
        joints = self.get_input_port(2).Eval(context)
        state.get_mutable_vector(self._lstm).SetZero()
        state.get_mutable_vector(self._last_joints).SetFromVector(joints)
        stay = np.zeros(ARM_DOF) if self._joint_target == "offset" else joints
        state.get_mutable_vector(self._window_state).SetFromVector(np.tile(stay, self._window))
        state.get_mutable_vector(self._joint_command_state).SetFromVector(joints)
        state.get_mutable_vector(self._command).SetFromVector([self.get_input_port(3).Eval(context)[0], 0.0, 0.0])

    def _step(self, context, state):
        features = self.get_input_port(0).Eval(context)
        ee_pose = self.get_input_port(1).Eval(context)
        joints = self.get_input_port(2).Eval(context)
        gripper = self.get_input_port(3).Eval(context)
        gripper_command, _, taken = self._state(context, self._command)
        velocity = (joints - self._state(context, self._last_joints)) * self._rate if taken > 0 else np.zeros(ARM_DOF)
        state_inputs = state_vector(ee_pose[None], joints[None], velocity[None], gripper[None], self._state_inputs)
        x = self._norm.inputs(np.concatenate([features[None], state_inputs], axis=1))
        hc = torch.from_numpy(self._state(context, self._lstm).astype(np.float32)).reshape(2, *self._lstm_shape)
        with torch.no_grad():
            out, (h, c) = self._model(torch.from_numpy(x)[None], (hc[0].contiguous(), hc[1].contiguous()))
        action = self._norm.actions(out["action"][0].numpy(), joints[None], self._joint_target)[0]
        action_type = float(out["action_type"][0, -1].argmax())
        prediction = action[:ARM_DOF] - joints if self._joint_target == "offset" else action[:ARM_DOF]
        window = self._state(context, self._window_state).reshape(self._window, ARM_DOF)
        window = np.concatenate([window[1:], prediction[None]])
        command = window.mean(axis=0) + (joints if self._joint_target == "offset" else 0.0)
        state.get_mutable_vector(self._lstm).SetFromVector(torch.cat([h, c]).reshape(-1).numpy().astype(float))
        state.get_mutable_vector(self._last_joints).SetFromVector(joints)
        state.get_mutable_vector(self._window_state).SetFromVector(window.reshape(-1))
        state.get_mutable_vector(self._joint_command_state).SetFromVector(command)
        state.get_mutable_vector(self._command).SetFromVector([action[ARM_DOF], action_type, taken + 1])


@dataclass
class LearnedControllerPorts:
    """Where to connect the learned controller inside a caller's diagram."""

    rgb_left: object
    rgb_right: object
    ee_pose: object
    joints: object
    gripper: object
    joint_command: object
    gripper_command: object
    action_type: object
    encoder: StereoDepthEncoderSystem
    controller: CombinedLstmControllerSystem


def add_learned_controller(builder: DiagramBuilder, bundle: PolicyBundle, name: str = "learned",
                           filter_window: int | None = None) -> LearnedControllerPorts:
    """Adds the encoder and the combined-LSTM controller to `builder`, wires features between
    them, and returns the input and output ports left for the caller to connect."""
    encoder = builder.AddNamedSystem(f"{name}_encoder", StereoDepthEncoderSystem(bundle.encoder))
    controller = builder.AddNamedSystem(f"{name}_controller", CombinedLstmControllerSystem(bundle, filter_window))
    builder.Connect(encoder.GetOutputPort("features"), controller.GetInputPort("features"))
    return LearnedControllerPorts(
        rgb_left=encoder.GetInputPort("rgb_left"), rgb_right=encoder.GetInputPort("rgb_right"),
        ee_pose=controller.GetInputPort("ee_pose"), joints=controller.GetInputPort("joints"),
        gripper=controller.GetInputPort("gripper"), joint_command=controller.GetOutputPort("joint_command"),
        gripper_command=controller.GetOutputPort("gripper_command"), action_type=controller.GetOutputPort("action_type"),
        encoder=encoder, controller=controller)
