"""The incremental mode (issue 15) of the torch reference, checked against torch's own LSTMs.

Definition: the call fed frame i outputs frame o = i - L. In each bidirectional block and each of its
two LSTM layers the forward direction carries its state after frame o - 1 across calls, advances it
over o..i and keeps the state after o; the backward direction starts from zero at frame i and runs
down to o; layer 1 takes layer 0's outputs at o..i; the joints net's outputs at o..i feed pose and
contact; results are read at o. Frames before the first repeat it.

The checks below build the expected values from nn.LSTM / nn.LSTMCell directly (the block's own
2-layer bidirectional LSTM with an initial state, or one cell step), never from the reference's code.
Note: the incremental output at the final frame is NOT the offline output at frame T-1-L: the carried
forward states of layer 1 and of the pose/contact nets were computed from inputs whose backward pass
was cut at earlier frames (and the repeated first frame enters the forward state), so offline is
compared only where the two coincide, the first call.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from mobileposer_export.validation.compare import load_sequence
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from mobileposer_export.model.kinematics import reduced_r6d_to_local_pose
from mobileposer_export.model.torch_backend import TorchReference
from reference_runtime.constants import LOOKAHEADS

SEQUENCE = GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz"
if not DEMO_CHECKPOINT.is_file() or not SEQUENCE.is_file():
    pytest.skip("needs the bundled demo checkpoint and golden sequences", allow_module_level=True)

TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def imu():
    return load_sequence(SEQUENCE).imu[:14]


def _blocks(model):
    return {"joints": model.joints_net, "pose": model.pose_net, "contact": model.contact_net}


def _frames(imu, i, lookahead):
    """(L+1, 60) frames o..i, frames before the first repeating it."""
    return torch.from_numpy(imu[[max(0, j) for j in range(i - lookahead, i + 1)]])


def _initial(states, hidden):
    """(h0, c0) of a 2-layer bidirectional nn.LSTM: carried forward states, zero backward."""
    zero = torch.zeros(1, 1, hidden)
    h = torch.cat([states[0][0], zero, states[1][0], zero])
    c = torch.cat([states[0][1], zero, states[1][1], zero])
    return h, c


def _copy_states(reference):
    return {name: [(h.clone(), c.clone()) for h, c in layers] for name, layers in reference.forward_states.items()}


def _native_call(model, frames, states):
    """One call from the definition, with each block's own nn.LSTM over o..i from (carried, zero).

    Returns the block outputs at o..i and each block's input rows, by block name."""
    blocks = _blocks(model)
    x = frames.unsqueeze(1)
    joints, _ = blocks["joints"](x, _initial(states["joints"], blocks["joints"].hidden))
    features = torch.cat((joints, x), dim=-1)
    outputs, inputs = {"joints": joints}, {"joints": x, "pose": features, "contact": features}
    for name in ("pose", "contact"):
        outputs[name], _ = blocks[name](features, _initial(states[name], blocks[name].hidden))
    return outputs, inputs


@pytest.mark.parametrize("lookahead", LOOKAHEADS)
def test_first_call_is_offline_over_the_repeated_first_frame(demo_model, imu, lookahead):
    """From a reset every carried state is zero, so the first call is the offline network over the L+1
    copies of frame 0 it sees, read at the first of them."""
    model, skeleton = demo_model
    got = TorchReference(model, skeleton, "incremental", lookahead).step(imu[0])
    offline = TorchReference(model, skeleton, "offline").run(np.repeat(imu[:1], lookahead + 1, axis=0))
    np.testing.assert_allclose(got.joints, offline["joints"][0], **TOL)
    np.testing.assert_allclose(got.pose, offline["pose"][0], **TOL)
    np.testing.assert_allclose(got.contact_logits, offline["contact_logits"][0], **TOL)
    assert got.frame_index == 0


