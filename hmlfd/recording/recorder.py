"""DemonstrationRecorder: samples the robot's observations and the teacher's commands at a
fixed rate (10 Hz by default) into an episode log kept in the context.

Observation keys (robomimic-style, Table 3.1 of the thesis plus bookkeeping):
  ee_pose (7: xyz + wxyz), joints (6), gripper (1, opening m), rgb_left, rgb_right
  (HxWx3 uint8), depth (HxWx1 float32 m), time (1, s), step_index (1), and object_poses
  (7 per object of the task, in its order: true xyz + wxyz; task 2: the cup's, the nut's) and
  landmark_poses (7 per landmark), which only training and the privileged diagnostic read: a
  deployed policy never sees them.
Commands: joint_command (6), gripper_command (1); the dataset's `actions` are the commands of
the next sample (next joint targets + gripper command).
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

ROBOT_INPUTS = {"ee_pose": 7, "joints": 6, "gripper": 1, "step_index": 1, "joint_command": 6, "gripper_command": 1}


def vector_inputs(task) -> dict:
    """name -> size of every vector the recorder samples for `task`."""
    return {**ROBOT_INPUTS, "object_poses": 7 * len(task.objects),
            **({"landmark_poses": 7 * len(task.landmarks)} if task.landmarks else {})}

RGB_INPUTS = ("rgb_left", "rgb_right")
DEPTH_INPUTS = ("depth",)


def clipped_depth(image, max_depth: float) -> np.ndarray:
    """A depth image (ImageDepth32F) as recorded: float32 metres, out of range or beyond
    `max_depth` stored as max_depth."""
    depth = np.array(image.data, dtype=np.float32)
    depth[~np.isfinite(depth) | (depth > max_depth)] = max_depth
    return depth


class EpisodeLog:
    """Samples as lists of arrays; one per context (a fresh context starts empty)."""

    def __init__(self):
        self.samples: dict[str, list] = {}

    def append(self, sample: dict) -> None:
        for key, value in sample.items():
            self.samples.setdefault(key, []).append(value)

    def __len__(self):
        return len(self.samples.get("time", []))

    def arrays(self) -> dict[str, np.ndarray]:
        return {key: np.stack(values) for key, values in self.samples.items()}

    def __deepcopy__(self, memo):
        # Drake clones the model value into each new context; copy the lists, share no state.
        copy = EpisodeLog()
        copy.samples = {k: list(v) for k, v in self.samples.items()}
        return copy


class DemonstrationRecorder(LeafSystem):
    def __init__(self, rate_hz: float, max_depth: float, task, extra_inputs: dict | None = None):
        """Records the robot, and the poses of `task`'s objects and landmarks; `extra_inputs`
        (name -> size) are recorded too (a DAgger rollout's expert_driving)."""
        super().__init__()
        self._max_depth = float(max_depth)
        self._vector_inputs = {**vector_inputs(task), **(extra_inputs or {})}
        for name, size in self._vector_inputs.items():
            self.DeclareVectorInputPort(name, size)
        for name in RGB_INPUTS:
            self.DeclareAbstractInputPort(name, AbstractValue.Make(ImageRgba8U()))
        for name in DEPTH_INPUTS:
            self.DeclareAbstractInputPort(name, AbstractValue.Make(ImageDepth32F()))
        # The log is an abstract state that only this publish event appends to, the way Drake's
        # own VectorLogSink keeps its log per context; copying it at every sample would cost
        # O(samples^2), which an unrestricted update would do.
        self._log = self.DeclareAbstractState(AbstractValue.Make(EpisodeLog()))
        self.DeclarePeriodicPublishEvent(1.0 / rate_hz, 0.0, self._sample)

    def log(self, context) -> EpisodeLog:
        return context.get_abstract_state(self._log).get_value()

    def _sample(self, context):
        sample = {"time": np.array([context.get_time()])}
        for name in self._vector_inputs:
            sample[name] = np.array(self.GetInputPort(name).Eval(context), dtype=np.float64)
        for name in RGB_INPUTS:
            sample[name] = np.array(self.GetInputPort(name).Eval(context).data[:, :, :3], dtype=np.uint8)
        for name in DEPTH_INPUTS:
            sample[name] = clipped_depth(self.GetInputPort(name).Eval(context), self._max_depth)
        self.log(context).append(sample)
