"""Device front end: raw phone / watch / earbud streams -> the 60-float model input at 30 fps.

Recording file formats
======================
A recording holds, per device, timestamped raw samples: time (s, on the device's own clock),
acceleration (m/s² or g: what the accelerometer reads, gravity included) and orientation
quaternion (x, y, z, w; device frame -> the device's world frame). All devices are assumed to
share one world frame (gravity-aligned, same heading reference), as the release's single
`smpl2imu` matrix assumes.

NPZ (`REC.npz`, no pickled objects):
- `devices`   (D,) str: device names, e.g. ["phone", "watch", "earbuds"]
- `placement` (D,) str: the body site of each device, one of reference_runtime.constants.SITES
              (left_wrist, right_wrist, left_thigh, right_thigh, head) or its short code (lw, rw, lp, rp, h)
- `acc_unit`  () str: "m/s2" or "g"
- `<dev>_t` (N,) seconds, strictly increasing, `<dev>_acc` (N, 3), `<dev>_quat` (N, 4) xyzw, for each device name
- optional `acc_frame` () str: "world" (default: acceleration already in the device's world frame,
  as the release's live demo receives it) or "sensor" (device axes; rotated by the sample's quaternion)
- optional `clock_offset` (D,) seconds: a device's clock minus the common clock (common = t - offset)
- optional calibration periods, in common-clock seconds: `calib_reference_device` () str,
  `calib_reference` (2,) [start, end] (that device held aligned with the body frame: x left, y up,
  z forward), `calib_tpose` (2,) [start, end] (every device worn, subject in T-pose)

CSV (`REC.csv`, one file): header `device,t,ax,ay,az,qx,qy,qz,qw`, one row per sample, rows of
devices interleaved in any order (each device's own rows in time order). Metadata in
`# key: value` lines before the header:
`# placement: phone=right_thigh watch=left_wrist earbuds=head`, `# acc_unit: g`,
`# acc_frame: world`, `# clock_offset: watch=0.12 earbuds=-0.05`,
`# calib_reference: phone 0.0 2.0`, `# calib_tpose: 3.0 5.0`.

Processing
==========
1. Load: units to m/s², sensor-frame acceleration to the world frame, clocks onto the common
   clock; samples with NaN/Inf, an implausible acceleration or a non-unit quaternion are dropped
   (frames interpolated across a dropped sample are flagged `bad_samples:<dev>`). A whole stream
   that is wrong is refused (InputError naming the device, the field and the row) rather than
   dropped sample by sample: a device's timestamps must strictly increase (a clock that jumps
   back, or two samples with one timestamp, is never sorted or merged) and be seconds (a median
   step of 16.7 is named as milliseconds); its quaternions must be unit as a rule (median norm
   within QUAT_NORM_TOLERANCE; all-zero ones are named); and where it is at rest (acceleration and
   orientation nearly constant) its acceleration's median norm must be gravity's in the declared
   `acc_unit` (within 0.5-2 g), else the unit it looks like is named. Complex arrays are refused.
2. Calibrate (the release's two steps): reference pose -> smpl2imu = R_mean^T; T-pose ->
   device2bone = (smpl2imu R_mean)^T, acc_offset = smpl2imu a_mean (means over each period).
3. Resample every device onto one 30 fps grid of the common clock: slerp for orientations,
   linear for accelerations, between the two samples around each grid time. Where those samples
   are more than `max_gap_s` apart (or the grid time is outside the device's samples) the
   device is absent: its site is masked (12 zeros), flagged `device_gap:<dev>` inside its
   stream, `device_left:<dev>` / `device_joined:<dev>` where presence changes.
4. Per frame: glb_acc = smpl2imu a - acc_offset, glb_ori = smpl2imu R device2bone; model input =
   [glb_acc / ACC_SCALE for the 5 sites (15), glb_ori row-major (45)], absent sites zero.

Clock offsets come from the file, or are estimated from a jump all devices feel
(`estimate_clock_offsets`, then `shift_clocks`). `to_model_input` does this for a whole recording; `StreamingFrontend` does the same live, sample
by sample (push / frames), and gives the same frames on the same samples.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reference_runtime.constants import ACC_SCALE, FPS, IMU_DIM, N_SITES, SITES
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import ACC_LIMIT_MS2, SITE_SLOTS, slerp
from reference_runtime.io.files import atomic_write, existing_file, load_npz, read_json, save_npz
from reference_runtime.body.rotations import quaternion_to_matrix

STANDARD_GRAVITY = 9.80665
ACC_UNITS = {"m/s2": 1.0, "m/s^2": 1.0, "g": STANDARD_GRAVITY}
ACC_FRAMES = ("world", "sensor")
SITE_CODES = {"lw": 0, "rw": 1, "lp": 2, "rp": 3, "h": 4}
CSV_COLUMNS = ("device", "t", "ax", "ay", "az", "qx", "qy", "qz", "qw")
DEFAULT_MAX_GAP_S = 0.2      # samples further apart than this do not bridge: the device is absent
QUAT_NORM_TOLERANCE = 0.05   # a device quaternion must be unit within this
SAMPLE_STEP_RANGE_S = (1e-4, 1.0)   # median time between a device's samples: 1 Hz to 10 kHz, in seconds
TIME_UNITS = ((1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds"))
# at rest an accelerometer reads gravity; a median norm outside this range at rest means a wrong unit
REST_ACC_RANGE_MS2 = (0.5 * STANDARD_GRAVITY, 2.0 * STANDARD_GRAVITY)
REST_ACC_CHANGE = 0.05       # at rest: |a_i+1 - a_i| within this fraction of |a_i| ...
REST_ANGULAR_SPEED = 1.0     # ... and the orientation turning slower than this (rad/s)
MIN_REST_SAMPLES = 10        # fewer resting samples than this: the unit is not checked


@dataclass
class DeviceStream:
    name: str
    site: int                 # index into SITES
    t: np.ndarray             # (N,) common-clock seconds, strictly increasing
    acc: np.ndarray           # (N, 3) m/s² in the device's world frame
    quat: np.ndarray          # (N, 4) unit xyzw, device -> world
    dropped_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # times of dropped bad samples


@dataclass
class Recording:
    streams: list[DeviceStream]
    source: str
    calib_reference_device: str | None = None
    calib_reference: tuple[float, float] | None = None
    calib_tpose: tuple[float, float] | None = None

    def stream(self, name: str) -> DeviceStream:
        for s in self.streams:
            if s.name == name:
                return s
        raise InputError(self.source, "devices", f"no device named {name!r}; has {[s.name for s in self.streams]}")


@dataclass
class Calibration:
    smpl2imu: np.ndarray                 # (3, 3)
    device2bone: dict[str, np.ndarray]   # device name -> (3, 3)
    acc_offset: dict[str, np.ndarray]    # device name -> (3,) m/s²

    def to_dict(self) -> dict:
        return {"format": "mobileposer-calibration", "format_version": 1, "smpl2imu": self.smpl2imu.tolist(),
                "device2bone": {k: v.tolist() for k, v in self.device2bone.items()},
                "acc_offset": {k: v.tolist() for k, v in self.acc_offset.items()}}

    def save(self, path) -> Path:
        text = json.dumps(self.to_dict(), indent=1)
        return atomic_write(path, lambda tmp: tmp.write_text(text))


@dataclass
class FrontendOutput:
    imu: np.ndarray             # (T, 60) float32 model input
    times: np.ndarray           # (T,) common-clock seconds of each frame
    present: np.ndarray         # (T, 5) bool: which sites carry a device
    flags: list[list[str]]      # per frame


# ----- loading -----

def site_index(value: str, source, field_name: str) -> int:
    key = str(value).strip()
    if key in SITES:
        return SITES.index(key)
    if key in SITE_CODES:
        return SITE_CODES[key]
    raise InputError(source, field_name, f"unknown site {key!r}; expected one of {', '.join(SITES)} "
                                         f"(or {', '.join(SITE_CODES)})")


def load_recording(path, placement: dict[str, str] | None = None) -> Recording:
    """Read an NPZ or CSV recording; `placement` (device -> site) overrides the file's."""
    path = Path(path)
    if path.suffix == ".npz":
        return _load_npz(path, placement or {})
    if path.suffix == ".csv":
        return _load_csv(path, placement or {})
    raise InputError(path, None, f"expected a .npz or .csv recording, got {path.suffix!r}")


