"""Inputs that used to pass silently wrong, or fail with a misleading message (issue 13, items 5 and 6).

Bad recordings are made from the project's own device recorder (synth.devices.record_devices) with one
realistic mistake each; every one must be refused with a message naming the file, the field and the
real problem, before calibration can report something else.
"""

from __future__ import annotations

import numpy as np
import pytest

from mobileposer_export.cli import main as mpx_main
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from mobileposer_export.synth.devices import STANDARD_GRAVITY, record_devices
from mobileposer_export.synth.motion import generate
from reference_runtime.cli import main as runtime_main
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import SITE_SLOTS
from reference_runtime.frontend.recording import calibrate, load_recording, save_recording_csv, save_recording_npz
from reference_runtime.io.files import load_imu_sequence

from test_robustness import assert_input_error, run_cli

SEQUENCE = GOLDEN_DIR / "sequences" / "squat_rp.npz"


@pytest.fixture(scope="module")
def recorded():
    return record_devices(generate("walk", 6.0, seed=3), seed=0)


def _save(tmp_path, rec, name, fmt="csv", acc_unit="m/s2", streams=None, clock_offset=None):
    save = save_recording_csv if fmt == "csv" else save_recording_npz
    return save(tmp_path / f"{name}.{fmt}", streams or rec.streams, rec.placement, acc_unit, "world",
                clock_offset=rec.clock_offset if clock_offset is None else clock_offset,
                calib_reference=rec.calib_reference, calib_tpose=rec.calib_tpose)


def _changed(rec, device, key, fn):
    streams = {d: dict(s) for d, s in rec.streams.items()}
    streams[device][key] = fn(np.array(streams[device][key]))
    return streams


def _refusal(path) -> InputError:
    """The error loading and calibrating `path` gives (what `replay --recording` runs first)."""
    with pytest.raises(InputError) as info:
        calibrate(load_recording(path))
    assert str(path) in str(info.value)
    return info.value


# ----- item 5: bad CSV recordings name their real problem -----

def test_csv_with_doubled_quaternions_names_the_norm(tmp_path, recorded):
    streams = {d: {**s, "quat": s["quat"] * 2.0} for d, s in recorded.streams.items()}
    error = _refusal(_save(tmp_path, recorded, "double", streams=streams))
    assert error.field == "qx,qy,qz,qw"
    assert "unit quaternions" in error.problem and "median norm of 2.000" in error.problem
    assert any(f"device {name!r}" in error.problem for name in recorded.streams)


def test_csv_with_zero_quaternions_names_the_first_row(tmp_path, recorded):
    path = _save(tmp_path, recorded, "zero", streams=_changed(recorded, "watch", "quat", np.zeros_like))
    error = _refusal(path)
    assert error.field == "qx,qy,qz,qw"
    assert "zero quaternion" in error.problem and "watch" in error.problem
    first = next(n for n, line in enumerate(path.read_text().splitlines(), start=1) if line.startswith("watch,"))
    assert f"line {first}" in error.problem


def test_csv_with_millisecond_timestamps_says_so(tmp_path, recorded):
    streams = {d: {**s, "t": s["t"] * 1000.0} for d, s in recorded.streams.items()}
    offsets = {d: v * 1000.0 for d, v in recorded.clock_offset.items()}
    error = _refusal(_save(tmp_path, recorded, "ms", streams=streams, clock_offset=offsets))
    assert error.field == "t" and "timestamps look like milliseconds" in error.problem
    steps = {"phone": "16.7 instead of about 0.0167 s", "watch": "16.7 instead of about 0.0167 s",
             "earbuds": "40 instead of about 0.04 s"}   # 60 Hz and 25 Hz
    assert any(f"device {name!r}" in error.problem and f"median step {step}" in error.problem
               for name, step in steps.items()), error.problem


