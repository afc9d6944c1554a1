"""Device front end: a known motion -> raw device streams -> model input, within stated tolerances.

Tolerances (stated in the report): with 0.05 m/s² acc noise per axis, 0.2° orientation noise,
±2 ms sampling jitter, 60 Hz phone/watch and 25 Hz earbuds with clock offsets of +137 ms / -81 ms,
calibrated orientation error <= 0.5° mean and <= 1.5° max per frame, acceleration error
<= 0.15 m/s² mean and <= 0.5 m/s² max (vector norm), over the motion part of the recording.
"""

from __future__ import annotations

import numpy as np
import pytest

from reference_runtime.constants import ACC_SCALE, N_SITES, SITES
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import SITE_SLOTS
from reference_runtime.frontend.recording import (
    DEFAULT_MAX_GAP_S, Calibration, StreamingFrontend, calibrate, estimate_clock_offsets, load_calibration,
    load_recording, save_recording_csv, save_recording_npz, shift_clocks, to_model_input,
)
from reference_runtime.body.rotations import angle_between

from test_runtime_support import DEVICES, MOTION_FROM, REFERENCE, TPOSE, synthetic_session, truth_at

ORI_MEAN_DEG, ORI_MAX_DEG = 0.5, 1.5
ACC_MEAN_MS2, ACC_MAX_MS2 = 0.15, 0.5


def _write(tmp_path, session, fmt="npz", acc_unit="m/s2", acc_frame="world"):
    save = save_recording_npz if fmt == "npz" else save_recording_csv
    return save(tmp_path / f"rec.{fmt}", session.streams, session.placement, acc_unit, acc_frame,
                clock_offset=session.clock_offset, calib_reference=REFERENCE, calib_tpose=TPOSE)


def _site_errors(frontend, site: str, frames):
    """Orientation error (deg) and acceleration error (m/s²) of one site at the given frames."""
    s = SITES.index(site)
    ori = frontend.imu[frames][:, SITE_SLOTS[s, 3:]].reshape(-1, 3, 3).astype(np.float64)
    acc = frontend.imu[frames][:, SITE_SLOTS[s, :3]].astype(np.float64) * ACC_SCALE
    true_ori, true_acc = truth_at(frontend.times[frames], site)
    return np.degrees(angle_between(ori, true_ori)), np.linalg.norm(acc - true_acc, axis=1)


def _assert_round_trip(frontend, sites=None):
    motion = frontend.times >= MOTION_FROM
    for name, (site, *_rest) in DEVICES.items():
        if sites is not None and site not in sites:
            continue
        frames = motion & frontend.present[:, SITES.index(site)]
        assert frames.sum() > 100
        ori_err, acc_err = _site_errors(frontend, site, frames)
        assert ori_err.mean() <= ORI_MEAN_DEG and ori_err.max() <= ORI_MAX_DEG, (name, ori_err.mean(), ori_err.max())
        assert acc_err.mean() <= ACC_MEAN_MS2 and acc_err.max() <= ACC_MAX_MS2, (name, acc_err.mean(), acc_err.max())


@pytest.mark.parametrize("fmt,acc_unit,acc_frame", [("npz", "m/s2", "world"), ("csv", "g", "sensor")])
def test_round_trip_within_tolerance(tmp_path, fmt, acc_unit, acc_frame):
    session = synthetic_session(16.0, seed=1, acc_unit=acc_unit, acc_frame=acc_frame)
    recording = load_recording(_write(tmp_path, session, fmt, acc_unit, acc_frame))
    frontend = to_model_input(recording, calibrate(recording))
    assert frontend.imu.dtype == np.float32 and frontend.imu.shape == (len(frontend.times), 60)
    np.testing.assert_allclose(np.diff(frontend.times), 1 / 30, atol=1e-9)
    _assert_round_trip(frontend)
    # the sites without a device stay exactly zero
    worn = [SITES.index(d[0]) for d in DEVICES.values()]
    for s in set(range(N_SITES)) - set(worn):
        assert not frontend.imu[:, SITE_SLOTS[s]].any()


