"""The one latency loop, for `mpx bench`, the report, the pruning benchmark and the runtime's bench."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


# a p99 of fewer samples is only their maximum, near enough: no verdict on it (`--frames 1` said "ok")
P99_MIN_FRAMES = 100


def p99_within(frames: int, p99_ms: float, limit_ms: float) -> bool | None:
    """The verdict on a p99 latency: under the limit, over it, or None over fewer than P99_MIN_FRAMES frames."""
    return None if frames < P99_MIN_FRAMES else p99_ms < limit_ms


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
                        progress=None, burst: int = 1) -> dict[str, dict[str, np.ndarray]]:
    """The one latency loop: the steppers take turns, each fed the next `burst` frames per turn (so a
    noisy machine slows them alike); milliseconds per stage and config, the first warmup_frames untimed.
    burst 1: every stepper is fed frame i before any is fed frame i + 1, so each runs with the caches the
    others just filled (cold, as a device idling between 60 Hz frames also finds them); a longer burst
    times each back to back with its own data in cache (warm: a lower bound).
    Steppers carry their state on from whatever reset the caller gave them."""
    if burst < 1:
        raise ValueError(f"burst {burst!r}; expected at least one frame per turn")
    samples: dict[str, dict[str, list]] = {name: {} for name in steppers}
    turns = range(0, len(imu), burst)
    for start in (progress(turns) if progress else turns):
        for name, step in steppers.items():
            for i in range(start, min(start + burst, len(imu))):
                seconds = step(imu[i])
                if i >= warmup_frames:
                    for stage, value in seconds.items():
                        samples[name].setdefault(stage, []).append(value * 1000)
    return {name: {stage: np.asarray(v, dtype=np.float64) for stage, v in stages.items()}
            for name, stages in samples.items()}
