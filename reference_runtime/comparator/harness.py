"""The one compare-and-judge harness: run A and B over every sequence, diff them, judge the budgets.

`mpx compare`, `mpx golden verify`, the report and the automatic precision plan all call
`evaluate`; what differs between them is only what A and B are (a backend with `run(imu)`, or
outputs already at hand: the golden expected files, a reference's outputs kept from an earlier
evaluation) and which budget section applies.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from reference_runtime.backends.results import FLAG_SEPARATOR, NONFINITE_FLAG
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.comparator.budgets import BudgetCheck, check_budgets
from reference_runtime.comparator.comparison import (TENSOR_KEYS, budget_figures, pose_differences, rotation_error, summarize,
                                                     tensor_errors)
from reference_runtime.constants import FPS, POSE_ROTATION_TOLERANCE
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import present_sites

# A verdict is judged on at least a second of every sequence: under that, drift per 10 s is scaled up
# more than tenfold from a few frames' displacement, and a frame or two has no jitter at all (one frame
# met every budget whatever the model did).
MIN_VERDICT_FRAMES = FPS


@dataclass(frozen=True)
class ImuSequence:
    """One model-input sequence: (T, 60) IMU frames, its name, device combination and motion kind
    (frame_kinds: the kind of each frame, when the file labels them)."""
    name: str
    imu: np.ndarray
    kind: str
    combo: str
    frame_kinds: np.ndarray | None = None
    source: str | None = None  # the file it was read from, for errors

    def frame_labels(self, frame_index) -> np.ndarray:
        """`name:frame (kind)` of the frames an output's rows describe."""
        kinds = self.frame_kinds[frame_index] if self.frame_kinds is not None else [self.kind] * len(frame_index)
        return np.array([f"{self.name}:{i} ({k})" for i, k in zip(frame_index, kinds)])


class Backend(Protocol):
    """What the harness needs of a backend: a whole sequence from a reset, and what it is."""
    path: Path | None
    mode: str
    skeleton: Skeleton
    precision: str

    def run(self, imu: np.ndarray) -> dict[str, np.ndarray]: ...


class Recorded:
    """Outputs already at hand, in place of a backend: a list of output dicts, one per sequence in
    the order evaluate is given them, or a function of the sequence (e.g. one that reads the golden
    expected file)."""

    def __init__(self, outputs: Sequence[dict] | Callable[[ImuSequence], dict], skeleton: Skeleton | None = None,
                 path: Path | None = None):
        self._outputs = outputs
        self.skeleton = skeleton
        self.path = path  # where the outputs were recorded, for messages

    def outputs(self, index: int, seq: ImuSequence) -> dict:
        return self._outputs(seq) if callable(self._outputs) else self._outputs[index]


Side = Backend | Recorded


@dataclass
class SequenceResult:
    sequence: ImuSequence
    outputs_a: dict
    outputs_b: dict
    differences: dict  # pose_differences(outputs_a, outputs_b)

    @property
    def per_frame_angle_deg(self) -> np.ndarray:
        """Mean over joints of B's global joint-angle difference, per output row."""
        return self.differences["angle_deg"].mean(axis=1)


@dataclass
class Evaluation:
    """B against A: per sequence, the summary (summarize: per joint and worst frames included), the
    summary per device combination and per motion kind (without per joint / worst frames), the
    tensor errors, the flat figures budgets are written in, and the budget checks (measured vs
    limit). `passed` is None when no budget section was given."""
    sequences: list[SequenceResult]
    summary: dict
    by_combo: dict[str, dict]
    by_kind: dict[str, dict]
    tensor: dict[str, dict[str, float]]
    figures: dict[str, float]
    checks: list[BudgetCheck] = field(default_factory=list)
    passed: bool | None = None

    @property
    def per_joint(self) -> dict[str, dict[str, float]]:
        return self.summary["per_joint"]

    def outputs_a(self) -> list[dict]:
        """A's outputs, per sequence: `Recorded(evaluation.outputs_a())` reuses them as A of the next
        evaluation on the same sequences, so a slow reference runs once for several candidates."""
        return [r.outputs_a for r in self.sequences]


def _outputs(side: Side, index: int, seq: ImuSequence) -> dict:
    return side.outputs(index, seq) if isinstance(side, Recorded) else side.run(seq.imu)


def brief(summary: dict) -> dict:
    """A summary without its per-joint and worst-frame tables."""
    return {k: v for k, v in summary.items() if k not in ("per_joint", "worst_frames")}