def test_ignoring_clock_offsets_breaks_the_alignment(tmp_path):
    """The offsets matter: without them the watch lags by 137 ms and misses the tolerance."""
    session = synthetic_session(16.0, seed=2)
    session.clock_offset = {k: 0.0 for k in session.clock_offset}
    recording = load_recording(_write(tmp_path, session))
    frontend = to_model_input(recording, calibrate(recording))
    frames = (frontend.times >= MOTION_FROM) & frontend.present[:, SITES.index("left_wrist")]
    ori_err, _ = _site_errors(frontend, "left_wrist", frames)
    assert ori_err.max() > ORI_MAX_DEG


def test_clock_offsets_estimated_from_a_jump(tmp_path):
    """Clocks unknown: one jump while standing still, before the T-pose, aligns them to within 2 ms."""
    session = synthetic_session(16.0, seed=9, jump_at=2.75)
    true_offsets = dict(session.clock_offset)
    session.clock_offset = {k: 0.0 for k in session.clock_offset}   # the file does not know them
    recording = load_recording(_write(tmp_path, session))
    offsets = estimate_clock_offsets(recording, (2.5, 3.0), reference_device="phone")
    for name, offset in true_offsets.items():
        assert abs(offsets[name] - offset) <= 0.002, (name, offsets[name], offset)
    aligned = shift_clocks(recording, offsets)
    _assert_round_trip(to_model_input(aligned, calibrate(aligned)))
    with pytest.raises(InputError) as info:
        estimate_clock_offsets(recording, (15.9, 16.5))
    assert info.value.field == "sync window"


def test_csv_and_npz_give_the_same_model_input(tmp_path):
    session = synthetic_session(9.0, seed=3)
    a = to_model_input(rec := load_recording(_write(tmp_path, session, "npz")), calibrate(rec))
    b = to_model_input(rec := load_recording(_write(tmp_path, session, "csv")), calibrate(rec))
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_allclose(a.imu, b.imu, atol=1e-6)


def test_device_leaving_and_rejoining_remasks_cleanly(tmp_path):
    session = synthetic_session(20.0, seed=4, outages={"watch": (10.0, 13.0)})
    recording = load_recording(_write(tmp_path, session))
    frontend = to_model_input(recording, calibrate(recording))
    wrist = SITES.index("left_wrist")
    away = (frontend.times > 10.1) & (frontend.times < 12.9)
    assert not frontend.present[away, wrist].any()
    assert not frontend.imu[away][:, SITE_SLOTS[wrist]].any()          # masked: all 12 values zero
    assert frontend.present[frontend.times > 13.2, wrist].all()        # back as soon as samples are
    left = [i for i, f in enumerate(frontend.flags) if "device_left:watch" in f]
    joined = [i for i, f in enumerate(frontend.flags) if "device_joined:watch" in f]
    assert len(left) == 1 and 9.8 < frontend.times[left[0]] < 10.2
    assert 12.8 < frontend.times[joined[-1]] < 13.2
    assert all("device_gap:watch" in frontend.flags[i] for i in np.flatnonzero(away))
    _assert_round_trip(frontend)  # other devices unaffected, the watch right again after rejoining


def test_bad_samples_are_dropped_and_flagged(tmp_path):
    session = synthetic_session(12.0, seed=5)
    phone = session.streams["phone"]
    bad = np.arange(500, 520, 4)
    phone["acc"][bad[:2], 0] = np.nan
    phone["quat"][bad[2:4]] *= 3.0           # not a unit quaternion
    phone["acc"][bad[4], 1] = 1e4            # beyond any accelerometer
    recording = load_recording(_write(tmp_path, session))
    assert len(recording.stream("phone").dropped_t) == len(bad)
    frontend = to_model_input(recording, calibrate(recording))
    assert np.isfinite(frontend.imu).all()
    flagged = [i for i, f in enumerate(frontend.flags) if "bad_samples:phone" in f]
    assert 3 <= len(flagged) <= 2 * len(bad)
    _assert_round_trip(frontend)


def test_calibration_file_round_trip(tmp_path):
    session = synthetic_session(9.0, seed=6)
    recording = load_recording(_write(tmp_path, session))
    calibration = calibrate(recording)
    path = calibration.save(tmp_path / "calib.json")
    loaded = load_calibration(path)
    np.testing.assert_allclose(loaded.smpl2imu, calibration.smpl2imu)
    assert sorted(loaded.device2bone) == sorted(calibration.device2bone)
    # smpl2imu is the transpose of the reference device's mean orientation: orthonormal
    np.testing.assert_allclose(loaded.smpl2imu @ loaded.smpl2imu.T, np.eye(3), atol=1e-9)
    missing = Calibration(calibration.smpl2imu, {}, {})
    with pytest.raises(InputError, match="no entry for device"):
        to_model_input(recording, missing)


