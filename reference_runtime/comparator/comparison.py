"""Pose-space differences between two backends' outputs on the same input (numpy only).

Users judge a quantized model in degrees and centimetres, not tensor tolerances: these functions
take two output dicts (keys of results.stack_results) and report how far B is from A.
"""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import FPS, JOINT_NAMES
from reference_runtime.body.rotations import angle_between, forward_kinematics, local_to_global
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.comparator.metrics import jitter

TENSOR_KEYS = ("pose", "joints", "tran", "contact_logits")


def tensor_errors(a: dict, b: dict) -> dict[str, dict[str, float]]:
    """Per output: max / mean absolute error and cosine similarity of the flattened outputs."""
    out = {}
    for key in TENSOR_KEYS:
        x = np.asarray(a[key], dtype=np.float64).reshape(-1)
        y = np.asarray(b[key], dtype=np.float64).reshape(-1)
        diff = np.abs(x - y)
        denom = np.linalg.norm(x) * np.linalg.norm(y)
        out[key] = {"max_abs": float(diff.max()), "mean_abs": float(diff.mean()),
                    "cosine": float(x @ y / denom) if denom > 0 else 1.0}
    return out


def rotation_error(pose) -> float:
    """How far (T, 24, 3, 3) matrices are from rotations: the largest |R^T R - I| entry or |det R - 1|.
    Angles between matrices that are not rotations measure nothing (a scaled matrix shrinks them)."""
    pose = np.asarray(pose, np.float64)
    gram = np.swapaxes(pose, -1, -2) @ pose - np.eye(3)
    return float(max(np.abs(gram).max(initial=0.0), np.abs(np.linalg.det(pose) - 1.0).max(initial=0.0)))


def budget_figures(summary: dict, tensors: dict[str, dict[str, float]]) -> dict[str, float]:
    """The flat metric -> value map budgets are checked against: the pose-space summary (see
    summarize) plus <output>_max_abs and <output>_mean_abs of tensor_errors."""
    figures = dict(summary)
    for key, errors in tensors.items():
        figures[f"{key}_max_abs"] = errors["max_abs"]
        figures[f"{key}_mean_abs"] = errors["mean_abs"]
    return figures


