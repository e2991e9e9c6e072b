"""The privileged diagnostic's observation: the objects' true poses in place of camera features.

A policy fed these (`RecurrentConfig.observation = "privileged"`) is the learner's upper bound on
task 2: if it fails too, perception is not what limits the learned controller, control is. It is a
diagnostic, never a vision result, and only the `privileged` replay mode wires it (a test checks
that no other replay diagram gives the policy an object pose).

Per object (cup, then nut), 6 numbers: position xyz (m), cos and sin of n * yaw, and the z
component of the object's up axis (1 upright, 0 on its side). n is the order of the object's
grasp-set symmetry, 2 x its number of fingertip pairs (the cup's six diameters repeat every 30
degrees, n = 12; the nut's three flats every 60, n = 6): every yaw that offers the same grasps
gives the same numbers, and there is no jump where a raw quaternion or yaw angle wraps.
"""

import numpy as np
from pydrake.systems.framework import LeafSystem

from hmlfd.errors import HmlfdError
from hmlfd.world.models import load_grasp_points

OBJECTS = ("cup", "nut")
POSE_SIZE = 7  # xyz + wxyz, as the station's object_poses port and the dataset hold them
PER_OBJECT = 6
PRIVILEGED_FEATURES = PER_OBJECT * len(OBJECTS)


def symmetry_orders(objects=OBJECTS) -> tuple[int, ...]:
    return tuple(2 * len(load_grasp_points(name).pairs()) for name in objects)


def privileged_features(object_poses: np.ndarray, orders: tuple[int, ...]) -> np.ndarray:
    """(T, 14) true poses (xyz + wxyz per object) -> (T, 12) features (see the module's docstring)."""
    poses = np.asarray(object_poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != POSE_SIZE * len(orders) or not np.all(np.isfinite(poses)):
        raise HmlfdError(f"object poses must be a finite (T, {POSE_SIZE * len(orders)}) array, got {poses.shape}")
    parts = []
    for k, n in enumerate(orders):
        p, q = poses[:, POSE_SIZE * k:POSE_SIZE * k + 3], poses[:, POSE_SIZE * k + 3:POSE_SIZE * (k + 1)]
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        w, x, y, z = q.T
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        up_z = 1 - 2 * (x * x + y * y)  # R[2, 2]
        parts.append(np.column_stack([p, np.cos(n * yaw), np.sin(n * yaw), up_z]))
    return np.concatenate(parts, axis=1)


class PrivilegedFeatureSystem(LeafSystem):
    """object_poses (14, the station's true poses) -> features (12). Diagnostic only."""

    def __init__(self):
        super().__init__()
        self._orders = symmetry_orders()
        self.DeclareVectorInputPort("object_poses", POSE_SIZE * len(OBJECTS))
        self.DeclareVectorOutputPort("features", PRIVILEGED_FEATURES, self._calc)

    def _calc(self, context, output):
        poses = self.get_input_port(0).Eval(context)
        output.SetFromVector(privileged_features(poses[None], self._orders)[0])