def _scalar_str(data, key, source, default=None):
    if key not in data:
        if default is None:
            raise InputError(source, key, "missing")
        return default
    value = np.asarray(data[key])
    if value.dtype.kind not in "US" or value.ndim != 0:
        raise InputError(source, key, f"expected a single string, got dtype {value.dtype} shape {value.shape}")
    return str(value)


def _window(values, source, key) -> tuple[float, float]:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)) or not arr[1] > arr[0]:
        raise InputError(source, key, f"expected [start, end] seconds with end > start, got {arr.tolist()}")
    return float(arr[0]), float(arr[1])


def _real(data, key, source) -> np.ndarray:
    """data[key] as float64; complex values are refused (a cast would silently drop the imaginary part)."""
    arr = np.asarray(data[key])
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputError(source, key, f"expected real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def _npz_rows(device: str):
    """Where sample i of a device is in an NPZ recording: (field, 'index i'), for error messages."""
    return lambda kind, i: (f"{device}_{kind}", f"index {i}")


def _csv_rows(lines: list[int]):
    """Where sample i of a device is in a CSV recording: (its columns, 'line N')."""
    columns = {"t": "t", "acc": "ax,ay,az", "quat": "qx,qy,qz,qw"}
    return lambda kind, i: (columns[kind], f"line {lines[i]}")


def _load_npz(path: Path, placement_override: dict) -> Recording:
    data = load_npz(path)
    if "devices" not in data:
        raise InputError(path, "devices", "missing: a recording lists its device names")
    devices = [str(d) for d in np.atleast_1d(data["devices"])]
    if "placement" in data:
        placement = [str(p) for p in np.atleast_1d(data["placement"])]
        if len(placement) != len(devices):
            raise InputError(path, "placement", f"expected {len(devices)} sites (one per device), got {len(placement)}")
    elif placement_override:
        placement = [placement_override.get(d, "") for d in devices]
    else:
        raise InputError(path, "placement", "missing: give each device's site (or use --placement DEV=SITE)")
    places = {d: placement_override.get(d, p) for d, p in zip(devices, placement)}
    unit = _scalar_str(data, "acc_unit", path)
    frame = _scalar_str(data, "acc_frame", path, "world")
    offsets = np.zeros(len(devices))
    if "clock_offset" in data:
        offsets = _real(data, "clock_offset", path).reshape(-1)
        if offsets.shape != (len(devices),) or not np.all(np.isfinite(offsets)):
            raise InputError(path, "clock_offset", f"expected {len(devices)} finite seconds, got {offsets.tolist()}")
    raw = {}
    for d, offset in zip(devices, offsets):
        arrays = []
        for suffix, tail in (("t", ()), ("acc", (3,)), ("quat", (4,))):
            key = f"{d}_{suffix}"
            if key not in data:
                raise InputError(path, key, "missing")
            arr = np.asarray(data[key])
            if (not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating)
                    or arr.shape[1:] != tail or arr.ndim != 1 + len(tail)):
                raise InputError(path, key, f"expected real numbers of shape (N{''.join(', ' + str(n) for n in tail)}), "
                                            f"got {arr.dtype} {arr.shape}")
            arrays.append(arr.astype(np.float64))
        if not (len(arrays[0]) == len(arrays[1]) == len(arrays[2])):
            raise InputError(path, f"{d}_t", f"{d}_t, {d}_acc and {d}_quat differ in length "
                                             f"({len(arrays[0])}, {len(arrays[1])}, {len(arrays[2])})")
        raw[d] = (arrays[0] - offset, arrays[1], arrays[2], _npz_rows(d))
    ref_device = _scalar_str(data, "calib_reference_device", path, "") or None
    ref = _window(_real(data, "calib_reference", path), path, "calib_reference") if "calib_reference" in data else None
    tpose = _window(_real(data, "calib_tpose", path), path, "calib_tpose") if "calib_tpose" in data else None
    return _build(path, raw, places, unit, frame, ref_device, ref, tpose)