def global_positions(pose: np.ndarray, tran: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(T, 24, 3) world joint positions from local rotations on the skeleton, placed at tran."""
    _, pos = forward_kinematics(np.asarray(pose, np.float64), skeleton.rest_joints, skeleton.parents)
    return pos + np.asarray(tran, np.float64)[:, None, :]


def _jitter_or_zero(positions: np.ndarray, fps: float) -> float:
    """metrics.jitter, 0.0 for a sequence too short to have a third derivative."""
    return jitter(positions, fps) if len(positions) >= 4 else 0.0


def translation_drift_per_10s(tran_a: np.ndarray, tran_b: np.ndarray, fps: float = FPS) -> float:
    """Mean, over 10 s windows starting every second, of |displacement_B - displacement_A| (cm).

    A sequence shorter than 10 s is one window, scaled linearly to 10 s.
    """
    span = int(round(10 * fps))
    diff = np.asarray(tran_b, np.float64) - np.asarray(tran_a, np.float64)
    if len(diff) < 2:
        return 0.0
    if len(diff) <= span:
        return float(np.linalg.norm(diff[-1] - diff[0]) * 100 * span / (len(diff) - 1))
    starts = np.arange(0, len(diff) - span, int(fps))
    return float(np.linalg.norm(diff[starts + span] - diff[starts], axis=-1).mean() * 100)


def pose_differences(a: dict, b: dict, skeleton: Skeleton, fps: float = FPS) -> dict:
    """Per-frame and per-joint pose-space differences of B against A.

    angle: geodesic angle between GLOBAL joint rotations (degrees) — a local error high in the chain
    shows at every child, as a user sees it; position: root-aligned joint positions by FK (cm).
    """
    glob_a = local_to_global(np.asarray(a["pose"], np.float64), skeleton.parents)
    glob_b = local_to_global(np.asarray(b["pose"], np.float64), skeleton.parents)
    angle_deg = np.degrees(angle_between(glob_a, glob_b))  # (T, 24)
    _, pos_a = forward_kinematics(np.asarray(a["pose"], np.float64), skeleton.rest_joints, skeleton.parents)
    _, pos_b = forward_kinematics(np.asarray(b["pose"], np.float64), skeleton.rest_joints, skeleton.parents)
    position_cm = np.linalg.norm(pos_a - pos_b, axis=-1) * 100  # (T, 24)
    contact_a = np.asarray(a["contact_logits"]) > 0
    contact_b = np.asarray(b["contact_logits"]) > 0
    world_a = global_positions(a["pose"], a["tran"], skeleton)
    world_b = global_positions(b["pose"], b["tran"], skeleton)
    return {
        "angle_deg": angle_deg,
        "position_cm": position_cm,
        "tran_error_cm": np.linalg.norm(np.asarray(a["tran"], np.float64) - np.asarray(b["tran"], np.float64), axis=-1) * 100,
        "contact_agree": (contact_a == contact_b),  # (T, 2)
        "tran_drift_cm_per_10s": translation_drift_per_10s(a["tran"], b["tran"], fps),
        "jitter_a": _jitter_or_zero(world_a, fps),
        "jitter_b": _jitter_or_zero(world_b, fps),
        # the jitter B adds: of its difference from A, so the motion's own cancels (a relative change of
        # the two jitters moved +85 % with an honest int8 graph on 45 frames, +17 % on the goldens)
        "difference_jitter": _jitter_or_zero(world_b - world_a, fps),
    }


def summarize(diffs: list[dict], worst: int = 5, frame_labels: list[np.ndarray] | None = None) -> dict:
    """Aggregate pose_differences over sequences into the figures budgets are written in."""
    angle = np.concatenate([d["angle_deg"] for d in diffs])
    position = np.concatenate([d["position_cm"] for d in diffs])
    agree = np.concatenate([d["contact_agree"] for d in diffs])
    per_frame_angle = angle.mean(axis=1)
    order = np.argsort(per_frame_angle)[::-1][:worst]
    labels = np.concatenate(frame_labels) if frame_labels else None
    jitter_a = float(np.mean([d["jitter_a"] for d in diffs]))
    jitter_b = float(np.mean([d["jitter_b"] for d in diffs]))
    return {
        "frames": int(len(angle)),
        "mean_angle_deg": float(angle.mean()),
        "p99_angle_deg": float(np.percentile(angle, 99)),
        "max_angle_deg": float(angle.max()),
        "mpjpe_diff_cm": float(position.mean()),
        "tran_drift_cm_per_10s": float(np.mean([d["tran_drift_cm_per_10s"] for d in diffs])),
        "tran_drift_cm_per_10s_max": float(np.max([d["tran_drift_cm_per_10s"] for d in diffs])),
        "contact_agreement": float(agree.mean()),
        "jitter_a": jitter_a,
        "jitter_b": jitter_b,
        "jitter_change_pct": float((jitter_b - jitter_a) / jitter_a * 100) if jitter_a > 0 else 0.0,
        "difference_jitter": float(np.max([d["difference_jitter"] for d in diffs])),  # the worst sequence
        "per_joint": {
            name: {"mean_angle_deg": float(angle[:, j].mean()), "p99_angle_deg": float(np.percentile(angle[:, j], 99)),
                   "mean_position_cm": float(position[:, j].mean())}
            for j, name in enumerate(JOINT_NAMES)
        },
        "worst_frames": [
            {"frame": int(i), "label": (str(labels[i]) if labels is not None else ""),
             "mean_angle_deg": float(per_frame_angle[i]), "max_joint": JOINT_NAMES[int(angle[i].argmax())]}
            for i in order
        ],
    }
