"""What a peer learner sees and does, computed alike from a recording (export) and from the
station's ports at each tick (the peer's LeafSystem in replay):

- `privileged` (9 per object): our privileged diagnostic's object features (learning/
  privileged.py), from the objects' true poses;
- `robot_state` (11): the box in the tcp's frame (3), the tcp's height (1), the finger opening
  (1) and the arm's joints (6); our privileged learner reads the first three, and the joints
  are what a peer's absolute joint actions are in;
- the action (7): the next joint targets (6, rad) and gripper command (1, m), as recorded.

A peer sees true poses: like `privileged`, it is a diagnostic, never a vision result.
"""

import numpy as np

from hmlfd.learning.privileged import privileged_features
from hmlfd.learning.robot_state import state_vector
from hmlfd.world.geometry import box_position, object_symmetries

ROBOT_STATE = ("box_in_tcp", "tcp_height", "gripper", "joints")
ROBOT_STATE_SIZE = 11
JOINTS = slice(5, 11)  # the joints' place in robot_state
LOW_DIM_KEYS = ("privileged", "robot_state")
IMAGE_KEYS = ("rgb_left", "rgb_right")  # the wrist's stereo pair, exported for image learners


class PeerObservation:
    """The peers' observation of one task: its objects' symmetries and the box's position."""

    def __init__(self, scenario):
        self.objects = tuple(scenario.task.model_of(n) for n in scenario.task.object_names)
        self._symmetries = object_symmetries(self.objects)
        self.box = np.asarray(box_position(scenario), dtype=np.float64)

    @property
    def privileged_size(self) -> int:
        return 9 * len(self.objects)

    def __call__(self, object_poses, ee_pose, joints, gripper) -> dict:
        """(T, k) arrays -> {'privileged': (T, 9 x objects), 'robot_state': (T, 11)}, float32."""
        ee_pose = np.asarray(ee_pose, dtype=np.float64)
        state = state_vector(ee_pose, joints, np.zeros_like(joints), gripper, ROBOT_STATE, self.box)
        return {"privileged": privileged_features(object_poses, ee_pose, self._symmetries, self.box).astype(np.float32),
                "robot_state": state.astype(np.float32)}