def _pairs(text: str, source, key) -> dict[str, str]:
    out = {}
    for item in text.replace(",", " ").split():
        if "=" not in item:
            raise InputError(source, key, f"expected DEVICE=VALUE items, got {item!r}")
        name, value = item.split("=", 1)
        out[name.strip()] = value.strip()
    return out


def _load_csv(path: Path, placement_override: dict) -> Recording:
    existing_file(path)
    meta: dict[str, str] = {}
    columns: dict[str, list[list[float]]] = {}
    lines_of: dict[str, list[int]] = {}
    try:
        with open(path, newline="") as fh:
            lines = iter(enumerate(fh, start=1))
            header = None
            for number, line in lines:
                stripped = line.strip()
                if not stripped:
                    continue
                if stripped.startswith("#"):
                    key, _, value = stripped[1:].partition(":")
                    meta[key.strip()] = value.strip()
                    continue
                header = [c.strip() for c in stripped.split(",")]
                break
            if header != list(CSV_COLUMNS):
                raise InputError(path, "header", f"expected columns {','.join(CSV_COLUMNS)}, got {header}")
            reader = csv.reader(line for _, line in lines)
            for row_number, row in enumerate(reader, start=number + 1):
                if not row:
                    continue
                if len(row) != len(CSV_COLUMNS):
                    raise InputError(path, f"line {row_number}", f"expected {len(CSV_COLUMNS)} columns, got {len(row)}")
                try:
                    values = [float(v) for v in row[1:]]
                except ValueError:
                    raise InputError(path, f"line {row_number}", f"expected numbers after the device name, got {row[1:]}") from None
                columns.setdefault(row[0].strip(), []).append(values)
                lines_of.setdefault(row[0].strip(), []).append(row_number)
    except OSError as exc:
        raise InputError(path, None, f"cannot read ({exc.strerror})") from None
    if not columns:
        raise InputError(path, None, "no samples")
    places = _pairs(meta.get("placement", ""), path, "placement")
    places.update(placement_override)
    offsets = {k: float(v) for k, v in _pairs(meta.get("clock_offset", ""), path, "clock_offset").items()}
    raw = {}
    for d, rows in columns.items():
        arr = np.asarray(rows, dtype=np.float64)
        raw[d] = (arr[:, 0] - offsets.get(d, 0.0), arr[:, 1:4], arr[:, 4:8], _csv_rows(lines_of[d]))
    ref_device, ref = None, None
    if "calib_reference" in meta:
        parts = meta["calib_reference"].split()
        if len(parts) != 3:
            raise InputError(path, "calib_reference", "expected 'DEVICE START END'")
        ref_device, ref = parts[0], _window(parts[1:], path, "calib_reference")
    tpose = _window(meta["calib_tpose"].split(), path, "calib_tpose") if "calib_tpose" in meta else None
    unit = meta.get("acc_unit")
    if unit is None:
        raise InputError(path, "acc_unit", "missing: add a '# acc_unit: m/s2' (or g) line")
    return _build(path, raw, places, unit, meta.get("acc_frame", "world"), ref_device, ref, tpose)


def _check_acc_convention(path, unit, frame) -> None:
    if unit not in ACC_UNITS:
        raise InputError(path, "acc_unit", f"expected one of {', '.join(ACC_UNITS)}, got {unit!r}")
    if frame not in ACC_FRAMES:
        raise InputError(path, "acc_frame", f"expected one of {', '.join(ACC_FRAMES)}, got {frame!r}")