@pytest.mark.parametrize("lookahead", [0, 2, 4])
def test_each_call_is_the_blocks_bidirectional_lstm_from_the_carried_states(demo_model, imu, lookahead):
    """Every call equals each block's own 2-layer bidirectional nn.LSTM run over frames o..i from the
    carried forward states and zero backward states, the joints outputs at o..i feeding pose and contact."""
    model, skeleton = demo_model
    reference = TorchReference(model, skeleton, "incremental", lookahead)
    with torch.no_grad():
        for i in range(len(imu)):
            states = _copy_states(reference)
            got = reference.step(imu[i])
            outputs, _ = _native_call(model, _frames(imu, i, lookahead), states)
            np.testing.assert_allclose(got.joints, outputs["joints"][0, 0].reshape(24, 3).numpy(), **TOL)
            np.testing.assert_allclose(got.contact_logits, outputs["contact"][0, 0].numpy(), **TOL)
            pose = reduced_r6d_to_local_pose(outputs["pose"][0])[0].numpy()
            np.testing.assert_allclose(got.pose, pose, **TOL)


def _cell(block, layer: int) -> nn.LSTMCell:
    """The forward direction of one layer of block.rnn as an nn.LSTMCell."""
    rnn = block.rnn
    cell = nn.LSTMCell(getattr(rnn, f"weight_ih_l{layer}").shape[1], rnn.hidden_size)
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(cell, name).copy_(getattr(rnn, f"{name}_l{layer}"))
    return cell


def _layer0_bidirectional(block) -> nn.LSTM:
    """Layer 0 of block.rnn alone, both directions."""
    rnn = block.rnn
    lstm = nn.LSTM(rnn.input_size, rnn.hidden_size, bidirectional=True)
    lstm.load_state_dict({k: v for k, v in rnn.state_dict().items() if "_l0" in k})
    return lstm


@pytest.mark.parametrize("lookahead", [0, 1, 4])
def test_kept_forward_state_is_one_cell_step_at_the_output_frame(demo_model, imu, lookahead):
    """After each call, every block's every layer keeps its forward state one LSTM cell step past the
    state it was given, the step on that layer's input at frame o (layer 1's input: layer 0's forward
    and backward outputs at o, the backward one having started from zero at frame i)."""
    model, skeleton = demo_model
    reference = TorchReference(model, skeleton, "incremental", lookahead)
    blocks = _blocks(model)
    with torch.no_grad():
        for i in range(len(imu)):
            before = _copy_states(reference)
            reference.step(imu[i])
            _, inputs = _native_call(model, _frames(imu, i, lookahead), before)
            for name, block in blocks.items():
                hidden = torch.relu(block.linear1(inputs[name]))
                h0 = torch.cat([before[name][0][0], torch.zeros_like(before[name][0][0])])
                c0 = torch.cat([before[name][0][1], torch.zeros_like(before[name][0][1])])
                layer0, _ = _layer0_bidirectional(block)(hidden, (h0, c0))
                for layer, step_input in ((0, hidden[0]), (1, layer0[0])):
                    h, c = _cell(block, layer)(step_input, (before[name][layer][0][0], before[name][layer][1][0]))
                    kept_h, kept_c = reference.forward_states[name][layer]
                    np.testing.assert_allclose(kept_h[0].numpy(), h.numpy(), **TOL, err_msg=f"{name} layer {layer}")
                    np.testing.assert_allclose(kept_c[0].numpy(), c.numpy(), **TOL, err_msg=f"{name} layer {layer}")


@pytest.mark.parametrize("lookahead", LOOKAHEADS)
def test_joints_first_layer_carries_a_plain_lstm_over_the_frames(demo_model, imu, lookahead):
    """The joints net's layer 0 sees only the raw frames, so its kept forward state after the call fed
    frame i is a one-layer nn.LSTM run from zero over every frame up to o: the L repeated copies of
    frame 0, then frames 0..o."""
    model, skeleton = demo_model
    block = model.joints_net
    lstm = nn.LSTM(block.hidden, block.hidden)
    lstm.load_state_dict({k: v for k, v in block.rnn.state_dict().items() if k.endswith("_l0")})
    reference = TorchReference(model, skeleton, "incremental", lookahead)
    padded = torch.from_numpy(np.concatenate([np.repeat(imu[:1], lookahead, axis=0), imu]))
    with torch.no_grad():
        hidden = torch.relu(block.linear1(padded)).unsqueeze(1)
        for i in range(len(imu)):
            reference.step(imu[i])
            _, (h, c) = lstm(hidden[: i + 1])  # padded row i is frame o = i - L
            kept_h, kept_c = reference.forward_states["joints"][0]
            np.testing.assert_allclose(kept_h.numpy(), h.numpy(), **TOL)
            np.testing.assert_allclose(kept_c.numpy(), c.numpy(), **TOL)


