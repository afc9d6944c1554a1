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
Online outputs lag the input by their lookahead (4 frames in the window modes, L in incremental);
they are matched to the frame they describe. Each online configuration also gets its latency: the
lookahead (L frames at 30 fps) plus the measured eager compute per frame of the float reference on one
thread (thread CPU time), and its multiply-adds per frame (compute_cost; the pruned count, what a step graph needs).
MPJPE and the translation error are reference_runtime.comparator.metrics' definitions.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from reference_runtime.comparator import metrics
from reference_runtime.constants import (
    COMBOS, DEFAULT_LOOKAHEAD, FPS, INCREMENTAL, OUTPUT_LAG_FRAMES, SMPL_PARENTS, site_mask,
)
from reference_runtime.body.rotations import forward_kinematics

from mobileposer_export.model.compute_cost import multiply_adds_per_frame
from mobileposer_export.model.networks import MobilePoserNetworks
from mobileposer_export.model.torch_backend import TorchReference
from mobileposer_export.synth.imu import synthesize
from mobileposer_export.synth.motion import generate, neutral_angles
from mobileposer_export.synth.rig import angles_to_local

EVAL_SEED_BASE = 900_000_000  # held-out sequences; training seeds are data_seed * 1_000_003 + i, far below
EVAL_KINDS = ("mixed", "walk", "run", "sit_stand", "jumping_jacks", "reach", "squat", "box", "lunge", "wave",
              "idle", "mixed")
# Locomotion kinds no training set contains (training.train.KIND_SETS): walking on slopes, zigzags of
# quick alternating turns, and wandering in any direction (diagonals too) with turns on the spot and pauses.
NOVEL_KINDS = ("slope", "zigzag", "wander")
KIND_SETS = {"procedural": EVAL_KINDS, "novel": NOVEL_KINDS}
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
    compute_ms: float  # CPU time per frame of the float reference over the sequence (one thread)


def config_label(mode: str, lookahead: int | None = None) -> str:
    """Name of an evaluated configuration: the mode, with its lookahead for incremental."""
    return f"{mode}_L{DEFAULT_LOOKAHEAD if lookahead is None else lookahead}" if mode == INCREMENTAL else mode


def score_sequence(model: MobilePoserNetworks, kind: str, seed: int, seconds: float, combo: str,
                   mode: str, lookahead: int | None = None) -> SequenceScore:
    motion = generate(kind, seconds, seed)
    s = synthesize(motion.pose, motion.tran, motion.skeleton)
    imu = s["imu"] * site_mask(COMBOS[combo])
    reference = TorchReference(model, motion.skeleton, mode, lookahead)
    # CPU time of this thread (torch runs on one): wall time on a shared machine measures the other load
    start = time.thread_time()
    out = reference.run(imu)
    compute_ms = 1000 * (time.thread_time() - start) / len(imu)
    keep = np.arange(len(out["frame_index"]))
    if mode != "offline":  # the first outputs all describe frame 0 (warm-up): keep one per frame
        keep = keep[reference.lookahead:]
    frames = out["frame_index"][keep]
    rest = motion.skeleton.rest_joints
    true_root = s["joints_root"][frames]
    mpjpe = mpjpe_cm(out["pose"][keep], true_root, rest)
    base = mpjpe_cm(standing_pose(s["global_pose"][frames, 0]), true_root, rest)
    tran, tran_base = translation_error_cm(out["tran"][keep], s["tran"][frames])
    labels = s["contact"][frames] > 0.5
    contact = float(((out["contact_logits"][keep] > 0) == labels).mean() * 100)
    return SequenceScore(kind, combo, len(frames), mpjpe, base, tran, tran_base, contact, float(labels.mean() * 100),
                         compute_ms)


def evaluate(model: MobilePoserNetworks, modes=("stream", "compat"), sequences: int = 12, seconds: float = 20.0,
             progress=None, lookaheads=(DEFAULT_LOOKAHEAD,), kinds: str = "procedural") -> dict:
    """Scores per configuration (mode; incremental once per lookahead in `lookaheads`) and device-count
    group, averaged over sequences (frame-weighted); `latency` gives each online configuration's cost.
    `kinds` names the held-out motion set (KIND_SETS): the trained kinds, or kinds never trained on."""
    chosen_kinds = KIND_SETS[kinds]
    torch.set_num_threads(1)
    model = model.eval()
    configs = [(mode, lookahead) for mode in modes
               for lookahead in (lookaheads if mode == INCREMENTAL else (None,))]
    jobs = []
    for mode, lookahead in configs:
        for n, combos in GROUPS.items():
            for i in range(sequences):
                jobs.append((mode, lookahead, n, chosen_kinds[i % len(chosen_kinds)], eval_seed(i), combos[i % len(combos)]))
    iterator = jobs if progress is None else progress(jobs, "evaluating")
    labels = [config_label(mode, lookahead) for mode, lookahead in configs]
    scores: dict[str, dict[int, list[SequenceScore]]] = {label: {n: [] for n in GROUPS} for label in labels}
    for mode, lookahead, n, kind, seed, combo in iterator:
        scores[config_label(mode, lookahead)][n].append(
            score_sequence(model, kind, seed, seconds, combo, mode, lookahead))
    result = {"kinds": kinds, "sequences": sequences, "seconds": seconds, "seeds": [eval_seed(i) for i in range(sequences)],
              "modes": {}, "latency": {}}
    for (mode, lookahead), label in zip(configs, labels):
        if mode != "offline":
            result["latency"][label] = _latency(model, mode, lookahead, scores[label])
        result["modes"][label] = {}
        for n, items in scores[label].items():
            w = np.array([s.frames for s in items], dtype=np.float64)
            avg = {f: float(np.average([getattr(s, f) for s in items], weights=w))
                   for f in ("mpjpe", "mpjpe_baseline", "tran", "tran_baseline", "contact", "contact_baseline")}
            avg["mpjpe_ratio"] = avg["mpjpe"] / avg["mpjpe_baseline"]
            avg["tran_ratio"] = avg["tran"] / avg["tran_baseline"]
            avg["passes"] = bool(avg["mpjpe_ratio"] <= 0.5 and avg["tran_ratio"] <= 0.5 and avg["contact"] >= 85.0)
            avg["combos"] = sorted({s.combo for s in items})
            avg["sequences"] = [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(s).items()}
                                for s in items]
            result["modes"][label][str(n)] = avg
    return result


def _latency(model: MobilePoserNetworks, mode: str, lookahead: int | None, scores) -> dict:
    """Lookahead (frames and ms), measured eager compute per frame (median over the sequences) and their
    sum, the output's delay behind the newest input; and the multiply-adds per frame."""
    if mode != INCREMENTAL:
        lookahead = OUTPUT_LAG_FRAMES
    elif lookahead is None:
        lookahead = DEFAULT_LOOKAHEAD
    compute_ms = float(np.median([s.compute_ms for group in scores.values() for s in group]))
    lookahead_ms = 1000 * lookahead / FPS
    return {"mode": mode, "lookahead": lookahead, "lookahead_ms": lookahead_ms, "compute_ms": compute_ms,
            "total_ms": lookahead_ms + compute_ms,
            "multiply_adds": multiply_adds_per_frame(model, mode, lookahead)["total"]}
