"""The one latency loop, for `mpx bench`, the report, the pruning benchmark and the runtime's bench."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def runtime_stages(runner) -> Callable[[np.ndarray], dict[str, float]]:
    """A stepper for interleaved_samples: the runtime's own per-stage seconds of each frame."""
    return lambda frame: runner.step(frame).timings


def wall_clock(step) -> Callable[[np.ndarray], dict[str, float]]:
    """A stepper for interleaved_samples: the wall time of `step(frame)` as its one stage, total."""
    def timed(frame) -> dict[str, float]:
        start = time.perf_counter()
        step(frame)
        return {"total": time.perf_counter() - start}
    return timed


def interleaved_samples(imu: np.ndarray, steppers: dict[str, Callable], warmup_frames: int,
                        progress=None) -> dict[str, dict[str, np.ndarray]]:
    """The one latency loop: every stepper fed frame i before any is fed frame i + 1 (so a noisy
    machine slows them alike); milliseconds per stage and config, the first warmup_frames untimed.
    Steppers carry their state on from whatever reset the caller gave them."""
    samples: dict[str, dict[str, list]] = {name: {} for name in steppers}
    rows = range(len(imu))
    for i in (progress(rows) if progress else rows):
        for name, step in steppers.items():
            seconds = step(imu[i])
            if i >= warmup_frames:
                for stage, value in seconds.items():
                    samples[name].setdefault(stage, []).append(value * 1000)
    return {name: {stage: np.asarray(v, dtype=np.float64) for stage, v in stages.items()}
            for name, stages in samples.items()}
