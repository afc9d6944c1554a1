"""Pose-stream metrics in numpy. Definitions (T frames, J joints, positions in metres, y up):

- MPJRE (deg): mean over frames and joints of the geodesic angle between estimated and true GLOBAL
  joint rotations, arccos((trace(R_est^T R_true) - 1) / 2).
- MPJPE (cm): mean over frames and joints of |(p_est - p_est_root) - (p_true - p_true_root)|, i.e.
  positions compared after moving both roots to the origin (root-aligned).
- MPJVE (cm): the same for mesh vertices (SMPL vertices), aligned by the given root positions.
- jitter (m/s^3): mean over frames 3..T-1 and joints of |p[t] - 3 p[t-1] + 3 p[t-2] - p[t-3]| * fps^3,
  the magnitude of the third derivative (jerk) of GLOBAL joint positions. Papers report it in
  10^2 m/s^3: divide by 100.
- root translation error (cm): for every 1 s window [t, t + fps] (stride one frame), the error of the
  root's displacement |(tran_est[t+w] - tran_est[t]) - (tran_true[t+w] - tran_true[t])|, averaged.
- foot skating (cm/frame): mean horizontal (x, z) displacement of a foot joint between consecutive
  frames, over the frame pairs in which that foot is in contact in both frames (contact from labels,
  or, when none are given, from the true motion: the foot moved less than 0.008 m, as the release
  labels contacts).
- floor penetration (cm): mean over frames of the depth of the lowest point below the floor,
  max(0, floor_y - min_j y_j); frames with nothing below the floor count as 0.
"""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import CONTACT_LABEL_THRESHOLD_M, LEFT_FOOT, RIGHT_FOOT
from reference_runtime.body.rotations import angle_between

CM = 100.0


def _as(arr, name, tail) -> np.ndarray:
    arr = np.asarray(arr, dtype=np.float64)
    if arr.shape[-len(tail):] != tuple(tail):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {arr.shape}")
    return arr


def _same_shape(a, b, what):
    if a.shape != b.shape:
        raise ValueError(f"{what}: estimate {a.shape} and truth {b.shape} differ in shape")


def mpjre(rot_est, rot_true, joints=None) -> float:
    """Mean global joint rotation error in degrees; inputs (T, 24, 3, 3) global rotations."""
    rot_est, rot_true = _as(rot_est, "rot_est", (3, 3)), _as(rot_true, "rot_true", (3, 3))
    _same_shape(rot_est, rot_true, "mpjre")
    if joints is not None:
        rot_est, rot_true = rot_est[:, list(joints)], rot_true[:, list(joints)]
    return float(np.degrees(angle_between(rot_est, rot_true)).mean())


def mpjpe(pos_est, pos_true, joints=None, root=0) -> float:
    """Root-aligned mean joint position error in cm; inputs (T, J, 3)."""
    pos_est, pos_true = _as(pos_est, "pos_est", (3,)), _as(pos_true, "pos_true", (3,))
    _same_shape(pos_est, pos_true, "mpjpe")
    est = pos_est - pos_est[:, root:root + 1]
    true = pos_true - pos_true[:, root:root + 1]
    if joints is not None:
        est, true = est[:, list(joints)], true[:, list(joints)]
    return float(np.linalg.norm(est - true, axis=-1).mean() * CM)


def mpjve(verts_est, verts_true, root_est, root_true) -> float:
    """Root-aligned mean vertex error in cm; vertices (T, V, 3), root positions (T, 3)."""
    verts_est, verts_true = _as(verts_est, "verts_est", (3,)), _as(verts_true, "verts_true", (3,))
    _same_shape(verts_est, verts_true, "mpjve")
    est = verts_est - _as(root_est, "root_est", (3,))[:, None]
    true = verts_true - _as(root_true, "root_true", (3,))[:, None]
    return float(np.linalg.norm(est - true, axis=-1).mean() * CM)


def jitter(positions, fps: float) -> float:
    """Mean jerk magnitude of global positions (T, J, 3) in m/s^3 (needs T >= 4)."""
    positions = _as(positions, "positions", (3,))
    if positions.shape[0] < 4:
        raise ValueError(f"jitter needs at least 4 frames, got {positions.shape[0]}")
    third = positions[3:] - 3 * positions[2:-1] + 3 * positions[1:-2] - positions[:-3]
    return float(np.linalg.norm(third, axis=-1).mean() * fps ** 3)


def root_translation_error(tran_est, tran_true, fps: float, window_s: float = 1.0) -> float:
    """Mean error (cm) of the root displacement over every window of window_s seconds; tran (T, 3)."""
    tran_est, tran_true = _as(tran_est, "tran_est", (3,)), _as(tran_true, "tran_true", (3,))
    _same_shape(tran_est, tran_true, "root_translation_error")
    w = int(round(window_s * fps))
    if w < 1 or tran_est.shape[0] <= w:
        raise ValueError(f"need more than {w} frames for {window_s} s windows, got {tran_est.shape[0]}")
    d_est = tran_est[w:] - tran_est[:-w]
    d_true = tran_true[w:] - tran_true[:-w]
    return float(np.linalg.norm(d_est - d_true, axis=-1).mean() * CM)


def contact_from_motion(feet_true, threshold_m: float = CONTACT_LABEL_THRESHOLD_M) -> np.ndarray:
    """(T, 2) bool: the foot moved less than threshold since the previous frame (first frame: False)."""
    feet_true = _as(feet_true, "feet_true", (3,))
    moved = np.linalg.norm(np.diff(feet_true, axis=0), axis=-1)
    return np.concatenate([np.zeros((1, feet_true.shape[1]), dtype=bool), moved < threshold_m])


def foot_skating(positions, contact=None, positions_true=None, feet=(LEFT_FOOT, RIGHT_FOOT)) -> float:
    """Mean horizontal foot motion (cm/frame) while in contact; positions (T, 24, 3), contact (T, 2) bool.

    Without contact labels they come from positions_true (foot moved less than 0.008 m).
    Returns 0.0 when no foot is in contact over any consecutive pair of frames.
    """
    positions = _as(positions, "positions", (3,))
    foot_pos = positions[:, list(feet)]
    if contact is None:
        if positions_true is None:
            raise ValueError("foot_skating needs contact labels or the true positions to derive them")
        contact = contact_from_motion(_as(positions_true, "positions_true", (3,))[:, list(feet)])
    contact = np.asarray(contact, dtype=bool)
    if contact.shape != foot_pos.shape[:2]:
        raise ValueError(f"contact: expected shape {foot_pos.shape[:2]}, got {contact.shape}")
    both = contact[1:] & contact[:-1]
    step = np.linalg.norm(np.diff(foot_pos, axis=0)[..., [0, 2]], axis=-1)
    if not both.any():
        return 0.0
    return float(step[both].mean() * CM)


def floor_penetration(positions, floor_y: float) -> float:
    """Mean depth (cm) of the lowest point below the floor per frame; positions (T, N, 3)."""
    positions = _as(positions, "positions", (3,))
    depth = np.maximum(0.0, floor_y - positions[..., 1].min(axis=-1))
    return float(depth.mean() * CM)
