"""Golden suite: fresh exports of the demo checkpoint against golden/expected and golden/budgets.toml,
stale-golden detection, deterministic regeneration, and the one 60 Hz latency gate."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import onnx
import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from reference_runtime.errors import InputError

if not (GOLDEN_DIR / "MANIFEST.json").is_file() or not DEMO_CHECKPOINT.is_file():
    pytest.skip("needs golden/MANIFEST.json and golden/checkpoints/demo.pt (mpx golden generate)", allow_module_level=True)

from mobileposer_export.model.checkpoints import load_checkpoint  # noqa: E402
from mobileposer_export.validation.golden import check_manifest, verify_artifact, write_files  # noqa: E402
from test_measured_precision import card_of, set_card  # noqa: E402

# One sequence where a check only needs a verdict to flip (a perturbed head): every sequence is judged
# by the budget tests, and each verify over all 13 costs 10-30 s. Jumping jacks, because the velocity
# head reaches the translation only while no foot is in contact (walking's translation follows the feet).
ONE_SEQUENCE = ["jumping_jacks_lw_lp_h"]


def test_manifest_matches_every_golden_file():
    manifest = check_manifest()
    assert manifest["checkpoint"]["sha256"] == load_checkpoint(DEMO_CHECKPOINT).sha256
    assert len(manifest["sequences"]) >= 12 and any("recording" in s for s in manifest["sequences"])
    combos = {s["combo"] for s in manifest["sequences"]}
    assert {len(c.split("_")) for c in combos} == {1, 2, 3}


ONNX_ARTIFACTS = ["stream_fp32.onnx", "compat_fp32.onnx", "stream_fp32.ort", "stream_fp16.onnx", "stream_int8.onnx",
                  "stream_int8-static.onnx", "stream_mixed.onnx"]


def report_text(report):
    return "; ".join(f"{c['metric']}={c['measured']:.4g} ({c['kind']} {c['limit']:g})" for c in report["checks"])


@pytest.fixture(scope="module")
def incremental_exports(demo_incremental_all):
    """The incremental ONNX artifacts, once the goldens hold the incremental reference's outputs."""
    if {"mode": "incremental", "physics": False} not in check_manifest().get("expected", []):
        pytest.skip("the goldens predate the incremental mode's expected outputs; run `mpx golden generate`")
    return demo_incremental_all


@pytest.mark.parametrize("name", ["incremental_fp32.onnx", "incremental_fp16.onnx", "incremental_int8.onnx",
                                  "incremental_int8-static.onnx"])
def test_incremental_artifacts_meet_golden_budgets(incremental_exports, name):
    """Judged against the incremental torch reference (lookahead 4) under their precision's section."""
    report = verify_artifact(incremental_exports / name)
    assert (report["mode"], report["lookahead"]) == ("incremental", 4)
    assert report["passed"], report_text(report)


@pytest.mark.parametrize("name", ONNX_ARTIFACTS)
def test_onnx_artifacts_meet_golden_budgets(demo_artifact, name):
    report = verify_artifact(demo_artifact(name))
    assert report["passed"], report_text(report)


def test_fp32_with_physics_meets_its_budget(demo_artifact):
    report = verify_artifact(demo_artifact("stream_fp32.onnx"), physics=True)
    assert report["budget_section"] == "accuracy.fp32-physics"
    assert report["passed"], report_text(report)


def _mpx(*args):
    return subprocess.run([sys.executable, "-m", "mobileposer_export", *map(str, args)], capture_output=True, text=True)


def _perturbed_copy(source, weight_name, out, scale):
    model = onnx.load(str(source))
    weight = next(i for i in model.graph.initializer if i.name == weight_name)
    values = onnx.numpy_helper.to_array(weight).copy()
    values += np.random.default_rng(0).normal(scale=scale, size=values.shape).astype(np.float32)
    weight.CopyFrom(onnx.numpy_helper.from_array(values, weight.name))
    onnx.save(model, str(out))
    return out


