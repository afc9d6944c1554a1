"""A hand-made walking sequence with ground truth, and a noisy "kinematic estimate" of it.

Used by the physics tests and the physics benchmark. The gait is built so that its ground truth is
physically clean: the stance foot is planted (it does not move while it supports the body), the
swing foot clears the floor, the feet stay flat (the ankles undo the leg's pitch), and the root is
wherever the planted foot puts it. Legs follow
    stance: hip = asin(sin(A) (2 (psi - pi) / pi - 1)), knee = 0   (psi in [pi, 2 pi): constant speed)
    swing:  hip = A cos(psi) - 0.6 B (psi / pi) sin(psi),  knee = B sin(psi)   (psi in [0, pi))
with psi the leg's phase (the right leg half a cycle after the left); the lower foot is the planted
one. The extra swing-hip flexion
grows over the swing so that the swing foot rises from the floor at toe-off and lands on it at
heel strike instead of dipping below it (to first order it needs at least shank/leg x B at landing
and at most that at toe-off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reference_runtime.constants import LEFT_FOOT, N_JOINTS, RIGHT_FOOT
from reference_runtime.body.rotations import forward_kinematics
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.physics.dynamics import exp_so3

L_HIP, R_HIP, L_KNEE, R_KNEE, L_ANKLE, R_ANKLE = 1, 2, 4, 5, 7, 8
L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW = 16, 17, 18, 19


@dataclass
class PoseStream:
    """Pose stream in the shapes the physics step consumes (and the metrics evaluate)."""
    fps: float
    pose: np.ndarray            # (T, 24, 3, 3) local rotations, root = global
    tran: np.ndarray            # (T, 3) root position
    joint_velocity: np.ndarray  # (T, 24, 3) m/s: joint 0 the root's velocity, j >= 1 root-relative joints' velocities
    contact_prob: np.ndarray    # (T, 2) left, right foot contact probability
    contact: np.ndarray         # (T, 2) bool, ground-truth foot contact (planted)


def _rot_x(angle):
    return exp_so3(np.stack([angle, np.zeros_like(angle), np.zeros_like(angle)], axis=-1))


def _rot_z(angle):
    return exp_so3(np.stack([np.zeros_like(angle), np.zeros_like(angle), angle], axis=-1))


def root_relative_velocity(joints: np.ndarray, tran: np.ndarray, fps: float) -> np.ndarray:
    """The velocity network's target convention in m/s: backward differences of the root-relative
    joints (world axes) for j >= 1, of the translation for joint 0. The release's targets are zero on
    the first frame; here the first frame repeats the second, so the walk does not start from a halt."""
    rel = joints - joints[:, :1]
    velocity = np.zeros_like(joints)
    velocity[1:] = (rel[1:] - rel[:-1]) * fps
    velocity[1:, 0] = (tran[1:] - tran[:-1]) * fps
    velocity[0] = velocity[1]
    return velocity


def _leg_angles(psi: np.ndarray, amplitude: float, knee_peak: float, pitch_offset: float):
    psi = np.mod(psi, 2 * np.pi)
    swing = psi < np.pi
    # stance: the foot moves back under the hip at a constant speed (constant walking speed)
    stance_hip = np.arcsin(np.clip(np.sin(amplitude) * (2 * (psi - np.pi) / np.pi - 1), -1, 1))
    swing_hip = amplitude * np.cos(psi) - 0.6 * knee_peak * (psi / np.pi) * np.sin(psi)
    hip = np.where(swing, swing_hip, stance_hip) - pitch_offset
    knee = np.where(swing, knee_peak * np.sin(psi), 0.0)
    return hip, knee, ~swing


def walking_sequence(skeleton: Skeleton, seconds: float = 6.0, fps: float = 60.0, speed: float = 1.2,
                     steps_per_second: float = 1.8, knee_peak: float = 0.9) -> PoseStream:
    """Ground truth of a straight walk along +z on the floor y = skeleton.floor_y, at about `speed` m/s."""
    rest = np.asarray(skeleton.rest_joints, dtype=np.float64)
    leg_length = rest[L_HIP, 1] - rest[LEFT_FOOT, 1]
    amplitude = float(np.arcsin(min(speed / steps_per_second / (2 * leg_length), 0.9)))
    for _ in range(3):  # the bones' offsets make the stride a little shorter than 2 L sin(A): rescale A
        sequence = _walk(skeleton, amplitude, seconds, fps, steps_per_second, knee_peak)
        reached = (sequence.tran[-1, 2] - sequence.tran[0, 2]) / (len(sequence.tran) - 1) * fps
        amplitude = float(np.arcsin(min(np.sin(amplitude) * speed / reached, 0.9)))
    return sequence


def _walk(skeleton: Skeleton, amplitude: float, seconds: float, fps: float, steps_per_second: float,
          knee_peak: float) -> PoseStream:
    rest = np.asarray(skeleton.rest_joints, dtype=np.float64)
    n = int(round(seconds * fps))
    t = np.arange(n) / fps
    phase = np.pi * steps_per_second * t  # one step per pi
    # the rest leg (hip to ankle) leans a little in the sagittal plane; angles are measured from it
    # so that a leg swung forward and one swung back by the same angle have their feet equally high
    leg = rest[L_ANKLE] - rest[L_HIP]
    pitch_offset = float(np.arctan2(-leg[2], -leg[1]))

    pose = np.broadcast_to(np.eye(3), (n, N_JOINTS, 3, 3)).copy()
    hips = {}
    for hip_joint, knee_joint, ankle_joint, offset in ((L_HIP, L_KNEE, L_ANKLE, 0.0), (R_HIP, R_KNEE, R_ANKLE, np.pi)):
        hip, knee, _ = _leg_angles(phase + offset, amplitude, knee_peak, pitch_offset)
        hips[hip_joint] = hip
        pose[:, hip_joint] = _rot_x(hip)
        pose[:, knee_joint] = _rot_x(knee)
        pose[:, ankle_joint] = _rot_x(-(hip + knee))  # keep the foot flat
    # arms hang down and swing against the leg of the same side
    for shoulder, side, hip_joint in ((L_SHOULDER, -1.0, L_HIP), (R_SHOULDER, 1.0, R_HIP)):
        pose[:, shoulder] = _rot_x(-0.5 * hips[hip_joint]) @ _rot_z(np.full(n, side * np.deg2rad(75.0)))
    pose[:, L_ELBOW] = pose[:, R_ELBOW] = _rot_x(np.full(n, -0.25))

    _, rel = forward_kinematics(pose, rest, skeleton.parents)  # root at the origin
    feet = rel[:, [LEFT_FOOT, RIGHT_FOOT]]
    # the lower foot supports the body: with the bones' small forward offsets the landing foot
    # reaches the floor a little before the phase says so, and must not pass through it
    stance = np.where(feet[:, 0, 1] <= feet[:, 1, 1], 0, 1)
    left_stance = stance == 0
    # the planted foot fixes the root; a new footprint is laid where the landing foot arrives
    tran = np.zeros((n, 3))
    footprint = np.array([0.0, skeleton.floor_y, 0.0]) + feet[0, stance[0]] * np.array([1.0, 0.0, 1.0])
    for i in range(n):
        if i > 0 and stance[i] != stance[i - 1]:  # lay the landing foot where the old stance puts it now
            footprint = footprint - feet[i, stance[i - 1]] + feet[i, stance[i]]
            footprint[1] = skeleton.floor_y
        tran[i] = footprint - feet[i, stance[i]]
    joints = rel + tran[:, None, :]
    velocity = root_relative_velocity(joints, tran, fps)
    contact = np.stack([left_stance, ~left_stance], axis=1)
    contact_prob = np.where(contact, 0.95, 0.01)
    return PoseStream(fps, pose, tran, velocity, contact_prob, contact)


def noisy_estimate(truth: PoseStream, skeleton: Skeleton, seed: int = 0, pose_noise_deg: float = 2.0,
                   velocity_noise: float = 0.15, sink_m: float = 0.03, slide_speed: float = 0.2,
                   tran_noise_m: float = 0.004, contact_noise: float = 0.04) -> PoseStream:
    """What a kinematic estimator might give: jittery rotations and velocities, feet sunk into the
    floor by sink_m, and a planted foot that slides back and forth (a zero-mean root velocity error
    of amplitude slide_speed at twice the step rate, integrated into the translation)."""
    rng = np.random.default_rng(seed)
    n = len(truth.pose)
    noise = rng.normal(0.0, np.deg2rad(pose_noise_deg), (n, N_JOINTS, 3))
    pose = truth.pose @ exp_so3(noise)
    t = np.arange(n) / truth.fps
    slide_velocity = np.zeros((n, 3))
    slide_velocity[:, 2] = slide_speed * np.sin(2 * np.pi * 2 * 1.8 * t)
    slide = np.cumsum(slide_velocity, axis=0) / truth.fps
    tran = truth.tran + slide + np.array([0.0, -sink_m, 0.0]) + rng.normal(0.0, tran_noise_m, (n, 3))
    velocity = truth.joint_velocity + rng.normal(0.0, velocity_noise, truth.joint_velocity.shape)
    velocity[:, 0] += slide_velocity
    contact_prob = np.clip(truth.contact_prob + rng.uniform(-contact_noise, contact_noise, (n, 2)), 0.0, 1.0)
    return PoseStream(truth.fps, pose, tran, velocity, contact_prob, truth.contact)


def global_joints(pose: np.ndarray, tran: np.ndarray, skeleton: Skeleton):
    """Global rotations and joint positions of a pose stream."""
    return forward_kinematics(pose, np.asarray(skeleton.rest_joints, dtype=np.float64), skeleton.parents,
                              root_position=tran)