def test_bad_recordings_name_file_and_field(tmp_path):
    session = synthetic_session(6.0, seed=7)
    path = _write(tmp_path, session)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}

    def broken(**changes):
        out = dict(arrays)
        for key, value in changes.items():
            if value is None:
                out.pop(key)
            else:
                out[key] = value
        target = tmp_path / f"broken{len(list(tmp_path.glob('broken*')))}.npz"
        np.savez(target, **out)
        return target

    cases = [
        (broken(placement=None), "placement"),
        (broken(placement=np.array(["right_thigh", "right_thigh", "head"])), "placement"),
        (broken(placement=np.array(["right_thigh", "left_elbow", "head"])), "placement"),
        (broken(acc_unit=np.array("furlongs")), "acc_unit"),
        (broken(watch_quat=np.zeros((5, 3))), "watch_quat"),
        (broken(phone_t=None), "phone_t"),
        (broken(calib_tpose=np.array([5.0, 3.0])), "calib_tpose"),
    ]
    for target, field in cases:
        with pytest.raises(InputError) as info:
            load_recording(target)
        assert info.value.field == field and str(target) in str(info.value)
    csv_path = tmp_path / "bad.csv"
    csv_path.write_text("# acc_unit: g\ndevice,time,ax\nphone,0,1\n")
    with pytest.raises(InputError) as info:
        load_recording(csv_path)
    assert info.value.field == "header"
    recording = load_recording(path)
    with pytest.raises(InputError) as info:
        calibrate(recording, tpose_window=(100.0, 101.0))
    assert info.value.field == "calib_tpose"


def test_streaming_front_end_matches_the_batch_one(tmp_path):
    """Samples pushed one by one in arrival order give the batch path's frames, promptly."""
    session = synthetic_session(16.0, seed=8, outages={"watch": (9.0, 11.0)})
    session.streams["earbuds"]["quat"][200] = np.nan
    recording = load_recording(_write(tmp_path, session))
    calibration = calibrate(recording)
    batch = to_model_input(recording, calibration)
    live = StreamingFrontend(calibration, session.placement, clock_offset=session.clock_offset)
    arrivals = sorted((s["t"][i] - session.clock_offset[d], d, i) for d, s in session.streams.items()
                      for i in range(len(s["t"])))
    frames, lag = [], []
    for arrival, device, i in arrivals:
        s = session.streams[device]
        live.push(device, s["t"][i], s["acc"][i], s["quat"][i])
        for frame in live.frames():
            frames.append(frame)
            lag.append(arrival - frame[0])
    frames += live.frames(flush=True)
    assert len(frames) == len(batch.times)
    np.testing.assert_allclose([f[0] for f in frames], batch.times, atol=1e-9)
    np.testing.assert_allclose(np.stack([f[1] for f in frames]), batch.imu, atol=1e-6)
    for (_, _, flags), want in zip(frames[:-1], batch.flags[:-1]):  # the batch knows where streams end
        assert sorted(flags) == sorted(want)
    lag = np.array(lag)
    times = np.array([f[0] for f in frames[:len(lag)]])
    watch_gone = (times > 9.0) & (times < 11.0 + DEFAULT_MAX_GAP_S)
    # a frame interpolated across the dropped earbud sample waits one earbud period longer
    across_drop = np.array(["bad_samples:earbuds" in f[2] for f in frames[:len(lag)]])
    assert across_drop.sum() >= 1
    normal = ~watch_gone & ~across_drop
    assert lag[normal].max() <= 0.045               # all devices there: wait for the 25 Hz earbuds only
    assert lag[across_drop].max() <= 0.085
    assert lag[watch_gone].max() <= DEFAULT_MAX_GAP_S + 0.045
    with pytest.raises(InputError) as info:
        live.push("tablet", 1.0, [0, 0, 0], [0, 0, 0, 1])
    assert info.value.field == "device"
