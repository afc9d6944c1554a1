"""Physics refinement around any backend with the common interface (torch, onnxruntime, Core ML)."""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import VEL_SCALE
from reference_runtime.backends.results import FrameResult, stack_results


def refine_result(result: FrameResult, optimizer) -> FrameResult:
    """Physics on a frame's network output, in place: the velocity output x VEL_SCALE is m/s and the
    kinematic translation places the body; a fallback frame is flagged, and so is one that ran past
    the optimizer's deadline (when it has one)."""
    probability = result.contact_prob
    if probability is None:
        probability = 1.0 / (1.0 + np.exp(-np.asarray(result.contact_logits, dtype=np.float64)))
    refined = optimizer.step(result.pose, result.joint_velocity * VEL_SCALE, probability, result.tran)
    result.pose = refined.pose.astype(np.float32)
    result.tran = refined.tran.astype(np.float32)
    if refined.fell_back:
        result.flags.append("physics_fallback")
    if refined.deadline_missed:
        result.flags.append("physics_deadline")
    return result


class PhysicsRefined:
    """reset() / step(frame) / run(imu) of `backend`, each frame's pose and translation refined by
    `optimizer` (reference_runtime.physics.optimizer.PhysicsOptimizer) as the runner does."""

    def __init__(self, backend, optimizer):
        self.backend = backend
        self.optimizer = optimizer
        self.mode = backend.mode
        self.precision = getattr(backend, "precision", "fp32")
        self.skeleton = backend.skeleton
        self.card = getattr(backend, "card", None)

    def reset(self) -> None:
        self.backend.reset()
        self.optimizer.reset()

    def step(self, frame) -> FrameResult:
        return refine_result(self.backend.step(frame), self.optimizer)

    def run(self, imu) -> dict[str, np.ndarray]:
        self.reset()
        return stack_results([self.step(frame) for frame in np.asarray(imu, dtype=np.float32)])
