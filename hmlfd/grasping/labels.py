"""GPN labels from a pile's free grasp points (thesis §4.1-4.2).

Stage 1: a 15 x 15 multi-hot grid over the bin's inside. A cell is positive when the centre of
a usable grasp (both fingertip cubes free, see piles.free_grasps) lies in it.
Stage 2: for a positive cell, one of 486 classes = 9 x 9 offsets of the grasp centre inside the
cell x 6 orientation bins of 30 degrees for the fingertip axis (a parallel grasp is the same
grasp turned by 180 degrees, so 6 bins cover it). Class = (row * 9 + col) * 6 + yaw_bin.

Our additions, because the gripper comes straight down with its fingers open (the thesis' 2D
grasps assume the same approach): a grasp is usable only if its fingertip axis is within
`max_tilt_deg` of horizontal, and only if both open fingers can come down to it. The thesis'
fingertip cubes sit where the pads close; the open fingers are wider apart, 12 mm thick and
reach 10 mm below the tcp, so a neighbour or a bin wall just outside the cubes stops them above
the grasp. That check (`fingers_clear`) reads the overhead depth image: whatever it sees inside a
finger's footprint higher than the fingertip's final height is in the way.
"""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

GRID = 15
OFFSETS = 9
YAW_BINS = 6
NUM_CLASSES = OFFSETS * OFFSETS * YAW_BINS  # 486


@dataclass
class GraspGeometry:
    centres: np.ndarray  # (N, G, 3) midpoint of the fingertips, bin frame
    yaws: np.ndarray  # (N, G) angle of the fingertip axis in the bin's xy plane, [0, pi)
    tilts: np.ndarray  # (N, G) angle of the fingertip axis above the horizontal, rad
    tips: np.ndarray  # (N, G, 2, 3) fingertip points, world frame


def grasp_geometry(poses7: np.ndarray, pairs: np.ndarray, X_WBin: RigidTransform) -> GraspGeometry:
    """Where each object's grasp points are, given object poses (N, 7: xyz + wxyz)."""
    from pydrake.common.eigen_geometry import Quaternion

    X_BinW = X_WBin.inverse()
    tips = np.zeros((len(poses7), len(pairs), 2, 3))
    for n, pose in enumerate(poses7):
        X_WO = RigidTransform(Quaternion(pose[3:] / np.linalg.norm(pose[3:])), pose[:3])
        for g, (a, b) in enumerate(pairs):
            tips[n, g, 0] = X_WO @ a
            tips[n, g, 1] = X_WO @ b
    tips_bin = np.einsum("ij,ngkj->ngki", X_BinW.rotation().matrix(), tips) + X_BinW.translation()
    centres = tips_bin.mean(axis=2)
    axis = tips_bin[:, :, 1] - tips_bin[:, :, 0]
    yaws = np.mod(np.arctan2(axis[..., 1], axis[..., 0]), np.pi)
    tilts = np.arctan2(np.abs(axis[..., 2]), np.hypot(axis[..., 0], axis[..., 1]))
    return GraspGeometry(centres, yaws, tilts, tips)


@dataclass
class FingerConfig:
    """The open gripper's fingers as they come straight down onto a grasp (the RG2 of models/rg2)."""
    thickness: float = 0.012  # m along the closing axis
    width: float = 0.020  # m across it
    reach: float = 0.010  # m the fingertips go below the tcp
    opening_margin: float = 0.012  # m the fingers open beyond the widest grasp point pair
    max_opening: float = 0.11  # m, the gripper's widest
    clearance: float = 0.002  # m kept free around each finger and below the fingertips

    def opening(self, pairs: np.ndarray) -> float:
        """How wide the fingers open for an object with these grasp point pairs (G, 2, 3)."""
        widths = np.linalg.norm(np.asarray(pairs)[:, 1] - np.asarray(pairs)[:, 0], axis=-1)
        return min(self.max_opening, float(widths.max()) + self.opening_margin)


