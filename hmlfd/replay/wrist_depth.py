"""Finding things in the wrist depth image, for the hierarchy's skills: the points the camera
sees beyond the gripper, the support they stand on, and round objects (cup, nut) located as
circles fitted to the points that rise above it."""

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.sensors import ImageDepth32F

from hmlfd.grasping.labels import depth_points
from hmlfd.world.models import load_grasp_points
from hmlfd.world.scenario import HierarchyConfig

MIN_LOCATE_POINTS = 20  # seen points an object must show to be located


def support_height(points_W: np.ndarray, bin_size: float = HierarchyConfig.support_bin) -> float:
    """Height of the surface the objects stand on: the mode of the seen points' heights (bins of
    `bin_size`). A low percentile is fooled near the table's edge, where the camera sees its sides."""
    z = points_W[:, 2]
    edges = np.arange(z.min(), z.max() + 2 * bin_size, bin_size)
    counts, edges = np.histogram(z, edges)
    k = int(np.argmax(counts))
    return float(np.median(z[(z >= edges[k]) & (z <= edges[k + 1])]))


def wrist_points(depth_image: ImageDepth32F, X_WC: RigidTransform, K: np.ndarray, X_WTcp: RigidTransform,
                 self_margin: float) -> np.ndarray:
    """(N, 3) world points the wrist depth camera sees beyond the gripper: pixels nearer than
    `self_margin` past the tcp (along the camera's axis) are the fingers themselves."""
    depth = np.asarray(depth_image.data, dtype=float)[..., 0]
    tcp_depth = (X_WC.inverse() @ X_WTcp.translation())[2]
    keep = np.isfinite(depth.ravel()) & (depth.ravel() > tcp_depth + self_margin) & (depth.ravel() < 1.5)
    return depth_points(np.where(np.isfinite(depth), depth, 0.0), X_WC.GetAsMatrix4(), K)[keep]


def axial_grasps(object_name: str) -> float | None:
    """The height of the grasps above the object's origin (m) if every user-defined grasp of the
    object is a diameter at one height (its fingertips' midpoint on the object's z axis: then a
    grasp centred on the located axis at that height is one of them), else None."""
    grasps = load_grasp_points(object_name).grasps
    middles = np.array([(np.asarray(g.fingertip_a) + np.asarray(g.fingertip_b)) / 2 for g in grasps])
    if np.all(np.hypot(middles[:, 0], middles[:, 1]) < 1e-3) and np.ptp(middles[:, 2]) < 1e-3:
        return float(middles[:, 2].mean())
    return None


def locate_round(points_W: np.ndarray, near_xy, reach: float, low_z: float, high_z: float = np.inf, rounds: int = 3):
    """(centre xy, top z) of a round object (cup, nut) seen from above: the circle fitted (Kasa's
    algebraic fit) to the points between low_z and high_z within `reach` of near_xy, re-centred
    `rounds` times; or None when fewer than MIN_LOCATE_POINTS are there. A circle, not the
    points' mean, since a camera beside the axis sees more of the wall on its own side."""
    centre = np.asarray(near_xy, float)[:2]
    band = points_W[(points_W[:, 2] > low_z) & (points_W[:, 2] < high_z)]
    for _ in range(rounds):
        near = band[np.linalg.norm(band[:, :2] - centre, axis=1) < reach]
        if len(near) < MIN_LOCATE_POINTS:
            return None
        x, y = near[:, 0] - centre[0], near[:, 1] - centre[1]
        A = np.column_stack([x, y, np.ones_like(x)])
        (a, b, _), *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
        shift = np.array([a / 2, b / 2])
        if not np.all(np.isfinite(shift)) or np.linalg.norm(shift) > reach:
            return None
        centre = centre + shift
    return centre, float(np.percentile(near[:, 2], 95))
