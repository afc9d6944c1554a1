"""Per-frame ONNX Runtime time of the pruned vs the unpruned step graph (1 thread, one run, interleaved).

    python -m mobileposer_export.bench.pruning [--frames 300] [--checkpoint CKPT] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def _timed_session(path: Path):
    from reference_runtime.backends.onnxruntime import OnnxRuntimeBackend
    return OnnxRuntimeBackend(path, threads=1)


def benchmark(checkpoint=None, frames: int = 300, modes=("stream", "compat")) -> dict:
    import torch

    from reference_runtime.comparator.latency import interleaved_samples, wall_clock

    from mobileposer_export.bench.latency import WARMUP_FRAMES
    from mobileposer_export.defaults import resolve_checkpoint, resolve_skeleton_for
    from mobileposer_export.model.checkpoints import Checkpoint, seeded_model
    from mobileposer_export.export.card import build_model_card
    from mobileposer_export.export.onnx_export import export_onnx
    from mobileposer_export.export.parity import plausible_imu
    from mobileposer_export.export.step_graph import StepGraph, initial_states

    torch.set_num_threads(1)
    if checkpoint is None:
        ckpt = Checkpoint(seeded_model(7).state_dict(), "seeded", sha256="seeded-7")
    else:
        ckpt = resolve_checkpoint(checkpoint)
    skeleton = resolve_skeleton_for(ckpt)
    model = ckpt.build_model()
    imu = plausible_imu(frames + WARMUP_FRAMES)
    results = {}
    with tempfile.TemporaryDirectory(prefix="mpx-bench-") as tmp:
        for mode in modes:
            backends = {}
            for pruned in (True, False):
                path = Path(tmp) / f"{mode}_{'pruned' if pruned else 'full'}.onnx"
                card = build_model_card(mode=mode, precision="fp32", checkpoint_sha256=ckpt.sha256 or "?",
                                        skeleton=skeleton, pruned=pruned)
                export_onnx(StepGraph(model, skeleton, mode, pruned=pruned), initial_states(skeleton), path, card)
                backends[pruned] = _timed_session(path)
            for b in backends.values():
                b.reset()
            samples = interleaved_samples(imu, {pruned: wall_clock(b.step) for pruned, b in backends.items()},
                                          WARMUP_FRAMES)
            pruned_ms = float(np.median(samples[True]["total"]))
            full_ms = float(np.median(samples[False]["total"]))
            results[mode] = {"pruned_ms": round(pruned_ms, 3), "unpruned_ms": round(full_ms, 3),
                             "ratio": round(pruned_ms / full_ms, 3), "frames": frames}
    return results


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    results = benchmark(args.checkpoint, args.frames)
    if args.json:
        print(json.dumps(results))
        return
    print(f"{'mode':8} {'pruned ms':>10} {'unpruned ms':>12} {'ratio':>6}   (ORT, 1 thread, median of {args.frames} frames)")
    for mode, r in results.items():
        print(f"{mode:8} {r['pruned_ms']:10.3f} {r['unpruned_ms']:12.3f} {r['ratio']:6.3f}")


if __name__ == "__main__":
    main()