def test_a_card_claiming_another_skeleton_is_refused_by_verify_and_compare(demo_artifact, tmp_path):
    """A card whose skeleton was scaled 1.3x (name kept) passed golden verify, exit 0, and compare with
    the real graph: both sides' joints were placed with that one skeleton, so every figure agreed, while
    a consumer of the card (the runtime's global joints, the physics) gets a body 1.3x the goldens'."""
    fp32 = demo_artifact("stream_fp32.onnx")
    model = onnx.load(str(fp32))
    card = card_of(model)
    card["skeleton"]["rest_joints"] = [[1.3 * v for v in joint] for joint in card["skeleton"]["rest_joints"]]
    card["floor_y"] *= 1.3  # consistent with itself: its floor and its feet's start are the scaled body's
    feet = next(s for s in card["states"] if s["name"] == "last_feet")
    feet["initial"] = [[1.3 * v for v in foot] for foot in feet["initial"]]
    set_card(model, card)
    forged = tmp_path / "forged.onnx"
    onnx.save(model, str(forged))
    for argv in (("golden", "verify", forged, "--sequences", ",".join(ONE_SEQUENCE)),
                 ("compare", fp32, forged, "--sequences", GOLDEN_DIR / "sequences" / f"{ONE_SEQUENCE[0]}.npz")):
        proc = _mpx(*argv)
        assert proc.returncode == 2, (argv[0], proc.returncode, proc.stdout[-1500:])
        error = proc.stderr.strip().splitlines()[-1]
        assert str(forged) in error and "field 'model_card.skeleton'" in error and "Traceback" not in proc.stderr, error


def _output_edited(source, output, op, constant, out):
    """The artifact with its output `output` replaced by op(constant, output), what the graph computes
    from it (states fed back) untouched: only what a consumer reads changes."""
    model = onnx.load(str(source))
    graph = model.graph
    raw = f"{output}_raw"
    for node in graph.node:
        node.output[:] = [raw if o == output else o for o in node.output]
        node.input[:] = [raw if i == output else i for i in node.input]
    graph.initializer.append(onnx.numpy_helper.from_array(np.asarray(constant, np.float32), f"{output}_edit"))
    graph.node.append(onnx.helper.make_node(op, [f"{output}_edit", raw], [output], name=f"{output}_edit"))
    card = card_of(model)
    for state in card["states"]:  # tran doubles as the next tran_prev: the state keeps the graph's own
        if state["output"] == output:
            state["output"] = raw
            copy = onnx.ValueInfoProto()
            copy.CopyFrom(next(o for o in graph.output if o.name == output))
            copy.name = raw
            graph.output.append(copy)
    set_card(model, card)
    onnx.save(model, str(out))
    return out


def _pose_left_multiplied(source, matrix, out):
    return _output_edited(source, "pose", "MatMul", matrix, out)


def test_every_accuracy_section_judges_every_output():
    """Each section limits the pose (angles or tensor), the joints, the translation itself (not only its
    drift) and the contacts: a consumer reads them all."""
    from reference_runtime.comparator.budgets import load_budgets

    sections = load_budgets(GOLDEN_DIR / "budgets.toml")["accuracy"]
    for name, limits in sections.items():
        metrics = {key.rsplit("_", 1)[0] for key in limits}
        assert metrics & {"pose_max_abs", "mean_angle_deg"}, name
        assert any(m.startswith("joints_") for m in metrics) and "tran_max_abs" in metrics, name
        assert metrics & {"contact_logits_max_abs", "contact_agreement"}, name
        if "pose_max_abs" not in metrics:  # a lossy section (the exact ones limit every tensor's largest error)
            # one joint far off, the logits' size (agreement sees only their sign) and the jitter B adds
            assert {"joints_max_abs", "difference_jitter"} <= metrics, name
            assert metrics & {"contact_logits_max_abs", "contact_logits_mean_abs"}, name


@pytest.mark.parametrize("name", ["stream_int8.onnx", "stream_int8-static.onnx"])
def test_every_output_is_judged_at_every_precision(demo_artifact, tmp_path, name):
    """Only the fp32 section judged joints and absolute translation: an int8 graph whose joints output
    was all zeros, or whose translation output was 5 m off (drift measures displacement), passed."""
    artifact = demo_artifact(name)
    for output, op, constant, metric in (("joints", "Mul", 0.0, "joints_mean_abs"),
                                         ("tran", "Add", [5.0, 0.0, 0.0], "tran_max_abs")):
        report = verify_artifact(_output_edited(artifact, output, op, constant, tmp_path / f"{output}.onnx"),
                                 sequences=ONE_SEQUENCE)
        rows = {c["metric"]: c["passed"] for c in report["checks"]}
        assert rows.get(metric) is False and not report["passed"], (output, report_text(report))


