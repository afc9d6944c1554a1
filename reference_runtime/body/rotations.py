"""Rotation utilities in numpy (batched over leading axes)."""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import SMPL_PARENTS


def r6d_to_matrix(r6d: np.ndarray) -> np.ndarray:
    """Decode the release's 6D rotation (first two columns, [col0, col1]) to matrices (..., 3, 3).

    Degenerate inputs give zeros where the release's division by a zero norm gives NaN (it zeroes NaNs too).
    """
    r6d = np.asarray(r6d)
    a, b = r6d[..., 0:3], r6d[..., 3:6]
    with np.errstate(invalid="ignore", divide="ignore"):
        c0 = a / np.linalg.norm(a, axis=-1, keepdims=True)
        b_orth = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
        c1 = b_orth / np.linalg.norm(b_orth, axis=-1, keepdims=True)
    c2 = np.cross(c0, c1)
    r = np.stack([c0, c1, c2], axis=-1)
    return np.nan_to_num(r, nan=0.0)


def matrix_to_r6d(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r)
    return np.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues' formula; exact identity at zero angle."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    safe = np.where(angle < 1e-12, 1.0, angle)
    axis = aa / safe
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zeros = np.zeros_like(x)
    k = np.stack([zeros, -z, y, z, zeros, -x, -y, x, zeros], axis=-1).reshape(aa.shape[:-1] + (3, 3))
    s = np.sin(angle)[..., None]
    c = np.cos(angle)[..., None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + s * k + (1.0 - c) * (k @ k)


def matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    return quaternion_to_axis_angle(matrix_to_quaternion(r))


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Rotation matrices to unit quaternions (x, y, z, w), w >= 0; stable for every angle."""
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    candidates = np.stack([
        np.stack([1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0], r[..., 2, 1] - r[..., 1, 2]], -1),
        np.stack([r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1], r[..., 0, 2] - r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22, r[..., 1, 0] - r[..., 0, 1]], -1),
        np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1], 1 + m00 + m11 + m22], -1),
    ], axis=-2)
    # pick the candidate with the largest diagonal term for numerical stability
    best = np.argmax(np.stack([m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11, m00 + m11 + m22], -1), axis=-1)
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w), normalised first, to rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., 3:4] < 0, -q, q)
    vec = q[..., :3]
    sin_half = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, q[..., 3:4])
    scale = np.where(sin_half < 1e-12, 2.0, angle / np.where(sin_half < 1e-12, 1.0, sin_half))
    return vec * scale


def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = angle / 2
    scale = np.where(angle < 1e-12, 0.5, np.sin(half) / np.where(angle < 1e-12, 1.0, angle))
    return np.concatenate([aa * scale, np.cos(half)], axis=-1)


def global_to_local(r_global: np.ndarray, parents=SMPL_PARENTS) -> np.ndarray:
    """R_local[i] = R_global[parent[i]]^T R_global[i]; the root keeps its global rotation."""
    r_global = np.asarray(r_global)
    parent_rot = r_global[..., [max(p, 0) for p in parents], :, :]
    local = np.swapaxes(parent_rot, -1, -2) @ r_global
    local[..., 0, :, :] = r_global[..., 0, :, :]
    return local


def local_to_global(r_local: np.ndarray, parents=SMPL_PARENTS) -> np.ndarray:
    r_local = np.asarray(r_local)
    out = np.empty_like(r_local)
    for i, p in enumerate(parents):
        out[..., i, :, :] = r_local[..., i, :, :] if p < 0 else out[..., p, :, :] @ r_local[..., i, :, :]
    return out


def forward_kinematics(r_local: np.ndarray, rest_joints: np.ndarray, parents=SMPL_PARENTS, root_position=None):
    """Global rotations and joint positions (..., 24, 3) from local rotations and a rest skeleton.

    Bones keep their rest offsets: p[i] = p[parent] + R_global[parent] (rest[i] - rest[parent]).
    """
    r_global = local_to_global(r_local, parents)
    rest = np.asarray(rest_joints, dtype=r_global.dtype)
    pos = np.empty(r_global.shape[:-1], dtype=r_global.dtype)
    pos[..., 0, :] = 0.0 if root_position is None else root_position
    for i, p in enumerate(parents):
        if p >= 0:
            pos[..., i, :] = pos[..., p, :] + (r_global[..., p, :, :] @ (rest[i] - rest[p]))
    return r_global, pos


def angle_between(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between rotation matrices.

    atan2 of the skew and symmetric parts stays accurate near zero, where arccos of the trace
    turns float rounding into hundredths of a degree.
    """
    rel = np.swapaxes(np.asarray(r1, np.float64), -1, -2) @ np.asarray(r2, np.float64)
    skew = np.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(skew, axis=-1), np.trace(rel, axis1=-2, axis2=-1) - 1.0)
