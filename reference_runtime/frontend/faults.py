"""Fault handling between raw input and the step graph, plus fault injection for soak tests.

What the runtime does with bad input (every case leaves a flag on the frame's FrameResult):
- a site whose 12 values hold NaN/Inf or are out of range (|acc| above ACC_LIMIT_MS2, an orientation
  entry above 1, or a non-orthonormal matrix) is replaced by that site's last good values
  (`held:<site>`); after HOLD_LIMIT_FRAMES bad frames in a row the site is masked instead
  (`masked:<site>`), so a dead sensor does not freeze a limb for ever. Nothing non-finite ever
  reaches the graph, hence never the LSTM state.
- timestamp gaps (Runner.step(frame, timestamp)): up to MAX_FILL_FRAMES missing frames are
  interpolated and fed through the graph (`gap_filled:<n>`); longer gaps reset the state (`gap_reset`).
- a stretch of at least RESET_AFTER_EMPTY_FRAMES frames with no device resets the state on the
  next frame that has one (`gap_reset`): the window would otherwise mix two unrelated motions.
- a non-finite graph output keeps the previous state and repeats the previous result
  (`output_nonfinite`).
- wrong shapes or dtypes raise InputError.
"""

from __future__ import annotations

import numpy as np

from reference_runtime.constants import ACC_SCALE, FPS, IMU_DIM, N_SITES, SITES
from reference_runtime.body.rotations import matrix_to_quaternion, quaternion_to_matrix

ACC_LIMIT_MS2 = 20 * 9.80665       # beyond any phone/watch accelerometer range (16 g)
ORTHONORMAL_TOLERANCE = 0.05       # max |R R^T - I| entry for a plausible rotation
HOLD_LIMIT_FRAMES = 15             # 0.5 s of holding a bad site, then mask it
MAX_FILL_FRAMES = 10               # gaps up to 1/3 s are interpolated
RESET_AFTER_EMPTY_FRAMES = 15      # 0.5 s without any device resets the state
# what the replay commands (mpx and the runtime) do with NaN/Inf in a model-input file: refuse it
# (the default) or hold the last good values as above
NAN_POLICIES = ("refuse", "hold")

# SITE_SLOTS[s] = the 12 positions of site s in the 60-float input: 3 acc, then 9 orientation.
SITE_SLOTS = np.array([[3 * s + k for k in range(3)] + [3 * N_SITES + 9 * s + k for k in range(9)]
                       for s in range(N_SITES)])
_ACC_LIMIT = ACC_LIMIT_MS2 / ACC_SCALE
_IDENTITY = np.eye(3, dtype=np.float32)


class FrameGuard:
    """Sanitises model-input frames site by site; keeps the last good values of every site."""

    def __init__(self):
        self.last_good = np.zeros((N_SITES, 12), dtype=np.float32)
        self.has_good = np.zeros(N_SITES, dtype=bool)
        self.bad_run = np.zeros(N_SITES, dtype=np.int64)
        self.clean = np.zeros(IMU_DIM, dtype=np.float32)

    def reset(self) -> None:
        self.last_good[:] = 0
        self.has_good[:] = False
        self.bad_run[:] = 0

    def bad_sites(self, sites: np.ndarray) -> np.ndarray:
        """(5, 12) site blocks -> (5,) bool: non-finite or implausible values."""
        finite = np.isfinite(sites).all(axis=1)
        safe = sites if finite.all() else np.where(finite[:, None], sites, 0.0)
        magnitude = np.abs(safe)
        acc = magnitude[:, :3].max(axis=1)
        present = magnitude[:, 3:].max(axis=1) > 0
        ori = safe[:, 3:].reshape(N_SITES, 3, 3)
        gram = np.matmul(ori, ori.transpose(0, 2, 1))
        gram -= _IDENTITY
        ori_bad = present & (np.abs(gram).reshape(N_SITES, 9).max(axis=1) > ORTHONORMAL_TOLERANCE)
        # acceleration without an orientation cannot come from a present device
        return ~finite | (acc > _ACC_LIMIT) | ori_bad | (~present & (acc > 0))

    def sanitise(self, frame: np.ndarray, flags: list[str]) -> np.ndarray:
        """Return the clean (60,) frame (an internal buffer, valid until the next call); append flags."""
        sites = frame[SITE_SLOTS]
        bad = self.bad_sites(sites)
        if not bad.any():
            self.last_good[:] = sites
            self.has_good[:] = True
            self.bad_run[:] = 0
            self.clean[:] = frame
            return self.clean
        good = ~bad
        self.last_good[good] = sites[good]
        self.has_good[good] = True
        self.bad_run[good] = 0
        self.bad_run[bad] += 1
        hold = bad & self.has_good & (self.bad_run <= HOLD_LIMIT_FRAMES)
        fixed = np.where(hold[:, None], self.last_good, np.where(bad[:, None], 0.0, sites))
        self.clean[SITE_SLOTS] = fixed
        for s in np.flatnonzero(bad):
            flags.append(f"{'held' if hold[s] else 'masked'}:{SITES[s]}")
        return self.clean


