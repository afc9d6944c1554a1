"""Training losses, sampling, determinism/resume, the train command, and the evaluation metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mobileposer_export.model.checkpoints import load_checkpoint, save_checkpoint, seeded_model
from mobileposer_export.validation.evaluation import score_sequence, standing_pose, translation_error_cm
from mobileposer_export.training.train import (
    TrainConfig, WindowSampler, checkpoint_metadata, forward_kinematics_torch, make_sequence, module_losses, train,
    velocity_loss,
)
from reference_runtime.constants import COMBOS, site_mask
from reference_runtime.body.rotations import forward_kinematics
from reference_runtime.body.skeleton import default_skeleton

WINDOW = 40  # short windows keep these tests fast; the release's 125 is the default


def _untrained_checkpoint(tmp_path) -> Path:
    """A seeded (untrained) release-layout model saved as a checkpoint file, for the evaluate command."""
    path = tmp_path / "seeded.pt"
    save_checkpoint(path, seeded_model(4))
    return path


@pytest.fixture(scope="module")
def tiny_data():
    return [make_sequence(kind, 6.0, 100 + i) for i, kind in enumerate(["walk", "squat", "run"])]


def test_velocity_loss_is_the_releases_chunked_mse():
    rng = torch.Generator().manual_seed(0)
    pred, target = torch.randn(125, 3, 72, generator=rng), torch.randn(125, 3, 72, generator=rng)
    mse = torch.nn.MSELoss()
    want = 0.0
    for n in (1, 3, 9):  # the release's loop over consecutive chunks, batch-first
        p, g = pred.transpose(0, 1), target.transpose(0, 1)
        for m in range(0, 125 // n):
            end = min(n * m + n, 125)
            want += mse(p[:, m * n:end], g[:, m * n:end])
    assert velocity_loss(pred, target).item() == pytest.approx(float(want), rel=1e-5)


def test_torch_forward_kinematics_matches_numpy():
    rng = np.random.default_rng(0)
    from reference_runtime.body.rotations import axis_angle_to_matrix
    local = axis_angle_to_matrix(rng.normal(0, 0.5, (4, 24, 3)))
    rest = default_skeleton().rest_joints
    _, want = forward_kinematics(local, rest)
    got = forward_kinematics_torch(torch.from_numpy(local), torch.from_numpy(np.tile(rest, (4, 1, 1))).double())
    np.testing.assert_allclose(got.numpy(), want, atol=1e-9)


def test_sampled_windows_are_masked_by_a_device_combination(tiny_data):
    sampler = WindowSampler(tiny_data, WINDOW)
    batch = sampler.batch(np.random.default_rng(0), 24)
    assert batch["imu"].shape == (WINDOW, 24, 60) and batch["joints"].shape == (WINDOW, 24, 72)
    masks = [site_mask(c) for c in COMBOS.values()]
    for b in range(24):
        nonzero = (batch["imu"][:, b].abs().sum(0) > 0).numpy()
        # a present site's rotation is never all zero (single entries and accelerations may be)
        present = nonzero[15:].reshape(5, 9).any(axis=1)
        matching = [m for m in masks if np.array_equal(present, m[15:].reshape(5, 9).all(axis=1))]
        assert len(matching) == 1 and not np.any(nonzero & ~matching[0])


def test_each_module_loss_only_reaches_its_own_network(tiny_data):
    model = seeded_model(3).train()
    batch = WindowSampler(tiny_data, WINDOW).batch(np.random.default_rng(1), 4)
    losses = module_losses(model, batch, ("contact",), torch.Generator().manual_seed(0))
    losses["contact"].backward()
    assert all(p.grad is None for p in model.pose_net.parameters())
    assert all(p.grad is not None for p in model.contact_net.parameters())


def test_training_is_deterministic_and_resumes_exactly(tiny_data, tmp_path):
    cfg = dict(batch_size=2, window=WINDOW, sequences=3, seconds=6.0, checkpoint_every=1)
    state = tmp_path / "run.state"
    train(TrainConfig(steps=2, **cfg), state, data=tiny_data)
    resumed = train(TrainConfig(steps=3, **cfg), state, resume=True, data=tiny_data)
    straight = train(TrainConfig(steps=3, **cfg), tmp_path / "other.state", data=tiny_data)
    for (k, a), b in zip(resumed.model.state_dict().items(), straight.model.state_dict().values()):
        assert torch.equal(a, b), k
    assert resumed.history[-1] == straight.history[-1]


def test_a_checkpoint_does_not_depend_on_the_clock(tiny_data, tmp_path, monkeypatch):
    """Two runs of one config, one of them on a clock that runs 100 times faster, saved under two names,
    write byte-equal checkpoints and training states: training seconds go to the train command's manifest and log, not into
    the file, and the archive inside is not named after the random temporary file it is written to."""
    import hashlib
    import time

    from mobileposer_export.training import train as train_module

    cfg = TrainConfig(steps=2, batch_size=2, window=WINDOW, sequences=3, seconds=6.0, log_every=1)
    digests = []
    for speed in (1.0, 100.0):
        clock = time.perf_counter
        monkeypatch.setattr(train_module.time, "perf_counter", lambda: clock() * speed)
        state = tmp_path / f"run{speed:g}.state"
        result = train(cfg, state, data=tiny_data)
        monkeypatch.undo()
        path = save_checkpoint(tmp_path / f"run{speed:g}.pt", result.model, checkpoint_metadata(cfg, result.step, result.history))
        digests.append([hashlib.sha256(p.read_bytes()).hexdigest() for p in (path, state)])
    assert digests[0] == digests[1]  # the checkpoint and the resumable state


def test_losses_fall_on_a_fixed_batch(tiny_data):
    torch.manual_seed(0)
    model = seeded_model(5).train()
    batch = WindowSampler(tiny_data, WINDOW).batch(np.random.default_rng(2), 4)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for _ in range(8):
        losses = module_losses(model, batch, ("joints", "pose", "contact", "velocity"), torch.Generator().manual_seed(0))
        if first is None:
            first = {k: v.item() for k, v in losses.items()}
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
    for k, v in losses.items():
        assert v.item() < first[k], k


def test_train_command_writes_fp16_checkpoint_and_manifest(mpx, tmp_path):
    out, manifest = tmp_path / "m.pt", tmp_path / "m.json"
    assert mpx("train", "--out", out, "--steps", "1", "--batch-size", "1", "--sequences", "2", "--seconds", "6",
               "--half", "--manifest", manifest, "--json") == 0
    ckpt = load_checkpoint(out)
    assert all(v.dtype == torch.float32 for v in ckpt.state_dict.values())
    assert ckpt.metadata["training"]["step"] == 1 and ckpt.skeleton().same_as(default_skeleton())
    record = json.loads(manifest.read_text())
    assert record["config"]["data_seed"] == 1 and record["steps"] == 1 and record["sha256"] == ckpt.sha256
    assert "mpx train" in record["command"] and record["fp16_storage"] is True
    assert mpx("train", "--out", out, "--modules", "joints,legs") == 2


def test_translation_metric_and_zero_velocity_baseline():
    t = np.arange(90) / 30.0
    true = np.stack([t, np.zeros(90), np.zeros(90)], 1)  # 1 m/s along x
    err, base = translation_error_cm(true.copy(), true)
    assert err == pytest.approx(0.0) and base == pytest.approx(100.0)
    err, _ = translation_error_cm(np.zeros_like(true), true)
    assert err == pytest.approx(base)


def test_standing_baseline_keeps_the_true_root_rotation():
    from reference_runtime.body.rotations import axis_angle_to_matrix
    root = axis_angle_to_matrix(np.array([[0.0, 1.0, 0.0]]))
    pose = standing_pose(root)
    np.testing.assert_allclose(pose[0, 0], root[0])
    np.testing.assert_allclose(pose[0, 1], np.eye(3))  # legs straight


def test_score_sequence_scores_each_described_frame_once():
    """One score row per input frame the outputs describe: every frame offline; online, the warm-up
    rows that all describe frame 0 count once, so 4 fewer (facts page: the call fed frame i describes
    frame i - 4). The trained demo model beats both trivial baselines on those frames."""
    from mobileposer_export.defaults import DEMO_CHECKPOINT
    from mobileposer_export.synth.motion import generate

    model = load_checkpoint(DEMO_CHECKPOINT).build_model()
    frames = len(generate("walk", 4.0, 900_000_001).pose)
    offline = score_sequence(model, "walk", 900_000_001, 4.0, "lw_rp_h", "offline")
    stream = score_sequence(model, "walk", 900_000_001, 4.0, "lw_rp_h", "stream")
    assert (offline.frames, stream.frames) == (frames, frames - 4)
    for score in (offline, stream):
        assert score.mpjpe < score.mpjpe_baseline and score.tran < score.tran_baseline
        assert score.contact > score.contact_baseline


def test_evaluate_command_reports_every_device_group(mpx, tmp_path):
    ckpt, out = _untrained_checkpoint(tmp_path), tmp_path / "eval.json"
    assert mpx("evaluate", "--checkpoint", ckpt, "--modes", "offline", "--sequences", "1", "--seconds", "3",
               "--out", out, "--check") == 1  # an untrained model misses the targets
    result = json.loads(out.read_text())
    groups = result["modes"]["offline"]
    assert sorted(groups) == ["1", "2", "3"] and not any(g["passes"] for g in groups.values())
    assert all(g["mpjpe_ratio"] > 0.5 for g in groups.values())


def test_finetune_changes_only_joints_and_pose(mpx, tmp_path):
    base, out = tmp_path / "base.pt", tmp_path / "tuned.pt"
    save_checkpoint(base, seeded_model(6))
    assert mpx("train", "--out", out, "--init", base, "--finetune", "--steps", "1", "--batch-size", "1",
               "--sequences", "2", "--seconds", "6") == 0
    before, after = load_checkpoint(base).state_dict, load_checkpoint(out)
    assert after.metadata["training"]["config"]["lr"] == 5e-5
    changed = {k for k, v in after.state_dict.items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith(("joints.", "pose.")) for k in changed)
    assert any(k.startswith("joints.") for k in changed) and any(k.startswith("pose.") for k in changed)


def test_locomotion_training_set_holds_its_kinds_and_bad_kinds_exit_2(mpx, tmp_path):
    from mobileposer_export.training.train import LOCOMOTION_TRAIN_KINDS, build_dataset
    data = build_dataset(3, len(LOCOMOTION_TRAIN_KINDS), 5.0, kinds="locomotion")
    assert [d.kind for d in data] == list(LOCOMOTION_TRAIN_KINDS)
    assert {"stairs", "turn", "march", "walk_varied"} <= {d.kind for d in data}
    assert [d.kind for d in build_dataset(3, 2, 5.0)] == ["mixed", "walk"]  # the base set is unchanged
    assert mpx("train", "--out", tmp_path / "m.pt", "--kinds", "slope") == 2


def test_evaluate_novel_kinds_scores_only_kinds_never_trained_on(mpx, tmp_path):
    from mobileposer_export.training.train import KIND_SETS
    ckpt, out = _untrained_checkpoint(tmp_path), tmp_path / "eval.json"
    assert mpx("evaluate", "--checkpoint", ckpt, "--modes", "offline", "--sequences", "2", "--seconds", "4",
               "--kinds", "novel", "--out", out) == 0
    result = json.loads(out.read_text())
    kinds = {s["kind"] for g in result["modes"]["offline"].values() for s in g["sequences"]}
    trained = {k for kinds_ in KIND_SETS.values() for k in kinds_}
    assert result["kinds"] == "novel" and len(kinds) == 2 and not kinds & trained
    assert mpx("evaluate", "--checkpoint", ckpt, "--kinds", "walk") == 2


def test_batched_incremental_forward_equals_the_torch_reference(tiny_data):
    """Chunks of calls through incremental_outputs (carried state between chunks, two streams at once)
    give the incremental reference's per-call outputs, warm-up calls included."""
    from mobileposer_export.model.checkpoints import load_checkpoint
    from mobileposer_export.defaults import DEMO_CHECKPOINT
    from mobileposer_export.model.kinematics import reduced_r6d_to_local_pose
    from mobileposer_export.model.torch_backend import TorchReference
    from mobileposer_export.training.train import incremental_outputs

    model = load_checkpoint(DEMO_CHECKPOINT).build_model()
    calls = 19
    imu = np.stack([tiny_data[0].imu[:calls] * site_mask(COMBOS["lw_rp_h"]), tiny_data[1].imu[30:30 + calls]], axis=1)
    for lookahead in (0, 4):
        state, parts = None, []
        with torch.no_grad():
            for start in range(0, calls, 7):
                out, state = incremental_outputs(model, torch.from_numpy(imu[start:start + 7]), lookahead, state)
                parts.append(out)
        got = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        for b in range(2):
            ref = TorchReference(model, default_skeleton(), "incremental", lookahead)
            rows = [ref.step(frame) for frame in imu[:, b]]
            np.testing.assert_allclose(got["joints"][:, b].numpy(), np.stack([r.joints.reshape(-1) for r in rows]), atol=1e-5)
            np.testing.assert_allclose(reduced_r6d_to_local_pose(got["r6d"][:, b]).numpy(), np.stack([r.pose for r in rows]),
                                       atol=1e-5)
            np.testing.assert_allclose(got["logits"][:, b].numpy(), np.stack([r.contact_logits for r in rows]), atol=1e-5)
            np.testing.assert_allclose(got["velocity"][:, b].numpy(),
                                       np.stack([r.joint_velocity.reshape(-1) for r in rows]), atol=1e-5)


