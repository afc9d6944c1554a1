"""The automatic precision plan: per-layer sensitivity in pose metrics, then the cheapest plan in budget.

1. Sensitivity: quantize ONE weight-bearing node to int8, run the calibration sequences, measure the
   pose-space drift against fp32 (mean joint angle, translation drift, contact agreement).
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

from reference_runtime.comparator.comparison import TENSOR_KEYS, budget_figures, pose_differences, summarize, tensor_errors
from reference_runtime.errors import InputError
from reference_runtime.io.files import read_json
from reference_runtime.runner import Runner
from reference_runtime.stream import stack_runtime_results

from mobileposer_export.validation.budgets import check_budgets
from mobileposer_export.model.checkpoints import file_sha256
from mobileposer_export.quantize.onnx_quant import apply_plan, quantizable_nodes

PLAN_FORMAT = "mpx-precision-plan"
PLAN_FORMAT_VERSION = 2  # 2: int8 nodes get per-channel weights (1: per tensor), so v1 plans would not reproduce


def _evaluate(path: Path, sequences, baselines) -> dict:
    """Budget figures of the artifact at `path` against the fp32 outputs, and its median network time."""
    runner = Runner(path, threads=1)
    diffs, network, outputs = [], [], []
    for seq, base in zip(sequences, baselines):
        runner.reset()
        results = [runner.step(frame) for frame in seq.imu]
        network.extend(r.timings["network"] for r in results[5:])
        outputs.append(stack_runtime_results(results))
        diffs.append(pose_differences(base, outputs[-1], runner.skeleton))
    tensors = tensor_errors({k: np.concatenate([b[k] for b in baselines]) for k in TENSOR_KEYS},
                            {k: np.concatenate([o[k] for o in outputs]) for k in TENSOR_KEYS})
    figures = budget_figures(summarize(diffs), tensors)
    figures["network_p50_ms"] = float(np.median(network) * 1e3)
    figures["bytes"] = path.stat().st_size
    return figures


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
    """Measure sensitivities and search the plan. Returns (plan, timing): the plan is JSON-ready and
    re-applied by apply_plan; timing holds the measured network p50 (ms) of each candidate."""
    fp32_path = Path(fp32_path)
    budget, limits = limits, tightened(limits, margin)
    metrics = list(dict.fromkeys(REPORTED_METRICS + tuple(k.rsplit("_", 1)[0] for k in limits)))
    nodes = quantizable_nodes(onnx.load(str(fp32_path), load_external_data=False))
    base_runner = Runner(fp32_path, threads=1)
    baselines = [base_runner.run(seq.imu) for seq in sequences]
    fp32 = _evaluate(fp32_path, sequences, baselines)
    with tempfile.TemporaryDirectory() as tmp:
        def measure(int8_nodes) -> dict:
            path = Path(tmp) / f"candidate{len(list(Path(tmp).iterdir()))}.onnx"
            apply_plan(fp32_path, path, {"nodes": {n: "int8" for n in int8_nodes}})
            return _evaluate(path, sequences, baselines)

        sensitivity = {}
        for node in progress(nodes, "layer sensitivity"):
            s = measure([node])
            sensitivity[node] = {m: s[m] for m in metrics}
        order = sorted(nodes, key=lambda n: budget_share(sensitivity[n], limits))
        evaluated: dict[int, dict] = {0: fp32}
        lo, hi = 0, len(order)  # invariant: k = lo passes (fp32 itself)
        steps = list(range(int(np.ceil(np.log2(len(order) + 1))) + 1))
        for _ in progress(steps, "plan search"):
            if lo >= hi:
                break
            k = (lo + hi + 1) // 2
            evaluated[k] = measure(order[:k])
            if all(c.passed for c in check_budgets(limits, evaluated[k])):
                lo = k
            else:
                hi = k - 1
    passing = {k: s for k, s in evaluated.items() if all(c.passed for c in check_budgets(limits, s))}
    best = max(passing)
    chosen = passing[best]
    timing = {"network_p50_ms": {str(k): s["network_p50_ms"] for k, s in sorted(evaluated.items())},
              "chosen": str(best)}
    plan = {
        "format": PLAN_FORMAT, "format_version": PLAN_FORMAT_VERSION,
        "source_sha256": file_sha256(fp32_path),
        "budget": budget,
        "margin": margin,
        "search_limits": limits,
        "nodes": {n: ("int8" if n in order[:best] else "fp32") for n in nodes},
        "measured": {
            **{m: chosen[m] for m in metrics},
            "bytes": chosen["bytes"], "fp32_bytes": fp32["bytes"],
            "sequences": [s.name for s in sequences], "frames": chosen["frames"],
        },
        "sensitivity": sensitivity,
        "search": {str(k): {"int8_nodes": k, **{m: s[m] for m in metrics}, "bytes": s["bytes"], "passed": k in passing}
                   for k, s in sorted(evaluated.items())},
    }
    return plan, timing


def load_plan(path) -> dict:
    path = Path(path)
    plan = read_json(path, "plan")
    if not isinstance(plan, dict) or plan.get("format") != PLAN_FORMAT:
        raise InputError(path, "format", f"expected {PLAN_FORMAT!r}: a plan written by mpx quantize --auto")
    if plan.get("format_version") != PLAN_FORMAT_VERSION:
        raise InputError(path, "format_version", f"expected {PLAN_FORMAT_VERSION}, got {plan.get('format_version')!r}; "
                                                  "write the plan again with mpx quantize --auto")
    plan["_source"] = str(path)
    return plan
