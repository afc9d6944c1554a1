"""`mpx export --mode incremental` (issue 15): ONNX step graphs of every precision with the card and
manifest naming mode and lookahead, replayed by both CLIs, quantized, and golden-verified against the
incremental torch reference. One export (fp32, fp16, int8) serves the module."""

from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR

if not DEMO_CHECKPOINT.is_file() or not (GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz").is_file():
    pytest.skip("needs golden/checkpoints/demo.pt and golden/sequences (mpx golden generate)", allow_module_level=True)

from reference_runtime.artifacts.card import resolve_artifact  # noqa: E402
from reference_runtime.comparator.budgets import budget_section, load_budgets  # noqa: E402
from reference_runtime.errors import InputError  # noqa: E402
from reference_runtime.io.files import load_npz, save_npz  # noqa: E402
from reference_runtime.runner import open_artifact  # noqa: E402

from mobileposer_export.backends import make_backend  # noqa: E402
from mobileposer_export.defaults import resolve_skeleton_for  # noqa: E402
from mobileposer_export.model.checkpoints import load_checkpoint  # noqa: E402
from mobileposer_export.validation.compare import load_sequence  # noqa: E402

FRAMES = 60
SEQUENCE = "walk_lw_rp_h"
PRECISIONS = ("fp32", "fp16", "int8")
KEYS = ("pose", "joints", "tran", "contact_logits")


@pytest.fixture(scope="module")
def checkpoint():
    return load_checkpoint(DEMO_CHECKPOINT)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, mpx):
    """The demo checkpoint's incremental ONNX artifacts (fp32, fp16, int8; each .onnx and .ort) through
    the CLI. Measured on this 2-core machine (shared): 7-10 s in all."""
    out = tmp_path_factory.mktemp("incremental") / "export"
    started = time.perf_counter()
    assert mpx("export", "--out", out, "--mode", "incremental", "--format", "onnx",
               "--precision", ",".join(PRECISIONS), "--json") == 0
    print(f"incremental export fp32+fp16+int8: {time.perf_counter() - started:.1f} s")
    return out


@pytest.fixture(scope="module")
def imu():
    return load_sequence(GOLDEN_DIR / "sequences" / f"{SEQUENCE}.npz").imu[:FRAMES]


@pytest.fixture(scope="module")
def reference(checkpoint, imu):
    """The fp32 torch reference of the incremental mode, lookahead 4, through the stream runner."""
    return make_backend("torch", "incremental", checkpoint=checkpoint, skeleton=resolve_skeleton_for(checkpoint)).run(imu)


def _max_abs(a: dict, b: dict) -> dict[str, float]:
    return {key: float(np.max(np.abs(a[key].astype(np.float64) - b[key]))) for key in KEYS}


def test_export_lists_every_precision_with_mode_and_lookahead(exported):
    manifest = json.loads((exported / "manifest.json").read_text())
    listed = [(e["path"], e["format"], e["precision"], e["mode"], e["lookahead"]) for e in manifest["artifacts"]]
    assert listed == [(f"incremental_{p}.{suffix}", suffix, p, "incremental", 4)
                      for p in PRECISIONS for suffix in ("onnx", "ort")]
    for path, *_ in listed:
        runner = open_artifact(exported / path)
        card = runner.card.raw
        assert (card["mode"], card["lookahead"], card["output_lag_frames"], card["pruned"]) == ("incremental", 4, 4, True)
        assert runner.precision == path.split("_")[1].split(".")[0]
        # the card lists the incremental graph's own states, in its input order
        assert [s.name for s in runner.card.states] == card["input_order"][1:]
        assert {"frames", "joints_h", "pose_c", "contact_h", "vel_h"} <= {s.name for s in runner.card.states}
        assert dict(zip(card["input_order"][1:], (list(s.shape) for s in runner.card.states)))["frames"] == [5, 60]


def test_artifacts_match_the_incremental_torch_reference(exported, imu, reference):
    """fp32 (.onnx and .ort) within [accuracy.fp32]; every precision's worst difference is printed."""
    limits = budget_section(load_budgets(GOLDEN_DIR / "budgets.toml"), "accuracy.fp32", GOLDEN_DIR / "budgets.toml")
    for precision in PRECISIONS:
        for suffix in ("onnx", "ort"):
            out = open_artifact(exported / f"incremental_{precision}.{suffix}").run(imu)
            assert out["frame_index"].tolist() == [max(0, t - 4) for t in range(FRAMES)]
            diff = _max_abs(out, reference)
            print(f"incremental_{precision}.{suffix} max |diff| vs torch: "
                  + ", ".join(f"{k} {v:.2e}" for k, v in diff.items()))
            if precision == "fp32":
                for key in KEYS:
                    assert diff[key] <= limits[f"{key}_max_abs_max"], (suffix, key, diff[key])


