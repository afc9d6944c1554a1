"""Raw device recordings of a procedural motion: what a phone, a watch and earbuds would log.

The recording follows the release's live-demo protocol, on a common clock (seconds from 0):

- `REFERENCE_PERIOD`: the phone is held aligned with the body frame (x left, y up, z forward),
  everything at rest; then it is put in the right thigh pocket (at `PHONE_MOUNTED_AT`).
- `TPOSE_PERIOD`: every device worn, the subject still in the T-pose (all bones identity). The
  T-pose lasts from 0 to `TPOSE_HOLD_S`, then blends over `TRANSITION_S` into the motion's first
  frame, and the motion's frames follow from `motion_start`, then its last frame is held for `TAIL_S`.

The body's 30 fps truth comes from `synth.imu.synthesize`: global accelerations of the sensor
points (gravity excluded) and global orientations of the site bones. The motion's own frames are
synthesised from the motion alone, so at the motion's frame times the truth is exactly
`synthesize(motion.pose, motion.tran, motion.skeleton)["imu"]`. Each device samples that truth at
its own rate (with a random phase and +-2 ms jitter; linear for acceleration, slerp for
orientation) and reports, like the release's demo receives them:

- quat (xyzw): device -> world, world = WORLD_FROM_BODY (z up, a heading offset) applied to the
  body frame, so R_device = WORLD_FROM_BODY R_bone mount^T (mount: device -> bone),
- acc: specific force in the world frame, WORLD_FROM_BODY (a_body + g_body), m/s²,
- t: device-clock seconds = common-clock seconds + the device's clock offset.

`reference_runtime.frontend.recording.calibrate` on the stored periods then recovers smpl2imu =
WORLD_FROM_BODY^T and device2bone = mount, and `to_model_input` the synthesised model input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reference_runtime.constants import FPS, N_JOINTS, SITES
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import slerp
from reference_runtime.frontend.recording import save_recording_npz
from reference_runtime.body.rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_matrix

from mobileposer_export.synth.imu import synthesize
from mobileposer_export.synth.motion import Motion, smoothstep

STANDARD_GRAVITY = 9.80665
GRAVITY_BODY = np.array([0.0, STANDARD_GRAVITY, 0.0])  # what a resting accelerometer reads, body frame
# body frame (y up) -> the devices' shared world frame: z up, heading 40 degrees off the body's forward
WORLD_FROM_BODY = axis_angle_to_matrix(np.array([0.0, 0.0, np.radians(40.0)])) @ axis_angle_to_matrix(
    np.array([np.pi / 2, 0.0, 0.0]))

REFERENCE_DEVICE = "phone"
REFERENCE_PERIOD = (0.5, 2.0)   # common-clock seconds
PHONE_MOUNTED_AT = 2.5
TPOSE_PERIOD = (3.0, 5.0)
TPOSE_HOLD_S = 5.5              # T-pose from 0 s to here, then the blend into the motion
TRANSITION_S = 1.0
TAIL_S = 0.5                    # the last motion frame held, so every device covers the last frame

JITTER_S = 0.002
ACC_NOISE_MS2 = 0.05            # per axis, Gaussian
ORI_NOISE_DEG = 0.2             # per axis of a small rotation, Gaussian


@dataclass(frozen=True)
class DeviceSpec:
    name: str
    site: str                   # one of reference_runtime.constants.SITES
    rate_hz: float
    clock_offset_s: float       # device clock minus common clock
    mount_axis_angle: tuple[float, float, float]  # device -> bone rotation

    @property
    def mount(self) -> np.ndarray:
        return axis_angle_to_matrix(np.array(self.mount_axis_angle, dtype=np.float64))


DEFAULT_DEVICES: tuple[DeviceSpec, ...] = (
    DeviceSpec("phone", "right_thigh", 60.0, 0.0, (0.3, -1.2, 0.4)),
    DeviceSpec("watch", "left_wrist", 60.0, 0.137, (1.9, 0.2, -0.5)),
    DeviceSpec("earbuds", "head", 25.0, -0.081, (-0.4, 0.8, 2.6)),
)


@dataclass
class DeviceRecording:
    streams: dict[str, dict[str, np.ndarray]]   # device -> {"t" device clock, "acc" (N,3) m/s² world, "quat" (N,4)}
    placement: dict[str, str]                    # device -> site
    clock_offset: dict[str, float]               # device -> seconds (device clock minus common clock)
    calib_reference: tuple[str, float, float]    # (device, start, end), common clock
    calib_tpose: tuple[float, float]             # (start, end), common clock
    motion_start: float                          # common-clock time of the motion's frame 0
    motion_frames: int
    fps: int = FPS

    def motion_times(self) -> np.ndarray:
        """(T,) common-clock times of the motion's frames: the grid to pass to to_model_input."""
        return self.motion_start + np.arange(self.motion_frames) / self.fps

    def save(self, path):
        """Write the reference_runtime.frontend.recording NPZ recording format (atomically)."""
        return save_recording_npz(path, self.streams, self.placement, "m/s2", "world",
                                  clock_offset=self.clock_offset, calib_reference=self.calib_reference,
                                  calib_tpose=self.calib_tpose)


