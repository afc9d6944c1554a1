"""Soak: a long replay through front end and runner with injected faults; no exception, no
non-finite output, flat memory, every injected fault flagged.

Memory is judged relative to the run itself, not against a number of bytes that depends on the
machine's allocator: after a warm-up the run is cut into four stretches, and the smaller growth of
the last two may not exceed an eighth of a frame's result bytes per frame (caches fill once, in one
stretch; a leak grows every stretch, so a leak of far less than one result a frame fails).

The suite runs SUITE_FRAMES (50 s at 30 fps). The full 10-minute soak is the same code as a script:

    .venv/bin/python tests/test_soak.py --artifact DIR --frames 18000 [--mode stream] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_runtime.constants import FPS, N_SITES  # noqa: E402
from reference_runtime.frontend.faults import HOLD_LIMIT_FRAMES, MAX_FILL_FRAMES, RESET_AFTER_EMPTY_FRAMES, SITE_SLOTS  # noqa: E402
from reference_runtime.frontend.recording import calibrate, load_recording, save_recording_npz, to_model_input  # noqa: E402
from reference_runtime.runner import Runner  # noqa: E402

from test_runtime_support import REFERENCE, TPOSE, exported_artifacts, rss_bytes, synthetic_session  # noqa: E402

SUITE_FRAMES = 1500
LEAK_FRAMES = 400
WARMUP_FRACTION = 0.1             # RSS is measured from here on: first-touch allocations are not growth
# A leak grows RSS in every stretch of frames; a one-time allocation (the runtime's, the allocator's:
# ~600 KB, landing in a different stretch from run to run) grows it in one. So the check is on the
# smaller growth of the last two of four stretches after warm-up.
STRETCHES = 4
FLOOR_RESULT_FRACTION = 1 / 8     # ... or this fraction of one frame's result bytes per frame


@dataclass
class SoakPlan:
    imu: np.ndarray           # (T, 60) model input after injection
    times: np.ndarray         # (T,) timestamps with the gaps
    frontend_flags: list
    nonfinite_frames: int     # injected bad site-frames
    masked_frames: int        # of which beyond the hold limit
    short_gaps: int
    long_gaps: int
    empty_runs: int


def make_plan(frames: int, tmp_dir: Path, seed: int = 0) -> SoakPlan:
    """Synthetic recording (watch leaves at 40% and rejoins at 45%) -> front end -> injected faults."""
    duration = frames / FPS + 10.0  # spare frames for those the gaps drop
    outage = (0.40 * duration, 0.45 * duration)
    session = synthetic_session(duration, seed=seed, outages={"watch": outage})
    path = save_recording_npz(tmp_dir / "soak_recording.npz", session.streams, session.placement,
                              clock_offset=session.clock_offset, calib_reference=REFERENCE, calib_tpose=TPOSE)
    recording = load_recording(path)
    frontend = to_model_input(recording, calibrate(recording))
    imu = frontend.imu.copy()
    rng = np.random.default_rng(seed)
    # every device gone for a moment (longer than the reset threshold); before the NaNs, which may land in it
    empty_start = len(imu) // 2 + 37
    imu[empty_start:empty_start + RESET_AFTER_EMPTY_FRAMES + 5] = 0.0
    bad = np.zeros((len(imu), N_SITES), dtype=bool)   # (frame, site) blocks made non-finite
    # isolated non-finite site values, about one every 5 s, and one burst longer than the hold limit
    for f in np.arange(200, len(imu) - 200, 150):
        site = rng.integers(N_SITES)
        imu[f, SITE_SLOTS[site, rng.integers(12)]] = rng.choice([np.nan, np.inf, -np.inf])
        bad[f, site] = True
    burst_start, burst = len(imu) // 3, HOLD_LIMIT_FRAMES + 10
    imu[burst_start:burst_start + burst, SITE_SLOTS[2, 5]] = np.nan
    bad[burst_start:burst_start + burst, 2] = True
    # timestamp gaps: drop frames (short gaps are filled, long ones reset)
    drop = np.zeros(len(imu), dtype=bool)
    short_starts = np.arange(450, len(imu) - 100, 600)
    for start in short_starts:
        drop[start:start + 3] = True
    long_start = (3 * len(imu)) // 4
    drop[long_start:long_start + MAX_FILL_FRAMES + 20] = True
    keep = np.flatnonzero(~drop)[:frames]
    assert len(keep) == frames
    flags = [frontend.flags[i] for i in keep]
    bad = bad[keep]
    return SoakPlan(imu[keep], frontend.times[keep], flags, int(bad.sum()), _masked_frames(bad),
                    int((short_starts < keep[-1]).sum()), int(long_start < keep[-1]), int(empty_start < keep[-1]))


def _masked_frames(bad: np.ndarray) -> int:
    """Bad site-frames beyond the hold limit of their run: those are masked, not held."""
    masked = 0
    for site in range(bad.shape[1]):
        run = 0
        for b in bad[:, site]:
            run = run + 1 if b else 0
            masked += run > HOLD_LIMIT_FRAMES
    return masked


@dataclass
class SoakReport:
    frames: int
    seconds: float
    ms_per_frame: float
    rss_warm_mb: float
    rss_end_mb: float
    growth_stretches_kb: list   # RSS growth over each of STRETCHES equal stretches after warm-up
    growth_floor_kb: float      # FLOOR_RESULT_FRACTION x result bytes x frames of one stretch
    nonfinite_outputs: int
    flag_counts: dict


def soak(runner: Runner, plan: SoakPlan, keep_results: bool = False) -> SoakReport:
    """Step through the plan keeping only counters: a device runtime does not keep its results.
    keep_results=True keeps every result, a real leak, to show the memory check catches one."""
    runner.reset()
    counts: Counter = Counter()
    nonfinite = 0
    kept = []
    frames = len(plan.imu)
    warm_at = int(frames * WARMUP_FRACTION)
    stretch = (frames - warm_at) // STRETCHES
    marks = {warm_at + k * stretch: k for k in range(STRETCHES)}
    rss_at = [rss_bytes()] * STRETCHES
    result_bytes = 0
    start = time.perf_counter()
    for i, (frame, t) in enumerate(zip(plan.imu, plan.times)):
        if i in marks:
            rss_at[marks[i]] = rss_bytes()
        result = runner.step(frame, t)
        if keep_results:
            kept.append(result)
        result_bytes = sum(a.nbytes for a in (result.pose, result.tran, result.joints, result.global_joints,
                                              result.contact_logits, result.joint_velocity, result.contact_prob))
        total = float(result.pose.sum() + result.tran.sum() + result.joints.sum() + result.global_joints.sum()
                      + result.contact_logits.sum() + result.joint_velocity.sum())
        nonfinite += not np.isfinite(total)
        for flag in plan.frontend_flags[i] + result.flags:
            counts[flag.split(":")[0]] += 1
    seconds = time.perf_counter() - start
    rss_end = rss_bytes()
    floor = FLOOR_RESULT_FRACTION * result_bytes * stretch
    growth = [(b - a) / 2**10 for a, b in zip(rss_at, rss_at[1:] + [rss_end])]
    return SoakReport(frames, seconds, seconds / frames * 1000, rss_at[0] / 2**20, rss_end / 2**20, growth, floor / 2**10,
                      nonfinite, dict(sorted(counts.items())))


def check_memory(report: SoakReport) -> None:
    persistent = min(report.growth_stretches_kb[-2:])
    assert persistent <= report.growth_floor_kb, (
        f"memory grows: at least {persistent:.0f} KB in each of the last two stretches "
        f"(KB per stretch: {[round(g) for g in report.growth_stretches_kb]}; allowed {report.growth_floor_kb:.0f} KB)", report)


def check(report: SoakReport, plan: SoakPlan) -> None:
    assert report.nonfinite_outputs == 0
    check_memory(report)
    c = report.flag_counts
    assert c.get("held", 0) + c.get("masked", 0) == plan.nonfinite_frames, c
    assert c.get("masked", 0) == plan.masked_frames > 0, c
    assert c.get("gap_filled", 0) == plan.short_gaps, c
    assert c.get("gap_reset", 0) == plan.long_gaps + plan.empty_runs, c
    assert c.get("device_left", 0) >= 1 and c.get("device_joined", 0) >= 1 and c.get("device_gap", 0) > 0, c


def test_soak_with_faults(tmp_path_factory, release_dir):
    """In a fresh process, as the leak check below: in the suite's long-lived worker (1.5 GB of earlier
    tests' heap) RSS moved by a megabyte at random, failing a sound runtime."""
    export_dir = exported_artifacts(tmp_path_factory.getbasetemp())
    proc = subprocess.run([sys.executable, __file__, "--artifact", str(export_dir), "--frames", str(SUITE_FRAMES)],
                          capture_output=True, text=True, timeout=600)
    print(proc.stdout)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]