def test_lookahead_needs_incremental_and_a_valid_value(mpx, tmp_path, capsys):
    assert mpx("export", "--out", tmp_path / "a", "--mode", "stream", "--format", "onnx", "--lookahead", "2") == 2
    assert "--lookahead" in capsys.readouterr().err
    assert mpx("export", "--out", tmp_path / "b", "--mode", "incremental", "--format", "onnx", "--lookahead", "5") == 2
    assert "--lookahead" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_lookahead_2_is_exported_picked_replayed_and_refused_by_golden_verify(mpx, tmp_path, imu, capsys):
    out = tmp_path / "l2"
    assert mpx("export", "--out", out, "--mode", "incremental", "--lookahead", "2", "--format", "onnx", "--json") == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert {e["lookahead"] for e in manifest["artifacts"]} == {2}
    assert open_artifact(out / "incremental_fp32.onnx").card.raw["lookahead"] == 2
    assert resolve_artifact(out, "incremental", lookahead=2).path.name == "incremental_fp32.onnx"
    with pytest.raises(InputError, match="lookahead 4"):
        resolve_artifact(out, "incremental", lookahead=4)
    save_npz(tmp_path / "in.npz", {"imu": imu})
    assert mpx("replay", tmp_path / "in.npz", "--artifact", out, "--mode", "incremental", "--lookahead", "2",
               "--out", tmp_path / "o.npz") == 0
    assert load_npz(tmp_path / "o.npz")["frame_index"].tolist() == [max(0, t - 2) for t in range(FRAMES)]
    assert mpx("replay", tmp_path / "in.npz", "--artifact", out / "incremental_fp32.onnx", "--mode", "incremental",
               "--lookahead", "3", "--out", tmp_path / "o3.npz") == 2
    assert "lookahead" in capsys.readouterr().err
    capsys.readouterr()
    assert mpx("golden", "verify", out / "incremental_fp32.onnx", "--sequences", SEQUENCE) == 2
    assert "lookahead 4 only" in capsys.readouterr().err


def test_compare_runs_the_torch_reference_at_b_s_lookahead_and_refuses_two_lookaheads(mpx, exported, tmp_path, capsys):
    """The torch reference ran lookahead 4 against a lookahead-3 export, so an exact fp32 graph failed
    every fp32 budget (exit 1), as did two artifacts of different lookaheads: one's rows describe other
    frames than the other's."""
    out = tmp_path / "l3"
    assert mpx("export", "--out", out, "--mode", "incremental", "--lookahead", "3", "--format", "onnx") == 0
    sequence = ("--sequences", GOLDEN_DIR / "sequences" / f"{SEQUENCE}.npz", "--budget", GOLDEN_DIR / "budgets.toml")
    assert mpx("compare", f"torch:{DEMO_CHECKPOINT}", out / "incremental_fp32.onnx", *sequence) == 0
    capsys.readouterr()
    assert mpx("compare", exported / "incremental_fp32.onnx", out / "incremental_fp32.onnx", *sequence) == 2
    assert "field 'model_card.lookahead'" in capsys.readouterr().err