def _check_devices(devices) -> None:
    names, sites = set(), set()
    for d in devices:
        if d.site not in SITES:
            raise InputError(None, "devices", f"device {d.name!r}: unknown site {d.site!r}; expected one of {', '.join(SITES)}")
        if not d.rate_hz > 0:
            raise InputError(None, "devices", f"device {d.name!r}: rate must be > 0 Hz, got {d.rate_hz}")
        if d.name in names or d.site in sites:
            raise InputError(None, "devices", f"device {d.name!r}: names and sites must be unique")
        names.add(d.name)
        sites.add(d.site)
    if REFERENCE_DEVICE not in names:
        raise InputError(None, "devices", f"the reference period needs a device named {REFERENCE_DEVICE!r}")


def _body_truth(motion: Motion):
    """30 fps global sensor accelerations (N, 5, 3) and site-bone quaternions (N, 5, 4) of the whole session.

    Frames: T-pose hold, the blend into the motion's first frame, the motion, its last frame held.
    """
    hold = int(round(TPOSE_HOLD_S * FPS))
    blend = int(round(TRANSITION_S * FPS))
    tail = int(round(TAIL_S * FPS))
    first = np.asarray(motion.pose[0], dtype=np.float64)
    # pre-motion: identity -> first frame, joint by joint; smoothstep so the blend starts and ends at rest
    w = np.concatenate([np.zeros(hold), smoothstep(np.arange(1, blend + 1) / blend)])
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (N_JOINTS, 1))
    pre_quat = slerp(identity[None], matrix_to_quaternion(first)[None], w[:, None])
    pre_pose = quaternion_to_matrix(pre_quat)
    pre_pose[-1] = first  # the blend ends exactly at the motion's first frame
    pre = synthesize(pre_pose, np.repeat(motion.tran[:1], hold + blend, axis=0), motion.skeleton, FPS)
    body = synthesize(motion.pose, motion.tran, motion.skeleton, FPS)
    sites = slice(0, len(SITES))
    acc = np.concatenate([pre["acc"][:, sites], body["acc"][:, sites],
                          np.zeros((tail,) + body["acc"].shape[1:])[:, sites]]).astype(np.float64)
    ori = np.concatenate([pre["ori"][:, sites], body["ori"][:, sites],
                          np.repeat(body["ori"][-1:, sites], tail, axis=0)]).astype(np.float64)
    return acc, matrix_to_quaternion(ori), (hold + blend) / FPS


def _sample_at(times: np.ndarray, acc: np.ndarray, quat: np.ndarray):
    """Linear acceleration and slerped orientation of 30 fps sequences (N, 3), (N, 4) at times (s)."""
    position = times * FPS
    j = np.clip(np.floor(position).astype(int), 0, len(acc) - 2)
    w = np.clip(position - j, 0.0, 1.0)
    return (1 - w)[:, None] * acc[j] + w[:, None] * acc[j + 1], slerp(quat[j], quat[j + 1], w)


def _noise_rotation(rng: np.random.Generator, n: int) -> np.ndarray:
    return axis_angle_to_matrix(rng.normal(0.0, np.radians(ORI_NOISE_DEG), size=(n, 3)))


def record_devices(motion: Motion, devices=DEFAULT_DEVICES, seed: int = 0, noise: bool = True) -> DeviceRecording:
    """The raw streams `devices` record of the calibration periods followed by `motion` (deterministic per seed)."""
    devices = tuple(devices)
    _check_devices(devices)
    if motion.fps != FPS:
        raise InputError(None, "motion", f"expected a {FPS} fps motion, got {motion.fps}")
    acc_body, quat_body, motion_start = _body_truth(motion)
    end = (len(acc_body) - 1) / FPS
    rng = np.random.default_rng(seed)
    streams = {}
    for d in devices:
        site = SITES.index(d.site)
        period = 1.0 / d.rate_hz
        phase = rng.uniform(0.0, period)
        t = phase + np.arange(int(np.floor((end - phase) / period)) + 1) * period
        if noise:
            t = np.sort(t + rng.uniform(-JITTER_S, JITTER_S, size=t.shape))
        t = t[(t >= 0.0) & (t <= end)]
        acc, quat = _sample_at(t, acc_body[:, site], quat_body[:, site])
        ori = WORLD_FROM_BODY @ quaternion_to_matrix(quat) @ d.mount.T
        if d.name == REFERENCE_DEVICE:
            ori = np.where((t < PHONE_MOUNTED_AT)[:, None, None], WORLD_FROM_BODY, ori)  # held in the hand
        acc_world = (WORLD_FROM_BODY @ (acc + GRAVITY_BODY)[:, :, None])[:, :, 0]
        if noise:
            ori = ori @ _noise_rotation(rng, len(t))
            acc_world = acc_world + rng.normal(0.0, ACC_NOISE_MS2, size=acc_world.shape)
        streams[d.name] = {"t": t + d.clock_offset_s, "acc": acc_world, "quat": matrix_to_quaternion(ori)}
    return DeviceRecording(streams, {d.name: d.site for d in devices}, {d.name: d.clock_offset_s for d in devices},
                           (REFERENCE_DEVICE, *REFERENCE_PERIOD), TPOSE_PERIOD, motion_start, motion.frames)