@pytest.mark.parametrize("lookahead", LOOKAHEADS)
def test_the_output_that_claims_a_frame_answers_an_impulse_there_most(demo_model, lookahead):
    """frame_index found from the network: an acceleration impulse at frame j moves most the output
    row that claims frame j; the first L + 1 rows all claim frame 0 (warm-up)."""
    model, skeleton = demo_model
    bumped_frame = 30
    imu = load_sequence(SEQUENCE).imu[:45]
    bumped = imu.copy()
    bumped[bumped_frame, 0:3] += 1.0  # left wrist acceleration, one frame
    plain = TorchReference(model, skeleton, "incremental", lookahead).run(imu)
    moved = TorchReference(model, skeleton, "incremental", lookahead).run(bumped)
    response = np.abs(moved["joints"] - plain["joints"]).reshape(len(imu), -1).sum(axis=1)
    strongest = int(np.argmax(response))
    # a clear peak: the carried state spreads the answer over later rows, but less
    assert response[strongest] > 1.15 * np.sort(response)[-2]
    assert moved["frame_index"][strongest] == bumped_frame
    assert (moved["frame_index"][: lookahead + 1] == 0).all() and moved["frame_index"][lookahead + 1] == 1
    # the newest frame is seen: the call fed frame j already answers it (lookahead > 0)
    assert (response[bumped_frame] > 0) and not response[:bumped_frame].any()


def test_lookahead_is_checked(demo_model):
    model, skeleton = demo_model
    with pytest.raises(ValueError, match="lookahead"):
        TorchReference(model, skeleton, "incremental", 5)
    with pytest.raises(ValueError, match="only incremental"):
        TorchReference(model, skeleton, "stream", 2)
    assert TorchReference(model, skeleton, "stream", 4).lookahead == 4
    assert TorchReference(model, skeleton, "incremental").lookahead == 4


# --- command line ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def imu_file(tmp_path_factory, imu):
    path = tmp_path_factory.mktemp("incremental") / "walk.npz"
    np.savez(path, imu=imu)
    return path


def test_replay_incremental_writes_every_output_with_its_lookahead(mpx, tmp_path, imu_file, imu):
    outputs = {}
    for lookahead in (2, 4):
        out = tmp_path / f"l{lookahead}.npz"
        assert mpx("replay", str(imu_file), "--mode", "incremental", "--lookahead", str(lookahead),
                   "--out", str(out)) == 0
        with np.load(out) as data:
            outputs[lookahead] = {k: data[k] for k in data.files}
    for lookahead, out in outputs.items():
        assert set(out) == {"pose", "joints", "tran", "contact_logits", "frame_index"}
        assert out["pose"].shape == (len(imu), 24, 3, 3)
        assert list(out["frame_index"][: lookahead + 2]) == [0] * (lookahead + 1) + [1]
    assert not np.allclose(outputs[2]["joints"], outputs[4]["joints"])  # the lookahead reaches the model


@pytest.mark.parametrize("extra, problem", [
    (["--mode", "incremental", "--lookahead", "5"], "--lookahead"),
    (["--mode", "stream", "--lookahead", "2"], "incremental only"),
])
def test_replay_refuses_a_bad_lookahead(mpx, tmp_path, imu_file, capsys, extra, problem):
    assert mpx("replay", str(imu_file), "--out", str(tmp_path / "o.npz"), *extra) == 2
    err = capsys.readouterr().err.strip()
    assert problem in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o.npz").exists()


