"""Inputs and measures for parity checks of exported artifacts against the torch reference."""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import ACC_SCALE, COMBOS, N_SITES, site_mask
from reference_runtime.body.rotations import axis_angle_to_matrix

PARITY_KEYS = ("pose", "joints", "tran", "contact_logits")


def plausible_imu(frames: int = 600, combo: str = "lw_rp_h", seed: int = 0, fps: int = 30) -> np.ndarray:
    """A deterministic, smooth, random IMU sequence (T, 60), normalised and masked to `combo`.

    Orientations: each site's axis-angle is a sum of a few random low-frequency sinusoids (0.2-2 Hz,
    up to ~1 rad); accelerations: smooth random signals of about 1-2 m/s^2, divided by acc_scale.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / fps

    def smooth(shape, amplitude):
        freq = rng.uniform(0.2, 2.0, size=shape + (3,))
        phase = rng.uniform(0, 2 * np.pi, size=shape + (3,))
        amp = rng.uniform(0.3, 1.0, size=shape + (3,)) * amplitude / 3
        return (amp * np.sin(2 * np.pi * freq * t[:, None, None, None] + phase)).sum(-1)

    axis_angle = smooth((N_SITES, 3), 1.0)
    ori = axis_angle_to_matrix(axis_angle).reshape(frames, N_SITES * 9)
    acc = smooth((N_SITES, 3), 2.0).reshape(frames, N_SITES * 3) / ACC_SCALE
    x = np.concatenate([acc, ori], axis=1)
    return (x * site_mask(COMBOS[combo])).astype(np.float32)


def max_abs_diff(a: dict, b: dict, keys=PARITY_KEYS) -> dict[str, float]:
    return {k: float(np.max(np.abs(np.asarray(a[k], np.float64) - np.asarray(b[k], np.float64)))) for k in keys}
