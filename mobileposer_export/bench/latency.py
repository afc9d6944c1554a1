"""`mpx bench`: per-frame latency of the release's eager pipeline against the runtime's configurations.

Every engine runs in ONE process, interleaved frame by frame on the same input (so a noisy machine
slows them alike), with the thread count pinned for torch and onnxruntime; warm-up frames are
excluded. Peak memory is measured per configuration in a child process running the torch-free runtime.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from reference_runtime.comparator.latency import interleaved_samples, runtime_stages, wall_clock
from reference_runtime.constants import COMBOS, site_mask
from reference_runtime.errors import InputError
from reference_runtime.runner import Runner
from reference_runtime.stream import STAGES

FRAME_BUDGET_MS = 1000.0 / 60.0
WARMUP_FRAMES = 30
BASELINE_NAME = "torch-eager-compat"


def machine_info(threads: int) -> dict:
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


def latency_stats(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=np.float64)
    return {"p50_ms": float(np.percentile(v, 50)), "p95_ms": float(np.percentile(v, 95)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max())}


def select_artifacts(artifacts_dir: Path) -> dict[str, tuple[Path, str, str]]:
    """name -> (path, precision, mode) of the configs the benchmark runs, from an export manifest."""
    from reference_runtime.artifacts.manifest import load_manifest

    manifest = load_manifest(artifacts_dir)
    wanted = [("stream", "fp32"), ("compat", "fp32"), ("stream", "int8"), ("stream", "mixed")]
    chosen = {f"onnx-{e.precision}-{e.mode}": (manifest.verified(e), e.precision, e.mode)
              for e in manifest.entries if e.format == "onnx" and (e.mode, e.precision) in wanted}
    if "onnx-fp32-stream" not in chosen:
        raise InputError(manifest.path, "artifacts", "needs at least the stream fp32 .onnx artifact")
    return chosen


def prepare_artifacts(checkpoint, skeleton, workdir: Path, plan_path=None) -> dict[str, tuple[Path, str, str]]:
    """Export fp32 stream/compat, quantize int8 and (given a plan) mixed, into workdir."""
    from mobileposer_export.export.pipeline import export_artifacts
    from mobileposer_export.quantize import onnx_quant

    export_artifacts(checkpoint, skeleton, workdir / "export", formats=("onnx",), progress=False)
    fp32 = workdir / "export" / "stream_fp32.onnx"
    chosen = {"onnx-fp32-stream": (fp32, "fp32", "stream"),
              "onnx-fp32-compat": (workdir / "export" / "compat_fp32.onnx", "fp32", "compat"),
              "onnx-int8-stream": (onnx_quant.quantize_int8_dynamic(fp32, workdir / "stream_int8.onnx"), "int8", "stream")}
    if plan_path is not None:
        from reference_runtime.artifacts.config import load_plan
        chosen["onnx-mixed-stream"] = (onnx_quant.apply_plan(fp32, workdir / "stream_mixed.onnx", load_plan(plan_path)),
                                       "mixed", "stream")
    return chosen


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


def run_bench(checkpoint, skeleton, artifacts: dict[str, tuple[Path, str, str]], threads: int = 1,
              frames: int = 600, progress=None, measure_memory: bool = True) -> dict:
    import torch

    from mobileposer_export.model.torch_backend import TorchReference

    if frames < 1:
        raise InputError(None, "--frames", f"expected at least 1, got {frames}")
    torch.set_num_threads(threads)
    imu = bench_sequence(frames + WARMUP_FRAMES)
    baseline = TorchReference(checkpoint.build_model(), skeleton, "compat")
    configs = []
    for name, (path, precision, mode) in artifacts.items():
        for physics in (False, True):
            configs.append({"name": f"{name}{'-physics' if physics else ''}", "backend": "onnxruntime",
                            "precision": precision, "mode": mode, "physics": physics, "threads": threads,
                            "artifact": path, "runner": Runner(path, threads=threads, physics=physics)})
    baseline.reset()
    for c in configs:
        c["runner"].reset()
    samples = interleaved_samples(imu, {BASELINE_NAME: wall_clock(baseline.step),
                                        **{c["name"]: runtime_stages(c["runner"]) for c in configs}},
                                  WARMUP_FRAMES, progress)
    base = latency_stats(samples[BASELINE_NAME]["total"])
    report = {"machine": machine_info(threads), "frames": frames, "warmup_frames": WARMUP_FRAMES,
              "baseline": {"name": BASELINE_NAME, "backend": "torch", "mode": "compat", "threads": threads,
                           "p50_ms": base["p50_ms"], "p99_ms": base["p99_ms"], "p95_ms": base["p95_ms"],
                           "max_ms": base["max_ms"]},
              "configs": []}
    for c in configs:
        stages = {s: latency_stats(samples[c["name"]][s]) for s in STAGES}
        entry = {k: c[k] for k in ("name", "backend", "precision", "mode", "physics", "threads")}
        entry.update({
            "artifact": str(c["artifact"]), "stages": stages,
            "speedup_vs_baseline_p50": base["p50_ms"] / stages["total"]["p50_ms"],
            "budget_ms": FRAME_BUDGET_MS, "within_budget": stages["total"]["p99_ms"] < FRAME_BUDGET_MS,
            "physics_fallbacks": int(getattr(c["runner"].physics, "fallbacks", 0)) if c["physics"] else 0,
        })
        if measure_memory:
            entry["peak_rss_mb"] = peak_rss_mb(c["artifact"], c["physics"], threads)
        report["configs"].append(entry)
    return report


def format_table(report: dict) -> str:
    b = report["baseline"]
    lines = [f"machine: {report['machine']['cpu']} ({report['machine']['cores']} cores), "
             f"{report['machine']['threads']} thread(s), {report['frames']} frames after {report['warmup_frames']} warm-up",
             f"baseline {b['name']}: p50 {b['p50_ms']:.2f} ms, p99 {b['p99_ms']:.2f} ms (60 Hz budget {FRAME_BUDGET_MS:.2f} ms)",
             f"{'config':30} {'net p50':>8} {'phys p99':>9} {'total p50':>10} {'total p99':>10} {'speedup':>8} {'RSS MB':>7}  budget"]
    for c in report["configs"]:
        s = c["stages"]
        rss = f"{c['peak_rss_mb']:.0f}" if "peak_rss_mb" in c else "-"
        lines.append(f"{c['name']:30} {s['network']['p50_ms']:8.2f} {s['physics']['p99_ms']:9.2f} "
                     f"{s['total']['p50_ms']:10.2f} {s['total']['p99_ms']:10.2f} {c['speedup_vs_baseline_p50']:7.2f}x "
                     f"{rss:>7}  {'ok' if c['within_budget'] else 'OVER'}")
    return "\n".join(lines)


def bench_workdir():
    return tempfile.TemporaryDirectory(prefix="mpx-bench-")
