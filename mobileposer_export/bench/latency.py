"""`mpx bench`: per-frame latency of the release's eager pipeline against the runtime's configurations.

Every engine runs in ONE process, interleaved frame by frame on the same input (so a noisy machine
slows them alike; `--burst N`: N frames per turn, each engine then runs with its own weights in
cache), with the thread count pinned for torch and onnxruntime; warm-up frames are excluded. Peak memory is measured per configuration in a child process running the torch-free runtime.
Several thread counts run one after another, each with its own baseline (speedups compare like with like).
Each config also carries its multiply-adds per frame and the floor they set on this machine (bench.floor).
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from reference_runtime.comparator.latency import P99_MIN_FRAMES, interleaved_samples, p99_within, runtime_stages, wall_clock
from reference_runtime.constants import COMBOS, DEFAULT_LOOKAHEAD, INCREMENTAL, site_mask
from reference_runtime.errors import InputError
from reference_runtime.runner import Runner
from reference_runtime.stream import STAGES

from mobileposer_export.bench.floor import DTYPE_BYTES, floor_ms, weight_floor_ms

FRAME_BUDGET_MS = 1000.0 / 60.0
WARMUP_FRAMES = 30
BASELINE_NAME = "torch-eager-compat"


def machine_info(threads) -> dict:
    """The machine, its library versions and the thread count(s) measured at."""
    from reference_runtime.machine import cpu_info

    cpu = cpu_info()["model"]
    import numpy
    import onnx
    import onnxruntime
    import osqp
    import torch
    return {"cpu": cpu, "cores": os.cpu_count(), "threads": threads, "platform": platform.platform(),
            "versions": {"python": platform.python_version(), "numpy": numpy.__version__, "torch": torch.__version__,
                         "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
                         "osqp": getattr(osqp, "__version__", "unknown")}}


def bench_sequence(frames: int) -> np.ndarray:
    """A procedural walk through virtual IMUs, three devices (left wrist, right pocket, head)."""
    from mobileposer_export.synth.imu import synthesize
    from mobileposer_export.synth.motion import generate

    motion = generate("walk", frames / 30.0 + 1.0, seed=9100)
    imu = synthesize(motion.pose, motion.tran, motion.skeleton)["imu"][:frames]
    return (imu * site_mask(COMBOS["lw_rp_h"])).astype(np.float32)


def _verdict_word(within: bool | None) -> str:
    return {True: "ok", False: "OVER", None: f"n/a (<{P99_MIN_FRAMES} frames)"}[within]


def latency_stats(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=np.float64)
    return {"p50_ms": float(np.percentile(v, 50)), "p95_ms": float(np.percentile(v, 95)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max())}


def select_artifacts(artifacts_dir: Path) -> dict[str, tuple[Path, str, str]]:
    """name -> (path, precision, mode) of the configs the benchmark runs, from an export manifest (the
    first entry of each mode and precision)."""
    from reference_runtime.artifacts.manifest import load_manifest

    manifest = load_manifest(artifacts_dir)
    wanted = [("stream", "fp32"), ("compat", "fp32"), ("stream", "int8"), ("stream", "mixed"),
              (INCREMENTAL, "fp32"), (INCREMENTAL, "int8")]
    chosen: dict[str, tuple[Path, str, str]] = {}
    for e in manifest.entries:
        if e.format == "onnx" and (e.mode, e.precision) in wanted:
            chosen.setdefault(f"onnx-{e.precision}-{e.mode}", (manifest.verified(e), e.precision, e.mode))
    if "onnx-fp32-stream" not in chosen:
        raise InputError(manifest.path, "artifacts", "needs at least the stream fp32 .onnx artifact")
    return chosen


def prepare_artifacts(checkpoint, skeleton, workdir: Path, plan_path=None,
                      lookahead: int = DEFAULT_LOOKAHEAD) -> tuple[dict[str, tuple[Path, str, str]], list[str]]:
    """Export fp32 stream/compat and incremental (at `lookahead`), quantize int8 and (given a plan) mixed,
    into workdir. Returns the configs and the ones left out, with why."""
    from mobileposer_export.export.incremental_graph import export_incremental_onnx
    from mobileposer_export.export.pipeline import export_artifacts
    from mobileposer_export.quantize import onnx_quant
    from reference_runtime.artifacts.precision import measure_artifact

    export_artifacts(checkpoint, skeleton, workdir / "export", formats=("onnx",), progress=False)
    fp32 = workdir / "export" / "stream_fp32.onnx"
    chosen = {"onnx-fp32-stream": (fp32, "fp32", "stream"),
              "onnx-fp32-compat": (workdir / "export" / "compat_fp32.onnx", "fp32", "compat"),
              "onnx-int8-stream": (onnx_quant.quantize_int8_dynamic(fp32, workdir / "stream_int8.onnx"), "int8", "stream")}
    if plan_path is not None:
        from reference_runtime.artifacts.config import load_plan
        chosen["onnx-mixed-stream"] = (onnx_quant.apply_plan(fp32, workdir / "stream_mixed.onnx", load_plan(plan_path)),
                                       "mixed", "stream")
    incremental = export_incremental_onnx(checkpoint.build_model(), skeleton, workdir / f"incremental_L{lookahead}_fp32.onnx",
                                          checkpoint.sha256 or "unknown", lookahead)
    chosen["onnx-fp32-incremental"] = (incremental, "fp32", INCREMENTAL)
    skipped = []
    int8 = onnx_quant.quantize_int8_dynamic(incremental, workdir / f"incremental_L{lookahead}_int8.onnx")
    measured = measure_artifact(int8).precision
    if measured == "int8":
        chosen["onnx-int8-incremental"] = (int8, "int8", INCREMENTAL)
    else:  # the runtime refuses a graph whose card claims a precision its nodes do not have
        skipped.append(f"onnx-int8-incremental: quantize_int8_dynamic left the incremental graph {measured}, not int8")
    return chosen, skipped


_CHILD = """
import sys
from reference_runtime.cli import main
try:
    main(sys.argv[1:])
