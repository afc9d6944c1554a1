"""The onnxruntime Runner: parity with the torch reference, the card-driven state loop, faults, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import onnx
import pytest

from reference_runtime.constants import (
    COMBOS, IMU_DIM, N_JOINTS, OUTPUT_INDEX, REDUCED_JOINTS, SMPL_PARENTS, site_mask,
)
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import (
    HOLD_LIMIT_FRAMES, MAX_FILL_FRAMES, RESET_AFTER_EMPTY_FRAMES, SITE_SLOTS, interpolate_frames,
)
from reference_runtime.backends.results import split_flags
from reference_runtime.body.rotations import axis_angle_to_matrix, forward_kinematics
from reference_runtime.artifacts.card import resolve_artifact
from reference_runtime.runner import Runner

from test_runtime_support import REPO

PARITY_FRAMES = 300
TOLERANCE = 1e-5
# A pose entry is a local rotation, parent^T child, of Gram-Schmidt-decoded r6d (a, b). The decode
# amplifies an r6d error e to about kappa * e with kappa = 1/|a| + 1/(|b| sin(a, b)) per joint
# (plus the parent's). The random-weight fixture gives short, sometimes nearly parallel r6d
# vectors (kappa up to ~5000), so onnxruntime's and torch's LSTM rounding (~1e-8) can reach 6e-5 in
# a pose entry. The test therefore holds the pose to TOLERANCE where kappa < WELL_CONDITIONED and
# everywhere to kappa * R6D_TOLERANCE: the r6d behind it agrees to 2e-7, far inside 1e-5.
WELL_CONDITIONED = 100.0
R6D_TOLERANCE = 2e-7


@pytest.fixture(scope="session")
def runners(export_dir):
    return {mode: Runner(export_dir, mode=mode, threads=1) for mode in ("stream", "compat")}


def motion_sequence(frames: int, combo: str = "lw_rp_h", seed: int = 0) -> np.ndarray:
    """Smooth, varied model input: every site swings about its own axis, with some acceleration."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 30.0
    axes = rng.normal(size=(5, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angle = 0.8 * np.sin(2 * np.pi * rng.uniform(0.4, 1.2, 5) * t[:, None] + rng.uniform(0, 6, 5))
    ori = axis_angle_to_matrix(angle[..., None] * axes)
    acc = 2.0 * np.sin(2 * np.pi * 0.7 * t[:, None, None] + rng.uniform(0, 6, (1, 5, 3)))
    x = np.concatenate([(acc / 30.0).reshape(frames, 15), ori.reshape(frames, 45)], axis=1)
    return (x * site_mask(COMBOS[combo])).astype(np.float32)


def decode_amplification(r6d: np.ndarray) -> np.ndarray:
    """(T, 96) reduced r6d -> (T, 24): how much each joint's local rotation amplifies an r6d error."""
    pairs = r6d.reshape(len(r6d), len(REDUCED_JOINTS), 2, 3).astype(np.float64)
    a, b = pairs[:, :, 0], pairs[:, :, 1]
    norm_a, norm_b = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    sin = np.linalg.norm(np.cross(a, b), axis=-1) / (norm_a * norm_b)
    per_reduced = 1 / norm_a + 1 / (norm_b * sin)
    kappa = np.zeros((len(r6d), N_JOINTS))  # ignored joints are exact identities
    for j in REDUCED_JOINTS:
        kappa[:, j] = per_reduced[:, REDUCED_JOINTS.index(j)]
        if SMPL_PARENTS[j] >= 0:
            kappa[:, j] += per_reduced[:, REDUCED_JOINTS.index(SMPL_PARENTS[j])]
    return kappa


@pytest.mark.parametrize("mode", ["stream", "compat"])
def test_matches_torch_reference(runners, release_checkpoint, release_skeleton, mode):
    from mobileposer_export.model.torch_backend import TorchReference

    class CapturingReference(TorchReference):
        """The reference itself, also keeping the pose network's r6d at the output frame."""

        def _networks(self, window):
            out = super()._networks(window)
            self.r6d.append(out[1][OUTPUT_INDEX].numpy().copy())
            return out

    imu = motion_sequence(PARITY_FRAMES)
    runner = runners[mode]
    assert runner.skeleton.same_as(release_skeleton)
    expected = CapturingReference(release_checkpoint.build_model(), release_skeleton, mode)
    expected.r6d = []
    got = runner.run(imu)
    ref = [expected.step(frame) for frame in imu]
    for key in ("joints", "tran", "contact_logits", "joint_velocity"):
        want = np.stack([getattr(r, key) for r in ref])
        np.testing.assert_allclose(got[key], want, rtol=0, atol=TOLERANCE, err_msg=key)
    pose_error = np.abs(got["pose"] - np.stack([r.pose for r in ref])).max(axis=(2, 3))
    kappa = decode_amplification(np.stack(expected.r6d))
    stable = kappa < WELL_CONDITIONED
    assert stable.mean() > 0.3
    assert pose_error[stable].max() <= TOLERANCE
    assert np.all(pose_error <= np.maximum(kappa * R6D_TOLERANCE, 1e-7))
    np.testing.assert_array_equal(got["frame_index"], np.maximum(0, np.arange(PARITY_FRAMES) - 4))  # facts page: frame i - 4
    assert set(got["flags"]) == {""}
    assert np.abs(np.diff(got["tran"], axis=0)).max() > 1e-4  # the translation loop really runs


def test_global_joints_and_contact_probabilities(runners):
    runner = runners["stream"]
    out = runner.run(motion_sequence(40, "rw_lp"))
    _, positions = forward_kinematics(out["pose"].astype(np.float64), runner.skeleton.rest_joints,
                                      root_position=out["tran"].astype(np.float64))
    np.testing.assert_allclose(out["global_joints"], positions, atol=1e-5)
    np.testing.assert_allclose(out["contact_prob"], 1 / (1 + np.exp(-out["contact_logits"].astype(np.float64))),
                               atol=1e-6)
    result = runner.step(motion_sequence(1)[0])
    assert set(result.timings) == {"frontend", "network", "translation", "physics", "total"}
    assert result.timings["total"] >= result.timings["network"] > 0


def test_ort_format_artifact_runs_the_same(export_dir, runners):
    """The ORT Mobile (.ort) form of the stream graph, loaded as a file, agrees with the .onnx one."""
    ort_path = export_dir / "stream_fp32.ort"
    imu = motion_sequence(30, "lw_lp", seed=2)
    got = Runner(ort_path, mode="stream").run(imu)
    want = runners["stream"].run(imu)
    for key in ("joints", "tran", "contact_logits"):
        np.testing.assert_allclose(got[key], want[key], rtol=0, atol=TOLERANCE, err_msg=key)


def test_reset_restores_the_card_states(runners):
    runner = runners["compat"]
    imu = motion_sequence(30, "lp_h", seed=3)
    first = runner.run(imu)
    runner.step(imu[0])
    second = runner.run(imu)
    for key in ("pose", "tran", "joints"):
        np.testing.assert_array_equal(first[key], second[key])


def test_nonfinite_site_is_held_and_never_reaches_the_state(runners):
    runner = runners["stream"]
    imu = motion_sequence(80, seed=5)
    bad = imu.copy()
    bad[30, SITE_SLOTS[3, 0]] = np.nan      # right thigh acc
    bad[31, SITE_SLOTS[0, 5]] = np.inf      # left wrist orientation
    bad[32, SITE_SLOTS[4, 1]] = 1e6         # head acc, beyond any sensor
    held = imu.copy()
    held[30, SITE_SLOTS[3]] = imu[29, SITE_SLOTS[3]]
    held[31, SITE_SLOTS[0]] = imu[30, SITE_SLOTS[0]]
    held[32, SITE_SLOTS[4]] = imu[31, SITE_SLOTS[4]]
    got, want = runner.run(bad), runner.run(held)
    for key in ("pose", "tran", "joints", "contact_logits"):
        np.testing.assert_array_equal(got[key], want[key])
    flags = split_flags(got["flags"])
    assert flags[30] == ["held:right_thigh"] and flags[31] == ["held:left_wrist"] and flags[32] == ["held:head"]
    assert not any(flags[i] for i in range(80) if i not in (30, 31, 32))


def test_a_site_bad_for_long_is_masked(runners):
    runner = runners["compat"]
    imu = motion_sequence(60, seed=6)
    bad = imu.copy()
    bad[10:50, SITE_SLOTS[4, 3]] = np.nan
    flags = split_flags(runner.run(bad)["flags"])
    assert all(flags[i] == ["held:head"] for i in range(10, 10 + HOLD_LIMIT_FRAMES))
    assert all(flags[i] == ["masked:head"] for i in range(10 + HOLD_LIMIT_FRAMES, 50))
    assert not flags[50]


def test_nonfinite_output_keeps_the_previous_state(runners):
    """Bypassing the input guard, a NaN frame makes the graph output NaN: the state is not swapped in."""
    runner = runners["stream"]
    imu = motion_sequence(20, seed=7)
    runner.reset()
    for frame in imu[:10]:
        runner.step(frame)
    before = {k: v.copy() for k, v in runner.backend._states[runner.backend._current].items()}
    assert runner.backend.step(np.full(IMU_DIM, np.nan, dtype=np.float32)) is None
    for k, v in runner.backend._states[runner.backend._current].items():
        np.testing.assert_array_equal(v, before[k])
    rest = [runner.step(frame) for frame in imu[10:]]
    clean = runner.run(imu)
    np.testing.assert_array_equal(np.stack([r.tran for r in rest]), clean["tran"][10:])


def test_short_gap_is_interpolated(runners):
    runner = runners["stream"]
    imu = motion_sequence(60, seed=8)
    times = np.arange(60) / 30.0
    times[40:] += 3 / 30.0                   # three frames missing before frame 40
    got = runner.run(imu, timestamps=times)
    flags = split_flags(got["flags"])
    assert flags[40] == ["gap_filled:3"] and not any(flags[i] for i in range(60) if i != 40)
    filled = np.concatenate([imu[:40], interpolate_frames(imu[39], imu[40], 3), imu[40:]])
    want = runner.run(filled)
    keep = np.r_[0:40, 43:63]
    np.testing.assert_array_equal(got["tran"], want["tran"][keep])
    np.testing.assert_array_equal(got["pose"], want["pose"][keep])


def test_interpolated_frames_follow_a_constant_rotation_rate():
    before, after = np.zeros(IMU_DIM, np.float32), np.zeros(IMU_DIM, np.float32)
    before[SITE_SLOTS[2, 3:]] = np.eye(3).reshape(9)
    after[SITE_SLOTS[2, 3:]] = axis_angle_to_matrix(np.array([0.0, 0.8, 0.0])).reshape(9)
    after[SITE_SLOTS[2, :3]] = [0.4, 0.0, -0.4]
    frames = interpolate_frames(before, after, 3)
    want = axis_angle_to_matrix(np.array([[0.0, 0.2 * k, 0.0] for k in (1, 2, 3)])).reshape(3, 9)
    np.testing.assert_allclose(frames[:, SITE_SLOTS[2, 3:]], want, atol=1e-6)
    np.testing.assert_allclose(frames[:, SITE_SLOTS[2, 0]], [0.1, 0.2, 0.3], atol=1e-6)


def test_long_gap_resets_the_state(runners):
    runner = runners["compat"]
    imu = motion_sequence(70, seed=9)
    times = np.arange(70) / 30.0
    times[35:] += (MAX_FILL_FRAMES + 5) / 30.0
    got = runner.run(imu, timestamps=times)
    assert split_flags(got["flags"])[35] == ["gap_reset"]
    fresh = runner.run(imu[35:])
    np.testing.assert_array_equal(got["tran"][35:], fresh["tran"])
    np.testing.assert_array_equal(got["pose"][35:], fresh["pose"])


def test_no_devices_for_long_resets_when_one_returns(runners):
    runner = runners["stream"]
    imu = motion_sequence(70, seed=10)
    imu[20:20 + RESET_AFTER_EMPTY_FRAMES] = 0.0
    resume = 20 + RESET_AFTER_EMPTY_FRAMES
    got = runner.run(imu)
    flags = split_flags(got["flags"])
    assert all(flags[i] == ["no_devices"] for i in range(20, resume)) and flags[resume] == ["gap_reset"]
    np.testing.assert_array_equal(got["tran"][resume:], runner.run(imu[resume:])["tran"])


def test_wrong_shapes_and_dtypes_are_input_errors(runners):
    runner = runners["stream"]
    for frame in (np.zeros(59, np.float32), np.zeros((2, 60), np.float32), np.array(["x"] * 60)):
        with pytest.raises(InputError) as info:
            runner.step(frame)
        assert info.value.field == "frame"
    with pytest.raises(InputError) as info:
        runner.run(np.zeros((10, 59), np.float32))
    assert info.value.field == "imu"
    with pytest.raises(InputError) as info:
        runner.run(np.zeros((10, 60), np.float32), timestamps=np.arange(9))
    assert info.value.field == "timestamps"


def test_artifact_resolution_and_its_errors(export_dir, tmp_path):
    manifest = json.loads((export_dir / "manifest.json").read_text())
    ref = resolve_artifact(export_dir, "compat")
    assert ref.path.name == "compat_fp32.onnx" and ref.mode == "compat"
    assert resolve_artifact(export_dir / "manifest.json").path.name == "stream_fp32.onnx"
    with pytest.raises(InputError, match="no onnx/ort artifact"):
        resolve_artifact(export_dir, "stream", precision="int3")
    with pytest.raises(InputError, match="not found"):
        resolve_artifact(tmp_path / "nothing.onnx")
    # a manifest whose checksum does not match its file
    broken = tmp_path / "broken"
    broken.mkdir()
    entry = next(e for e in manifest["artifacts"] if e["mode"] == "stream" and e["format"] == "onnx"
                 and e["precision"] == "fp32")
    (broken / entry["path"]).write_bytes((export_dir / entry["path"]).read_bytes()[:-10])
    (broken / "manifest.json").write_text(json.dumps({"artifacts": [entry]}))
    with pytest.raises(InputError) as info:
        resolve_artifact(broken)
    assert "sha256" in info.value.field
    # a graph with no card, and one whose card disagrees with the runtime's facts
    model = onnx.load(str(export_dir / entry["path"]))
    card = json.loads(next(p.value for p in model.metadata_props if p.key == "model_card"))
    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "no_card.onnx"))
    with pytest.raises(InputError, match="not a mobileposer-export step graph"):
        Runner(tmp_path / "no_card.onnx")
    prop = model.metadata_props.add()
    prop.key, prop.value = "model_card", json.dumps({**card, "fps": 60})
    onnx.save(model, str(tmp_path / "fps60.onnx"))
    with pytest.raises(InputError) as info:
        Runner(tmp_path / "fps60.onnx")
    assert info.value.field == "model_card.fps"
    with pytest.raises(InputError) as info:
        Runner(export_dir / entry["path"], mode="compat")
    assert info.value.field == "model_card.mode"


