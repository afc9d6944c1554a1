"""Per-frame results and sequence outputs, the same for every backend."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

OUTPUT_KEYS = ("pose", "joints", "tran", "contact_logits", "frame_index")
FLAG_SEPARATOR = ","
NONFINITE_FLAG = "output_nonfinite"  # a frame repeated because the call's outputs were not finite


@dataclass
class FrameResult:
    pose: np.ndarray            # (24, 3, 3) local rotations, root = global root rotation
    joints: np.ndarray          # (24, 3) joint network output at the output frame (root at origin)
    tran: np.ndarray            # (3,) running root translation
    contact_logits: np.ndarray  # (2,) left, right foot
    joint_velocity: np.ndarray  # (24, 3) velocity network output at the output frame
    frame_index: int            # which input frame this result describes
    flags: list[str] = field(default_factory=list)
    # Filled by the onnxruntime Runner; None where a backend does not compute them.
    global_joints: np.ndarray | None = None   # (24, 3) forward kinematics of pose on the skeleton, at tran
    contact_prob: np.ndarray | None = None    # (2,) sigmoid of contact_logits
    timings: dict[str, float] | None = None   # seconds per stage: frontend, network, translation, physics, total


def result_from_outputs(outputs: dict[str, np.ndarray], call_index: int, lookahead: int) -> FrameResult:
    """The FrameResult of one step-graph call (outputs by the contract's names)."""
    return FrameResult(pose=outputs["pose"], joints=outputs["joints"], tran=outputs["tran"],
                       contact_logits=outputs["contact_logits"], joint_velocity=outputs["joint_velocity"],
                       frame_index=online_frame_index(call_index, lookahead))


def stack_results(results: list[FrameResult]) -> dict[str, np.ndarray]:
    return {
        "pose": np.stack([r.pose for r in results]).astype(np.float32),
        "joints": np.stack([r.joints for r in results]).astype(np.float32),
        "tran": np.stack([r.tran for r in results]).astype(np.float32),
        "contact_logits": np.stack([r.contact_logits for r in results]).astype(np.float32),
        "frame_index": np.array([r.frame_index for r in results], dtype=np.int64),
    }


def stack_flags(results: list[FrameResult]) -> np.ndarray:
    """(T,) unicode strings, each the frame's flags joined by commas ('' when clean); NPZ-safe without pickle."""
    return flags_array([r.flags for r in results])


def flags_array(flags: list[list[str]]) -> np.ndarray:
    """stack_flags of per-frame flag lists."""
    joined = [FLAG_SEPARATOR.join(f) for f in flags]
    width = max([1] + [len(s) for s in joined])
    return np.array(joined, dtype=f"<U{width}")


def split_flags(flags: np.ndarray) -> list[list[str]]:
    """Inverse of stack_flags."""
    return [[f for f in str(s).split(FLAG_SEPARATOR) if f] for s in np.asarray(flags).reshape(-1)]


def online_frame_index(call_index: int, lookahead: int) -> int:
    """Input frame that call `call_index` (fed that frame) describes; the warm-up calls all describe frame 0.

    lookahead: frames between the newest input and the output (the backend's, from its card).
    """
    return max(0, call_index - lookahead)
