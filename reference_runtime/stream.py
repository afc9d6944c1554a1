"""The stream runner: one loop around any step backend (reference_runtime.backends.base.StepBackend).

`StreamRunner(backend, physics=..., ...)` owns everything between raw frames and results, the same
for the torch reference, onnxruntime and Core ML: input checks, the fault guards of
frontend/faults.py (sanitised sites, no-device frames, a state reset after a long empty run), gap
filling from timestamps, a non-finite network output (the backend keeps its state; the runner
repeats the last result, flagged `output_nonfinite`), forward kinematics (global_joints), contact
probabilities, per-stage timings and physics refinement.

reset() / step(frame, timestamp=None) -> FrameResult / run(imu, timestamps=None) -> dict of stacked
arrays, the same keys for every backend (RUN_KEYS).
"""

from __future__ import annotations

import time

import numpy as np

from reference_runtime.backends.results import (NONFINITE_FLAG, FrameResult, flags_array, online_frame_index, stack_flags,
                                              stack_results)
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.constants import FPS, IMU_DIM, VEL_SCALE
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import (
    MAX_FILL_FRAMES, RESET_AFTER_EMPTY_FRAMES, FrameGuard, interpolate_frames, missing_frames, present_sites,
)

STAGES = ("frontend", "network", "translation", "physics", "total")
RUN_KEYS = ("pose", "joints", "tran", "contact_logits", "frame_index", "flags", "joint_velocity",
            "global_joints", "contact_prob")


class _LevelFK:
    """Forward kinematics by tree depth: one batched product per level instead of a loop over joints.

    Joints are kept in depth order, those with children first within a depth, so each level is a slice
    and the leaves' global rotations (which no position needs) are never computed; gathers use take
    (a third of fancy indexing's cost). Per joint the same products as a loop, so the same bits."""

    def __init__(self, skeleton: Skeleton):
        parents = skeleton.parents
        depth = [0] * len(parents)
        for i, p in enumerate(parents):
            depth[i] = 0 if p < 0 else depth[p] + 1
        has_child = {p for p in parents if p >= 0}
        order = sorted(range(len(parents)), key=lambda j: (depth[j], j not in has_child))
        rank = {joint: k for k, joint in enumerate(order)}
        self.order = np.array(order)
        self.unsort = np.argsort(self.order)
        self.position_levels, self.rotation_levels = [], []
        for d in range(1, max(depth) + 1):
            level = [k for k, joint in enumerate(order) if depth[joint] == d]
            inner = [k for k in level if order[k] in has_child]
            for ranks, levels in ((level, self.position_levels), (inner, self.rotation_levels)):
                if ranks:
                    levels.append((slice(ranks[0], ranks[-1] + 1), np.array([rank[parents[order[k]]] for k in ranks])))
        self.parent_rank = np.array([rank[parents[joint]] for joint in order[1:]])
        self.offsets = skeleton.bone_offsets.astype(np.float32)[self.order][1:, :, None]
        self.rotations = np.empty((len(parents), 3, 3), dtype=np.float32)
        self.world_offsets = np.empty((len(parents) - 1, 3, 1), dtype=np.float32)

    def positions(self, pose: np.ndarray, root: np.ndarray) -> np.ndarray:
        """(24, 3) global joint positions of local rotations `pose` with the root at `root`."""
        rot = self.rotations
        local = np.asarray(pose, dtype=np.float32).take(self.order, axis=0)
        rot[0] = local[0]
        for joints, parents in self.rotation_levels:
            np.matmul(rot.take(parents, axis=0), local[joints], out=rot[joints])
        np.matmul(rot.take(self.parent_rank, axis=0), self.offsets, out=self.world_offsets)
        offsets = self.world_offsets[:, :, 0]  # row k - 1 belongs to joint rank k
        pos = np.empty((len(rot), 3), dtype=np.float32)
        pos[0] = root
        for joints, parents in self.position_levels:
            np.add(pos.take(parents, axis=0), offsets[joints.start - 1:joints.stop - 1], out=pos[joints])
        return pos.take(self.unsort, axis=0)


