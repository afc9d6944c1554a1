"""Calibration sequences: procedural motions through virtual IMUs, masked to device combinations."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from reference_runtime.comparator.harness import ImuSequence
from reference_runtime.constants import COMBOS, site_mask

from mobileposer_export.validation.compare import load_sequence

CALIBRATION_KINDS = ("walk", "run", "squat", "box", "sit_stand", "jumping_jacks")
CALIBRATION_COMBOS = ("lw_rp_h", "rp_h", "lw_lp", "rp")


def procedural_sequences(seconds: float = 8.0, seed: int = 9000, kinds=CALIBRATION_KINDS,
                         combos=CALIBRATION_COMBOS) -> list[ImuSequence]:
    """Deterministic calibration set; seeds from 9000 on are never used for training."""
    from mobileposer_export.synth.imu import synthesize
    from mobileposer_export.synth.motion import generate

    sequences = []
    for i, kind in enumerate(kinds):
        motion = generate(kind, seconds, seed + i)
        imu = synthesize(motion.pose, motion.tran, motion.skeleton)["imu"]
        combo = combos[i % len(combos)]
        masked = (imu * site_mask(COMBOS[combo])).astype(np.float32)
        sequences.append(ImuSequence(f"calib-{kind}-{combo}", masked, kind, combo))
    return sequences


def sequences_from(paths=None, **procedural) -> list[ImuSequence]:
    """Given .npz files, else the procedural calibration set."""
    if paths:
        return [load_sequence(Path(p)) for p in paths]
    return procedural_sequences(**procedural)