def test_a_zeroed_velocity_output_fails_the_physics_verdict(demo_artifact, tmp_path):
    """joint_velocity is read only by the physics: zeroed, the physics verdict moved from mean 1.8e-5 deg
    to 0.155 deg and still met the old fp32-physics limits (0.2 / 2.0 deg)."""
    artifact = demo_artifact("stream_fp32.onnx")
    zeroed = _output_edited(artifact, "joint_velocity", "Mul", 0.0, tmp_path / "velocity0.onnx")
    report = verify_artifact(zeroed, sequences=["walk_rp"], physics=True)  # there: mean 0.13, p99 0.47 deg
    assert report["budget_section"] == "accuracy.fp32-physics" and not report["passed"], report_text(report)


def test_pose_outputs_that_are_not_rotations_fail_the_verdict(demo_artifact, tmp_path):
    """A failing int8 graph (pose turned 0.3 degrees) passed once its matrices were also scaled 3x: the
    angle between non-rotations shrinks. Every verdict now checks both sides' poses are rotations."""
    c, s = np.cos(np.radians(0.3)), np.sin(np.radians(0.3))
    turn = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    int8 = demo_artifact("stream_int8.onnx")
    turned = verify_artifact(_pose_left_multiplied(int8, turn, tmp_path / "turned.onnx"), sequences=ONE_SEQUENCE)
    scaled = verify_artifact(_pose_left_multiplied(int8, 3 * turn, tmp_path / "scaled.onnx"), sequences=ONE_SEQUENCE)
    rows = {name: {c["metric"]: c for c in report["checks"]} for name, report in (("turned", turned), ("scaled", scaled))}
    assert rows["turned"]["pose_rotation_error"]["passed"] and not turned["passed"], report_text(turned)
    assert rows["scaled"]["mean_angle_deg"]["measured"] < rows["turned"]["mean_angle_deg"]["measured"]
    assert not rows["scaled"]["pose_rotation_error"]["passed"] and not scaled["passed"], report_text(scaled)


def test_cli_verify_passes_then_a_perturbed_artifact_fails_on_the_right_row(demo_artifact, tmp_path):
    fp32 = demo_artifact("stream_fp32.onnx")
    one = ("--sequences", ",".join(ONE_SEQUENCE))
    proc = _mpx("golden", "verify", fp32, *one, "--json")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr
    assert json.loads(proc.stdout)["passed"]
    perturbed = _perturbed_copy(fp32, "pose_net.linear2.weight", tmp_path / "perturbed.onnx", scale=2e-3)
    proc = _mpx("golden", "verify", perturbed, *one, "--json")
    assert proc.returncode == 1
    checks = {c["metric"]: c for c in json.loads(proc.stdout)["reports"][0]["checks"]}
    assert not checks["pose_max_abs"]["passed"] and not checks["mean_angle_deg"]["passed"]
    assert checks["joints_max_abs"]["passed"] and checks["contact_logits_max_abs"]["passed"]  # only the pose head moved
    table = _mpx("golden", "verify", perturbed, *one).stdout
    assert "pose_max_abs" in table and "FAIL" in table


# Each head's output bias (every head keeps it by name in the graph), perturbed: the rows that must fail, and the rows that must still pass
# because that head does not feed them (contact and velocity only reach the translation).
HEADS = {
    "joints_net": ({"joints_max_abs"}, set()),
    "pose_net": ({"pose_max_abs", "mean_angle_deg"}, {"joints_max_abs", "contact_logits_max_abs", "tran_max_abs"}),
    "contact_net": ({"contact_logits_max_abs"}, {"pose_max_abs", "joints_max_abs", "mean_angle_deg"}),
    "velocity_net": ({"tran_max_abs"}, {"pose_max_abs", "joints_max_abs", "contact_logits_max_abs", "mean_angle_deg"}),
}