def check_physics_deadline(deadline_ms: float | None, physics: bool) -> None:
    """--physics-deadline-ms: a positive number of milliseconds, and only with --physics."""
    if deadline_ms is None:
        return
    if not physics:
        raise InputError(None, "--physics-deadline-ms", "needs --physics")
    if not (np.isfinite(deadline_ms) and deadline_ms > 0):
        raise InputError(None, "--physics-deadline-ms", f"expected a positive number of milliseconds, got {deadline_ms}")


def load_physics(skeleton: Skeleton, floor_y: float, deadline_ms: float | None = None):
    """The physics helper's per-frame optimizer at the model rate on `skeleton` and `floor_y`;
    deadline_ms (None: none) caps each frame's QP wall time, at the cost of load-dependent results."""
    try:
        from reference_runtime.physics.optimizer import PhysicsOptimizer, PhysicsSettings
    except ImportError:
        raise InputError(None, "--physics", "physics not available in this build") from None
    settings = PhysicsSettings(deadline_s=None if deadline_ms is None else deadline_ms / 1e3)
    return PhysicsOptimizer(skeleton, fps=FPS, floor_y=floor_y, settings=settings)


def _blas_on_one_thread_for_physics() -> None:
    """The physics step's numpy matrices are at most 75 x 75, so BLAS threads only wake, spin and take
    a core from the backend: at --threads 1 a machine-sized pool cost 11.4 instead of 6.6 ms CPU per
    frame, and a pool of two beside onnxruntime's two threads made the physics p99 23.7 ms instead of
    1.4 (2 cores). Process-wide, as BLAS pools are. threadpoolctl is optional."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=1, user_api="blas")


def refine_result(result: FrameResult, optimizer) -> FrameResult:
    """Physics on a frame's network output, in place: the velocity output x VEL_SCALE is m/s and the
    kinematic translation places the body; a fallback frame is flagged, and so is one that ran past
    the optimizer's deadline (when it has one)."""
    refined = optimizer.step(result.pose, result.joint_velocity * VEL_SCALE, result.contact_prob, result.tran)
    result.pose = refined.pose.astype(np.float32)
    result.tran = refined.tran.astype(np.float32)
    if refined.fell_back:
        result.flags.append("physics_fallback")
    if refined.deadline_missed:
        result.flags.append("physics_deadline")
    return result


