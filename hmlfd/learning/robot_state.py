"""The robot-state inputs the LSTM reads beside its observation, computed alike from a
recording (training) and from the station's ports at each tick (replay/controller.py).

- `ee_pose` (7: the tcp's xyz and quaternion wxyz), `joints` (6), `joint_velocity` (6: the
  change since the last tick, rad/s), `gripper` (1: the opening, m);
- `box_in_tcp` (3): the box's origin, the workcell's fixed landmark, in the tcp's frame;
- `tcp_height` (1): the tcp's z above the table.
The last two come from the arm's own pose; neither is a position in the room.
"""

import numpy as np

from hmlfd.errors import HmlfdError
from hmlfd.kinematics.poses import quaternion_matrices

STATE_SIZES = {"ee_pose": 7, "joints": 6, "joint_velocity": 6, "gripper": 1, "box_in_tcp": 3, "tcp_height": 1}


def state_vector(ee_pose, joints, joint_velocity, gripper, keys, box=()) -> np.ndarray:
    """(T, n) the robot-state inputs named by `keys`, in that order, from (T, k) arrays (and the
    box's world position, for box_in_tcp)."""
    ee_pose = np.asarray(ee_pose, dtype=np.float64)
    parts = {"ee_pose": ee_pose, "joints": joints, "joint_velocity": joint_velocity, "gripper": gripper,
             "tcp_height": ee_pose[:, 2:3]}
    if "box_in_tcp" in keys:
        if len(box) != 3:
            raise HmlfdError(f"the box_in_tcp input needs the box's position (3 numbers), got {tuple(box)}")
        R_WT = quaternion_matrices(ee_pose[:, 3:])
        parts["box_in_tcp"] = np.einsum("tji,tj->ti", R_WT, np.asarray(box, dtype=np.float64) - ee_pose[:, :3])
    return np.concatenate([np.asarray(parts[k], dtype=np.float64) for k in keys], axis=1)


def robot_state(obs: dict, rate_hz: float, keys, box=()) -> np.ndarray:
    """A recording's state inputs; the joint velocity is the finite difference (0 at the first step)."""
    joints = np.asarray(obs["joints"], dtype=np.float64)
    velocity = np.concatenate([np.zeros((1, joints.shape[1])), np.diff(joints, axis=0)]) * rate_hz
    return state_vector(obs["ee_pose"], joints, velocity, obs["gripper"], keys, box)
