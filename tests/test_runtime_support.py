"""Shared helpers for the runtime, front-end and soak tests (no tests here).

- `exported_artifacts(root)`: the real exporter (`mpx export`) run once per session into root.
- `synthetic_session(...)`: a known motion and the raw device streams it produces, numpy only.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference_runtime.constants import SITES
from reference_runtime.body.rotations import axis_angle_to_matrix, matrix_to_quaternion

REPO = Path(__file__).resolve().parent.parent
RELEASE_DIR = REPO.parent / "shared" / "fixtures" / "release_layout"


def exported_artifacts(root: Path) -> Path:
    """Export the release-layout fixture's stream and compat fp32 ONNX graphs once into root/export."""
    out = root / "export"
    if (out / "manifest.json").is_file():
        return out
    cmd = [sys.executable, "-m", "mobileposer_export", "export", str(RELEASE_DIR / "release_layout_seed1234.pt"),
           "--skeleton", str(RELEASE_DIR / "rest_joints.json"), "--out", str(out),
           "--mode", "stream,compat", "--format", "onnx"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"mpx export failed ({done.returncode}): {done.stderr[-2000:]}")
    return out


# ----- a known motion and the raw streams devices would record of it -----

GRAVITY_BODY = np.array([0.0, 9.80665, 0.0])  # what a resting accelerometer reads, body frame (y up)
# body frame -> the devices' shared world frame: z up, heading 40 degrees off the body's forward axis
WORLD_FROM_BODY = axis_angle_to_matrix(np.array([0.0, 0.0, np.radians(40)])) @ axis_angle_to_matrix(
    np.array([np.pi / 2, 0.0, 0.0]))
DEVICES = {  # name: (site, rate Hz, clock offset s, mounting rotation device->bone as axis-angle)
    "phone": ("right_thigh", 60.0, 0.0, (0.3, -1.2, 0.4)),
    "watch": ("left_wrist", 60.0, 0.137, (1.9, 0.2, -0.5)),
    "earbuds": ("head", 25.0, -0.081, (-0.4, 0.8, 2.6)),
}
REFERENCE = ("phone", 0.5, 2.0)   # phone held aligned with the body frame
PHONE_MOUNTED_AT = 2.5
TPOSE = (3.0, 5.0)
MOTION_RAMP = (5.0, 6.0)          # motion fades in over this period
MOTION_FROM = 6.5                 # compare only where the motion is fully on
JUMP_PEAK_MS2, JUMP_WIDTH_S = 15.0, 0.05


def _envelope(t):
    x = np.clip((t - MOTION_RAMP[0]) / (MOTION_RAMP[1] - MOTION_RAMP[0]), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def bone_orientation(site: str, t: np.ndarray) -> np.ndarray:
    """(N, 3, 3) smooth analytic global orientation of the site's bone (identity in the T-pose)."""
    k = SITES.index(site) + 1
    aa = np.stack([0.9 * np.sin(2 * np.pi * 0.8 * t + k), 0.5 * np.sin(2 * np.pi * 0.5 * t + 2 * k),
                   0.35 * np.cos(2 * np.pi * 1.1 * t + 0.5 * k)], axis=-1)
    if site == "head":
        aa = aa * 0.35
    return axis_angle_to_matrix(aa * _envelope(t)[:, None])


def body_acceleration(site: str, t: np.ndarray) -> np.ndarray:
    """(N, 3) smooth analytic linear acceleration of the site, body frame, m/s² (gravity excluded)."""
    k = SITES.index(site) + 1
    acc = np.stack([2.5 * np.sin(2 * np.pi * 1.3 * t + k), 1.5 * np.cos(2 * np.pi * 0.9 * t + k),
                    3.0 * np.sin(2 * np.pi * 0.6 * t + 3 * k)], axis=-1)
    return acc * _envelope(t)[:, None]


@dataclass
class SyntheticSession:
    streams: dict[str, dict]           # device -> {"t" (device clock), "acc" (unit as asked), "quat"}
    placement: dict[str, str]
    clock_offset: dict[str, float]
    duration: float


def _noise_rotation(rng, n, sigma_deg):
    return axis_angle_to_matrix(rng.normal(0.0, np.radians(sigma_deg), size=(n, 3)))


def synthetic_session(duration: float = 20.0, seed: int = 0, acc_unit: str = "m/s2", acc_frame: str = "world",
                      acc_noise: float = 0.05, ori_noise_deg: float = 0.2, jitter_s: float = 0.002,
                      outages: dict[str, tuple[float, float]] | None = None,
                      jump_at: float | None = None) -> SyntheticSession:
    """Raw streams of the three devices over `duration` s of the known motion.

    Samples come at each device's rate with timing jitter (true sample times are recorded),
    stamped on a clock offset from the common one; acc and orientation carry Gaussian noise.
    `outages[dev] = (start, end)` drops that device's samples in that common-clock period.
    `jump_at`: a landing impact (upward pulse, 100 ms wide) every device feels at that time.
    """
    rng = np.random.default_rng(seed)
    streams = {}
    for name, (site, rate, offset, mount_aa) in DEVICES.items():
        t = np.arange(0.0, duration, 1.0 / rate)
        t = np.sort(t + rng.uniform(-jitter_s, jitter_s, size=t.shape))
        t = t[(t >= 0) & (t <= duration)]
        if outages and name in outages:
            lo, hi = outages[name]
            t = t[(t < lo) | (t > hi)]
        bone = bone_orientation(site, t)
        mount = axis_angle_to_matrix(np.array(mount_aa))
        ori = WORLD_FROM_BODY @ bone @ mount.T  # device -> world, so that smpl2imu R device2bone = bone
        if name == REFERENCE[0]:
            ori = np.where((t < PHONE_MOUNTED_AT)[:, None, None], WORLD_FROM_BODY, ori)
        ori = ori @ _noise_rotation(rng, len(t), ori_noise_deg)
        specific_force = body_acceleration(site, t) + GRAVITY_BODY
        if jump_at is not None:
            specific_force[:, 1] += JUMP_PEAK_MS2 * np.exp(-0.5 * ((t - jump_at) / JUMP_WIDTH_S) ** 2)
        acc_world = (WORLD_FROM_BODY @ specific_force[:, :, None])[:, :, 0] + rng.normal(0.0, acc_noise, (len(t), 3))
        acc = acc_world if acc_frame == "world" else (np.swapaxes(ori, 1, 2) @ acc_world[:, :, None])[:, :, 0]
        if acc_unit == "g":
            acc = acc / 9.80665
        streams[name] = {"t": t + offset, "acc": acc, "quat": matrix_to_quaternion(ori)}
    return SyntheticSession(streams, {n: d[0] for n, d in DEVICES.items()},
                            {n: d[2] for n, d in DEVICES.items()}, duration)


def truth_at(times: np.ndarray, site: str):
    """Ground-truth calibrated orientation (N, 3, 3) and acceleration (N, 3) of a site at common-clock times."""
    return bone_orientation(site, times), body_acceleration(site, times)


def rss_bytes() -> int:
    """Resident set size of this process, from /proc (Linux)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

