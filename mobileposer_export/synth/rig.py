"""Joint-angle rig on the 24-joint skeleton: Euler-style joint angles and analytic-free leg IK.

Every joint's local rotation is R = Ry(ay) @ Rx(ax) @ Rz(az) (angles in radians, parent frame):
Rz first (e.g. lowers a T-pose arm to the side), then Rx (swings it forward/back about the
subject's left axis), then Ry (turns it about the vertical). Frame: y up, +x left, facing +z.
"""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import N_JOINTS

L_HIP, R_HIP, L_KNEE, R_KNEE, L_ANKLE, R_ANKLE, L_FOOT, R_FOOT = 1, 2, 4, 5, 7, 8, 10, 11
LEGS = ((L_HIP, L_KNEE, L_ANKLE, L_FOOT), (R_HIP, R_KNEE, R_ANKLE, R_FOOT))

# Joint limits (radians) of the leg IK, as (min, max); flexion of the hip forward is negative about x.
HIP_FLEX_LIMITS = (-2.2, 0.6)
HIP_ABD_LIMITS = (-0.7, 0.7)
KNEE_LIMITS = (0.0, 2.5)


def _axis_rotation(a, entries):
    """Rotations by the angles `a` (radians) about one axis; entries(cos, sin, one, zero) lists the 9, row-major."""
    a = np.asarray(a, dtype=np.float64)
    return np.stack(entries(np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)), -1).reshape(a.shape + (3, 3))


def rot_x(a):
    return _axis_rotation(a, lambda c, s, o, z: [o, z, z, z, c, -s, z, s, c])


def rot_y(a):
    return _axis_rotation(a, lambda c, s, o, z: [c, z, s, z, o, z, -s, z, c])


def rot_z(a):
    return _axis_rotation(a, lambda c, s, o, z: [c, -s, z, s, c, z, z, z, o])


def euler_yxz(angles):
    """(..., 3) angles (ax, ay, az) -> Ry(ay) Rx(ax) Rz(az)."""
    angles = np.asarray(angles, dtype=np.float64)
    return rot_y(angles[..., 1]) @ rot_x(angles[..., 0]) @ rot_z(angles[..., 2])


def mirror_angles(angles):
    """Angles of the left side -> the mirrored right side (reflection x -> -x flips y and z rotations)."""
    out = np.array(angles, dtype=np.float64, copy=True)
    out[..., 1:] *= -1
    return out


def angles_to_local(angles) -> np.ndarray:
    """(T, 24, 3) joint angles -> (T, 24, 3, 3) local rotations."""
    angles = np.asarray(angles, dtype=np.float64)
    assert angles.shape[-2:] == (N_JOINTS, 3)
    return euler_yxz(angles)


def _leg_chain(params, twist, knee_off, ankle_off):
    """Ankle position relative to the hip, in the pelvis frame, for (flex, abd, knee) params (T, 3)."""
    r_hip = rot_y(twist) @ rot_x(params[:, 0]) @ rot_z(params[:, 1])
    shank = rot_x(params[:, 2]) @ ankle_off
    return np.einsum("tij,tj->ti", r_hip, knee_off + shank)


def _planar_guess(target_local, twist, knee_off, ankle_off):
    """Law-of-cosines start for the knee-forward solution (Newton then removes the planar error)."""
    l1, l2 = np.linalg.norm(knee_off), np.linalg.norm(ankle_off)
    target = np.einsum("tji,tj->ti", rot_y(twist), target_local)  # undo the twist
    d = np.clip(np.linalg.norm(target, axis=1), abs(l1 - l2) + 1e-4, l1 + l2 - 1e-4)
    line = np.arctan2(target[:, 2], -target[:, 1])  # forward angle of the hip-ankle line
    beta = np.arccos(np.clip((l1 ** 2 + d ** 2 - l2 ** 2) / (2 * l1 * d), -1, 1))
    knee = np.pi - np.arccos(np.clip((l1 ** 2 + l2 ** 2 - d ** 2) / (2 * l1 * l2), -1, 1))
    abd = np.arctan2(target[:, 0], -target[:, 1]) - np.arctan2(knee_off[0] + ankle_off[0], -(knee_off[1] + ankle_off[1]))
    guess = np.stack([-(line + beta), abd, knee], axis=1)
    return np.clip(guess, [HIP_FLEX_LIMITS[0], HIP_ABD_LIMITS[0], KNEE_LIMITS[0]],
                   [HIP_FLEX_LIMITS[1], HIP_ABD_LIMITS[1], KNEE_LIMITS[1]])