def depth_points(depth: np.ndarray, X_WC: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H*W, 3) world points of a depth image (H, W[, 1]) from a Drake camera at X_WC (4x4). A
    pixel whose depth is inf (Drake's "nothing within range") gives a point that is not finite,
    which callers drop."""
    depth = np.asarray(depth, dtype=float).reshape(depth.shape[0], depth.shape[1])
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    rays = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3) @ np.linalg.inv(K).T
    p_C = rays * depth.reshape(-1, 1)
    with np.errstate(invalid="ignore"):  # inf - inf in the rotation of such a point: nan, expected
        return p_C @ X_WC[:3, :3].T + X_WC[:3, 3]


def fingers_clear(geometry: GraspGeometry, points_bin: np.ndarray, opening: float, fingers: FingerConfig) -> np.ndarray:
    """(N, G) bool: both open fingers, centred on each grasp and turned to its axis, come straight
    down to it without meeting a surface of the depth image (points_bin: (M, 3), bin frame)."""
    c, t = fingers.clearance, fingers.thickness
    inner, outer, side = opening / 2 - c, opening / 2 + t + c, fingers.width / 2 + c
    clear = np.ones(geometry.yaws.shape, dtype=bool)
    for n, g in np.ndindex(*geometry.yaws.shape):
        centre, yaw = geometry.centres[n, g], geometry.yaws[n, g]
        d = points_bin[:, :2] - centre[:2]
        along = np.abs(d @ [np.cos(yaw), np.sin(yaw)])
        across = np.abs(d @ [-np.sin(yaw), np.cos(yaw)])
        under = (along >= inner) & (along <= outer) & (across <= side)
        clear[n, g] = not np.any(points_bin[under, 2] > centre[2] - fingers.reach + c)
    return clear


def usable(free: np.ndarray, geometry: GraspGeometry, max_tilt_deg: float = 30.0,
           clear: np.ndarray | None = None) -> np.ndarray:
    """Free fingertip cubes, a near-horizontal fingertip axis and, if given, clear fingers."""
    ok = free & (geometry.tilts <= np.radians(max_tilt_deg))
    return ok if clear is None else ok & clear


def cell_of(xy: np.ndarray, half_size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid row (along bin x), column (along bin y) and the fractional position inside the cell
    (0..1 each) of bin-frame points xy (..., 2). Rows/cols outside the grid are -1."""
    hx, hy = half_size
    u = (xy[..., 0] + hx) / (2 * hx) * GRID
    v = (xy[..., 1] + hy) / (2 * hy) * GRID
    inside = (u >= 0) & (u < GRID) & (v >= 0) & (v < GRID)
    row = np.where(inside, np.floor(u), -1).astype(int)
    col = np.where(inside, np.floor(v), -1).astype(int)
    frac = np.stack([u - np.floor(u), v - np.floor(v)], axis=-1)
    return row, col, frac


def cell_centre(row: int, col: int, half_size) -> np.ndarray:
    hx, hy = half_size
    return np.array([(row + 0.5) / GRID * 2 * hx - hx, (col + 0.5) / GRID * 2 * hy - hy])


def stage2_class(frac: np.ndarray, yaw: float) -> int:
    i, j = np.minimum((np.asarray(frac) * OFFSETS).astype(int), OFFSETS - 1)
    k = int(np.mod(yaw, np.pi) // (np.pi / YAW_BINS)) % YAW_BINS
    return int((i * OFFSETS + j) * YAW_BINS + k)


def decode_class(cls: int, row: int, col: int, half_size) -> tuple[np.ndarray, float]:
    """Inverse of stage2_class: the bin-frame xy of the bin centre and the yaw bin's centre."""
    cell_ij, k = divmod(int(cls), YAW_BINS)
    i, j = divmod(cell_ij, OFFSETS)
    hx, hy = half_size
    size = np.array([2 * hx / GRID, 2 * hy / GRID])
    corner = cell_centre(row, col, half_size) - size / 2
    xy = corner + (np.array([i, j]) + 0.5) / OFFSETS * size
    return xy, (k + 0.5) * np.pi / YAW_BINS


def mirror_class(cls: np.ndarray, flip_rows: bool, flip_cols: bool) -> np.ndarray:
    """Stage-2 classes of the mirrored crops: offsets mirror, and one mirror turns a yaw into -yaw."""
    cell_ij, k = np.divmod(np.asarray(cls), YAW_BINS)
    i, j = np.divmod(cell_ij, OFFSETS)
    if flip_rows:
        i = OFFSETS - 1 - i
    if flip_cols:
        j = OFFSETS - 1 - j
    if flip_rows != flip_cols:
        k = YAW_BINS - 1 - k
    return (i * OFFSETS + j) * YAW_BINS + k


def mirror_image_axes(flips: dict, flip_rows: bool, flip_cols: bool, offset: int = 2) -> list[int]:
    """Tensor axes to flip for a mirror of the grid's rows and/or columns, given which image axis
    mirrors each (`flips`, as train.mirror_flips finds them); `offset`: the axes before the image's."""
    return [offset + flips[name] for name, on in (("rows", flip_rows), ("cols", flip_cols)) if on]


@dataclass
class PileLabels:
    grid: np.ndarray  # (15, 15) uint8 multi-hot
    cells: np.ndarray  # (K, 2) int rows, cols of the positive cells
    classes: np.ndarray  # (K,) int stage-2 class of each positive cell
    grasp_of_cell: np.ndarray  # (K, 2) int (object, grasp) that each cell's class describes


def pile_labels(free_usable: np.ndarray, geometry: GraspGeometry, half_size) -> PileLabels:
    """Stage-1 grid and stage-2 classes. When several usable grasps share a cell, the one
    nearest the cell's centre names its class."""
    row, col, frac = cell_of(geometry.centres[..., :2], half_size)
    grid = np.zeros((GRID, GRID), dtype=np.uint8)
    best = {}
    for n, g in zip(*np.nonzero(free_usable & (row >= 0))):
        r, c = row[n, g], col[n, g]
        grid[r, c] = 1
        d = np.linalg.norm(frac[n, g] - 0.5)
        if (r, c) not in best or d < best[(r, c)][0]:
            best[(r, c)] = (d, n, g)
    keys = sorted(best)
    cells = np.array(keys, dtype=int).reshape(-1, 2)
    chosen = np.array([best[k][1:] for k in keys], dtype=int).reshape(-1, 2)
    classes = np.array([stage2_class(frac[n, g], geometry.yaws[n, g]) for n, g in chosen], dtype=int)
    return PileLabels(grid, cells, classes, chosen)


def cell_class_targets(usable_grasps: np.ndarray, geometry: GraspGeometry, half_size, cells) -> np.ndarray:
    """(K, 486) float: for each positive cell, the stage-2 classes of every usable grasp whose
    centre lies in it, each grasp weighted alike. An upright cup offers its six rim pairs in one
    cell, and which of them the fingers can reach is what the depth image tells: one class picked
    among them (PileLabels.classes) would teach stage 2 a coin toss."""
    row, col, frac = cell_of(geometry.centres[..., :2], half_size)
    targets = np.zeros((len(cells), NUM_CLASSES), dtype=np.float32)
    for k, (r, c) in enumerate(np.asarray(cells, dtype=int).reshape(-1, 2)):
        for n, g in zip(*np.nonzero(usable_grasps & (row == r) & (col == c))):
            targets[k, stage2_class(frac[n, g], geometry.yaws[n, g])] += 1.0
    if len(targets) and not np.all(targets.sum(axis=1) > 0):
        raise ValueError("a positive cell holds no usable grasp")
    return targets / np.maximum(targets.sum(axis=1, keepdims=True), 1e-9)


def label_pile(poses7: np.ndarray, free: np.ndarray, depth: np.ndarray, X_WC: np.ndarray, K: np.ndarray,
               pairs: np.ndarray, X_WBin: RigidTransform, half_size, fingers: FingerConfig):
    """(geometry, usable (N, G), PileLabels) of one pile from what its record holds: object
    poses, the fingertip-cube flags and the overhead depth image."""
    geometry = grasp_geometry(poses7, pairs, X_WBin)
    X_BinW = X_WBin.inverse().GetAsMatrix4()
    points = depth_points(depth, X_WC, K)
    points_bin = points @ X_BinW[:3, :3].T + X_BinW[:3, 3]
    ok = usable(free, geometry, clear=fingers_clear(geometry, points_bin, fingers.opening(pairs), fingers))
    return geometry, ok, pile_labels(ok, geometry, half_size)
