"""Consumer-IMU noise for augmentation: bias, white noise, orientation drift, 25 Hz earbuds.

Applied to the 60-float model input of a window (acc / 30, then row-major orientations):
- accelerometer: a constant bias per sensor and window plus white noise (m/s^2);
- orientation: a heading drift (random walk about the vertical, the axis a magnetometer-free
  fusion cannot hold) plus small white tilt/heading jitter;
- earbuds (head site) deliver 25 Hz: the head channels are resampled to 25 Hz and linearly
  upsampled back to the model rate, as a live pipeline must do.
Absent sites (all zero) stay zero.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from reference_runtime.constants import ACC_SCALE, FPS, N_SITES
from reference_runtime.body.rotations import axis_angle_to_matrix

HEAD_SITE = 4


@dataclass(frozen=True)
class NoiseModel:
    acc_bias_std: float = 0.15        # m/s^2, per sensor and window
    acc_noise_std: float = 0.08       # m/s^2, per sample
    heading_drift_std: float = 0.5    # degrees per sqrt(second), random walk about the vertical
    orientation_noise_std: float = 0.4  # degrees, per sample, about a random axis
    earbud_hz: float | None = 25.0    # head sensor rate; None keeps the model rate

    def to_dict(self) -> dict:
        return asdict(self)


def _upsample_from(values: np.ndarray, source_hz: float, fps: float) -> np.ndarray:
    """Values (T, F) sampled at fps -> as if sampled at source_hz and linearly interpolated back to fps."""
    t = values.shape[0]
    times = np.arange(t) / fps
    coarse_times = np.arange(0.0, times[-1] + 1e-9, 1.0 / source_hz)
    coarse = np.stack([np.interp(coarse_times, times, values[:, k]) for k in range(values.shape[1])], 1)
    return np.stack([np.interp(times, coarse_times, coarse[:, k]) for k in range(values.shape[1])], 1)


def _reorthonormalise(r: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def apply_noise(imu: np.ndarray, rng: np.random.Generator, model: NoiseModel = NoiseModel(),
                fps: float = FPS) -> np.ndarray:
    """A noisy copy of a (T, 60) model-input window."""
    imu = np.asarray(imu, dtype=np.float64)
    t = imu.shape[0]
    acc = imu[:, :15].reshape(t, N_SITES, 3) * ACC_SCALE
    ori = imu[:, 15:].reshape(t, N_SITES, 3, 3).copy()
    present = np.abs(ori).reshape(t, N_SITES, 9).sum(-1).max(0) > 0
    acc = acc + rng.normal(0, model.acc_bias_std, (1, N_SITES, 3)) + rng.normal(0, model.acc_noise_std, acc.shape)
    drift = np.cumsum(rng.normal(0, np.radians(model.heading_drift_std) / np.sqrt(fps), (t, N_SITES)), axis=0)
    heading = axis_angle_to_matrix(np.stack([np.zeros_like(drift), drift, np.zeros_like(drift)], -1))
    jitter = axis_angle_to_matrix(rng.normal(0, np.radians(model.orientation_noise_std), (t, N_SITES, 3)))
    ori = heading @ ori @ jitter
    if model.earbud_hz is not None and present[HEAD_SITE] and t > 1:
        acc[:, HEAD_SITE] = _upsample_from(acc[:, HEAD_SITE], model.earbud_hz, fps)
        ori[:, HEAD_SITE] = _reorthonormalise(
            _upsample_from(ori[:, HEAD_SITE].reshape(t, 9), model.earbud_hz, fps).reshape(t, 3, 3))
    acc[:, ~present] = 0.0
    ori[:, ~present] = 0.0
    return np.concatenate([(acc / ACC_SCALE).reshape(t, -1), ori.reshape(t, -1)], axis=1).astype(np.float32)
