"""Batched rigid-transform arithmetic in numpy (4 x 4 matrices), for the policy's tcp-frame
actions: an action is a pose relative to the current tcp, six numbers [p (m), rotation vector
(rad)], both in the tcp's frame. Rotation vectors stay away from their wrap at pi because the
relative rotations a policy predicts one second ahead are small.
"""

import numpy as np

def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(T, 4) quaternions wxyz (normalized here) -> (T, 3, 3) rotation matrices."""
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)], axis=1)


def rotvec_matrices(v: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices (Rodrigues)."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)[..., None, None]
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k = k - np.swapaxes(k, -1, -2)  # the cross-product matrix of v
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0 - angle ** 2 / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - angle ** 2 / 24, (1 - np.cos(safe)) / safe ** 2)
    return np.eye(3) + a * k + b * (k @ k)


def matrix_rotvecs(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors with angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    axis_sin = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
                              axis=-1)  # axis * sin(angle)
    sin = np.sin(angle)[..., None]
    out = np.where(sin > 1e-6, axis_sin * (angle[..., None] / np.where(sin > 1e-6, sin, 1.0)), axis_sin)
    # near pi, sin vanishes: read the axis from the symmetric part, (R + R^T) / 2 - cos I =
    # (1 - cos) axis axis^T, instead
    near_pi = angle > np.pi - 1e-3
    if np.any(near_pi):
        S = (R[near_pi] + np.swapaxes(R[near_pi], -1, -2)) / 2 - cos[near_pi][..., None, None] * np.eye(3)
        column = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        axis = S[np.arange(len(S)), :, column]
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        axis = axis * np.where(np.sum(axis * axis_sin[near_pi], axis=-1, keepdims=True) < 0, -1.0, 1.0)
        out[near_pi] = axis * angle[near_pi][..., None]
    return out


def relative_poses(X_WA: np.ndarray, X_WB: np.ndarray) -> np.ndarray:
    """(..., 4, 4) frames A and B in the world -> (..., 6) B in A's frame: [p_AB, rotvec(R_AB)]."""
    R_AW = np.swapaxes(X_WA[..., :3, :3], -1, -2)
    p = np.einsum("...ij,...j->...i", R_AW, X_WB[..., :3, 3] - X_WA[..., :3, 3])
    return np.concatenate([p, matrix_rotvecs(R_AW @ X_WB[..., :3, :3])], axis=-1)


def compose_relative(X_WA: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """(..., 4, 4) frame A and (..., 6) poses in A's frame -> (..., 4, 4) those poses in the world."""
    relative = np.asarray(relative, dtype=np.float64)
    X = np.zeros((*relative.shape[:-1], 4, 4))
    X[..., 3, 3] = 1.0
    X[..., :3, :3] = X_WA[..., :3, :3] @ rotvec_matrices(relative[..., 3:])
    X[..., :3, 3] = X_WA[..., :3, 3] + np.einsum("...ij,...j->...i", X_WA[..., :3, :3], relative[..., :3])
    return X


def world_vectors(X: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) [p, rotvec(R)] in the world (a compact store for poses)."""
    return np.concatenate([X[..., :3, 3], matrix_rotvecs(X[..., :3, :3])], axis=-1)


def vector_poses(v: np.ndarray) -> np.ndarray:
    """The inverse of world_vectors: (..., 6) -> (..., 4, 4)."""
    v = np.asarray(v, dtype=np.float64)
    X = np.zeros((*v.shape[:-1], 4, 4))
    X[..., 3, 3] = 1.0
    X[..., :3, :3] = rotvec_matrices(v[..., 3:])
    X[..., :3, 3] = v[..., :3]
    return X