def judge(limits: dict[str, float] | None, figures: dict[str, float]) -> tuple[list[BudgetCheck], bool | None]:
    """Every limit of a budget section against the measured figures, and with any section the output
    contract's own: both sides' poses are rotations; passed is None without a section."""
    if limits is None:
        return [], None
    checks = check_budgets(limits, figures)
    checks.append(BudgetCheck("pose_rotation_error", POSE_ROTATION_TOLERANCE, "max", figures.get("pose_rotation_error")))
    # a frame the graph could not compute is repeated from the last (flagged output_nonfinite): one
    # such frame moved no figure past a budget
    checks.append(BudgetCheck("nonfinite_frames", 0, "max", figures.get("nonfinite_frames")))
    return checks, all(c.passed for c in checks)


def nonfinite_rows(outputs: dict) -> int:
    """Rows of a runner's outputs that repeat an earlier result because the call's outputs were not
    finite (flag output_nonfinite); 0 for outputs without flags (recorded reference outputs)."""
    flags = outputs.get("flags")
    if flags is None:
        return 0
    return sum(NONFINITE_FLAG in str(row).split(FLAG_SEPARATOR) for row in np.asarray(flags).reshape(-1))


def check_judgeable(sequences: Sequence[ImuSequence]) -> None:
    """Every sequence is long enough for a budget verdict (MIN_VERDICT_FRAMES, counting only frames where
    a device is present: a recording without any met every budget), else InputError naming it."""
    for seq in sequences:
        if len(seq.imu) < MIN_VERDICT_FRAMES:
            raise InputError(seq.source or seq.name, "imu", f"a budget verdict needs at least {MIN_VERDICT_FRAMES} frames "
                                                             f"(1 s) of every sequence, got {len(seq.imu)}")
        with_device = sum(bool(present_sites(frame).any()) for frame in np.asarray(seq.imu))
        if with_device < MIN_VERDICT_FRAMES:
            raise InputError(seq.source or seq.name, "imu", f"a budget verdict needs at least {MIN_VERDICT_FRAMES} frames "
                                                             f"(1 s) with a device present, got {with_device}")


def placing_skeleton(a: Side, b: Side, skeleton: Skeleton | None = None) -> Skeleton | None:
    """The skeleton both sides' joints are placed with (`skeleton`, else A's, else B's); a side holding
    another is refused: a card claiming another body would agree on every figure while its runtime
    places other joints."""
    if skeleton is not None:
        source = "the one given"
    elif a.skeleton is not None:
        skeleton, source = a.skeleton, a.path or "A"
    else:
        skeleton, source = b.skeleton, b.path
    for side in (a, b):
        if side.skeleton is not None and not side.skeleton.same_as(skeleton):
            apart = np.abs(side.skeleton.rest_joints - skeleton.rest_joints).max() * 100
            raise InputError(side.path, "model_card.skeleton",
                             f"is not the skeleton of {source} ({side.skeleton.name!r} against {skeleton.name!r}, "
                             f"rest joints up to {apart:.1f} cm apart): their joints cannot be compared")
    return skeleton


def evaluate(a: Side, b: Side, sequences: list[ImuSequence], budget_section: dict[str, float] | None = None,
             skeleton: Skeleton | None = None, progress: Callable | None = None) -> Evaluation:
    """Run A and B over every sequence (each from a reset) and judge B's differences from A.

    budget_section: the limits (`<metric>_max` / `<metric>_min`, see budgets.budget_section);
    skeleton: for forward kinematics, by default A's, else B's (placing_skeleton: each side's must be
    it); progress wraps the sequence loop.
    """
    if budget_section is not None:
        check_judgeable(sequences)
    skeleton = placing_skeleton(a, b, skeleton)
    results = []
    for index, seq in enumerate(progress(sequences) if progress else sequences):
        out_a, out_b = _outputs(a, index, seq), _outputs(b, index, seq)
        results.append(SequenceResult(seq, out_a, out_b, pose_differences(out_a, out_b, skeleton)))
    diffs = [r.differences for r in results]
    summary = summarize(diffs, frame_labels=[r.sequence.frame_labels(r.outputs_a["frame_index"]) for r in results])
    groups = {}
    for group in ("combo", "kind"):
        names = sorted({getattr(r.sequence, group) for r in results})
        groups[group] = {name: brief(summarize([r.differences for r in results if getattr(r.sequence, group) == name]))
                         for name in names}
    tensor = tensor_errors({k: np.concatenate([r.outputs_a[k] for r in results]) for k in TENSOR_KEYS},
                           {k: np.concatenate([r.outputs_b[k] for r in results]) for k in TENSOR_KEYS})
    figures = budget_figures(summary, tensor)
    figures["pose_rotation_error"] = max(rotation_error(out["pose"]) for r in results for out in (r.outputs_a, r.outputs_b))
    figures["nonfinite_frames"] = sum(nonfinite_rows(out) for r in results for out in (r.outputs_a, r.outputs_b))
    checks, passed = judge(budget_section, figures)
    return Evaluation(results, summary, groups["combo"], groups["kind"], tensor, figures, checks, passed)
