"""Foundation: release-layout networks, checkpoints, skeleton, rotations, and the float reference."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from mobileposer_export.model.checkpoints import load_checkpoint, save_checkpoint, save_release_state_dict
from mobileposer_export.model.kinematics import r6d_to_matrix as torch_r6d_to_matrix
from mobileposer_export.model.networks import MobilePoserNetworks, parameter_count
from mobileposer_export.model.torch_backend import TorchReference
from reference_runtime.body import rotations as rot
from reference_runtime.constants import COMBOS, SMPL_PARENTS, site_mask
from reference_runtime.errors import InputError
from reference_runtime.body.skeleton import default_skeleton, load_skeleton, skeleton_from_dict


def random_rotations(rng, n):
    return rot.axis_angle_to_matrix(rng.normal(size=(n, 3)) * 1.2)


def sinusoid_imu(frames: int, seed: int = 0, combo: str = "lw_rp_h") -> np.ndarray:
    """Smoothly varying orientations and small accelerations, masked to a device combination (the tests'
    own motion; export.parity.plausible_imu is the parity checks' random smooth one)."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / 30.0
    freq = rng.uniform(0.3, 1.5, size=(1, 5, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, 5, 3))
    ori = rot.axis_angle_to_matrix(0.8 * np.sin(2 * np.pi * freq * t + phase))
    acc = 2.0 * np.sin(2 * np.pi * freq[..., ::-1] * t + phase)
    x = np.concatenate([(acc / 30).reshape(frames, 15), ori.reshape(frames, 45)], axis=1)
    return (x * site_mask(COMBOS[combo])).astype(np.float32)


# ---------------------------------------------------------------- networks and checkpoints

def test_network_layout_matches_release(release_dir):
    model = MobilePoserNetworks()
    assert parameter_count(model) == 6_674_994
    state = model.state_dict()
    assert len(state) == 72
    listed = {}
    for line in (release_dir / "keys.txt").read_text().splitlines():
        key, shape = line.split("\t")
        listed[key] = tuple(json.loads(shape.replace("(", "[").replace(",)", "]").replace(")", "]")))
    assert {k: tuple(v.shape) for k, v in state.items()} == listed


def test_release_state_dict_loads(release_checkpoint):
    assert release_checkpoint.kind == "release"
    assert len(release_checkpoint.sha256) == 64
    release_checkpoint.build_model()


def test_lightning_and_own_formats_load(tmp_path, seeded_checkpoint):
    state = seeded_checkpoint.state_dict
    lightning = tmp_path / "epoch=3.ckpt"
    torch.save({"state_dict": state, "epoch": 3, "global_step": 120, "pytorch-lightning_version": "2.2.0"}, lightning)
    loaded = load_checkpoint(lightning)
    assert loaded.kind == "lightning" and loaded.metadata["epoch"] == 3
    assert all(torch.equal(loaded.state_dict[k], state[k]) for k in state)

    skeleton = default_skeleton()
    own = save_checkpoint(tmp_path / "own.pt", state, {"skeleton": skeleton.to_dict(), "fps": 30})
    loaded = load_checkpoint(own)
    assert loaded.kind == "mobileposer-export"
    assert loaded.skeleton().same_as(skeleton)

    half = load_checkpoint(save_checkpoint(tmp_path / "half.pt", state, half=True))
    assert all(v.dtype == torch.float32 for v in half.state_dict.values())
    assert max(float((half.state_dict[k] - state[k]).abs().max()) for k in state) < 1e-2

    plain = load_checkpoint(save_release_state_dict(tmp_path / "plain.pt", seeded_checkpoint.build_model()))
    assert plain.kind == "release"


def test_key_and_shape_errors_are_listed(tmp_path, seeded_checkpoint):
    state = dict(seeded_checkpoint.state_dict)
    del state["pose.pose.linear1.bias"]
    state["pose.pose.extra"] = torch.zeros(3)
    state["joints.joints.linear2.weight"] = torch.zeros(72, 256)
    bad = tmp_path / "bad.pt"
    torch.save(state, bad)
    with pytest.raises(InputError) as info:
        load_checkpoint(bad)
    message = str(info.value)
    assert str(bad) in message
    assert "missing keys: pose.pose.linear1.bias" in message
    assert "unexpected keys: pose.pose.extra" in message
    assert "joints.joints.linear2.weight (72, 256) (expected (72, 512))" in message


class _Payload:
    def __reduce__(self):
        return (print, ("a checkpoint must never run code",))


def test_checkpoint_that_would_run_code_is_refused(tmp_path):
    evil = tmp_path / "evil.pt"
    torch.save({"state_dict": _Payload()}, evil)
    with pytest.raises(InputError, match="refused"):
        load_checkpoint(evil)


def test_truncated_and_foreign_files_give_clear_errors(tmp_path, seeded_checkpoint):
    good = save_release_state_dict(tmp_path / "good.pt", seeded_checkpoint.build_model())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(InputError, match="truncated or corrupt"):
        load_checkpoint(truncated)
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "absent.pt")
    listy = tmp_path / "list.pt"
    torch.save([1, 2, 3], listy)
    with pytest.raises(InputError, match="expected a dict"):
        load_checkpoint(listy)