def test_the_memory_check_catches_a_leak(tmp_path_factory, release_dir):
    """In a fresh process: inside the suite's long-lived one, memory freed by earlier tests absorbs a
    small leak and RSS does not move, so the check could not fail there."""
    export_dir = exported_artifacts(tmp_path_factory.getbasetemp())
    proc = subprocess.run([sys.executable, __file__, "--artifact", str(export_dir), "--frames", str(LEAK_FRAMES),
                           "--keep-results", "--memory-only"], capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0 and "memory grows" in proc.stderr, proc.stdout[-2000:] + proc.stderr[-2000:]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Soak the runtime with injected faults.")
    parser.add_argument("--artifact", type=Path, help="export directory (default: export the release fixture)")
    parser.add_argument("--frames", type=int, default=18000)
    parser.add_argument("--mode", default="stream")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--keep-results", action="store_true", help="keep every result: a real leak, for the check's test")
    parser.add_argument("--memory-only", action="store_true", help="check memory growth only")
    args = parser.parse_args(argv)
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        artifact = args.artifact or exported_artifacts(Path(tmp))
        plan = make_plan(args.frames, Path(tmp))
        runner = Runner(artifact, mode=args.mode, threads=args.threads)
        report = soak(runner, plan, keep_results=args.keep_results)
        if args.memory_only:
            check_memory(report)
        else:
            check(report, plan)
    summary = {**report.__dict__, "mode": args.mode, "threads": args.threads,
               "injected": {"nonfinite_site_frames": plan.nonfinite_frames, "short_gaps": plan.short_gaps,
                            "long_gaps": plan.long_gaps, "empty_runs": plan.empty_runs},
               "stage_ms_per_frame": {k: v / report.frames * 1000 for k, v in runner.stage_seconds.items()}}
    print(json.dumps(summary, indent=1) if args.json else summary)


if __name__ == "__main__":
    main()