def _build(path, raw, places, unit, frame, ref_device, ref, tpose) -> Recording:
    _check_acc_convention(path, unit, frame)
    streams, used = [], {}
    for name, (t, acc, quat, rows) in raw.items():
        if not places.get(name):
            raise InputError(path, "placement", f"no site given for device {name!r}")
        site = site_index(places[name], path, "placement")
        if site in used:
            raise InputError(path, "placement", f"devices {used[site]!r} and {name!r} are both at {SITES[site]}")
        used[site] = name
        _check_times(name, t, path, rows)
        _check_quaternions(name, quat, path, rows)
        stream = _clean_stream(name, site, t, acc * ACC_UNITS[unit], quat, frame == "sensor")
        _check_acc_unit(stream, unit, path)
        streams.append(stream)
    if ref_device is not None and ref_device not in raw:
        raise InputError(path, "calib_reference_device", f"no device named {ref_device!r}")
    return Recording(streams, str(path), ref_device, ref, tpose)


def _clean_stream(name, site, t, acc, quat, sensor_frame: bool) -> DeviceStream:
    """Drop bad samples, bring acc to the world frame (times were checked to increase: _check_times)."""
    with np.errstate(invalid="ignore"):
        norm = np.linalg.norm(quat, axis=1)
        good = (np.isfinite(t) & np.isfinite(acc).all(axis=1) & np.isfinite(quat).all(axis=1)
                & (np.abs(norm - 1.0) <= QUAT_NORM_TOLERANCE) & (np.linalg.norm(acc, axis=1) <= ACC_LIMIT_MS2))
    dropped = t[~good & np.isfinite(t)]
    t, acc, quat = t[good], acc[good], quat[good] / norm[good, None]
    if sensor_frame and len(t):
        acc = (quaternion_to_matrix(quat) @ acc[:, :, None])[:, :, 0]
    return DeviceStream(name, site, t, acc, quat, dropped)


def _check_times(name, t, source, rows) -> None:
    """A device's timestamps must increase, in seconds: sorting a clock that jumps back, or keeping one
    of two samples with the same time, would silently change the input."""
    finite = np.flatnonzero(np.isfinite(t))
    steps = np.diff(t[finite])
    bad = np.flatnonzero(steps <= 0)
    if len(bad):
        i, before = finite[bad[0] + 1], finite[bad[0]]
        field, row = rows("t", i)
        if steps[bad[0]] == 0:
            problem = f"repeats the timestamp of {rows('t', before)[1]}"
        else:
            problem = f"goes back {-steps[bad[0]]:.3f} s from {rows('t', before)[1]} (a clock jump?)"
        raise InputError(source, field, f"device {name!r}: {row} {problem}; expected strictly increasing "
                                        f"times, one sample per timestamp")
    if not len(steps):
        return
    step = float(np.median(steps))
    low, high = SAMPLE_STEP_RANGE_S
    if low <= step <= high:
        return
    field, _ = rows("t", finite[0])
    for factor, unit in TIME_UNITS:
        if low <= step / factor <= high:
            raise InputError(source, field, f"device {name!r}: timestamps look like {unit} (median step {step:.3g} "
                                            f"instead of about {step / factor:.3g} s); expected seconds")
    raise InputError(source, field, f"device {name!r}: median step between samples {step:.3g} s; expected seconds, "
                                    f"{low} to {high} s apart")


def _check_quaternions(name, quat, source, rows) -> None:
    """Refuse a stream whose quaternions are not unit as a rule (scaled or zero); odd single samples are
    dropped and flagged instead (_clean_stream)."""
    with np.errstate(invalid="ignore"):
        norm = np.linalg.norm(quat, axis=1)
    finite = np.isfinite(norm)
    if not finite.any():
        return  # all NaN/Inf: dropped as bad samples, and calibration names the period left without any
    median = float(np.median(norm[finite]))
    if abs(median - 1.0) <= QUAT_NORM_TOLERANCE:
        return
    zero = np.flatnonzero(norm == 0)
    if median == 0:
        field, row = rows("quat", zero[0])
        raise InputError(source, field, f"device {name!r}: zero quaternions ({len(zero)} of {len(norm)} samples, the "
                                        f"first at {row}); expected unit quaternions x, y, z, w (norm 1)")
    first = int(np.flatnonzero(finite & (np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE))[0])
    field, row = rows("quat", first)
    raise InputError(source, field, f"device {name!r}: expected unit quaternions (norm 1 +- {QUAT_NORM_TOLERANCE}), "
                                    f"got a median norm of {median:.3f} (the first at {row}: {norm[first]:.3f})")


def _at_rest(stream: DeviceStream) -> np.ndarray:
    """Samples (all but the last) where the device is still: acceleration and orientation nearly constant.

    Judged relative to the acceleration's own size, so it does not depend on the unit being checked."""
    if len(stream.t) < 2:
        return np.zeros(max(len(stream.t) - 1, 0), bool)
    acc_norm = np.linalg.norm(stream.acc[:-1], axis=1)
    change = np.linalg.norm(np.diff(stream.acc, axis=0), axis=1)
    turn = 2 * np.arccos(np.clip(np.abs(np.sum(stream.quat[:-1] * stream.quat[1:], axis=1)), 0.0, 1.0))
    return (acc_norm > 0) & (change <= REST_ACC_CHANGE * acc_norm) & (turn <= REST_ANGULAR_SPEED * np.diff(stream.t))