def test_replay_picks_the_incremental_artifact_in_both_clis(mpx, exported, imu, tmp_path, capsys):
    from reference_runtime.cli import main as runtime_main

    save_npz(tmp_path / "in.npz", {"imu": imu})
    capsys.readouterr()
    assert mpx("replay", tmp_path / "in.npz", "--artifact", exported, "--mode", "incremental", "--precision", "int8",
               "--out", tmp_path / "mpx.npz", "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["mode"], summary["lookahead"], summary["precision"]) == ("incremental", 4, "int8")
    assert summary["artifact"].endswith("incremental_int8.onnx")
    with pytest.raises(SystemExit) as exit_info:
        runtime_main(["replay", str(tmp_path / "in.npz"), "--artifact", str(exported), "--mode", "incremental",
                      "--precision", "int8", "--format", "ort", "--out", str(tmp_path / "rt.npz"), "--json"])
    assert exit_info.value.code == 0
    assert json.loads(capsys.readouterr().out)["artifact"].endswith("incremental_int8.ort")
    mpx_out, rt_out = load_npz(tmp_path / "mpx.npz"), load_npz(tmp_path / "rt.npz")
    assert rt_out["frame_index"].tolist() == [max(0, t - 4) for t in range(FRAMES)]
    for key in KEYS:  # the .ort holds the .onnx graph: the same numbers
        np.testing.assert_allclose(rt_out[key], mpx_out[key], atol=1e-5, err_msg=key)


def test_int8_static_quantizes_the_incremental_graph(mpx, exported, imu, reference, tmp_path):
    """int8-static calibrates on the graph's own inputs, its states included; the card keeps mode and lookahead."""
    save_npz(tmp_path / "calib.npz", {"imu": imu[:30]})
    assert mpx("quantize", exported / "incremental_fp32.onnx", "--precision", "int8-static",
               "--sequences", tmp_path / "calib.npz", "--out", tmp_path / "static.onnx") == 0
    _check_quantized(tmp_path / "static.onnx", "int8-static", imu, reference)


def test_int8_static_keeps_the_cell_states_fp32_and_meets_the_golden_budgets(mpx, exported, tmp_path, capsys):
    """The incremental graph carries every forward LSTM's cell state c from call to call, so an int8 c
    is rounded again every frame. Calibrated as here (2 s of each procedural motion), int8 c measured on
    these two goldens 4.5 deg mean, 27.6 deg p99, 34 cm per 10 s of drift (budgets 2, 8, 3); fp32 c
    0.22 deg, 1.3 deg, 1.3 cm. The LSTMs' inputs, hidden states and weights stay static int8. 26 s here."""
    import onnx

    from mobileposer_export.quantize.calibration import procedural_sequences
    from mobileposer_export.quantize.onnx_quant import quantize_int8_static

    out = quantize_int8_static(exported / "incremental_fp32.onnx", tmp_path / "static.onnx",
                               procedural_sequences(seconds=2.0))
    nodes = onnx.load(str(out)).graph.node
    dequantized = {n.output[0] for n in nodes if n.op_type == "DequantizeLinear"}
    quantized = {n.input[0] for n in nodes if n.op_type == "QuantizeLinear"}
    lstms = [n for n in nodes if n.op_type == "LSTM"]
    # per block and layer a forward step at o and a backward run; the forward past o for all but the
    # pruned top layers of pose and contact (4); the velocity LSTM's two layers (2)
    assert len(lstms) == 3 * 2 * 2 + 4 + 2
    for lstm in lstms:
        x, w, r, b, _, initial_h, initial_c = lstm.input
        assert {x, w, r, b, initial_h} <= dequantized and initial_c not in dequantized, lstm.name
        assert lstm.output[1] in quantized and lstm.output[2] not in quantized, lstm.name  # Y_h int8, Y_c fp32
    runner = open_artifact(out)
    assert runner.precision == "int8-static" and runner.card.raw["int8_scheme"]["cell_states"].startswith("fp32")
    capsys.readouterr()
    code = mpx("golden", "verify", out, "--sequences", "walk_lw_rp_h,sit_stand_lp_h", "--json")
    report = json.loads(capsys.readouterr().out)["reports"][0]
    print("golden verify incremental int8-static: " + ", ".join(f"{c['metric']} {c['measured']:.3g}" for c in report["checks"]))
    assert report["budget_section"] == "accuracy.int8-static" and code == 0


@pytest.mark.slow
def test_auto_plan_of_the_incremental_graph_is_applied_as_mixed(mpx, exported, imu, reference, tmp_path):
    """--auto finds a plan of the incremental graph's nodes (its forward LSTMs that share one weight
    planned alike), which --precision mixed applies. About 70 s on this loaded 2-core machine."""
    save_npz(tmp_path / "calib.npz", {"imu": imu[:30]})
    fp32 = exported / "incremental_fp32.onnx"
    started = time.perf_counter()
    assert mpx("quantize", fp32, "--auto", "--sequences", tmp_path / "calib.npz", "--out", tmp_path / "plan.json") == 0
    print(f"mpx quantize --auto on the incremental graph (30 frames): {time.perf_counter() - started:.1f} s")
    nodes = json.loads((tmp_path / "plan.json").read_text())["nodes"]
    assert nodes["/joints/forward_layers.0/LSTM"] == nodes["/joints/forward_layers.0_1/LSTM"]
    assert mpx("quantize", fp32, "--precision", "mixed", "--plan", tmp_path / "plan.json", "--out", tmp_path / "mixed.onnx") == 0
    _check_quantized(tmp_path / "mixed.onnx", "mixed", imu, reference)


def test_a_plan_splitting_shared_weights_is_refused(exported, tmp_path):
    from reference_runtime.artifacts.config import Precision, QuantizationPlan, write_plan
    from mobileposer_export.quantize.artifact import quantize_artifact

    plan = write_plan(tmp_path / "plan.json", QuantizationPlan({"/joints/forward_layers.0/LSTM": Precision.INT8}))
    with pytest.raises(InputError) as info:
        quantize_artifact(exported / "incremental_fp32.onnx", tmp_path / "mixed.onnx", "mixed", plan_path=plan)
    assert info.value.field == "nodes./joints/forward_layers.0_1/LSTM"
    assert not (tmp_path / "mixed.onnx").exists()


def _check_quantized(path, precision, imu, reference):
    runner = open_artifact(path)
    assert (runner.mode, runner.lookahead, runner.precision) == ("incremental", 4, precision)
    diff = _max_abs(runner.run(imu), reference)
    print(f"incremental {precision} max |diff| vs torch: " + ", ".join(f"{k} {v:.2e}" for k, v in diff.items()))
    assert diff["joints"] < 0.1  # a quantized, not a broken, graph (its budgets: the golden verify test)


def _golden_dir(tmp_path, checkpoint, configs):
    """A golden directory of one sequence, written by the generator's own code path."""
    from mobileposer_export.validation.golden import write_files, write_manifest

    golden = tmp_path / "golden"
    golden.mkdir(parents=True)
    shutil.copyfile(GOLDEN_DIR / "budgets.toml", golden / "budgets.toml")
    files = write_files(golden, checkpoint, names=[SEQUENCE], configs=configs) + [golden / "budgets.toml"]
    write_manifest(golden, DEMO_CHECKPOINT, checkpoint, files, names=[SEQUENCE], configs=configs)
    return golden


def test_golden_verify_judges_incremental_against_its_own_reference(mpx, exported, checkpoint, tmp_path, capsys):
    from mobileposer_export.validation.golden import EXPECTED_CONFIGS, expected_name

    assert ("incremental", False) in EXPECTED_CONFIGS  # mpx golden generate writes <sequence>_incremental.npz
    golden = _golden_dir(tmp_path, checkpoint, (("incremental", False),))
    expected = load_npz(golden / "expected" / expected_name(SEQUENCE, "incremental", False))
    assert expected["frame_index"].tolist() == [max(0, t - 4) for t in range(len(expected["frame_index"]))]
    capsys.readouterr()
    assert mpx("golden", "verify", exported, "--golden", golden, "--json") == 0
    reports = json.loads(capsys.readouterr().out)["reports"]
    assert [(r["mode"], r["lookahead"], r["budget_section"]) for r in reports] == [
        ("incremental", 4, f"accuracy.{p}") for p in PRECISIONS for _ in ("onnx", "ort")]
    for r in reports:
        print(f"golden verify {r['artifact'].rsplit('/', 1)[-1]}: "
              + ", ".join(f"{c['metric']} {c['measured']:.3g}" for c in r["checks"]))
    # goldens without incremental expected outputs: refused, naming what to regenerate
    stale = _golden_dir(tmp_path / "stale", checkpoint, (("stream", False),))
    assert mpx("golden", "verify", exported / "incremental_fp32.onnx", "--golden", stale) == 2
    assert "mode incremental" in capsys.readouterr().err


def test_a_manifest_relabelling_the_lookahead_is_refused(tmp_path, capsys):
    """The card states what the graph does: a manifest entry claiming another lookahead (edited by
    hand or by a tool) is refused by the runtime, naming the entry's field, not run under its label."""
    import json

    from mobileposer_export.export.pipeline import export_artifacts
    from mobileposer_export.model.checkpoints import Checkpoint, seeded_model
    from reference_runtime.body.skeleton import default_skeleton
    from reference_runtime.errors import InputError
    from reference_runtime.runner import open_artifact
    out = tmp_path / "exp"
    export_artifacts(Checkpoint(seeded_model(3).state_dict(), "seeded"), default_skeleton(), out,
                     modes=("incremental",), formats=("onnx",), progress=False, lookahead=4)
    manifest = json.loads((out / "manifest.json").read_text())
    for entry in manifest["artifacts"]:
        entry["lookahead"] = 2
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError) as info:
        open_artifact(out, mode="incremental")
    assert info.value.field == "artifacts[incremental_fp32.onnx].lookahead", info.value