def test_incremental_finetune_is_reproducible_and_bad_flags_exit_2(mpx, tmp_path):
    base = tmp_path / "base.pt"
    save_checkpoint(base, seeded_model(7))
    args = ("--init", base, "--finetune", "--mode", "incremental", "--lookahead", "2", "--steps", "2",
            "--batch-size", "1", "--streams", "2", "--chunk", "6", "--burn-in", "4", "--sequences", "2", "--seconds", "6")
    first, second = tmp_path / "a.pt", tmp_path / "b.pt"
    assert mpx("train", "--out", first, *args) == 0
    assert mpx("train", "--out", second, *args) == 0
    tuned, again = load_checkpoint(first), load_checkpoint(second)
    # same weights, bit for bit, and the same losses (the file also records the wall time taken)
    assert all(torch.equal(v, again.state_dict[k]) for k, v in tuned.state_dict.items())
    losses = [{k: v for k, v in c.metadata["training"]["last_losses"].items() if k != "seconds"} for c in (tuned, again)]
    assert losses[0] == losses[1] and "incremental_velocity" in losses[0]
    config = tuned.metadata["training"]["config"]
    assert (config["mode"], config["lookahead"]) == ("incremental", 2)
    # the carried-state fine-tune reaches every network (translation depends on contact and velocity too)
    before = load_checkpoint(base).state_dict
    changed = {k.split(".")[0] for k, v in tuned.state_dict.items() if not torch.equal(v, before[k])}
    assert changed == {"joints", "pose", "foot_contact", "velocity"}
    out = tmp_path / "bad.pt"
    assert mpx("train", "--out", out, "--init", base, "--finetune", "--mode", "carried") == 2
    assert mpx("train", "--out", out, "--init", base, "--finetune", "--lookahead", "2") == 2  # window mode
    assert mpx("train", "--out", out, "--init", base, "--finetune", "--mode", "incremental", "--lookahead", "5") == 2
    assert mpx("train", "--out", out, "--mode", "incremental") == 2  # not a fine-tune
    assert mpx("train", "--out", out, "--batch-size", "0") == 2  # no losses at all in window mode
    assert not out.exists()


