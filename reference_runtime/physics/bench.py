"""Physics benchmark: the hand-made walk, its noisy kinematic estimate, and the physics step's effect.

    python -m reference_runtime.physics.bench [--seconds 6] [--seed 0] [--json]

Returns (and prints) the metrics with and without physics, QP latency percentiles (wall clock and
this thread's CPU time, which other processes' load does not inflate), iterations, fallbacks and the
QP's size. Runs on one thread: BLAS threads are pinned to 1 before numpy loads when run as a script.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__":  # before numpy is imported: the benchmark is about one thread
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import argparse
import json
import time

import numpy as np

from reference_runtime.comparator import metrics
from reference_runtime.body.skeleton import Skeleton, default_skeleton
from reference_runtime.physics.gait import global_joints, noisy_estimate, walking_sequence
from reference_runtime.physics.optimizer import PhysicsOptimizer, PhysicsSettings


def evaluate(pose, tran, truth, skeleton: Skeleton) -> dict:
    """Metrics of a pose stream against the walk's ground truth."""
    rot, pos = global_joints(pose, tran, skeleton)
    rot_true, pos_true = global_joints(truth.pose, truth.tran, skeleton)
    fps = truth.fps
    return {
        "jitter_m_s3": metrics.jitter(pos, fps),
        "floor_penetration_cm": metrics.floor_penetration(pos, skeleton.floor_y),
        "mpjpe_cm": metrics.mpjpe(pos, pos_true),
        "mpjre_deg": metrics.mpjre(rot, rot_true),
        "foot_skating_cm_per_frame": metrics.foot_skating(pos, truth.contact),
        "root_translation_error_1s_cm": metrics.root_translation_error(tran, truth.tran, fps),
    }


def run_physics(estimate, skeleton: Skeleton, settings: PhysicsSettings | None = None,
                velocity_frame: str = "root_relative", progress=None):
    optimizer = PhysicsOptimizer(skeleton, fps=estimate.fps, settings=settings, velocity_frame=velocity_frame)
    poses, trans = [], []
    n = len(estimate.pose)
    start = time.perf_counter()
    for i in range(n):
        result = optimizer.step(estimate.pose[i], estimate.joint_velocity[i], estimate.contact_prob[i],
                                estimate.tran[i])
        poses.append(result.pose)
        trans.append(result.tran)
        if progress is not None and (i % 30 == 0 or i == n - 1):
            progress(i + 1, n)
    frame_ms = (time.perf_counter() - start) / n * 1e3
    return np.array(poses), np.array(trans), optimizer, frame_ms


# issue 15's budget for the whole physics stage per frame on one thread (CPU time, p99)
STAGE_P99_TARGET_MS = 1.5


def _percentiles(values) -> dict:
    values = np.asarray(values, dtype=np.float64)
    return {f"p{q}": float(np.percentile(values, q)) for q in (50, 90, 99)} | {"max": float(values.max())}


def _loadavg() -> list[float] | None:
    """The machine's 1, 5 and 15 minute load averages where /proc has them: wall times mean little without."""
    try:
        with open("/proc/loadavg") as handle:
            return [float(v) for v in handle.read().split()[:3]]
    except OSError:
        return None


def _change(before: float, after: float) -> float | None:
    return None if before == 0 else (after - before) / before * 100.0


