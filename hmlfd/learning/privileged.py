"""The privileged diagnostic's observation: the objects' true poses in place of camera features.

A policy fed these (`RecurrentConfig.observation = "privileged"`) is the learner's upper bound on
task 2: if it fails too, perception is not what limits the learned controller, control is. It is a
diagnostic, never a vision result, and only the `privileged` replay mode wires it (a test checks
that no other replay diagram gives the policy an object pose).

Per object (cup, then nut), 9 numbers, all read at the point it is located by (its grasp
file's `located_at`: the cup's base centre, the nut's middle):
- its position in the tcp's frame (m): where it is as seen from the gripper, which makes "move
  towards it" the same function of the inputs wherever it stands;
- its height above the table, and its x and y from the box (the workcell's fixed landmark): where
  it is in the task (on the table, in the box, in the cup) without saying where in the room;
- cos and sin of n * (its yaw less the tcp's): how far the gripper must turn to grasp it, with n
  the order of the object's grasp-set symmetry, 2 x its number of fingertip pairs (the cup's six
  diameters repeat every 30 degrees, n = 12; the nut's three flats every 60, n = 6), so every yaw
  that offers the same grasps gives the same numbers and no wrap of an angle makes a jump;
- the z component of its up axis (1 upright, 0 on its side), unsigned for an object that turns
  over (the nut: face down is the same nut; in closed loop a learner's drop turned it over in
  15 of 16 episodes lost at step 5, and read at its bottom face with a signed axis it looked 2 cm
  higher and upside down, a nut no demonstration had shown).
None of them is a position in the room: a policy fed these and tcp-frame actions does the same
thing for a cup 10 cm further left (the world's x and y enter only through the box).
"""

import numpy as np
from pydrake.systems.framework import LeafSystem

from hmlfd.errors import HmlfdError
from hmlfd.kinematics.poses import quaternion_matrices
from hmlfd.world.geometry import POSE_SIZE, ObjectSymmetry, object_frames, object_symmetries

PER_OBJECT = 9


def privileged_features(object_poses: np.ndarray, ee_pose: np.ndarray, symmetries: tuple[ObjectSymmetry, ...],
                        box) -> np.ndarray:
    """(T, 7 x objects) true poses (xyz + wxyz per object), (T, 7) tcp poses, the objects'
    symmetries and the box's position (3) -> (T, 9 x objects) features (see the module's docstring)."""
    poses, ee = np.asarray(object_poses, dtype=np.float64), np.asarray(ee_pose, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != POSE_SIZE * len(symmetries) or not np.all(np.isfinite(poses)):
        raise HmlfdError(f"object poses must be a finite (T, {POSE_SIZE * len(symmetries)}) array, got {poses.shape}")
    if ee.shape != (len(poses), POSE_SIZE) or not np.all(np.isfinite(ee)):
        raise HmlfdError(f"tcp poses must be a finite ({len(poses)}, {POSE_SIZE}) array, got {ee.shape}")
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (3,):
        raise HmlfdError(f"the box's position must be 3 numbers, got shape {box.shape}")
    R_WT = quaternion_matrices(ee[:, 3:])
    tcp_yaw = np.arctan2(R_WT[:, 1, 0], R_WT[:, 0, 0])
    points, rotations = object_frames(poses, symmetries)
    parts = []
    for k, symmetry in enumerate(symmetries):
        p, R, n = points[:, k], rotations[:, k], symmetry.order
        # turned over, an object's x axis still lies along a grasp of the set it offers, so
        # the yaw term needs no change
        turn = np.arctan2(R[:, 1, 0], R[:, 0, 0]) - tcp_yaw
        up = np.abs(R[:, 2, 2]) if symmetry.turns_over else R[:, 2, 2]
        in_tcp = np.einsum("tji,tj->ti", R_WT, p - ee[:, :3])  # R_WT^T (p - p_WT)
        parts.append(np.column_stack([in_tcp, p[:, 2], p[:, :2] - box[:2], np.cos(n * turn), np.sin(n * turn), up]))
    return np.concatenate(parts, axis=1)


class PrivilegedFeatureSystem(LeafSystem):
    """object_poses (7 per object: the station's true poses), ee_pose (7) -> features (9 per
    object). `objects`: their models, in the port's order. Diagnostic only."""

    def __init__(self, box, objects: tuple):
        super().__init__()
        self._symmetries = object_symmetries(tuple(objects))
        self._box = np.asarray(box, dtype=np.float64)
        self.DeclareVectorInputPort("object_poses", POSE_SIZE * len(objects))
        self.DeclareVectorInputPort("ee_pose", POSE_SIZE)
        self.DeclareVectorOutputPort("features", PER_OBJECT * len(objects), self._calc)

    def _calc(self, context, output):
        poses, ee = self.get_input_port(0).Eval(context), self.get_input_port(1).Eval(context)
        output.SetFromVector(privileged_features(poses[None], ee[None], self._symmetries, self._box)[0])


