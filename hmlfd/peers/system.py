"""A peer's policy as a Drake system (evaluate_policy.py's `bc_rnn` and `act` modes).

`PeerPolicySystem(policy, observation, rate_hz)`: inputs object_poses (7 per object, the station's
true poses: a diagnostic, like `privileged`), ee_pose (7), joints (6), gripper (1); outputs
joint_command (6), gripper_command (1). A periodic discrete update at the recording rate reads
the observation (peers/observation.py, as the export computed it), restores the policy's episode
state from the context, asks the policy for its action and keeps the new state, the action and
the time the policy took (its latency) in the context. Between ticks the joint command moves in a
straight line from the last target to the new one, so that the recorded actions, the commands of
the next sample, replay as the teacher's continuous command did. The initialization event resets
the policy, seeded by the episode's seed (`set_episode`), and holds the arm where it stands.
"""

import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from hmlfd.world.geometry import POSE_SIZE

ARM_DOF = 6


class PeerPolicySystem(LeafSystem):
    def __init__(self, policy, observation, rate_hz: float):
        super().__init__()
        self._policy, self._observe, self._rate = policy, observation, float(rate_hz)
        self.DeclareVectorInputPort("object_poses", POSE_SIZE * len(observation.objects))
        self.DeclareVectorInputPort("ee_pose", POSE_SIZE)
        self.DeclareVectorInputPort("joints", ARM_DOF)
        self.DeclareVectorInputPort("gripper", 1)
        self._memory = self.DeclareAbstractState(AbstractValue.Make(object()))
        self._seed = self.DeclareNumericParameter(BasicVector([0.0]))  # the episode's: the policy's sampling
        # the last target and the new one (6 + 6), the gripper command, the last tick's time,
        # ticks taken and the policy's total seconds over them
        self._command = self.DeclareDiscreteState(2 * ARM_DOF + 4)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._start)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / self._rate, 0.0, self._step)
        self.DeclareVectorOutputPort("joint_command", ARM_DOF, self._calc_joint_command,
                                     prerequisites_of_calc={self.time_ticket(), self.xd_ticket()})
        self.DeclareVectorOutputPort("gripper_command", 1, lambda c, o: o.SetAtIndex(0, self._vector(c)[2 * ARM_DOF]),
                                     prerequisites_of_calc={self.xd_ticket()})

    def set_episode(self, context, seed: int) -> None:
        """Seeds the policy's sampling for the episode (its reset at initialization uses it)."""
        context.get_mutable_numeric_parameter(self._seed).SetAtIndex(0, float(seed))

    def _vector(self, context) -> np.ndarray:
        return context.get_discrete_state(self._command).get_value()

    def latency(self, context) -> tuple[int, float]:
        """(ticks taken, mean seconds the policy took a tick)."""
        v = self._vector(context)
        return int(v[-2]), float(v[-1] / v[-2]) if v[-2] else 0.0

    def _calc_joint_command(self, context, output):
        output.SetFromVector(self._command_now(context, self._vector(context)))

    def _start(self, context, state):
        joints = self.get_input_port(2).Eval(context)
        self._policy.reset(int(context.get_numeric_parameter(self._seed).GetAtIndex(0)))
        state.get_mutable_abstract_state(self._memory).set_value(self._policy.memory())
        gripper = self.get_input_port(3).Eval(context)[0]
        state.get_mutable_discrete_state(self._command).SetFromVector(
            np.concatenate([joints, joints, [gripper, context.get_time(), 0.0, 0.0]]))

    def _step(self, context, state):
        ports = [self.get_input_port(i).Eval(context)[None] for i in range(4)]
        obs = {k: v[0] for k, v in self._observe(*ports).items()}
        self._policy.restore(context.get_abstract_state(self._memory).get_value())
        start = time.perf_counter()
        action = self._policy.act(obs)
        seconds = time.perf_counter() - start
        state.get_mutable_abstract_state(self._memory).set_value(self._policy.memory())
        v = self._vector(context)
        now = self._command_now(context, v)
        state.get_mutable_discrete_state(self._command).SetFromVector(
            np.concatenate([now, action[:ARM_DOF], [action[ARM_DOF], context.get_time(), v[-2] + 1, v[-1] + seconds]]))

    def _command_now(self, context, v) -> np.ndarray:
        """Where the joint command stands now, on its way from the last target to the new one."""
        s = np.clip((context.get_time() - v[2 * ARM_DOF + 1]) * self._rate, 0.0, 1.0)
        return v[:ARM_DOF] + s * (v[ARM_DOF:2 * ARM_DOF] - v[:ARM_DOF])