def solve_leg(target_local, twist, knee_off, ankle_off, iterations: int = 30):
    """Hip (flex, abd) and knee angles putting the ankle at target_local (T, 3), hip frame = pelvis frame.

    Damped Gauss-Newton with a numeric Jacobian, vectorised over frames, angles clamped to the
    joint limits after every step. Unreachable targets end with the leg stretched toward them.
    """
    t = target_local.shape[0]
    params = _planar_guess(target_local, twist, knee_off, ankle_off)
    lo = np.array([HIP_FLEX_LIMITS[0], HIP_ABD_LIMITS[0], KNEE_LIMITS[0]])
    hi = np.array([HIP_FLEX_LIMITS[1], HIP_ABD_LIMITS[1], KNEE_LIMITS[1]])
    eps = 1e-5
    for _ in range(iterations):
        residual = _leg_chain(params, twist, knee_off, ankle_off) - target_local
        jac = np.empty((t, 3, 3))
        for k in range(3):
            shifted = params.copy()
            shifted[:, k] += eps
            jac[:, :, k] = (_leg_chain(shifted, twist, knee_off, ankle_off) - target_local - residual) / eps
        jt = np.swapaxes(jac, 1, 2)
        step = np.linalg.solve(jt @ jac + 1e-6 * np.eye(3), np.einsum("tij,tj->ti", jt, residual)[..., None])[..., 0]
        params = np.clip(params - step, lo, hi)
    return params


def foot_rotation(foot_yaw, foot_pitch):
    """Global foot rotations (T, 2, 3, 3): turned by yaw, heel raised about the toe by pitch (> 0)."""
    return rot_y(foot_yaw) @ rot_x(foot_pitch)


def leg_ik(rest_joints, pelvis_pos, pelvis_rot, foot_targets, foot_rot, hip_twist):
    """Local rotations of hips, knees and ankles so the foot joints (10, 11) sit at foot_targets.

    pelvis_pos (T, 3), pelvis_rot (T, 3, 3) global; foot_targets (T, 2, 3) world; foot_rot
    (T, 2, 3, 3) global foot rotations. hip_twist (T, 2) turns each knee toward its foot.
    Returns dict joint -> (T, 3, 3) local rotation, and the reached foot positions (T, 2, 3).
    """
    rest = np.asarray(rest_joints, dtype=np.float64)
    locals_ = {}
    reached = np.empty_like(foot_targets)
    for side, (hip, knee, ankle, foot) in enumerate(LEGS):
        r_foot = foot_rot[:, side]
        ankle_target = foot_targets[:, side] - r_foot @ (rest[foot] - rest[ankle])
        hip_world = pelvis_pos + pelvis_rot @ (rest[hip] - rest[0])
        target_local = np.einsum("tji,tj->ti", pelvis_rot, ankle_target - hip_world)
        params = solve_leg(target_local, hip_twist[:, side], rest[knee] - rest[hip], rest[ankle] - rest[knee])
        r_hip = rot_y(hip_twist[:, side]) @ rot_x(params[:, 0]) @ rot_z(params[:, 1])
        r_knee = rot_x(params[:, 2])
        knee_global = pelvis_rot @ r_hip @ r_knee
        locals_[hip], locals_[knee] = r_hip, r_knee
        locals_[ankle] = np.swapaxes(knee_global, 1, 2) @ r_foot
        ankle_world = hip_world + np.einsum("tij,tj->ti", pelvis_rot, _leg_chain(
            params, hip_twist[:, side], rest[knee] - rest[hip], rest[ankle] - rest[knee]))
        reached[:, side] = ankle_world + r_foot @ (rest[foot] - rest[ankle])
    return locals_, reached


def max_pelvis_height(rest_joints, pelvis_xz, pelvis_rot, foot_targets, foot_rot, reach: float = 0.985):
    """Highest pelvis y, per frame and foot, at which each foot target is still within reach (T, 2)."""
    rest = np.asarray(rest_joints, dtype=np.float64)
    out = np.empty(foot_targets.shape[:2])
    for side, (hip, knee, ankle, foot) in enumerate(LEGS):
        leg = np.linalg.norm(rest[knee] - rest[hip]) + np.linalg.norm(rest[ankle] - rest[knee])
        ankle_target = foot_targets[:, side] - foot_rot[:, side] @ (rest[foot] - rest[ankle])
        hip_off = pelvis_rot @ (rest[hip] - rest[0])
        hip_xz = pelvis_xz + hip_off[:, [0, 2]]
        horizontal = np.linalg.norm(ankle_target[:, [0, 2]] - hip_xz, axis=1)
        vertical = np.sqrt(np.maximum((reach * leg) ** 2 - horizontal ** 2, 0.0))
        out[:, side] = ankle_target[:, 1] + vertical - hip_off[:, 1]
    return out