def present_sites(frame: np.ndarray) -> np.ndarray:
    """(5,) bool: sites whose orientation block is non-zero."""
    return np.abs(frame[SITE_SLOTS[:, 3:]]).max(axis=1) > 0


def interpolate_frames(before: np.ndarray, after: np.ndarray, count: int) -> np.ndarray:
    """`count` frames strictly between two clean frames: acc linearly, orientation by slerp.

    A site present on one side only takes the later frame's values (it joined or left in the gap).
    """
    w = (np.arange(1, count + 1) / (count + 1))[:, None]
    out = np.repeat(after[None].astype(np.float64), count, axis=0)
    both = present_sites(before) & present_sites(after)
    for s in np.flatnonzero(both):
        acc, ori = SITE_SLOTS[s, :3], SITE_SLOTS[s, 3:]
        out[:, acc] = (1 - w) * before[acc] + w * after[acc]
        q0 = matrix_to_quaternion(before[ori].reshape(3, 3))
        q1 = matrix_to_quaternion(after[ori].reshape(3, 3))
        out[:, ori] = quaternion_to_matrix(slerp(q0, q1, w[:, 0])).reshape(count, 9)
    return out.astype(np.float32)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (xyzw), broadcast over leading axes; w in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # take the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    a = np.where(near, 1 - w, np.sin((1 - w) * theta) / safe)
    b = np.where(near, w, np.sin(w * theta) / safe)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def missing_frames(dt: float) -> int:
    """Frames missing between two timestamps dt seconds apart at the model rate (0 when regular)."""
    return max(0, int(round(dt * FPS)) - 1)


# ----- fault injection, for soak tests and robustness scripts -----

def inject_nonfinite(imu: np.ndarray, frames, site: int, value=np.nan) -> np.ndarray:
    """Copy of imu with `value` written into one site's block at the given frames."""
    out = np.array(imu, dtype=np.float32, copy=True)
    for f in np.atleast_1d(frames):
        out[f, SITE_SLOTS[site, [0, 4]]] = value
    return out


def drop_site(imu: np.ndarray, start: int, stop: int, site: int) -> np.ndarray:
    """Copy of imu with one site masked (device left) over frames [start, stop)."""
    out = np.array(imu, dtype=np.float32, copy=True)
    out[start:stop][:, SITE_SLOTS[site]] = 0.0
    return out


def timestamps_with_gaps(frames: int, gaps: dict[int, int]) -> np.ndarray:
    """Regular 30 fps timestamps where, before frame i, gaps[i] frames' time went missing."""
    skips = np.zeros(frames)
    for i, n in gaps.items():
        skips[i:] += n
    return (np.arange(frames) + skips) / FPS
