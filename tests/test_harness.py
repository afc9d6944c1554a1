"""The one compare-and-judge harness: a known perturbation of a real backend fails exactly the budget
rows it should, with measured and limit reported; groups, recorded outputs and the report's section."""

from __future__ import annotations

import numpy as np
import pytest

from reference_runtime.comparator.harness import Recorded, evaluate

from mobileposer_export.backends import make_backend
from mobileposer_export.defaults import GOLDEN_DIR
from mobileposer_export.validation.compare import load_sequence

FRAMES = 45
NAMES = ("walk_lw_rp_h", "squat_rp")
SHIFT_M = 0.01  # added to B's translation from STEP_FRAME on, in the first sequence only
STEP_FRAME = 20


def onnx(path):
    return make_backend("onnx", None, artifact=path)


def sequences():
    from dataclasses import replace

    return [replace(s, imu=s.imu[:FRAMES], frame_kinds=None if s.frame_kinds is None else s.frame_kinds[:FRAMES])
            for s in (load_sequence(GOLDEN_DIR / "sequences" / f"{n}.npz") for n in NAMES)]


class Shifted:
    """A real runner whose translation is moved SHIFT_M along x from STEP_FRAME on, for one sequence."""

    def __init__(self, runner, victim):
        self.runner, self.victim = runner, victim
        self.mode, self.skeleton, self.precision, self.path = runner.mode, runner.skeleton, runner.precision, runner.path

    def run(self, imu):
        out = self.runner.run(imu)
        if imu is self.victim.imu:
            out["tran"] = out["tran"].copy()
            out["tran"][STEP_FRAME:, 0] += np.float32(SHIFT_M)
        return out


LIMITS = {"tran_max_abs_max": 0.005, "pose_max_abs_max": 1e-6, "mean_angle_deg_max": 0.01,
          "contact_agreement_min": 0.999, "joints_max_abs_max": 1e-6}


def test_a_shifted_translation_fails_exactly_the_translation_row(demo_export):
    seqs = sequences()
    a = onnx(demo_export / "stream_fp32.onnx")
    b = Shifted(onnx(demo_export / "stream_fp32.onnx"), seqs[0])
    result = evaluate(a, b, seqs, LIMITS)
    assert result.passed is False
    rows = {c.metric: c for c in result.checks}
    assert [c.metric for c in result.checks] == ["tran_max_abs", "pose_max_abs", "mean_angle_deg",
                                                 "contact_agreement", "joints_max_abs", "pose_rotation_error",
                                                 "nonfinite_frames"]
    assert {m for m, c in rows.items() if not c.passed} == {"tran_max_abs"}
    tran = rows["tran_max_abs"].to_dict()
    assert tran["limit"] == 0.005 and tran["kind"] == "max"
    assert tran["measured"] == pytest.approx(SHIFT_M, abs=1e-6)  # float32 rounding of tran + shift
    assert rows["pose_max_abs"].measured == 0 and rows["contact_agreement"].measured == 1.0
    # per sequence: the step, where it is; per combo: only the victim's combination moved
    victim, other = result.sequences
    assert victim.differences["tran_error_cm"][:STEP_FRAME].max() == pytest.approx(0, abs=1e-4)
    assert victim.differences["tran_error_cm"][STEP_FRAME:].min() == pytest.approx(SHIFT_M * 100, abs=1e-3)
    assert other.differences["tran_error_cm"].max() == 0
    assert result.by_combo[seqs[1].combo]["tran_drift_cm_per_10s"] == 0
    assert result.by_combo[seqs[0].combo]["tran_drift_cm_per_10s"] > 0
    assert set(result.by_kind) == {s.kind for s in seqs}
    assert result.summary["frames"] == 2 * FRAMES and result.per_joint["pelvis"]["mean_angle_deg"] == 0