TORCH_FREE = textwrap.dedent("""
    import sys
    sys.modules["torch"] = None          # any import of torch now fails
    import numpy as np
    from reference_runtime.cli import main
    from reference_runtime.runner import Runner
    from reference_runtime.frontend import recording as frontend
    from reference_runtime.frontend import faults  # noqa: F401
    from reference_runtime.physics import optimizer  # noqa: F401  (what --physics loads)
    export_dir, inp, out = sys.argv[1:4]
    runner = Runner(export_dir, mode="compat")
    imu = np.load(inp)["imu"]
    direct = runner.run(imu)
    np.savez(out + ".direct.npz", tran=direct["tran"], pose=direct["pose"])
    assert "mobileposer_export" not in sys.modules and sys.modules["torch"] is None
    main(["replay", inp, "--artifact", export_dir, "--mode", "compat", "--out", out, "--json", "--nan", "hold"])
""")


def test_runtime_runs_with_torch_unimportable(export_dir, tmp_path):
    imu = motion_sequence(60, "rp_h", seed=11)
    imu[25, SITE_SLOTS[3, 2]] = np.nan
    np.savez(tmp_path / "in.npz", imu=imu)
    out = tmp_path / "out.npz"
    done = subprocess.run([sys.executable, "-c", TORCH_FREE, str(export_dir), str(tmp_path / "in.npz"), str(out)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["frames"] == 60 and summary["flag_counts"] == {"held": 1}
    with np.load(out) as data:
        assert set(data.files) == {"pose", "joints", "tran", "contact_logits", "frame_index", "flags"}
        assert data["flags"][25] == "held:right_thigh"
        with np.load(str(out) + ".direct.npz") as direct:
            np.testing.assert_array_equal(data["tran"], direct["tran"])
            np.testing.assert_array_equal(data["pose"], direct["pose"])
        assert np.isfinite(data["pose"]).all()


def _cli(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "reference_runtime", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def test_cli_bad_input_is_one_line_and_exit_2(export_dir, tmp_path):
    np.savez(tmp_path / "wrong.npz", imu=np.zeros((5, 59), np.float32))
    np.savez(tmp_path / "nokey.npz", frames=np.zeros((5, 60), np.float32))
    cases = [
        ((tmp_path / "wrong.npz", "--artifact", export_dir, "--out", tmp_path / "o.npz"), "wrong.npz", "'imu'"),
        ((tmp_path / "nokey.npz", "--artifact", export_dir, "--out", tmp_path / "o.npz"), "nokey.npz", "'imu'"),
        ((tmp_path / "nokey.npz", "--artifact", tmp_path / "none.onnx", "--out", tmp_path / "o.npz"), "none.onnx",
         "not found"),
        (("--recording", tmp_path / "missing.csv", "--artifact", export_dir, "--out", tmp_path / "o.npz"),
         "missing.csv", "not found"),
    ]
    for args, name, text in cases:
        done = _cli("replay", *args)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and name in lines[0] and text in lines[0], lines
    assert not (tmp_path / "o.npz").exists()


def test_cli_replays_a_recording_through_the_front_end(export_dir, runners, tmp_path, capsys):
    from reference_runtime.cli import main
    from reference_runtime.frontend.recording import load_calibration, save_recording_csv

    from test_runtime_support import REFERENCE, TPOSE, synthetic_session

    session = synthetic_session(9.0, seed=12, outages={"earbuds": (7.0, 7.6)})
    rec = save_recording_csv(tmp_path / "rec.csv", session.streams, session.placement, "m/s2",
                             clock_offset=session.clock_offset)
    out, model_input, calib = tmp_path / "out.npz", tmp_path / "input.npz", tmp_path / "calib.json"
    args = ["replay", "--recording", str(rec), "--artifact", str(export_dir), "--mode", "stream", "--out", str(out),
            "--calib-reference", f"{REFERENCE[0]}:{REFERENCE[1]}:{REFERENCE[2]}", "--calib-tpose",
            f"{TPOSE[0]}:{TPOSE[1]}", "--save-input", str(model_input), "--save-calibration", str(calib), "--json"]
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["flag_counts"]["device_left"] >= 1 and summary["flag_counts"]["device_gap"] > 0
    with np.load(out) as data, np.load(model_input) as given:
        assert len(data["pose"]) == len(given["imu"]) == summary["frames"]
        direct = runners["stream"].run(given["imu"])
        np.testing.assert_array_equal(data["tran"], direct["tran"])
        assert any("device_left:earbuds" in f for f in data["flags"])
    assert set(load_calibration(calib).device2bone) == set(session.streams)
    # the same replay with the saved calibration instead of the periods
    with pytest.raises(SystemExit):
        main(["replay", "--recording", str(rec), "--artifact", str(export_dir), "--out", str(tmp_path / "again.npz"),
              "--calibration", str(calib), "--json"])
    capsys.readouterr()
    with np.load(out) as first, np.load(tmp_path / "again.npz") as again:
        np.testing.assert_array_equal(first["tran"], again["tran"])
    with pytest.raises(SystemExit) as exit_info:
        main(["replay", "--recording", str(rec), "--artifact", str(export_dir), "--out", str(tmp_path / "x.npz")])
    assert exit_info.value.code == 2 and "calib_reference" in capsys.readouterr().err


def test_cli_estimates_clock_offsets_with_sync(export_dir, tmp_path, capsys):
    from reference_runtime.cli import main
    from reference_runtime.frontend.recording import save_recording_npz

    from test_runtime_support import REFERENCE, TPOSE, synthetic_session

    session = synthetic_session(8.0, seed=14, jump_at=2.75)
    rec = save_recording_npz(tmp_path / "rec.npz", session.streams, session.placement, calib_reference=REFERENCE,
                             calib_tpose=TPOSE)  # clock offsets unknown to the file
    with pytest.raises(SystemExit) as exit_info:
        main(["replay", "--recording", str(rec), "--artifact", str(export_dir), "--out", str(tmp_path / "o.npz"),
              "--sync", "2.5:3.0", "--json"])
    assert exit_info.value.code == 0
    offsets = json.loads(capsys.readouterr().out)["estimated_clock_offsets_s"]
    for name, offset in session.clock_offset.items():
        assert abs(offsets[name] - offset) <= 0.002


def test_physics_refines_the_network_output(export_dir, runners):
    """--physics runs the physics helper's optimizer on each frame; a fallback frame keeps the network pose."""
    imu = motion_sequence(30, seed=13)
    plain = runners["stream"].run(imu)
    refined = Runner(export_dir, mode="stream", physics=True).run(imu)
    for key in ("pose", "tran", "global_joints"):
        assert np.isfinite(refined[key]).all()
    fallback = np.array(["physics_fallback" in f for f in split_flags(refined["flags"])])
    np.testing.assert_array_equal(refined["pose"][fallback], plain["pose"][fallback])
    solved = ~fallback
    solved[0] = False  # the first frame initialises the body from the network pose
    assert solved.any()
    assert np.abs(refined["pose"][solved] - plain["pose"][solved]).max() > 1e-4
    _, positions = forward_kinematics(refined["pose"].astype(np.float64), runners["stream"].skeleton.rest_joints,
                                      root_position=refined["tran"].astype(np.float64))
    np.testing.assert_allclose(refined["global_joints"], positions, atol=1e-4)


def test_physics_keeps_blas_on_one_thread_at_any_runner_thread_count(demo_export):
    """The physics step's matrices are at most 75 x 75: a BLAS pool of two beside onnxruntime's two
    threads made its p99 23.7 ms instead of 1.4 (demo int8 stream, 2 cores, 660 frames)."""
    from threadpoolctl import threadpool_info, threadpool_limits

    with threadpool_limits(limits=2, user_api="blas"):  # what a machine-sized pool would be here
        Runner(demo_export / "stream_int8.onnx", threads=2, physics=True)
        pools = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    assert pools and set(pools) == {1}, pools


def test_cli_bench_and_info_report_json(export_dir, capsys):
    from reference_runtime.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "--artifact", str(export_dir), "--mode", "compat", "--frames", "5"])
    assert exit_info.value.code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["mode"] == "compat" and report["frames"] == 5
    stages = report["ms_per_frame"]
    assert set(stages) == {"frontend", "network", "translation", "physics", "total"}
    assert stages["total"]["mean"] >= stages["network"]["mean"] > 0
    with pytest.raises(SystemExit):
        main(["info", str(export_dir / "stream_fp32.onnx")])
    card = json.loads(capsys.readouterr().out)
    assert card["mode"] == "stream" and [s["name"] for s in card["states"]][0] == "window"