except SystemExit as exc:
    if exc.code:
        raise
for line in open("/proc/self/status"):
    if line.startswith("VmHWM:"):
        print(int(line.split()[1]), file=sys.stderr)
"""


def peak_rss_mb(artifact: Path, physics: bool, threads: int, frames: int = 120) -> float:
    """Peak resident memory (VmHWM, which execve resets, unlike ru_maxrss) of a fresh torch-free
    runtime process running `frames` frames."""
    args = ["bench", "--artifact", str(artifact), "--frames", str(frames), "--threads", str(threads),
            "--physics" if physics else "--no-physics"]
    proc = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True)
    lines = proc.stderr.strip().splitlines()
    if proc.returncode != 0 or not lines or not lines[-1].isdigit():
        raise RuntimeError(f"runtime bench failed for {artifact}: {lines[-1:] or proc.returncode}")
    return int(lines[-1]) / 1024.0  # kB


def thread_counts(threads) -> tuple[int, ...]:
    """`--threads`: one count or several (each its own interleaved run with its own baseline)."""
    counts = (threads,) if isinstance(threads, int) else tuple(threads)
    if not counts or any(t < 1 for t in counts) or len(set(counts)) != len(counts):
        raise InputError(None, "--threads", f"expected distinct thread counts of at least 1, got {list(counts)}")
    return counts


def _floors(entry: dict, throughput: dict) -> dict:
    """floor_ms over the fastest product rate the entry's weights allow (the int8 product's when it
    stores 8-bit weights: int8 and mixed graphs; the fp32 product's otherwise) and weight_floor_ms: its
    weights (stored elements per dtype, every one read each frame) at the measured streaming rates;
    for a graph read here, weight_step_floor_ms: the weights its nodes read (weight_reads: each node its
    own, a recurrent one its recurrent weights once per step) at those rates.
    A mixed graph's fp32 nodes run slower than the int8 rate, but a floor must stay below the graph:
    on an AMD EPYC its mixed stream graph ran faster than its multiply-adds at the fp32 rate."""
    eight_bit = any(DTYPE_BYTES.get(dtype, 4) <= 1 for dtype in entry["weights"])
    rate, basis = ((max(throughput["int8_gops"], throughput["fp32_gflops"]), "int8 matmul") if eight_bit
                   else (throughput["fp32_gflops"], "fp32 matmul"))
    floors = {"floor_ms": floor_ms(entry["multiply_adds"], rate), "floor_basis": basis,
              "weight_floor_ms": weight_floor_ms(entry["weights"], throughput["streaming"])}
    if entry.get("weight_reads") is not None:
        floors["weight_step_floor_ms"] = weight_floor_ms(entry["weight_reads"], throughput["streaming"])
    return floors


def _best_throughput(*measured: dict) -> dict:
    """The fastest of several measurements of the same products: a floor is the machine at its fastest,
    and measuring before and after a run keeps a burst of load during one from raising the floors."""
    best = dict(measured[0])
    for key in ("fp32_gflops", "int8_gops"):
        best[key] = max(m[key] for m in measured)
    best["streaming"] = dict(measured[0]["streaming"])
    for key in ("fp32_gb_per_s", "int8_gb_per_s"):
        best["streaming"][key] = max(m["streaming"][key] for m in measured)
    return best


def _run_threads(model, skeleton, artifacts, threads: int, imu: np.ndarray, lookahead: int, progress, measure_memory: bool,
                 burst: int) -> tuple[dict, list[dict]]:
    """One interleaved run at `threads`: the release's eager pipeline (the baseline of this thread count),
    the eager torch incremental mode and every artifact with and without physics."""
    import torch

    from reference_runtime.artifacts.precision import measure_artifact

    from mobileposer_export.bench.graph_cost import artifact_costs
    from mobileposer_export.model.compute_cost import multiply_adds_per_frame
    from mobileposer_export.model.torch_backend import TorchReference

    torch.set_num_threads(threads)
    torch_weights = {"fp32": sum(p.numel() for p in model.parameters())}
    baseline = TorchReference(model, skeleton, "compat")
    eager_incremental = TorchReference(model, skeleton, INCREMENTAL, lookahead)
    eager_name = f"torch-eager-incremental-L{lookahead}"
    configs = []
    for name, (path, precision, mode) in artifacts.items():
        for physics in (False, True):
            runner = Runner(path, threads=threads, physics=physics)
            label = f"{name}-L{runner.lookahead}" if mode == INCREMENTAL else name
            configs.append({"name": f"{label}{'-physics' if physics else ''}", "backend": "onnxruntime",
                            "precision": precision, "mode": mode, "physics": physics, "threads": threads,
                            "artifact": path, "runner": runner, "lookahead": runner.lookahead,
                            "pruned": bool(runner.card.raw.get("pruned", False))})
    for stepper in (baseline, eager_incremental, *(c["runner"] for c in configs)):
        stepper.reset()
    samples = interleaved_samples(imu, {BASELINE_NAME: wall_clock(baseline.step), eager_name: wall_clock(eager_incremental.step),
                                        **{c["name"]: runtime_stages(c["runner"]) for c in configs}},
                                  WARMUP_FRAMES, progress, burst)
    base = latency_stats(samples[BASELINE_NAME]["total"])
    baseline_entry = {"name": BASELINE_NAME, "backend": "torch", "mode": "compat", "threads": threads, **base,
                      "multiply_adds": int(multiply_adds_per_frame(model, "compat", pruned=False)["total"]), "weights": torch_weights}
    eager = latency_stats(samples[eager_name]["total"])
    entries = [{"name": eager_name, "backend": "torch", "precision": "fp32", "mode": INCREMENTAL, "lookahead": lookahead,
                "physics": False, "threads": threads, "stages": {"total": eager},
                "speedup_vs_baseline_p50": base["p50_ms"] / eager["p50_ms"],
                "multiply_adds": int(multiply_adds_per_frame(model, INCREMENTAL, lookahead, pruned=False)["total"]),
                "weights": torch_weights,
                "budget_ms": FRAME_BUDGET_MS,
                "within_budget": p99_within(len(samples[eager_name]["total"]), eager["p99_ms"], FRAME_BUDGET_MS)}]
    for c in configs:
        stages = {s: latency_stats(samples[c["name"]][s]) for s in STAGES}
        entry = {k: c[k] for k in ("name", "backend", "precision", "mode", "physics", "threads")}
        if c["mode"] == INCREMENTAL:
            entry["lookahead"] = c["lookahead"]
        # what the graph computes, counted from the graph; an .ort file (not read here) as its card says
        costs, source = artifact_costs(c["artifact"]), "graph"
        cost, reads = (costs.multiply_adds, costs.weight_reads) if costs is not None else (None, None)
        if cost is None:
            cost = multiply_adds_per_frame(model, c["mode"], c["lookahead"], pruned=c["pruned"])["total"]
            source = "model card (pruned) and the checkpoint's layer sizes"
        entry.update({
            "artifact": str(c["artifact"]), "stages": stages,
            "speedup_vs_baseline_p50": base["p50_ms"] / stages["total"]["p50_ms"],
            "multiply_adds": int(cost), "multiply_adds_source": source, "weights": measure_artifact(c["artifact"]).weights,
            "weight_reads": reads,
            "budget_ms": FRAME_BUDGET_MS,
            "within_budget": p99_within(len(samples[c["name"]]["total"]), stages["total"]["p99_ms"], FRAME_BUDGET_MS),
            "physics_fallbacks": int(getattr(c["runner"].physics, "fallbacks", 0)) if c["physics"] else 0,
        })
        if measure_memory:
            entry["peak_rss_mb"] = peak_rss_mb(c["artifact"], c["physics"], threads)
        entries.append(entry)
    return baseline_entry, entries


def run_bench(checkpoint, skeleton, artifacts: dict[str, tuple[Path, str, str]], threads=1, frames: int = 600,
              progress=None, measure_memory: bool = True, skipped=(), lookahead: int = DEFAULT_LOOKAHEAD,
              burst: int = 1) -> dict:
    """Every config at each thread count in `threads` (an int or several), each count its own
    interleaved run whose speedups are against the baseline timed in it; the machine block records
    the matrix-product throughput the floors are divided by, per thread count. burst: frames each engine
    runs per turn (1: cold, each frame after every other engine's; see interleaved_samples)."""
    from mobileposer_export.bench.floor import matmul_throughput, weight_streaming

    counts = thread_counts(threads)
    if frames < 1:
        raise InputError(None, "--frames", f"expected at least 1, got {frames}")
    imu = bench_sequence(frames + WARMUP_FRAMES)
    burst = min(burst, len(imu))  # a longer turn is the whole run: recorded as what was run
    model = checkpoint.build_model()
    report = {"machine": machine_info(list(counts)), "frames": frames, "warmup_frames": WARMUP_FRAMES, "burst_frames": burst,
              "baselines": [], "configs": [], "skipped": list(skipped)}
    report["machine"]["matmul"] = []
    for count in counts:
        before = dict(matmul_throughput(count), streaming=weight_streaming(count))
        baseline, entries = _run_threads(model, skeleton, artifacts, count, imu, lookahead, progress, measure_memory, burst)
        throughput = _best_throughput(before, dict(matmul_throughput(count), streaming=weight_streaming(count)))
        for entry in (baseline, *entries):
            entry.update(_floors(entry, throughput))
        report["machine"]["matmul"].append(throughput)
        report["baselines"].append(baseline)
        report["configs"] += entries
    return report


def format_table(report: dict) -> str:
    m = report["machine"]
    rates = ", ".join(f"{r['threads']} thread(s): fp32 {r['fp32_gflops']:.0f} GFLOP/s, int8 {r['int8_gops']:.0f} GOP/s; "
                      f"one row streams fp32 {r['streaming']['fp32_gb_per_s']:.1f} GB/s, "
                      f"int8 {r['streaming']['int8_gb_per_s']:.1f} GB/s" for r in m["matmul"])
    turns = ("engines take turns frame by frame (cold caches)" if report["burst_frames"] == 1
             else f"engines take turns every {report['burst_frames']} frames (warm caches)")
    lines = [f"machine: {m['cpu']} ({m['cores']} cores), {report['frames']} frames after {report['warmup_frames']} warm-up; {turns}",
             f"matrix product {'x'.join(map(str, m['matmul'][0]['shape']))}: {rates}"]
    for b in report["baselines"]:
        lines.append(f"baseline {b['name']} ({b['threads']} thread(s)): p50 {b['p50_ms']:.2f} ms, p99 {b['p99_ms']:.2f} ms, "
                     f"floor {b['floor_ms']:.2f} ms, weights {b['weight_floor_ms']:.2f} ms "
                     f"(60 Hz budget {FRAME_BUDGET_MS:.2f} ms)")
    lines.append(f"{'config':38} {'thr':>3} {'net p50':>8} {'phys p99':>9} {'total p50':>10} {'total p99':>10} "
                 f"{'speedup':>8} {'M madd':>7} {'floor':>6} {'wfloor':>6} {'sfloor':>6} {'RSS MB':>7}  budget")
    for c in report["configs"]:
        s = c["stages"]
        net = f"{s['network']['p50_ms']:8.2f}" if "network" in s else f"{'-':>8}"
        phys = f"{s['physics']['p99_ms']:9.2f}" if "physics" in s else f"{'-':>9}"
        rss = f"{c['peak_rss_mb']:.0f}" if "peak_rss_mb" in c else "-"
        step_floor = f"{c['weight_step_floor_ms']:6.2f}" if "weight_step_floor_ms" in c else f"{'-':>6}"
        lines.append(f"{c['name']:38} {c['threads']:3d} {net} {phys} {s['total']['p50_ms']:10.2f} "
                     f"{s['total']['p99_ms']:10.2f} {c['speedup_vs_baseline_p50']:7.2f}x {c['multiply_adds'] / 1e6:7.1f} "
                     f"{c['floor_ms']:6.2f} {c['weight_floor_ms']:6.2f} {step_floor} {rss:>7}  {_verdict_word(c['within_budget'])}")
    lines += [f"left out: {s}" for s in report["skipped"]]
    lines.append("speedup: p50 against the baseline of the same thread count, timed in the same run; floor (ms): "
                 "multiply-adds per frame over the measured matrix-product throughput (int8 graphs: the int8 product's); "
                 "wfloor (ms): the stored weights read once at the rate a one-row product streams them; sfloor (ms): the same with "
                 "each recurrent weight read once per step, as the steps run one after another")
    return "\n".join(lines)


def bench_workdir():
    return tempfile.TemporaryDirectory(prefix="mpx-bench-")