def test_replay_refuses_incremental_for_a_window_step_graph(mpx, tmp_path, imu_file, capsys):
    from mobileposer_export.model.checkpoints import Checkpoint, seeded_model
    from mobileposer_export.export.pipeline import export_artifacts
    from reference_runtime.body.skeleton import default_skeleton
    export_artifacts(Checkpoint(seeded_model(3).state_dict(), "seeded"), default_skeleton(), tmp_path / "exp",
                     modes=("stream",), formats=("onnx",), progress=False)
    artifact = tmp_path / "exp" / "stream_fp32.onnx"
    assert artifact.is_file()
    assert mpx("replay", str(imu_file), "--artifact", str(artifact), "--mode", "incremental",
               "--out", str(tmp_path / "o.npz")) == 2
    err = capsys.readouterr().err.strip()
    assert "stream" in err and "incremental" in err and len(err.splitlines()) == 1, err


def test_evaluate_reports_each_lookahead_with_its_latency(mpx, tmp_path):
    out = tmp_path / "eval.json"
    assert mpx("evaluate", "--modes", "stream,incremental", "--lookahead", "0,4", "--sequences", "1",
               "--seconds", "3", "--out", str(out)) == 0
    import json
    result = json.loads(out.read_text())
    assert list(result["modes"]) == ["stream", "incremental_L0", "incremental_L4"]
    for label, groups in result["modes"].items():
        assert set(groups) == {"1", "2", "3"}
        for g in groups.values():
            assert {"mpjpe", "tran", "contact"} <= set(g) and g["mpjpe"] > 0
    latency = result["latency"]
    assert [latency[k]["lookahead"] for k in result["modes"]] == [4, 0, 4]
    for t in latency.values():
        assert t["total_ms"] == pytest.approx(t["lookahead"] * 1000 / 30 + t["compute_ms"])
        assert t["compute_ms"] > 0
    # the counts from the layer sizes: ~212 M multiply-adds per frame for the pruned window graph;
    # incremental needs far fewer
    assert latency["stream"]["multiply_adds"] == pytest.approx(212e6, rel=0.01)
    assert latency["incremental_L0"]["multiply_adds"] < latency["incremental_L4"]["multiply_adds"] < 30e6


def test_evaluate_refuses_lookahead_without_incremental(mpx, capsys):
    assert mpx("evaluate", "--modes", "stream", "--lookahead", "2") == 2
    assert "incremental only" in capsys.readouterr().err


# --- ONNX step graph ---------------------------------------------------------------------------------

@pytest.mark.parametrize("lookahead", [0, 4])
def test_onnx_step_graph_matches_the_torch_reference(tmp_path, demo_model, imu, lookahead):
    """The exported incremental step graph, run by onnxruntime with its states fed back as its model card
    lists them, gives the torch reference's outputs; the card names the mode and the lookahead."""
    import json

    import onnxruntime as ort

    from reference_runtime.artifacts.manifest import CARD_KEY
    from mobileposer_export.export.incremental_graph import export_incremental_onnx
    model, skeleton = demo_model
    path = export_incremental_onnx(model, skeleton, tmp_path / "incremental.onnx", "demo", lookahead)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    card = json.loads(session.get_modelmeta().custom_metadata_map[CARD_KEY])
    assert (card["mode"], card["lookahead"], card["output_lag_frames"], card["pruned"]) == ("incremental", lookahead, lookahead, True)
    states = {s["input"]: np.asarray(s["initial"], dtype=np.float32) for s in card["states"]}
    assert [i.name for i in session.get_inputs()] == card["input_order"]
    names = [o.name for o in session.get_outputs()]
    expected = TorchReference(model, skeleton, "incremental", lookahead).run(imu)
    for t, frame in enumerate(imu):
        out = dict(zip(names, session.run(None, {"imu": frame.reshape(1, -1), **states})))
        states = {s["input"]: out[s["output"]] for s in card["states"]}
        for key in ("pose", "joints", "tran", "contact_logits"):
            np.testing.assert_allclose(out[key], expected[key][t], **TOL, err_msg=f"{key} at frame {t}")