def test_save_is_atomic_on_failure(tmp_path):
    target = tmp_path / "out.pt"
    with pytest.raises(InputError):
        save_checkpoint(target, {"not": torch.zeros(1)})
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- skeleton and rotations

def test_fixture_skeleton_loads(release_skeleton, release_dir):
    raw = json.loads((release_dir / "rest_joints.json").read_text())
    assert release_skeleton.parents == SMPL_PARENTS
    np.testing.assert_allclose(release_skeleton.rest_joints, np.array(raw["rest_joints"]) - raw["rest_joints"][0], atol=1e-7)
    assert release_skeleton.floor_y == pytest.approx(min(raw["rest_joints"][10][1], raw["rest_joints"][11][1]))


def test_default_skeleton_is_plausible():
    sk = default_skeleton()
    assert sk.rest_joints[15, 1] - sk.floor_y == pytest.approx(1.535, abs=0.15)  # floor to head joint
    left = sk.rest_joints[[1, 4, 7, 10, 13, 16, 18, 20, 22], 0]
    assert np.all(left > 0), "+x is the subject's left"
    np.testing.assert_allclose(sk.rest_joints[:, 0], -sk.rest_joints[[0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13,
                                                                        15, 17, 16, 19, 18, 21, 20, 23, 22], 0], atol=1e-6)


@pytest.mark.parametrize("data, field", [
    ({"rest_joints": [[0, 0, 0]] * 24}, "parents"),
    ({"parents": list(SMPL_PARENTS), "rest_joints": [[0, 0, 0]] * 23}, "rest_joints"),
    ({"parents": [0] * 24, "rest_joints": [[0, 0, 0]] * 24}, "parents"),
])
def test_bad_skeleton_names_the_field(data, field):
    with pytest.raises(InputError) as info:
        skeleton_from_dict(data, "s.json")
    assert info.value.field == field and "s.json" in str(info.value)


def test_skeleton_file_errors(tmp_path):
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_skeleton(broken)