@pytest.mark.parametrize("head", sorted(HEADS))
def test_a_perturbed_head_fails_verify_on_its_own_rows(demo_artifact, tmp_path, head):
    must_fail, must_pass = HEADS[head]
    perturbed = _perturbed_copy(demo_artifact("stream_fp32.onnx"), f"{head}.linear2.bias",
                                tmp_path / f"{head}.onnx", scale=2e-3)
    report = verify_artifact(perturbed, sequences=ONE_SEQUENCE)
    checks = {c["metric"]: c["passed"] for c in report["checks"]}
    assert not report["passed"]
    assert not any(checks[m] for m in must_fail), report_text(report)
    assert all(checks[m] for m in must_pass), report_text(report)


def test_a_consistently_forged_golden_file_is_caught_by_the_comparison(tmp_path, demo_artifact):
    """An expected output edited together with its manifest hash passes the stale check; the honest
    artifact must then fail verify on the edited quantity."""
    from mobileposer_export.model.checkpoints import file_sha256
    from reference_runtime.io.files import save_npz_deterministic

    copy = tmp_path / "golden"
    shutil.copytree(GOLDEN_DIR, copy, ignore=shutil.ignore_patterns("checkpoints"))
    rel = "expected/walk_lw_rp_h_stream.npz"
    with np.load(copy / rel) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["tran"][60:, 0] += 0.01  # 1 cm from frame 60 on
    save_npz_deterministic(copy / rel, arrays)
    manifest = json.loads((copy / "MANIFEST.json").read_text())
    manifest["files"][rel] = file_sha256(copy / rel)
    (copy / "MANIFEST.json").write_text(json.dumps(manifest))
    check_manifest(copy)
    report = verify_artifact(demo_artifact("stream_fp32.onnx"), golden_dir=copy, sequences=["walk_lw_rp_h"])
    checks = {c["metric"]: c["passed"] for c in report["checks"]}
    assert not checks["tran_max_abs"] and checks["pose_max_abs"] and checks["joints_max_abs"]


def test_edited_golden_file_is_reported_stale(tmp_path, demo_artifact):
    copy = tmp_path / "golden"
    shutil.copytree(GOLDEN_DIR, copy, ignore=shutil.ignore_patterns("checkpoints"))
    target = copy / "expected" / "walk_lw_rp_h_stream.npz"
    with np.load(target) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["tran"][10, 0] += 0.01
    np.savez(target, **arrays)
    with pytest.raises(InputError, match="stale golden files: expected/walk_lw_rp_h_stream.npz"):
        check_manifest(copy)
    proc = _mpx("golden", "verify", demo_artifact("stream_fp32.onnx"), "--golden", copy)
    assert proc.returncode == 2 and "stale" in proc.stderr and "Traceback" not in proc.stderr


def test_a_golden_file_dropped_from_the_manifest_is_not_read(tmp_path, demo_artifact):
    """A perturbed artifact fails verify; with budgets.toml (or an expected output) loosened and dropped
    from the manifest's files it passed, exit 0: verify hashed only what the manifest listed."""
    perturbed = _perturbed_copy(demo_artifact("stream_fp32.onnx"), "pose_net.linear2.bias", tmp_path / "p.onnx", scale=2e-3)
    assert not verify_artifact(perturbed, sequences=ONE_SEQUENCE)["passed"]
    for rel, edit in (("budgets.toml", lambda path: path.write_text(path.read_text().replace(
                          "mean_angle_deg_max = 0.01", "mean_angle_deg_max = 90").replace("_max_abs_max = 1e-", "_max_abs_max = 1e+"))),
                      (f"expected/{ONE_SEQUENCE[0]}_stream.npz", lambda path: shutil.copy(path.parent / "squat_rp_stream.npz", path))):
        copy = tmp_path / rel.replace("/", "_")
        shutil.copytree(GOLDEN_DIR, copy, ignore=shutil.ignore_patterns("checkpoints"))
        edit(copy / rel)
        manifest = json.loads((copy / "MANIFEST.json").read_text())
        del manifest["files"][rel]
        (copy / "MANIFEST.json").write_text(json.dumps(manifest))
        proc = _mpx("golden", "verify", perturbed, "--golden", copy, "--sequences", ",".join(ONE_SEQUENCE))
        assert proc.returncode == 2 and f"does not list {rel}" in proc.stderr, (rel, proc.returncode, proc.stderr[-500:])


