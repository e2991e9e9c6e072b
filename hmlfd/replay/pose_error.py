"""Perception error for the privileged diagnostic: how well must the objects be located for the
learner to do the task?

`ObjectPoseErrorSystem` sits between the station's true object poses and the privileged
features and moves each object's position (never its orientation) by the error a perception
stage might make: a `bias`, drawn once per episode and object (a locator that is off the same
way all episode), plus `noise`, drawn anew at every control tick (a locator that jitters). Both
are isotropic Gaussians in the world frame with the given standard deviation per axis (m).
Every draw comes from the episode's seed and the tick's index, so an episode is the same for
any number of workers. Only `evaluate_policy.py --modes privileged --pose-bias/--pose-noise`
wires it; with both 0 the diagnostic sees the true poses.
"""

from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from hmlfd.errors import require_non_negative
from hmlfd.world.geometry import POSE_SIZE


@dataclass(frozen=True)
class PoseError:
    bias: float = 0.0   # m, std per axis, one draw per episode and object
    noise: float = 0.0  # m, std per axis, one draw per tick and object

    def __post_init__(self):
        require_non_negative(self, ("bias", "noise"), "pose error (m) ")

    @property
    def any(self) -> bool:
        return self.bias > 0.0 or self.noise > 0.0


class ObjectPoseErrorSystem(LeafSystem):
    """object_poses (xyz + wxyz per object) -> object_poses with each position moved by the
    episode's bias and this tick's noise. The seed is a numeric parameter (`set_episode`), the
    bias and the current noise live in the context's discrete state."""

    def __init__(self, num_objects: int, error: PoseError, rate_hz: float = 10.0):
        super().__init__()
        self._n, self._error = int(num_objects), error
        self._seed = self.DeclareNumericParameter(BasicVector([0.0]))
        self._bias = self.DeclareDiscreteState(3 * self._n)
        self._noise = self.DeclareDiscreteState(3 * self._n)
        self._period = 1.0 / rate_hz
        self.DeclareInitializationDiscreteUpdateEvent(self._draw_bias)
        self.DeclareInitializationDiscreteUpdateEvent(self._draw_noise)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._draw_noise)
        self.DeclareVectorInputPort("object_poses", POSE_SIZE * self._n)
        self.DeclareVectorOutputPort("object_poses", POSE_SIZE * self._n, self._calc,
                                     prerequisites_of_calc={self.all_input_ports_ticket(), self.all_state_ticket()})

    def set_episode(self, context, seed: int) -> None:
        context.get_mutable_numeric_parameter(self._seed).SetFromVector([float(seed)])

    def _rng(self, context, *stream):
        return np.random.default_rng([int(context.get_numeric_parameter(self._seed).get_value()[0]), 7, *stream])

    def _draw_bias(self, context, discrete_state):
        bias = self._rng(context, 0).normal(0.0, 1.0, 3 * self._n) * self._error.bias
        discrete_state.get_mutable_vector(self._bias).SetFromVector(bias)

    def _draw_noise(self, context, discrete_state):
        tick = int(round(context.get_time() / self._period))
        noise = self._rng(context, 1, tick).normal(0.0, 1.0, 3 * self._n) * self._error.noise
        discrete_state.get_mutable_vector(self._noise).SetFromVector(noise)

    def _calc(self, context, output):
        poses = np.array(self.get_input_port().Eval(context), dtype=float).reshape(self._n, POSE_SIZE)
        moved = (context.get_discrete_state(self._bias).get_value()
                 + context.get_discrete_state(self._noise).get_value()).reshape(self._n, 3)
        poses[:, :3] += moved
        output.SetFromVector(poses.reshape(-1))