def test_a_calibration_period_left_without_good_samples_says_why(tmp_path, recorded):
    """Zero quaternions only during the T-pose: single bad samples are dropped, and calibration says so."""
    def zero_in_tpose(quat):
        t = recorded.streams["watch"]["t"] - recorded.clock_offset["watch"]
        quat[(t >= recorded.calib_tpose[0] - 0.1) & (t <= recorded.calib_tpose[1] + 0.1)] = 0.0
        return quat
    error = _refusal(_save(tmp_path, recorded, "tpose", streams=_changed(recorded, "watch", "quat", zero_in_tpose)))
    assert error.field == "calib_tpose" and "device 'watch'" in error.problem
    t = recorded.streams["watch"]["t"] - recorded.clock_offset["watch"]
    inside = int(np.sum((t >= recorded.calib_tpose[0]) & (t <= recorded.calib_tpose[1])))
    assert f"({inside} there were dropped" in error.problem and "non-unit quaternion" in error.problem


# ----- item 6: silently wrong, exit 0 -----

def test_complex_model_input_is_refused(tmp_path):
    with np.load(SEQUENCE) as data:
        imu = data["imu"]
    path = tmp_path / "complex.npz"
    np.savez(path, imu=imu.astype(np.complex64) + 1j)
    with pytest.raises(InputError) as info:
        load_imu_sequence(path)
    assert info.value.field == "imu" and "complex64" in info.value.problem


def test_complex_recording_arrays_are_refused(tmp_path, recorded):
    with np.load(_save(tmp_path, recorded, "good", "npz")) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["watch_acc"] = arrays["watch_acc"] + 0.5j
    path = tmp_path / "complex.npz"
    np.savez(path, **arrays)
    error = _refusal(path)
    assert error.field == "watch_acc" and "complex128" in error.problem


def test_a_clock_jumping_back_is_refused_not_sorted(tmp_path, recorded):
    jump_at = 300

    def back(t):
        t[jump_at:] -= 3.0
        return t
    error = _refusal(_save(tmp_path, recorded, "jump", "npz", streams=_changed(recorded, "watch", "t", back)))
    assert error.field == "watch_t"
    assert f"index {jump_at}" in error.problem and "back" in error.problem and "2.98" in error.problem


def test_a_clock_jumping_back_in_a_csv_is_refused(tmp_path, recorded):
    """Rows in arrival order, the watch's clock 3 s back from its 301st sample on."""
    path = _save(tmp_path, recorded, "jump")
    lines = path.read_text().splitlines()
    watch = [n for n, line in enumerate(lines) if line.startswith("watch,")]
    for n in watch[300:]:
        name, t, *rest = lines[n].split(",")
        lines[n] = ",".join([name, repr(float(t) - 3.0), *rest])
    path.write_text("\n".join(lines) + "\n")
    jumped = watch[300] + 1  # 1-based line number
    error = _refusal(path)
    assert error.field == "t" and "device 'watch'" in error.problem and "back 2.98" in error.problem
    assert f"line {jumped}" in error.problem


def test_repeated_timestamps_are_refused(tmp_path, recorded):
    def repeat(t):
        t[201] = t[200]
        return t
    error = _refusal(_save(tmp_path, recorded, "dup", "npz", streams=_changed(recorded, "earbuds", "t", repeat)))
    assert error.field == "earbuds_t" and "index 201" in error.problem and "repeat" in error.problem


def test_metres_per_second_squared_labelled_g_is_refused(tmp_path, recorded):
    error = _refusal(_save(tmp_path, recorded, "as_g", "npz", acc_unit="g"))
    assert error.field == "acc_unit" and "look like m/s2" in error.problem


def test_g_labelled_metres_per_second_squared_is_refused(tmp_path, recorded):
    streams = {d: {**s, "acc": s["acc"] / STANDARD_GRAVITY} for d, s in recorded.streams.items()}
    error = _refusal(_save(tmp_path, recorded, "as_ms2", streams=streams))
    assert error.field == "acc_unit" and "look like g" in error.problem


def test_the_golden_recording_is_still_accepted():
    recording = load_recording(GOLDEN_DIR / "sequences" / "raw_walk_recording.npz")
    calibrate(recording)


