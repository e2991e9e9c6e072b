"""Finding things in the wrist depth image, for the hierarchy's skills: the points the camera
sees beyond the gripper, the support they stand on, and objects and landmarks located among the
points that rise above it: a round one (cup, nut) as the circle fitted to them, a rectangular one
(box, tray) as the middle of their extent. How far above the support and how far around its
expected place an object is looked for comes from its model's shape file (`locate_band`)."""

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.sensors import ImageDepth32F

from hmlfd.grasping.labels import depth_points
from hmlfd.world.models import load_grasp_points
from hmlfd.world.scenario import HierarchyConfig
from hmlfd.world.task import load_shape

MIN_LOCATE_POINTS = 20  # seen points an object must show to be located
# ... to be found where nothing says where it is: fewer, since its height must match too (a nut
# seen from search height shows about 20 points above its half height)
MIN_FIND_POINTS = 8
RISE_FRACTION = 0.6  # of its height: the points of an object are those this high above its support
REACH_FACTOR = 1.8  # of its outline's extent: how far from where it should be its points may lie
EDGE_STRIP = 0.025  # m inside a rectangular object's outline: the strip along each edge its middle is taken from
TOP_BAND = 0.008  # m below a rectangular object's top: its walls' tops, where it is located
HEIGHT_TOLERANCE = 0.3  # of its height: how far the top of what is found may be from the model's


def locate_band(model: str) -> tuple[float, float, float]:
    """(rise, reach, height) of a model, from its shape file: its points rise `rise` above the
    support it stands on, up to `height`, within `reach` of its middle."""
    shape = load_shape(model)
    return RISE_FRACTION * shape.height, REACH_FACTOR * shape.outline.extent, shape.height


def locate(points_W: np.ndarray, model: str, near_xy, floor_z: float, reach: float | None = None,
           high_z: float = np.inf, min_points: int = MIN_LOCATE_POINTS):
    """(centre xy, top z) of the object of `model` standing on the support at floor_z nearest
    `near_xy` (within `reach`, by default its own), or None; points above high_z are ignored (a
    held object)."""
    rise, own_reach, height = locate_band(model)
    reach = own_reach if reach is None else reach
    if load_shape(model).outline.radius > 0:
        return locate_round(points_W, near_xy, reach, floor_z + rise, high_z, min_points=min_points)
    # only its top: the outer faces of the walls nearest the camera would widen the extent on one side
    low = floor_z + max(rise, height - TOP_BAND)
    return locate_rectangle(points_W, near_xy, reach, low, min(high_z, floor_z + height + 0.01),
                            load_shape(model).outline.half_size, min_points=min_points)


def find(points_W: np.ndarray, model: str, near_xy, floor_z: float, reach: float, high_z: float = np.inf,
         candidates: int = 6):
    """(centre xy, top z) of an object of `model` standing on the support at floor_z within
    `reach` of near_xy, found where nothing says where it is: the rising points nearest near_xy
    are located as that model, and taken where their top stands at its height (so a nut is not
    a cup); otherwise those points are set aside and the next nearest tried. None if none is."""
    rise, own_reach, height = locate_band(model)
    rising = points_W[(points_W[:, 2] > floor_z + rise) & (points_W[:, 2] < high_z)]
    rising = rising[np.linalg.norm(rising[:, :2] - np.asarray(near_xy)[:2], axis=1) < reach]
    for _ in range(candidates):
        if len(rising) < MIN_FIND_POINTS:
            return None
        seed = rising[np.argmin(np.linalg.norm(rising[:, :2] - np.asarray(near_xy)[:2], axis=1)), :2]
        found = locate(points_W, model, seed, floor_z, high_z=high_z, min_points=MIN_FIND_POINTS)
        if found is not None and abs(found[1] - floor_z - height) < HEIGHT_TOLERANCE * height + 0.005:
            return found
        centre = seed if found is None else found[0]
        rising = rising[np.linalg.norm(rising[:, :2] - centre, axis=1) > own_reach]
    return None


def locate_rectangle(points_W: np.ndarray, near_xy, reach: float, low_z: float, high_z: float, half_size,
                     rounds: int = 3, min_points: int = MIN_LOCATE_POINTS):
    """(centre xy, top z) of a rectangular object of outer `half_size` seen from above, from the
    points between low_z and high_z (its top): first the middle of their extent in x and y,
    re-centred `rounds` times within its own reach (a centrally symmetric outline has its middle
    there, however it is turned); then, turned to the yaw at which their bounding rectangle is
    smallest, the mean of the two opposite edge strips along each side, whose middle is the centre
    to within a fraction of a pixel (the extent alone is a pixel's width, 6 mm at 0.5 m, off).
    None when fewer than `min_points` are there."""
    band = points_W[(points_W[:, 2] > low_z) & (points_W[:, 2] < high_z)]
    half = np.asarray(half_size, float)
    own_reach = REACH_FACTOR * float(half.max())
    centre, radius = np.asarray(near_xy, float)[:2], reach
    for _ in range(rounds):
        near = band[np.linalg.norm(band[:, :2] - centre, axis=1) < radius]
        if len(near) < min_points:
            return None
        centre, radius = (near[:, :2].min(axis=0) + near[:, :2].max(axis=0)) / 2, own_reach
    xy = near[:, :2] - centre
    yaws = np.radians(np.arange(0.0, 90.0, 1.0))
    areas = [np.prod(np.ptp(xy @ _rotation(-a).T, axis=0)) for a in yaws]
    R = _rotation(yaws[int(np.argmin(areas))])
    u = xy @ R  # in the rectangle's axes
    middle = np.zeros(2)
    for axis in (0, 1):
        strip = half[axis] - EDGE_STRIP
        plus, minus = u[u[:, axis] > strip, axis], u[u[:, axis] < -strip, axis]
        if len(plus) >= 3 and len(minus) >= 3:
            middle[axis] = (plus.mean() + minus.mean()) / 2
    return centre + R @ middle, float(np.percentile(near[:, 2], 95))


def _rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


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


def locate_round(points_W: np.ndarray, near_xy, reach: float, low_z: float, high_z: float = np.inf, rounds: int = 3,
                 min_points: int = MIN_LOCATE_POINTS):
    """(centre xy, top z) of a round object (cup, nut) seen from above: the circle fitted (Kasa's
    algebraic fit) to the points between low_z and high_z within `reach` of near_xy, re-centred
    `rounds` times; or None when fewer than `min_points` are there. A circle, not the
    points' mean, since a camera beside the axis sees more of the wall on its own side."""
    centre = np.asarray(near_xy, float)[:2]
    band = points_W[(points_W[:, 2] > low_z) & (points_W[:, 2] < high_z)]
    for _ in range(rounds):
        near = band[np.linalg.norm(band[:, :2] - centre, axis=1) < reach]
        if len(near) < min_points:
            return None
        x, y = near[:, 0] - centre[0], near[:, 1] - centre[1]
        A = np.column_stack([x, y, np.ones_like(x)])
        (a, b, _), *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
        shift = np.array([a / 2, b / 2])
        if not np.all(np.isfinite(shift)) or np.linalg.norm(shift) > reach:
            return None
        centre = centre + shift
    return centre, float(np.percentile(near[:, 2], 95))