@pytest.mark.parametrize("field, edit", [
    (None, lambda m: list(m)), ("files", lambda m: dict(m, files=list(m["files"]))),
    ("checkpoint", lambda m: {k: v for k, v in m.items() if k != "checkpoint"}),
    ("sequences", lambda m: dict(m, sequences=[{"kind": "walk"}])), ("expected", lambda m: dict(m, expected="stream")),
    ("sequences", lambda m: dict(m, sequences=[])),  # no verdict over nothing (a ValueError traceback)
    # two sequences kept, every file still hashed: verify's default narrowed to them, and passed a graph
    # that fails on the others
    ("sequences", lambda m: dict(m, sequences=[q for q in m["sequences"] if q["name"] in ("idle_lp", "squat_rp")])),
    ("skeleton", lambda m: dict(m, skeleton=[1, 2])),
    ("files.../budgets.toml", lambda m: dict(m, files={**m["files"], "../budgets.toml": "0" * 64})),
])
def test_a_malformed_golden_manifest_is_one_line_exit_2(tmp_path, demo_artifact, field, edit):
    """Each raised a traceback (AttributeError, KeyError, TypeError) that exited 1, read as a budget failure."""
    copy = tmp_path / "golden"
    shutil.copytree(GOLDEN_DIR, copy, ignore=shutil.ignore_patterns("checkpoints", "expected"))
    (copy / "MANIFEST.json").write_text(json.dumps(edit(json.loads((GOLDEN_DIR / "MANIFEST.json").read_text()))))
    with pytest.raises(InputError) as info:
        check_manifest(copy)
    assert info.value.field == field, str(info.value)


def test_an_edited_budgets_file_is_recorded_by_a_command_and_nothing_else_is(tmp_path, demo_artifact):
    """budgets.toml is the one golden file a person writes: record-budgets records its hash (same bytes
    when nothing changed) and verify then judges by it; an edited generated file, or a section verify
    cannot judge by, is refused and the manifest left as it was."""
    from mobileposer_export.validation.golden import record_budgets

    copy = tmp_path / "golden"
    shutil.copytree(GOLDEN_DIR, copy, ignore=shutil.ignore_patterns("checkpoints"))
    original = (copy / "MANIFEST.json").read_bytes()
    record_budgets(copy)
    assert (copy / "MANIFEST.json").read_bytes() == original
    budgets = copy / "budgets.toml"
    budgets.write_text(budgets.read_text().replace("mean_angle_deg_max = 0.01", "mean_angle_deg_max = 1e-12"))
    with pytest.raises(InputError, match="record-budgets"):
        check_manifest(copy)
    record_budgets(copy)
    report = verify_artifact(demo_artifact("stream_fp32.onnx"), golden_dir=copy, sequences=ONE_SEQUENCE)
    assert {c["metric"]: c["passed"] for c in report["checks"]}["mean_angle_deg"] is False
    recorded = (copy / "MANIFEST.json").read_bytes()
    for edit in (lambda: budgets.write_text(budgets.read_text() + "\n[accuracy.loose]\njitter_b_max = 1e30\n"),
                 lambda: (copy / "expected" / "squat_rp_stream.npz").write_bytes(b"edited")):
        saved = budgets.read_text()
        edit()
        with pytest.raises(InputError):
            record_budgets(copy)
        assert (copy / "MANIFEST.json").read_bytes() == recorded
        budgets.write_text(saved)


