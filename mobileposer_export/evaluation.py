"""Accuracy of a checkpoint on held-out procedural sequences, per device-count group.

Every held-out sequence is run through the float reference (TorchReference) once per device-count
group (1, 2, 3 devices) under one of that group's combinations, in turn, so every combination of
the release is used. Metrics, each beside a trivial baseline computed on the same frames:
- root-aligned MPJPE (cm): forward kinematics of the predicted pose on the sequence's skeleton vs
  the true joints, both with the root at the origin; baseline: a neutral standing pose under the
  TRUE root orientation (so the baseline is not penalised for heading, only for the body's pose);
- 1 s root translation error (cm): |predicted - true displacement| over every 30-frame window;
  baseline: zero velocity (no displacement);
- foot-contact accuracy (%): logit > 0 against the synthesis labels; baseline: always "in contact".
Online outputs lag the input by 4 frames; they are matched to the frame they describe.
MPJPE and the translation error are reference_runtime.metrics' definitions.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from reference_runtime import metrics
from reference_runtime.constants import COMBOS, FPS, OUTPUT_LAG_FRAMES, SMPL_PARENTS, site_mask
from reference_runtime.rotations import forward_kinematics

from .models import MobilePoserNetworks
from .reference import TorchReference
from .synth.imu import synthesize
from .synth.motion import generate, neutral_angles
from .synth.rig import angles_to_local

EVAL_SEED_BASE = 900_000_000  # held-out sequences; training seeds are data_seed * 1_000_003 + i, far below
EVAL_KINDS = ("mixed", "walk", "run", "sit_stand", "jumping_jacks", "reach", "squat", "box", "lunge", "wave",
              "idle", "mixed")
GROUPS = {n: [name for name, sites in COMBOS.items() if len(sites) == n] for n in (1, 2, 3)}
TRANSLATION_WINDOW_S = 1.0


def eval_seed(index: int) -> int:
    return EVAL_SEED_BASE + index


def standing_pose(root_rotation: np.ndarray) -> np.ndarray:
    """(T, 24, 3, 3): the generator's neutral standing pose (arms down, legs straight) under root_rotation."""
    local = angles_to_local(neutral_angles(root_rotation.shape[0]))
    local[:, 0] = root_rotation
    return local


def mpjpe_cm(pose: np.ndarray, true_joints: np.ndarray, rest: np.ndarray) -> float:
    """Root-aligned MPJPE (cm) of the forward kinematics of `pose` on `rest` against true joint positions."""
    _, joints = forward_kinematics(pose, rest, SMPL_PARENTS)
    return metrics.mpjpe(joints, true_joints)


def translation_error_cm(pred_tran: np.ndarray, true_tran: np.ndarray, window_s: float = TRANSLATION_WINDOW_S):
    """1 s root translation error (cm) of a prediction, and of the zero-velocity baseline."""
    error = metrics.root_translation_error(pred_tran, true_tran, FPS, window_s)
    standing_still = np.broadcast_to(true_tran[:1], true_tran.shape)
    return error, metrics.root_translation_error(standing_still, true_tran, FPS, window_s)


@dataclass
class SequenceScore:
    kind: str
    combo: str
    frames: int
    mpjpe: float
    mpjpe_baseline: float
    tran: float
    tran_baseline: float
    contact: float
    contact_baseline: float


def score_sequence(model: MobilePoserNetworks, kind: str, seed: int, seconds: float, combo: str,
                   mode: str) -> SequenceScore:
    motion = generate(kind, seconds, seed)
    s = synthesize(motion.pose, motion.tran, motion.skeleton)
    imu = s["imu"] * site_mask(COMBOS[combo])
    out = TorchReference(model, motion.skeleton, mode).run(imu)
    keep = np.arange(len(out["frame_index"]))
    if mode != "offline":  # the first outputs all describe frame 0 (window warm-up): keep one per frame
        keep = keep[OUTPUT_LAG_FRAMES:]
    frames = out["frame_index"][keep]
    rest = motion.skeleton.rest_joints
    true_root = s["joints_root"][frames]
    mpjpe = mpjpe_cm(out["pose"][keep], true_root, rest)
    base = mpjpe_cm(standing_pose(s["global_pose"][frames, 0]), true_root, rest)
    tran, tran_base = translation_error_cm(out["tran"][keep], s["tran"][frames])
    labels = s["contact"][frames] > 0.5
    contact = float(((out["contact_logits"][keep] > 0) == labels).mean() * 100)
    return SequenceScore(kind, combo, len(frames), mpjpe, base, tran, tran_base, contact, float(labels.mean() * 100))


def evaluate(model: MobilePoserNetworks, modes=("stream", "compat"), sequences: int = 12, seconds: float = 20.0,
             progress=None) -> dict:
    """Scores per mode and device-count group, averaged over sequences (frame-weighted)."""
    torch.set_num_threads(1)
    model = model.eval()
    jobs = []
    for mode in modes:
        for n, combos in GROUPS.items():
            for i in range(sequences):
                jobs.append((mode, n, EVAL_KINDS[i % len(EVAL_KINDS)], eval_seed(i), combos[i % len(combos)]))
    iterator = jobs if progress is None else progress(jobs, "evaluating")
    scores: dict[str, dict[int, list[SequenceScore]]] = {m: {n: [] for n in GROUPS} for m in modes}
    for mode, n, kind, seed, combo in iterator:
        scores[mode][n].append(score_sequence(model, kind, seed, seconds, combo, mode))
    result = {"sequences": sequences, "seconds": seconds, "seeds": [eval_seed(i) for i in range(sequences)],
              "modes": {}}
    for mode in modes:
        result["modes"][mode] = {}
        for n, items in scores[mode].items():
            w = np.array([s.frames for s in items], dtype=np.float64)
            avg = {f: float(np.average([getattr(s, f) for s in items], weights=w))
                   for f in ("mpjpe", "mpjpe_baseline", "tran", "tran_baseline", "contact", "contact_baseline")}
            avg["mpjpe_ratio"] = avg["mpjpe"] / avg["mpjpe_baseline"]
            avg["tran_ratio"] = avg["tran"] / avg["tran_baseline"]
            avg["passes"] = bool(avg["mpjpe_ratio"] <= 0.5 and avg["tran_ratio"] <= 0.5 and avg["contact"] >= 85.0)
            avg["combos"] = sorted({s.combo for s in items})
            avg["sequences"] = [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(s).items()}
                                for s in items]
            result["modes"][mode][str(n)] = avg
    return result
