"""The step-backend contract: what the stream runner (reference_runtime.stream) needs of a backend.

Three implementations: the torch reference (mobileposer_export.model.torch_backend.TorchReference),
an onnxruntime session (reference_runtime.backends.onnxruntime) and the Core ML interpreter
(reference_runtime.backends.coreml). A backend computes the network outputs of one frame and keeps
the state between frames; everything else (input checks, fault guards, gap filling, forward
kinematics, contact probabilities, timings, physics) is the stream runner's, the same for all.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from reference_runtime.artifacts.card import ModelCard
from reference_runtime.backends.results import FrameResult
from reference_runtime.body.skeleton import Skeleton

BackendName = Literal["torch", "onnxruntime", "coreml"]
BACKEND_NAMES: tuple[str, ...] = ("torch", "onnxruntime", "coreml")


@runtime_checkable
class StepBackend(Protocol):
    """One frame in, the network outputs of one frame out; the state carried between calls.

    name: which backend, one of BACKEND_NAMES.
    path: the artifact it runs (None for the torch reference), for messages.
    mode: the step graph's mode (stream, compat, incremental ...).
    precision: measured from the artifact (never the card's word); "fp32" for the torch reference.
    skeleton, card: the typed ModelCard the backend runs by (its skeleton is `skeleton`).
    lookahead: frames between the newest input and the output row.

    reset(): the initial state (as after construction).
    step(frame): `frame` is a clean (60,) float32 frame (the runner has checked and sanitised it).
      Returns a FrameResult holding the network outputs only (pose, joints, tran, contact_logits,
      joint_velocity; frame_index counted from this backend's reset(), which the runner renumbers
      by input row so gap fillers and state resets do not shift rows; no flags, global_joints,
      contact_prob or timings).
      Returns None when any output (states included) is not finite: the backend then keeps the
      state it had before the call, so the next call continues from the last good frame (the
      runner repeats its last result, flagged output_nonfinite).

    A backend whose mode has no per-frame step (the torch reference's offline mode) offers
    run_sequence(imu) -> dict of stacked network outputs instead.
    """

    name: BackendName
    path: Path | None
    mode: str
    precision: str
    skeleton: Skeleton
    card: ModelCard
    lookahead: int

    def reset(self) -> None: ...

    def step(self, frame: np.ndarray) -> FrameResult | None: ...


def all_finite(outputs) -> bool:
    """True when every array in `outputs` is finite: one sum each (NaN/Inf anywhere makes it non-finite,
    and a ReLU downstream can hide a NaN state from the results, so states count too)."""
    return bool(np.isfinite(sum(float(np.sum(value)) for value in outputs)))