def test_recorded_outputs_stand_for_a_backend(demo_export):
    """A's outputs kept from one evaluation, or read by a function as golden verify does, judge B as A itself did."""
    seqs = sequences()
    a, b = onnx(demo_export / "stream_fp32.onnx"), onnx(demo_export / "stream_int8.onnx")
    first = evaluate(a, b, seqs, LIMITS)
    again = evaluate(Recorded(first.outputs_a()), b, seqs, LIMITS)
    by_name = dict(zip(NAMES, first.outputs_a()))
    read = evaluate(Recorded(lambda seq: by_name[seq.name]), b, seqs, LIMITS)
    assert first.figures["mean_angle_deg"] > 0  # int8 differs from fp32
    for other in (again, read):
        assert other.figures == first.figures
        assert [c.to_dict() for c in other.checks] == [c.to_dict() for c in first.checks]
    assert evaluate(a, b, seqs).passed is None and evaluate(a, b, seqs).checks == []


def test_the_report_judges_by_the_measured_precision_not_the_manifests(demo_export):
    """A manifest entry claiming `mixed` for a graph that measures int8 (a plan may put exactly the
    int8 nodes in int8) is judged by [accuracy.int8], as golden verify judges it."""
    from reference_runtime.comparator.budgets import load_budgets

    from mobileposer_export.report import collect

    artifacts, _ = collect.select_artifacts(demo_export, "stream")
    int8 = next(x for x in artifacts if x.precision == "int8")
    int8.precision = "mixed"  # what the manifest says
    runners = {x.name: onnx(x.path) for x in artifacts}
    assert runners[int8.name].precision == "int8"
    report_sequences = [collect.load_report_sequence(GOLDEN_DIR / "sequences" / f"{n}.npz", FRAMES) for n in NAMES]
    summaries, _ = collect.accuracy(runners[artifacts[0].name], artifacts, runners, report_sequences,
                                    runners[int8.name].skeleton, load_budgets(GOLDEN_DIR / "budgets.toml"),
                                    GOLDEN_DIR / "budgets.toml")
    assert summaries[int8.name]["budget"]["section"] == "accuracy.int8"
    assert summaries[artifacts[0].name]["budget"]["section"] == "accuracy.fp32"


def test_a_side_holding_another_skeleton_than_the_joints_are_placed_with_is_refused(demo_export, tmp_path):
    """The report passes its reference's skeleton: an artifact whose card claims another body was judged
    with the reference's, every figure agreeing. Either side, named or not, is checked against it."""
    from dataclasses import replace

    from reference_runtime.errors import InputError

    seqs = sequences()
    b = onnx(demo_export / "stream_fp32.onnx")
    first = evaluate(b, b, seqs)
    taller = replace(b.skeleton, rest_joints=b.skeleton.rest_joints * 1.1)
    recorded = Recorded(first.outputs_a(), taller, tmp_path / "recorded.npz")
    for a, side, skeleton in ((Recorded(first.outputs_a()), b, taller), (recorded, b, None), (b, recorded, None)):
        with pytest.raises(InputError) as info:
            evaluate(a, side, seqs, skeleton=skeleton)
        assert info.value.field == "model_card.skeleton"
    assert evaluate(Recorded(first.outputs_a(), b.skeleton), b, seqs, skeleton=b.skeleton).figures == first.figures


class FailsOnce:
    """A real backend whose call number `at` after each reset gives a non-finite output (step -> None),
    as a graph with a NaN on one input peak does; the stream runner repeats its last result, flagged."""

    def __init__(self, backend, at):
        self.backend, self.at = backend, at
        for name in ("name", "path", "mode", "precision", "skeleton", "card", "lookahead"):
            setattr(self, name, getattr(backend, name))

    def reset(self):
        self.backend.reset()
        self.calls = 0

    def step(self, frame):
        self.calls += 1
        result = self.backend.step(frame)
        return None if self.calls == self.at else result