# ----- NaN frames: one behaviour for mpx replay and the runtime -----

@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    from mobileposer_export.defaults import resolve_checkpoint, resolve_skeleton_for
    from mobileposer_export.export.pipeline import export_artifacts

    if not DEMO_CHECKPOINT.is_file() or not SEQUENCE.is_file():
        pytest.skip("the demo checkpoint or the golden sequences are missing")
    checkpoint = resolve_checkpoint(DEMO_CHECKPOINT)
    out = tmp_path_factory.mktemp("nan") / "export"
    export_artifacts(checkpoint, resolve_skeleton_for(checkpoint), out, modes=("stream",), formats=("onnx",),
                     precisions=("fp32",), progress=False)
    return out / "stream_fp32.onnx"


def test_nan_frames_get_one_behaviour_in_both_replays(tmp_path, artifact):
    with np.load(SEQUENCE) as data:
        imu = data["imu"][:40].copy()
    imu[25, SITE_SLOTS[3, 2]] = np.nan     # right thigh acceleration
    source = tmp_path / "nan.npz"
    np.savez(source, imu=imu)
    clis = {"mpx": (mpx_main, tmp_path / "mpx.npz"), "runtime": (runtime_main, tmp_path / "runtime.npz")}
    for entry, out in clis.values():        # default: refused, naming the first bad value
        code, err = run_cli(["replay", source, "--artifact", artifact, "--out", out], entry)
        assert_input_error(code, err, source, "imu")
        assert "(25, 11)" in err and not out.exists()
    outputs = {}
    for name, (entry, out) in clis.items():  # --nan hold: the runtime's fault rule, flagged
        code, err = run_cli(["replay", source, "--artifact", artifact, "--out", out, "--nan", "hold"], entry)
        assert code == 0, err
        with np.load(out) as data:
            outputs[name] = {k: data[k] for k in data.files}
    for name, out in outputs.items():
        assert [i for i, f in enumerate(out["flags"]) if f] == [25], name
        assert out["flags"][25] == "held:right_thigh" and np.isfinite(out["pose"]).all()
    np.testing.assert_allclose(outputs["mpx"]["tran"], outputs["runtime"]["tran"], atol=1e-5)
    code, err = run_cli(["replay", source, "--artifact", artifact, "--out", tmp_path / "x.npz", "--nan", "drop"])
    assert code == 2 and "--nan" in err


def test_float64_input_beyond_float32_is_refused_like_inf(tmp_path):
    """A finite float64 value too large for float32 became Inf in the cast and slipped past --nan refuse
    (masked, with numpy's overflow warning); it is refused naming the first such value."""
    with np.load(SEQUENCE) as data:
        imu = data["imu"][:20].astype(np.float64)
    imu[7, 3] = 1e300
    path = tmp_path / "huge.npz"
    np.savez(path, imu=imu)
    with pytest.raises(InputError) as info:
        load_imu_sequence(path)
    assert info.value.field == "imu" and "(7, 3)" in info.value.problem and "float32" in info.value.problem
    held = load_imu_sequence(path, finite=False)  # --nan hold: the guard holds it as it holds an Inf
    assert np.isinf(held[7, 3]) and np.isfinite(np.delete(held.reshape(-1), 7 * 60 + 3)).all()


def test_the_runner_api_names_bad_sequences_and_timestamps(artifact):
    from reference_runtime.runner import Runner

    runner = Runner(artifact)
    with np.load(SEQUENCE) as data:
        imu = data["imu"][:5]
    cases = [(lambda: runner.run(imu[:0]), "imu"),
             (lambda: runner.run(imu, timestamps=["a"] * 5), "timestamps"),
             (lambda: runner.run(imu, timestamps=[0, 1, np.nan, 3, 4]), "timestamps"),
             (lambda: runner.step(imu[0], timestamp="abc"), "timestamp"),
             (lambda: runner.step(imu[0], timestamp=float("nan")), "timestamp")]
    for call, field in cases:
        with pytest.raises(InputError) as info:
            call()
        assert info.value.field == field, info.value