class StreamRunner:
    """Any StepBackend, frame by frame, with the runtime's guards, kinematics, timings and physics."""

    def __init__(self, backend, physics: bool = False, physics_deadline_ms: float | None = None,
                 warmup_frames: int = 0):
        check_physics_deadline(physics_deadline_ms, physics)
        self.backend = backend
        self.name = backend.name
        self.path = backend.path
        self.mode = backend.mode
        self.precision = backend.precision
        self.skeleton = backend.skeleton
        self.card = backend.card
        self.lookahead = backend.lookahead
        self._fk = _LevelFK(self.skeleton)
        self.guard = FrameGuard()
        self.physics = load_physics(self.skeleton, self.card.floor_y, physics_deadline_ms) if physics else None
        if physics and backend.name != "torch":  # torch sizes its own pools (torch.set_num_threads)
            _blas_on_one_thread_for_physics()
        self.stage_seconds = dict.fromkeys(STAGES, 0.0)  # cumulative, for benchmarks
        self.reset()
        if warmup_frames:
            self.warm_up(warmup_frames)

    def reset(self) -> None:
        """The backend's initial state; clears fault history and gap tracking."""
        self.backend.reset()
        self.calls = 0
        self.guard.reset()
        self._last_clean = np.zeros(IMU_DIM, dtype=np.float32)
        self._last_result: FrameResult | None = None
        self._last_time: float | None = None
        self._empty_run = 0
        if self.physics is not None:
            self.physics.reset()

    def warm_up(self, frames: int = 3) -> None:
        """A few calls so first-call allocations and kernel selection happen before real frames."""
        frame = np.zeros(IMU_DIM, dtype=np.float32)
        for _ in range(frames):
            self.step(frame)
        self.reset()
        self.stage_seconds = dict.fromkeys(STAGES, 0.0)

    def step(self, frame, timestamp: float | None = None) -> FrameResult:
        """One IMU frame (60,) float32 -> FrameResult. `timestamp` (s) enables gap handling."""
        start = time.perf_counter()
        frame = self._check_frame(frame)
        flags: list[str] = []
        clean = self.guard.sanitise(frame, flags)
        self._handle_empty_run(clean, flags)
        if timestamp is not None:
            self._handle_gap(self._check_timestamp(timestamp), clean, flags)
        self._last_clean[:] = clean
        frontend_done = time.perf_counter()
        result = self.backend.step(clean)
        network_done = time.perf_counter()
        ok = result is not None
        if ok:
            self._complete(result, flags)
            if self.physics is None:  # with physics, the kinematics of the refined pose (below) only
                result.global_joints = self._fk.positions(result.pose, result.tran)
        else:
            flags.append(NONFINITE_FLAG)
            result = self._repeat_last(flags)
        translation_done = time.perf_counter()
        if self.physics is not None and ok:
            refine_result(result, self.physics)
            result.global_joints = self._fk.positions(result.pose, result.tran)
        end = time.perf_counter()
        timings = {"frontend": frontend_done - start, "network": network_done - frontend_done,
                   "translation": translation_done - network_done, "physics": end - translation_done,
                   "total": end - start}
        for stage, seconds in timings.items():
            self.stage_seconds[stage] += seconds
        result.timings = timings
        self._last_result = result
        self.calls += 1
        return result

    def run(self, imu, timestamps=None) -> dict[str, np.ndarray]:
        """Outputs for a whole (T, 60) sequence from a reset; row i = the call fed frame i (RUN_KEYS).

        A backend whose mode has no per-frame step (the torch reference's offline mode) runs the
        whole sequence at once through its run_sequence(imu); no guards or physics apply there."""
        imu = self._check_sequence(imu)
        if timestamps is not None:
            try:
                timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise InputError(None, "timestamps", "expected numbers (seconds)") from None
            if timestamps.shape[0] != imu.shape[0]:
                raise InputError(None, "timestamps", f"expected {imu.shape[0]} values, got {timestamps.shape[0]}")
            if not np.all(np.isfinite(timestamps)):
                raise InputError(None, "timestamps", "expected finite seconds, got NaN or Inf")
        self.reset()
        if self.mode == "offline":
            return self._run_offline(imu)
        results = [self.step(frame, None if timestamps is None else timestamps[i]) for i, frame in enumerate(imu)]
        return stack_runtime_results(results)

    # ----- internals -----

    def _complete(self, result: FrameResult, flags: list[str]) -> None:
        """What the runner adds to a backend's network outputs: row number, flags, probabilities."""
        result.frame_index = online_frame_index(self.calls, self.lookahead)
        result.flags = flags
        result.contact_prob = (1.0 / (1.0 + np.exp(-result.contact_logits))).astype(np.float32)

    def _run_offline(self, imu: np.ndarray) -> dict[str, np.ndarray]:
        if self.physics is not None:
            raise InputError(None, "--physics", "physics refines frame by frame; use --mode stream or compat")
        out = self.backend.run_sequence(imu)
        out["flags"] = flags_array([[] for _ in range(len(imu))])
        out["global_joints"] = np.stack([self._fk.positions(p, t) for p, t in zip(out["pose"], out["tran"])])
        out["contact_prob"] = (1.0 / (1.0 + np.exp(-out["contact_logits"]))).astype(np.float32)
        return {key: out[key] for key in RUN_KEYS}

    def _repeat_last(self, flags: list[str]) -> FrameResult:
        last = self._last_result
        if last is None:  # nothing to repeat yet: the rest state, identity pose
            pose = np.broadcast_to(np.eye(3, dtype=np.float32), (len(self.skeleton.parents), 3, 3)).copy()
            tran = np.zeros(3, dtype=np.float32)
            last = FrameResult(pose, self.skeleton.rest_joints.copy(), tran, np.zeros(2, np.float32),
                               np.zeros((len(pose), 3), np.float32), 0, [],
                               self._fk.positions(pose, tran), np.full(2, 0.5, np.float32))
        return FrameResult(last.pose.copy(), last.joints.copy(), last.tran.copy(), last.contact_logits.copy(),
                           last.joint_velocity.copy(), online_frame_index(self.calls, self.lookahead), flags,
                           None if last.global_joints is None else last.global_joints.copy(),
                           None if last.contact_prob is None else last.contact_prob.copy())

    def _handle_empty_run(self, clean: np.ndarray, flags: list[str]) -> None:
        if present_sites(clean).any():
            if self._empty_run >= RESET_AFTER_EMPTY_FRAMES:
                self._reset_state(flags)
            self._empty_run = 0
        else:
            self._empty_run += 1
            flags.append("no_devices")

    def _handle_gap(self, timestamp: float, clean: np.ndarray, flags: list[str]) -> None:
        last = self._last_time
        self._last_time = timestamp
        if last is None:
            return
        if not timestamp > last:
            flags.append("timestamp_not_increasing")
            return
        missing = missing_frames(timestamp - last)
        if missing == 0:
            return
        if missing > MAX_FILL_FRAMES:
            self._reset_state(flags)
            return
        for filler in interpolate_frames(self._last_clean, clean, missing):
            if self.backend.step(filler) is None:
                flags.append(NONFINITE_FLAG)
        flags.append(f"gap_filled:{missing}")

    def _reset_state(self, flags: list[str]) -> None:
        """Start the backend state afresh (not the call count: rows still follow the input)."""
        self.backend.reset()
        if self.physics is not None:
            self.physics.reset()
        if "gap_reset" not in flags:
            flags.append("gap_reset")

    @staticmethod
    def _check_frame(frame) -> np.ndarray:
        if not isinstance(frame, np.ndarray):
            try:
                frame = np.asarray(frame)
            except (TypeError, ValueError):
                raise InputError(None, "frame", f"expected an array of {IMU_DIM} numbers, got {type(frame).__name__}") from None
        if not (np.issubdtype(frame.dtype, np.floating) or np.issubdtype(frame.dtype, np.integer)):
            raise InputError(None, "frame", f"expected float32 numbers, got dtype {frame.dtype}")
        if frame.shape not in ((IMU_DIM,), (1, IMU_DIM)):
            raise InputError(None, "frame", f"expected shape ({IMU_DIM},), got {frame.shape}")
        return frame.reshape(IMU_DIM).astype(np.float32, copy=False)

    @staticmethod
    def _check_timestamp(timestamp) -> float:
        try:
            seconds = float(timestamp)
        except (TypeError, ValueError):
            raise InputError(None, "timestamp", f"expected seconds as a number, got {timestamp!r}") from None
        if not np.isfinite(seconds):
            raise InputError(None, "timestamp", f"expected finite seconds, got {seconds}")
        return seconds

    @staticmethod
    def _check_sequence(imu) -> np.ndarray:
        imu = np.asarray(imu)
        if not (np.issubdtype(imu.dtype, np.floating) or np.issubdtype(imu.dtype, np.integer)):
            raise InputError(None, "imu", f"expected float32 numbers, got dtype {imu.dtype}")
        if imu.ndim != 2 or imu.shape[1] != IMU_DIM:
            raise InputError(None, "imu", f"expected shape (T, {IMU_DIM}), got {imu.shape}")
        if imu.shape[0] == 0:
            raise InputError(None, "imu", "expected at least one frame, got 0")
        return imu.astype(np.float32, copy=False)


def stack_runtime_results(results: list[FrameResult]) -> dict[str, np.ndarray]:
    """stack_results plus what the runner adds: flags, global joints, contact probabilities, velocity."""
    out = stack_results(results)
    out["flags"] = stack_flags(results)
    out["joint_velocity"] = np.stack([r.joint_velocity for r in results]).astype(np.float32)
    out["global_joints"] = np.stack([r.global_joints for r in results]).astype(np.float32)
    out["contact_prob"] = np.stack([r.contact_prob for r in results]).astype(np.float32)
    return out
