"""Device recordings of a procedural motion, through the release-style front end and back.

Round-trip tolerances over the frames of a 6 s procedural walk (errors: geodesic angle of each
site's orientation, norm of each site's acceleration difference, against synthesize()'s model
input of the motion alone):
- with noise (0.05 m/s² acc, 0.2° orientation, ±2 ms jitter): orientation <= 1.0° mean and <= 2.5° max,
  acceleration <= 0.3 m/s² mean and <= 1.5 m/s² max (the max is a heel strike seen by the 25 Hz earbuds),
- without noise (only the resampling 30 fps -> device rate -> 30 fps): <= 0.3° / 0.15 m/s² mean.
"""

from __future__ import annotations

import numpy as np
import pytest

from mobileposer_export.synth.devices import DEFAULT_DEVICES, WORLD_FROM_BODY, DeviceSpec, record_devices
from mobileposer_export.synth.imu import synthesize
from mobileposer_export.synth.motion import generate
from reference_runtime.constants import ACC_SCALE, SITES
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import SITE_SLOTS
from reference_runtime.frontend.recording import calibrate, frame_times, load_recording, to_model_input
from reference_runtime.body.rotations import angle_between

WITH_NOISE = dict(ori_mean=1.0, ori_max=2.5, acc_mean=0.3, acc_max=1.5)
NOISE_FREE = dict(ori_mean=0.3, ori_max=2.0, acc_mean=0.15, acc_max=1.5)


@pytest.fixture(scope="module")
def walk():
    return generate("walk", 6.0, seed=3)


def _round_trip(tmp_path, motion, **kwargs):
    recording = record_devices(motion, **kwargs)
    loaded = load_recording(recording.save(tmp_path / "rec.npz"))
    calibration = calibrate(loaded)
    return recording, calibration, to_model_input(loaded, calibration, recording.motion_times())


def _site_errors(model_input: np.ndarray, truth: np.ndarray, site: int):
    ori = model_input[:, SITE_SLOTS[site, 3:]].reshape(-1, 3, 3)
    true_ori = truth[:, SITE_SLOTS[site, 3:]].reshape(-1, 3, 3)
    acc_error = (model_input[:, SITE_SLOTS[site, :3]].astype(np.float64) - truth[:, SITE_SLOTS[site, :3]]) * ACC_SCALE
    return np.degrees(angle_between(ori, true_ori)), np.linalg.norm(acc_error, axis=1)


@pytest.mark.parametrize("noise,bounds", [(True, WITH_NOISE), (False, NOISE_FREE)])
def test_round_trip_matches_the_synthesised_input(tmp_path, walk, noise, bounds):
    recording, _, out = _round_trip(tmp_path, walk, seed=0, noise=noise)
    truth = synthesize(walk.pose, walk.tran, walk.skeleton)["imu"]
    assert out.imu.shape == truth.shape == (walk.frames, 60)
    worn = {SITES.index(site) for site in recording.placement.values()}
    assert out.present[:, sorted(worn)].all() and not any(out.flags)
    for name, site in recording.placement.items():
        ori_err, acc_err = _site_errors(out.imu, truth, SITES.index(site))
        assert ori_err.mean() <= bounds["ori_mean"] and ori_err.max() <= bounds["ori_max"], (name, ori_err.mean(), ori_err.max())
        assert acc_err.mean() <= bounds["acc_mean"] and acc_err.max() <= bounds["acc_max"], (name, acc_err.mean(), acc_err.max())
    for site in set(range(len(SITES))) - worn:
        assert not out.imu[:, SITE_SLOTS[site]].any()


def test_calibration_recovers_the_world_frame_and_the_mounts(tmp_path, walk):
    _, calibration, _ = _round_trip(tmp_path, walk, seed=0, noise=False)
    np.testing.assert_allclose(calibration.smpl2imu, WORLD_FROM_BODY.T, atol=1e-9)
    for d in DEFAULT_DEVICES:
        np.testing.assert_allclose(calibration.device2bone[d.name], d.mount, atol=1e-9)
        np.testing.assert_allclose(calibration.acc_offset[d.name], [0.0, 9.80665, 0.0], atol=1e-9)


def test_motion_frames_sit_on_the_front_end_grid(tmp_path, walk):
    recording = record_devices(walk, seed=1)
    loaded = load_recording(recording.save(tmp_path / "rec.npz"))
    times = recording.motion_times()
    np.testing.assert_allclose(frame_times(loaded, times[0], times[-1]), times, atol=1e-12)
    # device clocks are offset from the common one; the file carries the offsets
    for d in DEFAULT_DEVICES:
        np.testing.assert_allclose(loaded.stream(d.name).t, recording.streams[d.name]["t"] - d.clock_offset_s)
        rate = 1.0 / np.median(np.diff(recording.streams[d.name]["t"]))
        assert abs(rate - d.rate_hz) < 0.5


def test_same_seed_same_recording(walk):
    a, b, c = record_devices(walk, seed=5), record_devices(walk, seed=5), record_devices(walk, seed=6)
    for name in a.streams:
        for key in ("t", "acc", "quat"):
            np.testing.assert_array_equal(a.streams[name][key], b.streams[name][key])
        assert not np.array_equal(a.streams[name]["acc"], c.streams[name]["acc"])
    assert (a.calib_reference, a.calib_tpose, a.motion_start) == (b.calib_reference, b.calib_tpose, b.motion_start)


def test_bad_device_lists_are_refused(walk):
    with pytest.raises(InputError, match="unknown site"):
        record_devices(walk, devices=(DeviceSpec("phone", "left_knee", 60.0, 0.0, (0, 0, 0)),))
    with pytest.raises(InputError, match="unique"):
        record_devices(walk, devices=DEFAULT_DEVICES + (DeviceSpec("ring", "head", 60.0, 0.0, (0, 0, 0)),))
    with pytest.raises(InputError, match="reference"):
        record_devices(walk, devices=DEFAULT_DEVICES[1:])
