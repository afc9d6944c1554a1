"""The automatic precision plan: per-layer sensitivity in pose metrics, then the cheapest plan in budget.

1. Sensitivity: quantize ONE weight-bearing node to int8 (nodes sharing one weight, as the incremental
   graph's forward LSTMs do, together: onnx_quant.weight_groups), run the calibration sequences, measure
   the pose-space drift against fp32 (mean joint angle, translation drift, contact agreement).
2. Order the nodes from least to most sensitive, a node's sensitivity being the largest share of any
   one budget it uses up alone (so a layer that barely turns joints but moves the translation is
   judged by the translation budget; a budget on a tensor error such as contact_logits_mean_abs
   counts like any other, and is the steadier guide where the pose figure jumps, as translation
   drift does when the supporting foot flips); the candidate with the k least sensitive nodes in
   int8 grows cheaper with k (smaller, and faster: measured for every candidate and reported).
   Binary-search the largest k whose plan meets every budget tightened by a safety margin (each
   candidate is built and measured for real) and keep it. The margin is there because the plan is
   chosen on calibration motions and must still hold on motions it has not seen.
The plan itself holds no timings, so the same inputs give the same plan bytes.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import onnx

from reference_runtime.artifacts.config import Precision, QuantizationPlan
from reference_runtime.comparator.harness import Recorded, evaluate
from reference_runtime.runner import Runner
from reference_runtime.stream import stack_runtime_results

from mobileposer_export.model.checkpoints import file_sha256
from mobileposer_export.quantize.onnx_quant import apply_plan, quantizable_nodes, weight_groups


class _NetworkTimed:
    """A runner whose run() also keeps each frame's network time (the first 5 frames of a sequence
    excluded), so the candidate's speed is measured in the same pass as its accuracy."""

    def __init__(self, path: Path):
        self.runner = Runner(path, threads=1)
        self.path, self.skeleton = path, self.runner.skeleton
        self.network: list[float] = []

    def run(self, imu) -> dict:
        self.runner.reset()
        results = [self.runner.step(frame) for frame in imu]
        self.network.extend(r.timings["network"] for r in results[5:])
        return stack_runtime_results(results)


def _evaluate(path: Path, sequences, baselines: Recorded, limits: dict[str, float]) -> tuple[dict, bool]:
    """Budget figures of the artifact at `path` against the fp32 outputs, its median network time
    and size; and whether it meets `limits`."""
    candidate = _NetworkTimed(path)
    result = evaluate(baselines, candidate, sequences, limits)
    figures = dict(result.figures)
    figures["network_p50_ms"] = float(np.median(candidate.network) * 1e3)
    figures["bytes"] = path.stat().st_size
    return figures, result.passed


DEFAULT_MARGIN = 0.6
REPORTED_METRICS = ("mean_angle_deg", "p99_angle_deg", "tran_drift_cm_per_10s", "contact_agreement")


def tightened(limits: dict[str, float], margin: float) -> dict[str, float]:
    """Each _max limit scaled by margin; each _min limit's distance from 1 scaled by margin."""
    return {k: (v * margin if k.endswith("_max") else 1 - (1 - v) * margin) for k, v in limits.items()}


def budget_share(measured: dict, limits: dict[str, float]) -> float:
    """The largest fraction of a budget that `measured` uses (1.0 = exactly at a limit)."""
    shares = [0.0]
    for key, limit in limits.items():
        metric, kind = key.rsplit("_", 1)
        if metric in measured:
            value = measured[metric]
            shares.append(value / limit if kind == "max" else (1 - value) / max(1 - limit, 1e-12))
    return max(shares)


def build_auto_plan(fp32_path, sequences, limits: dict[str, float], progress=lambda items, label: items,
                    margin: float = DEFAULT_MARGIN):
    """Measure sensitivities and search the plan. Returns (plan, timing): the QuantizationPlan, which
    write_plan saves and apply_plan re-applies; timing holds the measured network p50 (ms) of each candidate."""
    fp32_path = Path(fp32_path)
    budget, limits = limits, tightened(limits, margin)
    metrics = list(dict.fromkeys(REPORTED_METRICS + tuple(k.rsplit("_", 1)[0] for k in limits)))
    graph = onnx.load(str(fp32_path), load_external_data=False)
    nodes = quantizable_nodes(graph)
    groups = weight_groups(graph)  # the search's units (each a single node in the window graphs)
    base_runner = Runner(fp32_path, threads=1)
    baselines = Recorded([base_runner.run(seq.imu) for seq in sequences])
    fp32, fp32_passed = _evaluate(fp32_path, sequences, baselines, limits)
    with tempfile.TemporaryDirectory() as tmp:
        def measure(int8_nodes) -> tuple[dict, bool]:
            path = Path(tmp) / f"candidate{len(list(Path(tmp).iterdir()))}.onnx"
            apply_plan(fp32_path, path, QuantizationPlan({n: Precision.INT8 for n in int8_nodes}))
            return _evaluate(path, sequences, baselines, limits)

        sensitivity = {}
        for group in progress(groups, "layer sensitivity"):
            s, _ = measure(group)
            sensitivity.update({node: {m: s[m] for m in metrics} for node in group})
        order = sorted(groups, key=lambda g: budget_share(sensitivity[g[0]], limits))
        evaluated: dict[int, dict] = {0: fp32}
        passed = {0: fp32_passed}
        lo, hi = 0, len(order)  # invariant: k = lo passes (fp32 itself)
        steps = list(range(int(np.ceil(np.log2(len(order) + 1))) + 1))
        for _ in progress(steps, "plan search"):
            if lo >= hi:
                break
            k = (lo + hi + 1) // 2
            evaluated[k], passed[k] = measure([n for group in order[:k] for n in group])
            if passed[k]:
                lo = k
            else:
                hi = k - 1
    passing = {k: s for k, s in evaluated.items() if passed[k]}
    best = max(passing)
    chosen = passing[best]
    in_int8 = {n for group in order[:best] for n in group}
    timing = {"network_p50_ms": {str(k): s["network_p50_ms"] for k, s in sorted(evaluated.items())},
              "chosen": str(best)}
    plan = QuantizationPlan(
        nodes={n: (Precision.INT8 if n in in_int8 else Precision.FP32) for n in nodes},
        provenance={"source_sha256": file_sha256(fp32_path), "budget": budget, "margin": margin, "search_limits": limits},
        results={
            "measured": {
                **{m: chosen[m] for m in metrics},
                "bytes": chosen["bytes"], "fp32_bytes": fp32["bytes"],
                "sequences": [s.name for s in sequences], "frames": chosen["frames"],
            },
            "sensitivity": sensitivity,
            "search": {str(k): {"int8_nodes": sum(len(g) for g in order[:k]), **{m: s[m] for m in metrics},
                                "bytes": s["bytes"], "passed": k in passing}
                       for k, s in sorted(evaluated.items())},
        })
    return plan, timing