@pytest.mark.parametrize("lookahead", [1, 4])
def test_pruned_graph_computes_what_the_bench_counts_and_less_than_the_reference(tmp_path, demo_model, lookahead):
    """The exported graph's own multiply-adds (counted from its nodes: the bench's figure) are
    compute_cost's pruned count, whatever precision, and fewer than the unpruned graph's, which are the
    reference's count."""
    from mobileposer_export.bench.graph_cost import graph_costs
    from mobileposer_export.export.card import build_model_card
    from mobileposer_export.quantize.onnx_quant import quantize_int8_dynamic
    from mobileposer_export.export.incremental_graph import (
        IncrementalStepGraph, export_incremental_onnx, incremental_initial_states,
    )
    from mobileposer_export.export.onnx_export import export_onnx
    from mobileposer_export.model.compute_cost import multiply_adds_per_frame

    model, skeleton = demo_model
    pruned_path = export_incremental_onnx(model, skeleton, tmp_path / "pruned.onnx", "demo", lookahead)
    pruned = graph_costs(pruned_path).multiply_adds
    card = build_model_card(mode="incremental", precision="fp32", checkpoint_sha256="demo", skeleton=skeleton,
                            pruned=False, lookahead=lookahead)
    full = graph_costs(export_onnx(IncrementalStepGraph(model, skeleton, lookahead, pruned=False),
                                            incremental_initial_states(skeleton, lookahead), tmp_path / "full.onnx", card)).multiply_adds
    assert pruned == multiply_adds_per_frame(model, "incremental", lookahead, pruned=True)["total"]
    assert full == multiply_adds_per_frame(model, "incremental", lookahead, pruned=False)["total"]
    assert pruned < full
    assert graph_costs(quantize_int8_dynamic(pruned_path, tmp_path / "int8.onnx")).multiply_adds == pruned


def test_runtime_numbers_rows_by_the_cards_lookahead(tmp_path, demo_model, imu):
    """The torch-free runtime opens an incremental artifact, takes its lookahead from the card (row t
    describes input frame t - L) and matches the torch reference; a card whose lookahead is not one
    the graph could have is refused, naming the field."""
    import json

    import onnx

    from reference_runtime.errors import InputError
    from reference_runtime.runner import open_artifact
    from mobileposer_export.export.incremental_graph import export_incremental_onnx
    model, skeleton = demo_model
    path = export_incremental_onnx(model, skeleton, tmp_path / "incremental.onnx", "demo", 1)
    runner = open_artifact(path)
    assert (runner.mode, runner.lookahead) == ("incremental", 1)
    out = runner.run(imu)
    assert out["frame_index"].tolist() == [max(0, t - 1) for t in range(len(imu))]
    expected = TorchReference(model, skeleton, "incremental", 1).run(imu)
    for key in ("pose", "joints", "tran", "contact_logits"):
        np.testing.assert_allclose(out[key], expected[key], **TOL, err_msg=key)

    # a lookahead no graph has, and one another graph has (the frames state keeps 2 frames: lookahead 1)
    for forged_lookahead in (7, 4):
        forged_model = onnx.load(str(path))
        prop = next(p for p in forged_model.metadata_props if p.key == "model_card")
        prop.value = json.dumps({**json.loads(prop.value), "lookahead": forged_lookahead, "output_lag_frames": forged_lookahead})
        forged = tmp_path / f"lookahead{forged_lookahead}.onnx"
        onnx.save(forged_model, str(forged))
        with pytest.raises(InputError) as info:
            open_artifact(forged)
        assert info.value.field == "model_card.lookahead"


def test_demo_runs_every_mode_of_the_float_reference(mpx, capsys):
    """`make demo`'s first command: one row per mode, incremental included, each with a finite time
    and a travelled distance."""
    assert mpx("demo", "--frames", "40") == 0
    rows = {line.split("  ")[0].strip(): line.split() for line in capsys.readouterr().out.splitlines()
            if line.startswith(("stream", "compat", "offline", "incremental"))}
    assert set(rows) == {"stream", "compat", "offline", "incremental L=4"}, rows
    for label, fields in rows.items():
        numbers = [float(v.rstrip(",")) for v in fields[-6:]]
        assert np.isfinite(numbers).all() and numbers[0] > 0, (label, fields)