def test_regeneration_reproduces_the_golden_files(tmp_path, demo):
    """On the machine (CPU vector units, versions) that made the goldens: the same bytes. Anywhere else
    float kernels differ by instruction set, so the same values within budgets.toml [regeneration]."""
    from reference_runtime.comparator.budgets import budget_section, load_budgets
    from mobileposer_export.model.checkpoints import file_sha256
    from mobileposer_export.validation.golden import regeneration_differences, same_float_machine

    checkpoint, _ = demo
    manifest = check_manifest()
    budgets = load_budgets(GOLDEN_DIR / "budgets.toml")
    tolerances = {physics: budget_section(budgets, "regeneration.physics" if physics else "regeneration", GOLDEN_DIR)
                  for physics in (False, True)}
    written = write_files(tmp_path, checkpoint, names=["squat_rp", "raw_walk_lw_rp_h"])
    # per sequence: its input and one file per expected config (stream, compat, offline, stream+physics,
    # incremental); the raw sequence also its recording
    assert len(written) == 2 * 6 + 1
    for path in written:
        rel = path.relative_to(tmp_path).as_posix()
        problems = regeneration_differences(path, GOLDEN_DIR / rel, tolerances[rel.endswith("_physics.npz")])
        assert not problems, f"{rel} departs from the committed file: {'; '.join(problems)}"
        if same_float_machine(manifest):
            assert file_sha256(path) == manifest["files"][rel], f"{rel} differs in bytes on the machine that made it"


def test_regeneration_check_catches_a_changed_golden_value(tmp_path):
    """The tolerance path is not blind: one joint moved by a millimetre more than allowed is reported."""
    from reference_runtime.comparator.budgets import budget_section, load_budgets
    from mobileposer_export.validation.golden import regeneration_differences
    from reference_runtime.io.files import load_npz, save_npz_deterministic

    tolerances = budget_section(load_budgets(GOLDEN_DIR / "budgets.toml"), "regeneration", GOLDEN_DIR / "budgets.toml")
    committed = GOLDEN_DIR / "expected" / "squat_rp_stream.npz"
    arrays = load_npz(committed)
    arrays["joints"][40, 10, 1] += tolerances.get("joints_abs_max", tolerances["float_abs_max"]) + 1e-3
    changed = save_npz_deterministic(tmp_path / "changed.npz", arrays)
    assert regeneration_differences(committed, committed, tolerances) == []
    assert [p.split(":")[0] for p in regeneration_differences(changed, committed, tolerances)] == ["joints"]


ROUNDS = 5
FRAME_BUDGET_MS = 1000 / 60


class _RunnableWait:
    """Nanoseconds this thread has spent runnable but waiting for a CPU that other work held: the
    second field of Linux's /proc/thread-self/schedstat (0 where the kernel does not keep it). Time a
    hypervisor takes from the whole machine is not in it."""

    def __init__(self):
        try:
            self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        except OSError:
            self._fd = None
        self.available = self._fd is not None

    def __del__(self):
        if self._fd is not None:
            os.close(self._fd)

    def __call__(self) -> int:
        if self._fd is None:
            return 0
        fields = os.pread(self._fd, 128, 0).split()
        return int(fields[1]) if len(fields) > 1 else 0


def _gate_rounds(runner, imu, rounds=ROUNDS):
    """Per round, each frame's time (ms, after 30 warm-up frames): its wall time less the time this
    thread waited, runnable, for a CPU other processes held. A step that computes, busy-waits or sleeps
    is timed in full; a busy machine's preemption is not (a whole run at a CPU share of 0.5 failed the
    gate, every round over budget). Rounds also keep the raw wall times."""
    import time

    waited_ns = _RunnableWait()
    measured = []
    for _ in range(rounds):
        runner.reset()
        wall, waited = [], []
        for frame in imu:
            wait_before, start = waited_ns(), time.perf_counter_ns()
            runner.step(frame)
            end, wait_after = time.perf_counter_ns(), waited_ns()
            wall.append((end - start) / 1e6)
            waited.append((wait_after - wait_before) / 1e6)
        wall, waited = np.array(wall[30:]), np.array(waited[30:])
        measured.append({"frame_ms": np.maximum(wall - waited, 0.0), "wall_ms": wall, "waited_ms": waited})
    return measured, os.getloadavg()


def _gate_verdict(measured, load, limit_ms):
    """Each frame's fastest time over the rounds, its p99 against the limit: a frame slowed in one round
    by what the machine did (cache, memory bandwidth, interrupts) is timed again in the others; a step
    slow in every round still fails."""
    fastest = np.min([r["frame_ms"] for r in measured], axis=0)
    p99 = float(np.percentile(fastest, 99))
    rounds = ", ".join(f"{np.percentile(r['frame_ms'], 99):.2f} ms (wall {np.percentile(r['wall_ms'], 99):.2f}, "
                       f"waited for a CPU {r['waited_ms'].sum():.0f} ms)" for r in measured)
    return p99 < limit_ms, (f"p99 of each frame's fastest round {p99:.2f} ms against {limit_ms:.2f} ms; round p99s: "
                            f"{rounds}; load average {load[0]:.2f}/{load[1]:.2f}/{load[2]:.2f}")