def _check_acc_unit(stream: DeviceStream, unit: str, source) -> None:
    """At rest the acceleration's norm is gravity's: 9.81 m/s² (or 1 g); a 9.81x error shows there."""
    rest = _at_rest(stream)
    if rest.sum() < MIN_REST_SAMPLES:
        return
    norm = float(np.median(np.linalg.norm(stream.acc[:-1][rest], axis=1)))
    low, high = REST_ACC_RANGE_MS2
    if low <= norm <= high:
        return
    raw = norm / ACC_UNITS[unit]
    fits = [u for u in ("m/s2", "g") if low <= raw * ACC_UNITS[u] <= high]
    if fits:
        looks = f"the values look like {fits[0]} (median {raw:.3g} {fits[0]} at rest)"
    elif norm < low:
        return  # gravity removed (linear acceleration) reads ~0 at rest in any unit: nothing to tell
    else:
        looks = "the values look like neither m/s2 nor g"
    raise InputError(source, "acc_unit", f"device {stream.name!r}: acceleration at rest has a median norm of "
                                         f"{norm:.3g} m/s² with acc_unit {unit!r}, expected about {STANDARD_GRAVITY:.2f} "
                                         f"(gravity); {looks}")


def save_recording_npz(path, streams: dict[str, dict], placement: dict[str, str], acc_unit: str = "m/s2",
                       acc_frame: str = "world", clock_offset: dict[str, float] | None = None,
                       calib_reference: tuple[str, float, float] | None = None,
                       calib_tpose: tuple[float, float] | None = None) -> Path:
    """Write a recording in the NPZ format above; streams[dev] = {"t", "acc", "quat"} (device clock)."""
    devices = list(streams)
    arrays = {"devices": np.array(devices), "placement": np.array([placement[d] for d in devices]),
              "acc_unit": np.array(acc_unit), "acc_frame": np.array(acc_frame),
              "clock_offset": np.array([(clock_offset or {}).get(d, 0.0) for d in devices])}
    for d in devices:
        for key in ("t", "acc", "quat"):
            arrays[f"{d}_{key}"] = np.asarray(streams[d][key], dtype=np.float64)
    if calib_reference is not None:
        arrays["calib_reference_device"] = np.array(calib_reference[0])
        arrays["calib_reference"] = np.array(calib_reference[1:], dtype=np.float64)
    if calib_tpose is not None:
        arrays["calib_tpose"] = np.array(calib_tpose, dtype=np.float64)
    return save_npz(path, arrays)


def save_recording_csv(path, streams: dict[str, dict], placement: dict[str, str], acc_unit: str = "m/s2",
                       acc_frame: str = "world", clock_offset: dict[str, float] | None = None,
                       calib_reference: tuple[str, float, float] | None = None,
                       calib_tpose: tuple[float, float] | None = None) -> Path:
    """Write a recording in the CSV format above (rows sorted by device time)."""
    lines = [f"# placement: {' '.join(f'{d}={placement[d]}' for d in streams)}", f"# acc_unit: {acc_unit}",
             f"# acc_frame: {acc_frame}"]
    if clock_offset:
        lines.append(f"# clock_offset: {' '.join(f'{d}={v!r}' for d, v in clock_offset.items())}")
    if calib_reference is not None:
        lines.append(f"# calib_reference: {calib_reference[0]} {calib_reference[1]!r} {calib_reference[2]!r}")
    if calib_tpose is not None:
        lines.append(f"# calib_tpose: {calib_tpose[0]!r} {calib_tpose[1]!r}")
    lines.append(",".join(CSV_COLUMNS))
    rows = []
    for d, s in streams.items():
        for i in range(len(s["t"])):
            rows.append((float(s["t"][i]), d, [*np.asarray(s["acc"][i]).tolist(), *np.asarray(s["quat"][i]).tolist()]))
    rows.sort(key=lambda r: r[0])
    lines += [",".join([d, repr(t)] + [repr(float(v)) for v in values]) for t, d, values in rows]
    text = "\n".join(lines) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


# ----- calibration -----

def mean_rotation(quat: np.ndarray) -> np.ndarray:
    """Mean orientation (3, 3) of unit quaternions: sign-aligned average, renormalised."""
    q = np.asarray(quat, dtype=np.float64)
    q = np.where((q @ q[0])[:, None] < 0, -q, q)
    mean = q.mean(axis=0)
    return quaternion_to_matrix(mean / np.linalg.norm(mean))


def _samples_in(stream: DeviceStream, window, source, key):
    inside = (stream.t >= window[0]) & (stream.t <= window[1])
    if not inside.any():
        dropped = int(np.sum((stream.dropped_t >= window[0]) & (stream.dropped_t <= window[1])))
        why = (f" ({dropped} there were dropped: NaN/Inf, |acc| above {ACC_LIMIT_MS2:.0f} m/s² or a non-unit quaternion)"
               if dropped else "")
        raise InputError(source, key, f"device {stream.name!r} has no good samples in [{window[0]}, {window[1]}] s{why}")
    return stream.acc[inside], stream.quat[inside]