def test_r6d_round_trips_and_matches_torch():
    rng = np.random.default_rng(3)
    r = random_rotations(rng, 200)
    np.testing.assert_allclose(rot.r6d_to_matrix(rot.matrix_to_r6d(r)), r, atol=1e-12)
    noisy = rot.matrix_to_r6d(r) + rng.normal(scale=0.05, size=(200, 6))
    decoded = rot.r6d_to_matrix(noisy)
    np.testing.assert_allclose(decoded @ np.swapaxes(decoded, -1, -2), np.broadcast_to(np.eye(3), decoded.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(decoded), 1.0, atol=1e-12)
    np.testing.assert_allclose(decoded[:, :, 0], noisy[:, :3] / np.linalg.norm(noisy[:, :3], axis=1, keepdims=True), atol=1e-12)
    from_torch = torch_r6d_to_matrix(torch.from_numpy(noisy)).numpy()
    np.testing.assert_allclose(from_torch, decoded, atol=1e-12)
    assert np.all(rot.r6d_to_matrix(np.zeros(6)) == 0)


def test_axis_angle_and_quaternion_round_trips():
    rng = np.random.default_rng(4)
    aa = rng.normal(size=(100, 3))
    aa = aa / np.linalg.norm(aa, axis=1, keepdims=True) * rng.uniform(0, 3.0, size=(100, 1))
    r = rot.axis_angle_to_matrix(aa)
    np.testing.assert_allclose(rot.matrix_to_axis_angle(r), aa, atol=1e-9)
    q = rot.matrix_to_quaternion(r)
    np.testing.assert_allclose(rot.quaternion_to_matrix(q), r, atol=1e-12)
    np.testing.assert_allclose(rot.axis_angle_to_quaternion(aa), q * np.sign(q[:, 3:4]), atol=1e-9)
    quarter = rot.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(quarter @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)


def test_forward_kinematics_hand_made_case():
    rest = np.zeros((24, 3))
    for i, p in enumerate(SMPL_PARENTS):
        if p >= 0:
            rest[i] = rest[p] + [0.0, 0.1, 0.0]  # every bone 10 cm straight up
    local = np.broadcast_to(np.eye(3), (24, 3, 3)).copy()
    local[3] = rot.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))  # spine1 turns +90 deg about z
    glob, pos = rot.forward_kinematics(local, rest, root_position=np.array([1.0, 0.0, 0.0]))
    # spine1 sits 0.1 above the root; its children are rotated: +y bones now point to -x
    np.testing.assert_allclose(pos[3], [1.0, 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(pos[6], [0.9, 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(pos[9], [0.8, 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(pos[1], [1.0, 0.1, 0.0], atol=1e-12)  # hip chain untouched
    np.testing.assert_allclose(rot.global_to_local(glob), local, atol=1e-12)


# ---------------------------------------------------------------- float reference against the release

@pytest.mark.parametrize("mode, prefix", [("compat", "online"), ("offline", "offline")])
def test_reference_matches_release_outputs(mode, prefix, release_checkpoint, release_skeleton, release_outputs):
    ref = TorchReference(release_checkpoint.build_model(), release_skeleton, mode)
    out = ref.run(release_outputs["imu"])
    for key, tol in (("pose", 1e-4), ("joints", 1e-4), ("tran", 1e-4), ("contact_logits", 1e-3)):
        expected = release_outputs[f"{prefix}_{key}"].reshape(out[key].shape)
        err = float(np.abs(out[key] - expected).max())
        assert err <= tol, f"{mode} {key}: max abs error {err:.3g} > {tol}"
    n = len(release_outputs["imu"])
    # facts page: the call fed frame i describes frame i - 4
    expected_index = np.maximum(0, np.arange(n) - 4) if mode == "compat" else np.arange(n)
    np.testing.assert_array_equal(out["frame_index"], expected_index)


def test_stream_advances_velocity_lstm_one_step_per_frame(seeded_checkpoint):
    model = seeded_checkpoint.build_model()
    ref = TorchReference(model, default_skeleton(), "stream")
    lengths = []
    hook = model.velocity_net.rnn.register_forward_hook(lambda mod, inputs, output: lengths.append(inputs[0].shape[0]))
    try:
        ref.run(sinusoid_imu(12))
    finally:
        hook.remove()
    assert lengths == [1] * 12
    compat_lengths = []
    hook = model.velocity_net.rnn.register_forward_hook(lambda mod, inputs, output: compat_lengths.append(inputs[0].shape[0]))
    try:
        TorchReference(model, default_skeleton(), "compat").run(sinusoid_imu(3))
    finally:
        hook.remove()
    assert compat_lengths == [45] * 3


def test_stream_velocity_state_is_the_lstm_over_output_frames(seeded_checkpoint):
    """After N calls the stream state equals one LSTM pass over the N output-frame inputs."""
    model = seeded_checkpoint.build_model()
    ref = TorchReference(model, default_skeleton(), "stream")
    imu = sinusoid_imu(20, seed=5)
    features = []
    for frame in imu:
        ref.step(frame)
        _, _, _, feats = ref._networks(ref.window)
        features.append(feats[40])
    with torch.no_grad():
        _, (h, c) = model.velocity_net(torch.stack(features))
    torch.testing.assert_close(ref.velocity_state[0], h, atol=1e-6, rtol=0)
    torch.testing.assert_close(ref.velocity_state[1], c, atol=1e-6, rtol=0)


@pytest.mark.parametrize("mode, lookahead", [("stream", None), ("compat", None), ("incremental", 3)])
def test_reset_restores_first_call_result(mode, lookahead, seeded_checkpoint):
    ref = TorchReference(seeded_checkpoint.build_model(), default_skeleton(), mode, lookahead)
    imu = sinusoid_imu(30, seed=1)
    first = ref.step(imu[0])
    for frame in imu[1:]:
        ref.step(frame)
    ref.reset()
    again = ref.step(imu[0])
    for key in ("pose", "joints", "tran", "contact_logits", "joint_velocity"):
        np.testing.assert_array_equal(getattr(first, key), getattr(again, key))
    assert again.frame_index == 0


def test_stream_differs_from_compat_only_in_translation_path(seeded_checkpoint):
    imu = sinusoid_imu(60, seed=2)
    model = seeded_checkpoint.build_model()
    stream = TorchReference(model, default_skeleton(), "stream").run(imu)
    compat = TorchReference(model, default_skeleton(), "compat").run(imu)
    for key in ("pose", "joints", "contact_logits"):
        np.testing.assert_array_equal(stream[key], compat[key])
    assert np.abs(stream["tran"] - compat["tran"]).max() > 1e-4


def test_offline_has_no_step(seeded_checkpoint):
    ref = TorchReference(seeded_checkpoint.build_model(), default_skeleton(), "offline")
    with pytest.raises(RuntimeError, match="offline"):
        ref.step(np.zeros(60, dtype=np.float32))
    with pytest.raises(ValueError, match="unknown mode"):
        TorchReference(seeded_checkpoint.build_model(), default_skeleton(), "fast")


# ---------------------------------------------------------------- mpx replay

def _mpx(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mobileposer_export", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


def test_replay_cli_matches_reference(tmp_path, release_dir, release_outputs):
    inp = tmp_path / "in.npz"
    np.savez(inp, imu=release_outputs["imu"][:40])
    out = tmp_path / "out.npz"
    proc = _mpx("replay", inp, "--checkpoint", release_dir / "release_layout_seed1234.pt",
                "--skeleton", release_dir / "rest_joints.json", "--mode", "compat", "--out", out)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as data:
        assert sorted(data.files) == ["contact_logits", "frame_index", "joints", "pose", "tran"]
        assert data["pose"].shape == (40, 24, 3, 3) and data["pose"].dtype == np.float32
        np.testing.assert_allclose(data["tran"], release_outputs["online_tran"][:40], atol=1e-4)
        np.testing.assert_array_equal(data["frame_index"], np.maximum(0, np.arange(40) - 4))


@pytest.mark.parametrize("payload, field", [
    ({"acc": np.zeros((5, 60), np.float32)}, "imu"),
    ({"imu": np.zeros((5, 59), np.float32)}, "imu"),
    ({"imu": np.full((5, 60), np.nan, np.float32)}, "imu"),
])
def test_replay_bad_input_exits_2(tmp_path, seeded_checkpoint, payload, field):
    ckpt = save_release_state_dict(tmp_path / "m.pt", seeded_checkpoint.build_model())
    inp = tmp_path / "in.npz"
    np.savez(inp, **payload)
    out = tmp_path / "out.npz"
    proc = _mpx("replay", inp, "--checkpoint", ckpt, "--out", out)
    assert proc.returncode == 2
    assert str(inp) in proc.stderr and f"'{field}'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_replay_with_physics_refines_and_offline_refuses(tmp_path, seeded_checkpoint):
    ckpt = save_release_state_dict(tmp_path / "m.pt", seeded_checkpoint.build_model())
    inp = tmp_path / "in.npz"
    np.savez(inp, imu=sinusoid_imu(20, seed=4))
    plain, refined = tmp_path / "plain.npz", tmp_path / "physics.npz"
    assert _mpx("replay", inp, "--checkpoint", ckpt, "--out", plain).returncode == 0
    proc = _mpx("replay", inp, "--checkpoint", ckpt, "--physics", "--out", refined)
    assert proc.returncode == 0, proc.stderr
    with np.load(plain) as a, np.load(refined) as b:
        assert np.all(np.isfinite(b["pose"])) and np.all(np.isfinite(b["tran"]))
        np.testing.assert_array_equal(a["contact_logits"], b["contact_logits"])  # the networks are untouched
        assert np.abs(a["pose"] - b["pose"]).max() > 1e-3
    proc = _mpx("replay", inp, "--checkpoint", ckpt, "--mode", "offline", "--physics", "--out", tmp_path / "x.npz")
    assert proc.returncode == 2 and "--physics" in proc.stderr
