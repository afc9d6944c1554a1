"""Virtual IMUs and training targets from a motion, as the release synthesises them from AMASS.

- Orientations: global rotations of joints 18, 19, 1, 2, 15 (and 0, the pelvis).
- Accelerations: second differences of sensor points (SMPL vertices 1961, 5424, 876, 4362, 411, 3021
  when a body model gives a mesh, else points fixed on the bones), in m/s^2, without gravity:
  every frame but the first and last gets (p[t-1] + p[t+1] - 2 p[t]) fps^2, then frames n..T-n-1 are
  replaced by the smoothed (p[t-n] + p[t+n] - 2 p[t]) fps^2 / n^2 with n = 4 (the release's _syn_acc).
- Model input: accelerations / 30 and orientations of the five sites, in the global frame (the
  release feeds global-frame values; nothing is expressed relative to the pelvis sensor).
- Contacts: a foot joint (10, 11) moved less than 0.008 m since the previous frame; frame 0 is 0.
- Joint targets: positions with the root at the origin in world axes (root rotation applied, no
  translation). The release's FK puts the root at its rest position; our skeletons have it at 0.
- Velocity targets: per-frame differences of those joints, joint 0 replaced by the root's own
  velocity from the translation, frame 0 zero, all times fps / vel_scale.
"""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import (
    ACC_SCALE, CONTACT_LABEL_THRESHOLD_M, FPS, LEFT_FOOT, N_SITES, RIGHT_FOOT, SITE_JOINTS, SMPL_PARENTS,
    VEL_SCALE,
)
from reference_runtime.body.rotations import forward_kinematics, local_to_global
from reference_runtime.body.skeleton import Skeleton

SENSOR_JOINTS: tuple[int, ...] = SITE_JOINTS + (0,)  # five sites, then the pelvis
SENSOR_VERTICES: tuple[int, ...] = (1961, 5424, 876, 4362, 411, 3021)
ACC_SMOOTH_N = 4
# Without a mesh, a sensor sits on its bone: a fraction of the way to the bone's end joint plus a
# skin offset in the rest pose (m, for a 1.75 m body; scaled with the skeleton).
_SENSOR_BONE_END = {18: 20, 19: 21, 1: 4, 2: 5, 15: 15, 0: 0}
_SENSOR_FRACTION = {18: 0.9, 19: 0.9, 1: 0.45, 2: 0.45, 15: 0.0, 0: 0.0}
_SENSOR_SKIN = {18: (0.0, 0.03, 0.0), 19: (0.0, 0.03, 0.0), 1: (0.06, 0.0, 0.05), 2: (-0.06, 0.0, 0.05),
                15: (0.08, 0.07, 0.0), 0: (0.0, 0.0, -0.1)}


def bone_sensor_offsets(skeleton: Skeleton) -> np.ndarray:
    """(6, 3) offsets of the virtual sensors from their joints, in the rest (joint) frame."""
    rest = skeleton.rest_joints.astype(np.float64)
    scale = (rest[0, 1] - rest[[LEFT_FOOT, RIGHT_FOOT], 1].min()) / 0.935
    out = np.zeros((len(SENSOR_JOINTS), 3))
    for i, j in enumerate(SENSOR_JOINTS):
        end = _SENSOR_BONE_END[j]
        out[i] = _SENSOR_FRACTION[j] * (rest[end] - rest[j]) + np.array(_SENSOR_SKIN[j]) * scale
    return out


def sensor_points(global_rot: np.ndarray, joints: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(T, 6, 3) world positions of the bone-attached virtual sensors."""
    offsets = bone_sensor_offsets(skeleton)
    idx = list(SENSOR_JOINTS)
    return joints[:, idx] + np.einsum("tsij,sj->tsi", global_rot[:, idx], offsets)


def synthesize_acc(points: np.ndarray, fps: float = FPS, smooth_n: int = ACC_SMOOTH_N) -> np.ndarray:
    """(T, S, 3) sensor positions -> accelerations (T, S, 3) m/s^2, with the release's edge handling."""
    p = np.asarray(points, dtype=np.float64)
    t = p.shape[0]
    acc = np.zeros_like(p)
    if t >= 3:
        acc[1:-1] = (p[:-2] + p[2:] - 2 * p[1:-1]) * fps ** 2
    if smooth_n > 1 and t > 2 * smooth_n:
        acc[smooth_n:-smooth_n] = (p[:-2 * smooth_n] + p[2 * smooth_n:] - 2 * p[smooth_n:-smooth_n]) * fps ** 2 / smooth_n ** 2
    return acc


def contact_labels(joints: np.ndarray, threshold: float = CONTACT_LABEL_THRESHOLD_M) -> np.ndarray:
    """(T, 2) 1 where the left/right foot joint moved less than threshold since the previous frame."""
    feet = joints[:, [LEFT_FOOT, RIGHT_FOOT]]
    moved = np.linalg.norm(np.diff(feet, axis=0), axis=-1)
    labels = np.zeros((joints.shape[0], 2), dtype=np.float32)
    labels[1:] = moved < threshold
    return labels


def velocity_targets(joints_root_origin: np.ndarray, tran: np.ndarray, fps: float = FPS) -> np.ndarray:
    """(T, 24, 3) velocity network targets: frame differences x fps / vel_scale, joint 0 from tran."""
    vel = np.zeros_like(joints_root_origin, dtype=np.float64)
    vel[1:] = np.diff(joints_root_origin, axis=0)
    vel[1:, 0] = np.diff(tran, axis=0)
    return vel * (fps / VEL_SCALE)


def imu_vector(acc: np.ndarray, ori: np.ndarray) -> np.ndarray:
    """(T, >=5, 3) m/s^2 and (T, >=5, 3, 3) -> (T, 60) model input: acc / 30, then row-major rotations."""
    t = acc.shape[0]
    return np.concatenate([(acc[:, :N_SITES] / ACC_SCALE).reshape(t, -1),
                           ori[:, :N_SITES].reshape(t, -1)], axis=1).astype(np.float32)


def synthesize(pose: np.ndarray, tran: np.ndarray, skeleton: Skeleton, fps: float = FPS,
               vertices: np.ndarray | None = None, joints: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Everything the release derives from a motion: model input and the four networks' targets.

    pose (T, 24, 3, 3) local rotations (root global), tran (T, 3). `vertices` (T, 6, 3): positions of
    the six sensor vertices when a body mesh is available; `joints` (T, 24, 3): shape-aware global
    joint positions from a body model (else the skeleton's forward kinematics).
    """
    pose = np.asarray(pose, dtype=np.float64)
    tran = np.asarray(tran, dtype=np.float64)
    global_rot = local_to_global(pose, SMPL_PARENTS)
    if joints is None:
        _, joints = forward_kinematics(pose, skeleton.rest_joints, SMPL_PARENTS, tran)
    points = vertices if vertices is not None else sensor_points(global_rot, joints, skeleton)
    acc = synthesize_acc(points, fps)
    ori = global_rot[:, list(SENSOR_JOINTS)]
    root_origin = joints - joints[:, :1]
    return {
        "imu": imu_vector(acc, ori),
        "acc": acc.astype(np.float32),
        "ori": ori.astype(np.float32),
        "pose": pose.astype(np.float32),
        "global_pose": global_rot.astype(np.float32),
        "joints": joints.astype(np.float32),
        "joints_root": root_origin.astype(np.float32),
        "tran": tran.astype(np.float32),
        "contact": contact_labels(joints),
        "velocity": velocity_targets(root_origin, tran, fps).astype(np.float32),
    }