def calibrate(recording: Recording, reference_device: str | None = None, reference_window=None,
              tpose_window=None) -> Calibration:
    """The release's two-step calibration from the recording's (or the given) periods."""
    source = recording.source
    reference_device = reference_device or recording.calib_reference_device
    reference_window = reference_window or recording.calib_reference
    tpose_window = tpose_window or recording.calib_tpose
    if reference_device is None or reference_window is None:
        raise InputError(source, "calib_reference", "missing: name the device held aligned with the body frame "
                                                     "and its period (--calib-reference DEV:START:END)")
    if tpose_window is None:
        raise InputError(source, "calib_tpose", "missing: give the T-pose period (--calib-tpose START:END)")
    _, ref_quat = _samples_in(recording.stream(reference_device), reference_window, source, "calib_reference")
    smpl2imu = mean_rotation(ref_quat).T
    device2bone, acc_offset = {}, {}
    for s in recording.streams:
        acc, quat = _samples_in(s, tpose_window, source, "calib_tpose")
        device2bone[s.name] = (smpl2imu @ mean_rotation(quat)).T
        acc_offset[s.name] = smpl2imu @ acc.mean(axis=0)
    return Calibration(smpl2imu, device2bone, acc_offset)


def load_calibration(path) -> Calibration:
    path = Path(path)
    data = read_json(path, "calibration")
    if not isinstance(data, dict):
        raise InputError(path, None, "expected a JSON object")

    def matrix(value, key, shape):
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(path, key, f"expected numbers of shape {shape}") from None
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            raise InputError(path, key, f"expected finite numbers of shape {shape}, got shape {arr.shape}")
        return arr

    for key in ("smpl2imu", "device2bone", "acc_offset"):
        if key not in data:
            raise InputError(path, key, "missing")
    if not isinstance(data["device2bone"], dict) or not isinstance(data["acc_offset"], dict):
        raise InputError(path, "device2bone", "expected objects keyed by device name")
    return Calibration(matrix(data["smpl2imu"], "smpl2imu", (3, 3)),
                       {k: matrix(v, f"device2bone.{k}", (3, 3)) for k, v in data["device2bone"].items()},
                       {k: matrix(v, f"acc_offset.{k}", (3,)) for k, v in data["acc_offset"].items()})


# ----- clock alignment from a shared motion -----

SYNC_RATE_HZ = 500.0


def _acc_norm_on(stream: DeviceStream, grid: np.ndarray) -> np.ndarray:
    """|acceleration| on a fine grid, mean removed: the same for every device during a jump or a stomp."""
    values = np.interp(grid, stream.t, np.linalg.norm(stream.acc, axis=1))
    return values - values.mean()


def estimate_clock_offsets(recording: Recording, window: tuple[float, float], reference_device: str | None = None,
                           max_offset_s: float = 0.5) -> dict[str, float]:
    """Each device's clock offset from the reference device's, from a motion all of them feel at once.

    The subject jumps (or stomps) once inside `window` (seconds on the recording's clock); the
    norm of each device's acceleration, which does not depend on how it is worn, is
    cross-correlated with the reference device's over lags up to max_offset_s, and the peak is
    refined by a parabola through its neighbours. Returns offsets to subtract (reference: 0).
    """
    source = recording.source
    reference_device = reference_device or recording.calib_reference_device or recording.streams[0].name
    reference = recording.stream(reference_device)
    start, end = window
    grid = np.arange(start, end, 1.0 / SYNC_RATE_HZ)
    if len(grid) < 10 or not ((reference.t[0] <= start) and (reference.t[-1] >= end)):
        raise InputError(source, "sync window", f"device {reference_device!r} does not cover [{start}, {end}] s")
    ref_signal = _acc_norm_on(reference, grid)
    if not np.any(ref_signal):
        raise InputError(source, "sync window", "no motion in the sync window to align clocks on")
    lags = int(round(max_offset_s * SYNC_RATE_HZ))
    wide = start - lags / SYNC_RATE_HZ + np.arange(len(grid) + 2 * lags) / SYNC_RATE_HZ
    offsets = {}
    for stream in recording.streams:
        if stream.name == reference_device:
            offsets[stream.name] = 0.0
            continue
        inside = (wide >= stream.t[0]) & (wide <= stream.t[-1]) if len(stream.t) >= 2 else np.zeros(0, bool)
        if len(stream.t) < 2 or not inside.all():
            raise InputError(source, "sync window", f"device {stream.name!r} does not cover the sync window "
                                                    f"+- {max_offset_s} s")
        signal = np.interp(wide, stream.t, np.linalg.norm(stream.acc, axis=1))
        score = np.correlate(signal - signal.mean(), ref_signal, mode="valid")  # score[k]: lag (k - lags) samples
        k = int(np.argmax(score))
        shift = 0.0
        if 0 < k < len(score) - 1:
            denom = score[k - 1] - 2 * score[k] + score[k + 1]
            shift = 0.5 * (score[k - 1] - score[k + 1]) / denom if denom != 0 else 0.0
        offsets[stream.name] = (k - lags + shift) / SYNC_RATE_HZ
    return offsets