def run_benchmark(seconds: float = 6.0, seed: int = 0, skeleton: Skeleton | None = None,
                  settings: PhysicsSettings | None = None, compare_release_velocity: bool = True,
                  progress=None) -> dict:
    """Everything the report needs, as a dict of plain numbers.

    stage.wall_ms / cpu_ms time each frame's whole physics step (dynamics and QP, every substep);
    qp.wall_ms / cpu_ms each QP update + solve. CPU time is this thread's, which other processes'
    load does not inflate (on a shared machine, compare code versions by it, in the same run).
    """
    skeleton = skeleton or default_skeleton()
    truth = walking_sequence(skeleton, seconds=seconds)
    estimate = noisy_estimate(truth, skeleton, seed=seed)
    pose, tran, optimizer, frame_ms = run_physics(estimate, skeleton, settings, progress=progress)
    without = evaluate(estimate.pose, estimate.tran, truth, skeleton)
    with_physics = evaluate(pose, tran, truth, skeleton)
    report = {
        "sequence": {"frames": len(truth.pose), "fps": truth.fps, "seed": seed,
                     "speed_m_s": float((truth.tran[-1, 2] - truth.tran[0, 2]) / (seconds - 1 / truth.fps))},
        "without_physics": without,
        "with_physics": with_physics,
        "change_percent": {k: _change(without[k], with_physics[k]) for k in without},
        "qp": {
            **optimizer.problem_size,
            "wall_ms": _percentiles(optimizer.solve_times_ms),
            "cpu_ms": _percentiles(optimizer.solve_cpu_times_ms),
            "iterations": _percentiles(optimizer.iterations),
            "statuses": dict(optimizer.statuses),
            "frames": optimizer.frames,
            "qp_per_frame": optimizer.substeps,
            "fallbacks": optimizer.fallbacks,
            "whole_solves": optimizer.whole_solves,
            "fallback_rate": optimizer.fallbacks / max(optimizer.frames - 1, 1),
        },
        "stage": {"wall_ms": _percentiles(optimizer.stage_ms), "cpu_ms": _percentiles(optimizer.stage_cpu_ms),
                  "substeps": optimizer.substeps, "loadavg": _loadavg(), "target_p99_ms": STAGE_P99_TARGET_MS},
        "step_wall_ms_mean": frame_ms,
    }
    if compare_release_velocity:
        # what the release does: root-relative velocities taken as world velocities
        pose_w, tran_w, opt_w, _ = run_physics(estimate, skeleton, settings, velocity_frame="world")
        report["with_physics_release_velocity_frame"] = evaluate(pose_w, tran_w, truth, skeleton)
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--no-release-comparison", action="store_true")
    parser.add_argument("--deadline-ms", type=float, default=None,
                        help="per-frame QP deadline (default: none; results then depend on the input alone)")
    args = parser.parse_args(argv)

    def progress(done, total):
        print(f"\rphysics {done}/{total} frames", end="" if done < total else "\n", file=sys.stderr, flush=True)

    settings = None if args.deadline_ms is None else PhysicsSettings(deadline_s=args.deadline_ms / 1e3)
    report = run_benchmark(args.seconds, args.seed, settings=settings,
                           compare_release_velocity=not args.no_release_comparison, progress=progress)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"walk: {report['sequence']['frames']} frames at {report['sequence']['fps']:.0f} fps, "
          f"{report['sequence']['speed_m_s']:.2f} m/s")
    print(f"{'metric':32s} {'no physics':>12s} {'physics':>12s} {'change %':>9s}")
    for key, before in report["without_physics"].items():
        after = report["with_physics"][key]
        change = report["change_percent"][key]
        print(f"{key:32s} {before:12.3f} {after:12.3f} {'' if change is None else f'{change:9.1f}'}")
    if "with_physics_release_velocity_frame" in report:
        rel = report["with_physics_release_velocity_frame"]
        print("physics with the release's velocity frame: "
              + ", ".join(f"{k} {v:.3f}" for k, v in rel.items()))
    qp = report["qp"]
    print(f"QP: {qp['variables']} variables, {qp['constraints']} constraints, nnz P {qp['P_nnz']} A {qp['A_nnz']}; "
          f"OSQP solves {qp['osqp_variables']} x {qp['osqp_constraints']} (arms and head in closed form)")
    for name in ("wall_ms", "cpu_ms"):
        print(f"QP {name:10s} " + " ".join(f"{k} {v:.3f}" for k, v in qp[name].items()))
    stage = report["stage"]
    for name in ("wall_ms", "cpu_ms"):
        print(f"stage {name:7s} " + " ".join(f"{k} {v:.3f}" for k, v in stage[name].items())
              + f" ({stage['substeps']} step(s) per frame, load average {stage['loadavg']})")
    met = stage["cpu_ms"]["p99"] <= STAGE_P99_TARGET_MS
    print(f"stage CPU p99 target {STAGE_P99_TARGET_MS} ms: {'met' if met else 'missed'}")
    print("iterations " + " ".join(f"{k} {v:.0f}" for k, v in qp["iterations"].items())
          + f" | fallbacks {qp['fallbacks']} of {qp['frames']} frames | solved whole {qp['whole_solves']}"
          + f" | statuses {qp['statuses']}")
    print(f"whole physics step, mean wall ms: {report['step_wall_ms_mean']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