def test_a_frame_the_graph_could_not_compute_fails_the_verdict(demo_export):
    """One repeated (output_nonfinite) frame moved no figure past an int8 budget: verify and compare passed."""
    from reference_runtime.stream import StreamRunner

    seqs = sequences()
    a, b = onnx(demo_export / "stream_fp32.onnx"), onnx(demo_export / "stream_fp32.onnx")
    b = StreamRunner(FailsOnce(b.backend, at=FRAMES - 5))
    limits = {"mean_angle_deg_max": 1.5, "tran_max_abs_max": 0.03}
    result = evaluate(a, b, seqs, limits)
    rows = {c.metric: c for c in result.checks}
    assert rows["nonfinite_frames"].measured == len(seqs) and not rows["nonfinite_frames"].passed
    assert rows["mean_angle_deg"].passed and rows["tran_max_abs"].passed  # what the budgets alone saw
    assert result.passed is False
    assert evaluate(a, onnx(demo_export / "stream_fp32.onnx"), seqs, limits).passed is True


def test_a_verdict_on_frames_without_any_device_is_refused(demo_export):
    """An all-zero recording (every frame flagged no_devices) met every budget: there is nothing to judge."""
    from dataclasses import replace

    from reference_runtime.errors import InputError

    seqs = sequences()
    seqs[1] = replace(seqs[1], imu=np.zeros_like(seqs[1].imu))
    a = onnx(demo_export / "stream_fp32.onnx")
    with pytest.raises(InputError, match="device"):
        evaluate(a, a, seqs, LIMITS)
    assert evaluate(a, a, seqs).passed is None  # without a budget, the figures are still reported


class Edited:
    """A real runner whose outputs `edit(outputs)` changes after each run, as a graph with one extra node would."""

    def __init__(self, runner, edit):
        self.runner, self.edit = runner, edit
        self.mode, self.skeleton, self.precision, self.path = runner.mode, runner.skeleton, runner.precision, runner.path

    def run(self, imu):
        out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.runner.run(imu).items()}
        self.edit(out)
        return out


def _one_joint_30_cm_up(out):
    out["joints"][:, 20, 1] += np.float32(0.30)


def _contact_logits_times_5(out):
    out["contact_logits"] *= np.float32(5.0)


def _translation_noise_4_mm(out):
    out["tran"][:, 0::2] += np.float32(0.004) * np.where(np.arange(len(out["tran"])) % 2, 1, -1)[:, None].astype(np.float32)


@pytest.mark.parametrize("artifact, section, edit, metric", [
    ("stream_int8.onnx", "accuracy.int8", _one_joint_30_cm_up, "joints_max_abs"),
    ("stream_fp16.onnx", "accuracy.fp16", _contact_logits_times_5, "contact_logits_mean_abs"),
    ("stream_int8.onnx", "accuracy.int8", _translation_noise_4_mm, "difference_jitter"),
])
def test_the_golden_budgets_fail_an_output_wrong_where_no_other_figure_looks(demo_stream_all, artifact, section,
                                                                             edit, metric):
    """Fourth hostile review: one joint 30 cm off (joints_mean_abs averages it over 72 numbers), contact
    logits 5 times too large at fp16 (agreement sees only their sign) and 4 mm of translation noise a
    frame (jitter was measured, never limited) each met every limit of their precision's section."""
    from reference_runtime.comparator.budgets import budget_section, load_budgets

    limits = budget_section(load_budgets(GOLDEN_DIR / "budgets.toml"), section, "budgets.toml")
    seqs = sequences()
    a, b = onnx(demo_stream_all / "stream_fp32.onnx"), onnx(demo_stream_all / artifact)
    honest = evaluate(a, b, seqs, limits)
    assert honest.passed, [c.to_dict() for c in honest.checks if not c.passed]
    edited = evaluate(Recorded(honest.outputs_a()), Edited(b, edit), seqs, limits)
    assert {c.metric for c in edited.checks if not c.passed} == {metric}