def shift_clocks(recording: Recording, offsets: dict[str, float]) -> Recording:
    """The recording with offsets[dev] subtracted from each device's times (calibration periods stay)."""
    streams = [DeviceStream(s.name, s.site, s.t - offsets.get(s.name, 0.0), s.acc, s.quat,
                            s.dropped_t - offsets.get(s.name, 0.0)) for s in recording.streams]
    return Recording(streams, recording.source, recording.calib_reference_device, recording.calib_reference,
                     recording.calib_tpose)


# ----- resampling and model input -----

def frame_times(recording: Recording, start: float | None = None, end: float | None = None, fps: int = FPS):
    """The common 30 fps grid from the first to the last sample of any device (or start/end)."""
    firsts = [s.t[0] for s in recording.streams if len(s.t)]
    lasts = [s.t[-1] for s in recording.streams if len(s.t)]
    if not firsts:
        raise InputError(recording.source, "devices", "no good samples in any device")
    start = min(firsts) if start is None else start
    end = max(lasts) if end is None else end
    count = int(np.floor((end - start) * fps + 1e-9)) + 1
    if count < 1:
        raise InputError(recording.source, "t", f"no frames between {start} and {end} s")
    return start + np.arange(count) / fps


def resample_stream(stream: DeviceStream, times: np.ndarray, max_gap_s: float = DEFAULT_MAX_GAP_S):
    """acc (T, 3), quat (T, 4), present (T,) bool, gap (T,) bool, bad (T,) bool at the given times."""
    t = stream.t
    count = len(times)
    if len(t) < 2:
        return np.zeros((count, 3)), np.tile([0.0, 0, 0, 1], (count, 1)), np.zeros(count, bool), \
            np.zeros(count, bool), np.zeros(count, bool)
    j = np.clip(np.searchsorted(t, times, side="right") - 1, 0, len(t) - 2)
    t0, t1 = t[j], t[j + 1]
    span = (times >= t[0]) & (times <= t[-1])
    bridged = (t1 - t0) <= max_gap_s
    present = span & bridged
    w = np.clip((times - t0) / (t1 - t0), 0.0, 1.0)
    acc = (1 - w)[:, None] * stream.acc[j] + w[:, None] * stream.acc[j + 1]
    quat = slerp(stream.quat[j], stream.quat[j + 1], w)
    bad = np.zeros(count, bool)
    if len(stream.dropped_t):
        # a dropped sample lies inside the interval this frame was interpolated over
        k = np.searchsorted(stream.dropped_t, t0, side="right")
        bad = present & (k < len(stream.dropped_t)) & (stream.dropped_t[np.minimum(k, len(stream.dropped_t) - 1)] < t1)
    return acc, quat, present, span & ~bridged, bad


def to_model_input(recording: Recording, calibration: Calibration, times: np.ndarray | None = None,
                   max_gap_s: float = DEFAULT_MAX_GAP_S) -> FrontendOutput:
    """Calibrated, normalised, masked model input on the 30 fps grid, with per-frame flags."""
    times = frame_times(recording) if times is None else np.asarray(times, dtype=np.float64)
    count = len(times)
    imu = np.zeros((count, IMU_DIM), dtype=np.float32)
    present = np.zeros((count, N_SITES), dtype=bool)
    flags: list[list[str]] = [[] for _ in range(count)]
    for s in recording.streams:
        if s.name not in calibration.device2bone or s.name not in calibration.acc_offset:
            raise InputError(recording.source, "devices", f"the calibration has no entry for device {s.name!r}")
        acc, quat, here, gap, bad = resample_stream(s, times, max_gap_s)
        glb_acc = (calibration.smpl2imu @ acc[:, :, None])[:, :, 0] - calibration.acc_offset[s.name]
        glb_ori = calibration.smpl2imu @ quaternion_to_matrix(quat) @ calibration.device2bone[s.name]
        values = np.concatenate([glb_acc / ACC_SCALE, glb_ori.reshape(count, 9)], axis=1)
        imu[:, SITE_SLOTS[s.site]] = np.where(here[:, None], values, 0.0)
        present[:, s.site] = here
        change = np.diff(here.astype(np.int8), prepend=here[:1].astype(np.int8))
        for label, frames in (("device_gap", gap), ("bad_samples", bad), ("device_left", change < 0),
                              ("device_joined", change > 0)):
            for f in np.flatnonzero(frames):
                flags[f].append(f"{label}:{s.name}")
    return FrontendOutput(imu, times, present, flags)



# ----- live (streaming) front end -----