def test_train_never_overwrites_a_file_it_did_not_write(mpx, tmp_path, capsys):
    """--out, its default .state and --manifest over a user's files replaced them; each is refused, and
    an earlier run's own files are still replaced."""
    tiny = ("--steps", "1", "--batch-size", "1", "--sequences", "2", "--seconds", "6")
    out = tmp_path / "model.pt"
    for victim, extra in ((out, ()), (tmp_path / "model.pt.state", ()), (tmp_path / "run.json", ("--manifest", tmp_path / "run.json"))):
        victim.write_text("my precious notes\n")
        assert mpx("train", "--out", out, *tiny, *extra) == 2
        assert victim.read_text() == "my precious notes\n"
        assert str(victim) in capsys.readouterr().err
        victim.unlink()
    assert mpx("train", "--out", out, *tiny, "--manifest", tmp_path / "run.json") == 0
    assert mpx("train", "--out", out, *tiny, "--manifest", tmp_path / "run.json") == 0  # its own files: replaced
    # resuming with another setting: one line naming it (was a ValueError traceback)
    assert mpx("train", "--out", out, *tiny, "--seed", "7", "--resume") == 2
    assert "config.seed" in capsys.readouterr().err
    # outputs that are its input or each other: --out over --init, --manifest over --out (both exit 0 before)
    for argv, named in ((("--out", out, "--init", out, "--finetune"), out), (("--out", out, "--manifest", out), out)):
        before = out.read_bytes()
        assert mpx("train", *argv, *tiny) == 2
        assert out.read_bytes() == before and str(named) in capsys.readouterr().err