@pytest.fixture(scope="module")
def gate_measurement(demo_artifact):
    from mobileposer_export.validation.compare import load_sequence
    from reference_runtime.runner import Runner

    runner = Runner(demo_artifact("stream_int8.onnx"), threads=1, physics=True)
    imu = np.concatenate([load_sequence(GOLDEN_DIR / "sequences" / f"{n}.npz").imu
                          for n in ("walk_lw_rp_h", "run_rp_h", "box_lw_lp")])
    return _gate_rounds(runner, imu)


def test_latency_gate_int8_stream_with_physics_fits_60hz(gate_measurement):
    """The one timed test: p99 < 16.67 ms on one thread, over each frame's fastest of several rounds."""
    passed, message = _gate_verdict(*gate_measurement, FRAME_BUDGET_MS)
    assert passed, message



def _slowed(runner, extra_ms, is_slow):
    """Spins `extra_ms` of CPU time inside the runner's network step where is_slow(round, frame) says
    (a round starts at each reset)."""
    import time

    step, reset, at = runner.backend.step, runner.reset, {"round": -1, "frame": 0}

    def slow_step(frame):
        out = step(frame)
        if is_slow(at["round"], at["frame"]):  # CPU time, as slow code spends it, however busy the machine
            until = time.thread_time() + extra_ms / 1000
            while time.thread_time() < until:
                pass
        at["frame"] += 1
        return out

    def counting_reset():
        at["round"], at["frame"] = at["round"] + 1, 0
        reset()
    runner.backend.step, runner.reset = slow_step, counting_reset
    return runner


@pytest.mark.parametrize("is_slow, passes", [(lambda r, f: True, False), (lambda r, f: f % ROUNDS == r, True)],
                         ids=["slow-every-round", "load-preempting-other-frames-each-round"])
def test_latency_gate_fails_a_slow_step_and_survives_load(demo_artifact, is_slow, passes):
    """The gate's verdict on the real int8 runner with 20 ms added to its step: in every frame of every
    round it must fail; where load hits a fifth of the frames in each round, different ones each time
    (every round's own p99 over budget), it must still pass."""
    from mobileposer_export.validation.compare import load_sequence
    from reference_runtime.runner import Runner

    runner = _slowed(Runner(demo_artifact("stream_int8.onnx"), threads=1, physics=True), 20.0, is_slow)
    imu = load_sequence(GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz").imu[:60]
    passed, message = _gate_verdict(*_gate_rounds(runner, imu), FRAME_BUDGET_MS)
    assert passed == passes, message


def test_latency_gate_holds_on_a_saturated_machine_and_still_fails_a_slow_step(demo_artifact):
    """A busy process per CPU beside the suite's own work while the gate measures (the rounds are
    preempted throughout), and the gate still passes the real runner and fails the one 20 ms slower."""
    from mobileposer_export.validation.compare import load_sequence
    from reference_runtime.runner import Runner

    if not _RunnableWait().available:
        pytest.skip("this kernel does not report the time a thread waits for a CPU")
    imu = load_sequence(GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz").imu[:60]
    artifact = demo_artifact("stream_int8.onnx")
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 1)]
    try:
        verdicts = {}
        for name, extra_ms, rounds in (("real", 0.0, ROUNDS), ("slow", 20.0, 2)):
            runner = _slowed(Runner(artifact, threads=1, physics=True), extra_ms, lambda r, f: extra_ms > 0)
            measured, load = _gate_rounds(runner, imu, rounds)
            verdicts[name] = _gate_verdict(measured, load, FRAME_BUDGET_MS)
            assert sum(r["waited_ms"].sum() for r in measured) > 0, "the busy processes never preempted the gate"
    finally:
        for process in busy:
            process.kill()
            process.wait()
    assert verdicts["real"][0], verdicts["real"][1]
    assert not verdicts["slow"][0], verdicts["slow"][1]