class StreamingFrontend:
    """The live form of to_model_input: push samples as they arrive, take 30 fps frames when decided.

    Same rules as the batch path (and the same numbers on the same samples): a frame at grid time
    g is emitted once every placed device has delivered a sample after g, or the newest sample of
    any device is more than max_gap_s past g (a device that has not delivered by then is absent).
    So frames wait for the slowest device (earbuds: up to 40 ms) and, while a device is gone, by
    max_gap_s. Samples of one device must come in time order (ones that do not are dropped).
    Timestamps are device-clock seconds; clock_offset[dev] is subtracted, as in the file formats.
    """

    def __init__(self, calibration: Calibration, placement: dict[str, str], acc_unit: str = "m/s2",
                 acc_frame: str = "world", clock_offset: dict[str, float] | None = None,
                 max_gap_s: float = DEFAULT_MAX_GAP_S, start_time: float | None = None, fps: int = FPS):
        _check_acc_convention(None, acc_unit, acc_frame)
        self.sites, used = {}, {}
        for name, place in placement.items():
            site = site_index(place, None, "placement")
            if site in used:
                raise InputError(None, "placement", f"devices {used[site]!r} and {name!r} are both at {SITES[site]}")
            if name not in calibration.device2bone or name not in calibration.acc_offset:
                raise InputError(None, "devices", f"the calibration has no entry for device {name!r}")
            used[site] = name
            self.sites[name] = site
        self.calibration = calibration
        self.acc_scale = ACC_UNITS[acc_unit]
        self.sensor_frame = acc_frame == "sensor"
        self.offsets = dict(clock_offset or {})
        self.max_gap_s = max_gap_s
        self.period = 1.0 / fps
        self.start = start_time
        self.emitted = 0
        self.newest = -np.inf
        # per device: the two latest samples (t, acc, quat), the time of the first, bad-sample times
        self.samples: dict[str, list] = {name: [] for name in self.sites}
        self.first: dict[str, float | None] = dict.fromkeys(self.sites)
        self.dropped: dict[str, list[float]] = {name: [] for name in self.sites}
        self.was_present: dict[str, bool | None] = dict.fromkeys(self.sites)

    def push(self, device: str, t: float, acc, quat) -> None:
        """One raw sample of a placed device (device clock, acc in the configured unit, xyzw quaternion)."""
        if device not in self.sites:
            raise InputError(None, "device", f"unknown device {device!r}; placed: {sorted(self.sites)}")
        t = float(t) - self.offsets.get(device, 0.0)
        acc = np.asarray(acc, dtype=np.float64).reshape(3) * self.acc_scale
        quat = np.asarray(quat, dtype=np.float64).reshape(4)
        norm = float(np.linalg.norm(quat))
        history = self.samples[device]
        if not np.isfinite(t) or (history and t <= history[-1][0]):
            return
        if (not np.isfinite(acc).all() or not np.isfinite(norm) or abs(norm - 1.0) > QUAT_NORM_TOLERANCE
                or np.linalg.norm(acc) > ACC_LIMIT_MS2):
            self.dropped[device].append(t)
            return
        quat = quat / norm
        if self.sensor_frame:
            acc = quaternion_to_matrix(quat) @ acc
        if self.start is None:
            self.start = t
        if self.first[device] is None:
            self.first[device] = t
        history.append((t, acc, quat))
        self.newest = max(self.newest, t)

    def frames(self, flush: bool = False) -> list[tuple[float, np.ndarray, list[str]]]:
        """Every frame decided so far, in order: (common-clock time, (60,) float32 model input, flags).

        flush=True decides the rest up to the newest sample (end of stream)."""
        out = []
        while self.start is not None:
            g = self.start + self.emitted * self.period
            if g > self.newest + 1e-12:
                break
            decided = flush or self.newest - g > self.max_gap_s or all(
                h and h[-1][0] > g for h in self.samples.values())
            if not decided:
                break
            out.append(self._frame(g, at_end=flush))
            self.emitted += 1
            self._forget(g)
        return out

    def _frame(self, g: float, at_end: bool):
        frame = np.zeros(IMU_DIM, dtype=np.float32)
        flags: list[str] = []
        for name, site in self.sites.items():
            pair = self._bracket(name, g, at_end)
            present = pair is not None and pair[1][0] - pair[0][0] <= self.max_gap_s
            if present:
                (t0, a0, q0), (t1, a1, q1) = pair
                w = min(max((g - t0) / (t1 - t0), 0.0), 1.0)
                acc = (1 - w) * a0 + w * a1
                rot = quaternion_to_matrix(slerp(q0, q1, w))
                cal = self.calibration
                glb_acc = cal.smpl2imu @ acc - cal.acc_offset[name]
                glb_ori = cal.smpl2imu @ rot @ cal.device2bone[name]
                frame[SITE_SLOTS[site]] = np.concatenate([glb_acc / ACC_SCALE, glb_ori.reshape(9)])
                if any(t0 < d < t1 for d in self.dropped[name]):
                    flags.append(f"bad_samples:{name}")
            elif self.first[name] is not None and self.first[name] <= g:
                flags.append(f"device_gap:{name}")
            before = self.was_present[name]
            if before is not None and before != present:
                flags.append(f"device_{'joined' if present else 'left'}:{name}")
            self.was_present[name] = present
        return g, frame, flags

    def _bracket(self, name: str, g: float, at_end: bool):
        """The samples around g: the latest at or before g and the next one (None when there is none)."""
        history = self.samples[name]
        if not history or history[0][0] > g:
            return None
        for i in range(len(history) - 1):
            if history[i][0] <= g < history[i + 1][0]:
                return history[i], history[i + 1]
        if at_end and len(history) >= 2 and history[-1][0] == g:
            return history[-2], history[-1]
        return None

    def _forget(self, g: float) -> None:
        """Drop samples no later frame needs: keep the latest one at or before the next grid time."""
        following = g + self.period
        for name, history in self.samples.items():
            while len(history) >= 2 and history[1][0] <= following:
                history.pop(0)
            self.dropped[name] = [d for d in self.dropped[name] if d > (history[0][0] if history else following)]
