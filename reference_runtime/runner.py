"""The torch-free runtime: an exported ONNX step graph, its model card, and the state loop around it.

`Runner(artifact, mode=...)` takes an .onnx/.ort file or an export directory (manifest.json; the
mode's fp32 ONNX artifact unless told otherwise). It exposes the common backend interface:
reset(), step(frame) -> FrameResult, run(imu) -> dict of stacked arrays.

The card alone drives the loop: each state's initial value, which graph input it feeds and which
output carries its next value. States live in two preallocated buffer sets bound to the session
with io_binding, one set read and the other written on each call, then swapped: no allocation and
no copy of the states per frame. A call whose outputs are not finite is not swapped in, so the
previous state survives (see faults.py for everything done to the input before it gets here).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from reference_runtime.artifacts.manifest import CARD_FORMAT_VERSION, CARD_KEY, MANIFEST_NAME, listed_artifact, load_manifest
from reference_runtime.constants import ACC_SCALE, FPS, IMU_DIM, ONLINE_MODES, OUTPUT_INDEX, SITES, VEL_SCALE, WINDOW
from reference_runtime.errors import InputError
from reference_runtime.artifacts.precision import check_card, check_claim, measure_artifact, plan_nodes
from reference_runtime.refine import refine_result
from reference_runtime.frontend.faults import (
    MAX_FILL_FRAMES, RESET_AFTER_EMPTY_FRAMES, FrameGuard, interpolate_frames, missing_frames, present_sites,
)
from reference_runtime.backends.results import FrameResult, online_frame_index, stack_flags, stack_results
from reference_runtime.body.skeleton import Skeleton, skeleton_from_dict

RESULT_NAMES = ("pose", "joints", "tran", "contact_logits", "joint_velocity")
STAGES = ("frontend", "network", "translation", "physics", "total")
# the manifest's artifact formats and their file suffixes; a picker lists those its caller can open
ARTIFACT_FORMATS = {"onnx": ".onnx", "ort": ".ort", "coreml": ".mlpackage"}
ONNX_FORMATS = ("onnx", "ort")


@dataclass(frozen=True)
class StateEntry:
    name: str
    input: str
    output: str
    shape: tuple[int, ...]
    initial: np.ndarray


@dataclass(frozen=True)
class ModelCard:
    mode: str
    precision: str
    skeleton: Skeleton
    floor_y: float
    states: tuple[StateEntry, ...]
    raw: dict


@dataclass(frozen=True)
class ArtifactRef:
    path: Path
    mode: str | None        # from the manifest entry, when there was one
    precision: str | None
    manifest: Path | None


def resolve_artifact(artifact, mode: str | None = None, precision: str | None = None, fmt: str | None = None,
                     formats: tuple[str, ...] = ONNX_FORMATS) -> ArtifactRef:
    """The one artifact picker of both CLIs. A file (of one of `formats`, the forms the caller can
    open, in order of preference) is itself; a directory (or its manifest.json) -> the manifest entry
    of `mode` (default stream), `precision` (default fp32) and format `fmt` (default: the first of
    `formats` it has). Whatever a manifest lists is checked against it (sha256, bytes, inside the
    directory) before it is opened, and a file it lists must be the precision and format asked for."""
    if fmt is not None and fmt not in formats:
        raise InputError(None, "--format", f"expected one of {', '.join(formats)}, got {fmt!r}")
    allowed = (fmt,) if fmt else formats
    suffixes = {ARTIFACT_FORMATS[f] for f in allowed}
    path = Path(artifact)
    if (path.is_dir() and path.suffix != ".mlpackage") or path.name == MANIFEST_NAME:
        return _from_manifest(path, mode, precision or "fp32", allowed)
    expected = " or ".join(sorted(suffixes))
    if not path.exists():
        raise InputError(path, None, f"artifact not found (expected an {expected} artifact or an export directory)")
    if path.suffix not in suffixes:
        raise InputError(path, None, f"expected an {expected} artifact or an export directory, got {path.suffix!r}")
    listed = listed_artifact(path)  # a file of an export directory is checked against its manifest too
    if listed is None:
        return ArtifactRef(path, None, None, None)
    manifest, entry = listed
    if precision is not None and entry.precision != precision:
        raise InputError(manifest.path, f"artifacts[{path.name}].precision",
                         f"is {entry.precision!r}; --precision asked for {precision!r}")
    return ArtifactRef(manifest.verified(entry), entry.mode, entry.precision, manifest.path)


def _from_manifest(target: Path, mode: str | None, precision: str, formats: tuple[str, ...]) -> ArtifactRef:
    manifest = load_manifest(target)
    mode = mode or "stream"
    candidates = [e for e in manifest.entries if e.mode == mode and e.precision == precision and e.format in formats]
    if not candidates:
        have = sorted({f"{e.mode}/{e.precision}/{e.format}" for e in manifest.entries})
        raise InputError(manifest.path, "artifacts", f"no {'/'.join(formats)} artifact for mode {mode!r}, precision "
                                                     f"{precision!r}; has {', '.join(have)}")
    entry = min(candidates, key=lambda e: (formats.index(e.format), e.index))  # the preferred form, first listed
    return ArtifactRef(manifest.verified(entry), entry.mode, entry.precision, manifest.path)


def _card_field(card: dict, key: str, source, expected=None):
    if key not in card:
        raise InputError(source, f"model_card.{key}", "missing")
    value = card[key]
    if expected is not None and value != expected:
        raise InputError(source, f"model_card.{key}", f"expected {expected!r}, got {value!r}")
    return value


def parse_model_card(text: str | None, source) -> ModelCard:
    """Validate the card against the facts this runtime implements."""
    if text is None:
        raise InputError(source, f"metadata.{CARD_KEY}", "missing: not a mobileposer-export step graph")
    try:
        card = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(source, f"metadata.{CARD_KEY}", f"not valid JSON ({exc.msg})") from None
    if not isinstance(card, dict):
        raise InputError(source, f"metadata.{CARD_KEY}", "expected a JSON object")
    _card_field(card, "format_version", source, CARD_FORMAT_VERSION)
    _card_field(card, "fps", source, FPS)
    _card_field(card, "window", source, WINDOW)
    _card_field(card, "output_index", source, OUTPUT_INDEX)
    _card_field(card, "acc_scale", source, ACC_SCALE)
    _card_field(card, "vel_scale", source, VEL_SCALE)
    _card_field(card, "sites", source, list(SITES))
    mode = _card_field(card, "mode", source)
    if mode not in ONLINE_MODES:
        raise InputError(source, "model_card.mode", f"expected one of {', '.join(ONLINE_MODES)}, got {mode!r}")
    skeleton = skeleton_from_dict(_card_field(card, "skeleton", source), f"{source}: model_card.skeleton")
    floor_y = _card_field(card, "floor_y", source)
    if not isinstance(floor_y, (int, float)) or not np.isfinite(floor_y):
        raise InputError(source, "model_card.floor_y", f"expected a finite number, got {floor_y!r}")
    raw_states = _card_field(card, "states", source)
    if not isinstance(raw_states, list) or not raw_states:
        raise InputError(source, "model_card.states", "expected a non-empty list")
    states = []
    for i, s in enumerate(raw_states):
        field = f"model_card.states[{i}]"
        if not isinstance(s, dict) or not all(k in s for k in ("name", "input", "output", "shape", "initial")):
            raise InputError(source, field, "expected name, input, output, shape, dtype and initial")
        if s.get("dtype", "float32") != "float32":
            raise InputError(source, f"{field}.dtype", f"expected float32, got {s['dtype']!r}")
        shape = tuple(int(d) for d in s["shape"])
        try:
            initial = np.asarray(s["initial"], dtype=np.float32)
        except (TypeError, ValueError):
            raise InputError(source, f"{field}.initial", "expected a nested list of numbers") from None
        if initial.shape != shape:
            raise InputError(source, f"{field}.initial", f"expected shape {list(shape)}, got {list(initial.shape)}")
        states.append(StateEntry(str(s["name"]), str(s["input"]), str(s["output"]), shape, initial))
    return ModelCard(mode, str(card.get("precision", "")), skeleton, float(floor_y), tuple(states), card)


class _LevelFK:
    """Forward kinematics by tree depth: one batched matmul per level instead of a loop over joints."""

    def __init__(self, skeleton: Skeleton):
        parents = skeleton.parents
        depth = [0] * len(parents)
        for i, p in enumerate(parents):
            depth[i] = 0 if p < 0 else depth[p] + 1
        self.levels = [(np.array([j for j in range(len(parents)) if depth[j] == d]),
                        np.array([parents[j] for j in range(len(parents)) if depth[j] == d]))
                       for d in range(1, max(depth) + 1)]
        self.offsets = skeleton.bone_offsets.astype(np.float32)
        self.rotations = np.zeros((len(parents), 3, 3), dtype=np.float32)

    def positions(self, pose: np.ndarray, root: np.ndarray) -> np.ndarray:
        """(24, 3) global joint positions of local rotations `pose` with the root at `root`."""
        rot = self.rotations
        pos = np.empty((len(rot), 3), dtype=np.float32)
        rot[0] = pose[0]
        pos[0] = root
        for joints, parents in self.levels:
            rot[joints] = rot[parents] @ pose[joints]
            pos[joints] = pos[parents] + (rot[parents] @ self.offsets[joints][:, :, None])[:, :, 0]
        return pos


def _load_physics(card: ModelCard, deadline_ms: float | None = None):
    """The physics helper's per-frame optimizer at the model rate, on the card's skeleton and floor;
    deadline_ms (None: none) caps each frame's QP wall time, at the cost of load-dependent results."""
    try:
        from reference_runtime.physics.optimizer import PhysicsOptimizer, PhysicsSettings
    except ImportError:
        raise InputError(None, "--physics", "physics not available in this build") from None
    settings = PhysicsSettings(deadline_s=None if deadline_ms is None else deadline_ms / 1e3)
    return PhysicsOptimizer(card.skeleton, fps=FPS, floor_y=card.floor_y, settings=settings)


def check_physics_deadline(deadline_ms: float | None, physics: bool) -> None:
    """--physics-deadline-ms: a positive number of milliseconds, and only with --physics."""
    if deadline_ms is None:
        return
    if not physics:
        raise InputError(None, "--physics-deadline-ms", "needs --physics")
    if not (np.isfinite(deadline_ms) and deadline_ms > 0):
        raise InputError(None, "--physics-deadline-ms", f"expected a positive number of milliseconds, got {deadline_ms}")


def _limit_blas_threads(threads: int) -> None:
    """The physics step's numpy BLAS would otherwise spin a thread per core beside onnxruntime's
    (measured: 11.4 -> 6.6 ms CPU per frame at the same wall time). threadpoolctl is optional."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=threads, user_api="blas")


class Runner:
    """onnxruntime backend with the common interface (reset / step / run)."""

    backend = "onnxruntime"

    def __init__(self, artifact, mode: str | None = None, precision: str | None = None, threads: int = 1,
                 physics: bool = False, warmup_frames: int = 3, physics_deadline_ms: float | None = None):
        if mode is not None and mode not in ONLINE_MODES:
            raise InputError(None, "--mode", f"expected one of {', '.join(ONLINE_MODES)}, got {mode!r}")
        check_physics_deadline(physics_deadline_ms, physics)
        self.ref = resolve_artifact(artifact, mode, precision)
        self.session = self._open_session(self.ref.path, threads)
        meta = self.session.get_modelmeta().custom_metadata_map
        self.card = parse_model_card(meta.get(CARD_KEY), self.ref.path)
        if mode is not None and self.card.mode != mode:
            raise InputError(self.ref.path, "model_card.mode", f"the artifact is a {self.card.mode!r} graph, not {mode!r}")
        self.mode = self.card.mode
        # the precision is the graph's, measured; a card or manifest claiming another is refused
        self.measured = measure_artifact(self.ref.path)
        check_card(self.ref.path, self.card.raw, self.measured)
        if self.ref.precision is not None:
            check_claim(self.ref.manifest, f"artifacts[{self.ref.path.name}].precision", self.ref.precision,
                        self.measured, plan_nodes(self.card.raw))
        self.precision = self.measured.precision
        self.skeleton = self.card.skeleton
        self.threads = threads
        self._check_signature()
        self._allocate()
        self._fk = _LevelFK(self.skeleton)
        self.guard = FrameGuard()
        self.physics = _load_physics(self.card, physics_deadline_ms) if physics else None
        if physics:
            _limit_blas_threads(threads)
        self.stage_seconds = dict.fromkeys(STAGES, 0.0)  # cumulative, for benchmarks
        self.reset()
        if warmup_frames:
            self.warm_up(warmup_frames)

    @staticmethod
    def _open_session(path: Path, threads: int) -> ort.InferenceSession:
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(path, None, f"onnxruntime cannot load this model: {first}") from None

    def _check_signature(self) -> None:
        """The session's inputs/outputs must be the card's: imu, every state, the results."""
        source = self.ref.path
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        expected_inputs = {"imu": (1, IMU_DIM), **{s.input: s.shape for s in self.card.states}}
        for name, shape in expected_inputs.items():
            if name not in inputs:
                raise InputError(source, f"graph input {name}", "missing")
            got = tuple(inputs[name].shape)
            if inputs[name].type != "tensor(float)" or got != shape:
                raise InputError(source, f"graph input {name}",
                                 f"expected float32 {list(shape)}, got {inputs[name].type} {list(got)}")
        extra = sorted(set(inputs) - set(expected_inputs))
        if extra:
            raise InputError(source, "graph inputs", f"unexpected inputs {extra} not described by the model card")
        for name in set(RESULT_NAMES) | {s.output for s in self.card.states}:
            if name not in outputs:
                raise InputError(source, f"graph output {name}", "missing")
        for name, out in outputs.items():
            if out.type != "tensor(float)" or any(not isinstance(d, int) for d in out.shape):
                raise InputError(source, f"graph output {name}", f"expected a static float32 shape, got {out.type} {out.shape}")
        self._output_shapes = {name: tuple(out.shape) for name, out in outputs.items()}

    def _allocate(self) -> None:
        """Two state sets (ping-pong) and one binding per direction, all made once."""
        self._imu = np.zeros((1, IMU_DIM), dtype=np.float32)
        self._states = [{s.name: np.zeros(s.shape, dtype=np.float32) for s in self.card.states} for _ in range(2)]
        state_of_output = {s.output: s.name for s in self.card.states}
        self._results = {name: np.zeros(shape, dtype=np.float32) for name, shape in self._output_shapes.items()
                         if name not in state_of_output}
        self._bindings, self._outputs = [], []
        for current in (0, 1):
            binding = self.session.io_binding()
            self._bind(binding.bind_input, "imu", self._imu)
            for s in self.card.states:
                self._bind(binding.bind_input, s.input, self._states[current][s.name])
            outputs = {}
            for name in self._output_shapes:
                buffer = (self._states[1 - current][state_of_output[name]] if name in state_of_output
                          else self._results[name])
                self._bind(binding.bind_output, name, buffer)
                outputs[name] = buffer
            self._bindings.append(binding)
            self._outputs.append(outputs)

    @staticmethod
    def _bind(bind, name: str, buffer: np.ndarray) -> None:
        bind(name, "cpu", 0, np.float32, list(buffer.shape), buffer.ctypes.data)

    # ----- the common interface -----

    def reset(self) -> None:
        """Initial states from the card; clears fault history and gap tracking."""
        for s in self.card.states:
            self._states[0][s.name][...] = s.initial
        self._current = 0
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
            self._handle_gap(float(timestamp), clean, flags)
        self._last_clean[:] = clean
        frontend_done = time.perf_counter()
        ok = self._advance(clean)
        network_done = time.perf_counter()
        if ok:
            result = self._result(flags)
        else:
            flags.append("output_nonfinite")
            result = self._repeat_last(flags)
        translation_done = time.perf_counter()
        if self.physics is not None and ok:
            self._refine(result)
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
        """Outputs for a whole (T, 60) sequence from a reset; row i = the call fed frame i."""
        imu = self._check_sequence(imu)
        if timestamps is not None:
            timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
            if timestamps.shape[0] != imu.shape[0]:
                raise InputError(None, "timestamps", f"expected {imu.shape[0]} values, got {timestamps.shape[0]}")
        self.reset()
        results = [self.step(frame, None if timestamps is None else timestamps[i]) for i, frame in enumerate(imu)]
        return stack_runtime_results(results)

    # ----- internals -----

    def _advance(self, clean: np.ndarray) -> bool:
        """One graph call on `clean`; swaps the state sets only if every output, states too, is finite."""
        self._imu[0] = clean
        self.session.run_with_iobinding(self._bindings[self._current])
        # one sum per output: NaN/Inf anywhere makes it non-finite (a ReLU can hide NaN from the results)
        total = sum(float(buffer.sum()) for buffer in self._outputs[self._current].values())
        if not np.isfinite(total):
            return False
        self._current = 1 - self._current
        return True

    def _result(self, flags: list[str]) -> FrameResult:
        outputs = self._outputs[1 - self._current]  # the set just written
        pose = outputs["pose"].copy()
        tran = outputs["tran"].copy()
        logits = outputs["contact_logits"].copy()
        return FrameResult(
            pose=pose, joints=outputs["joints"].copy(), tran=tran, contact_logits=logits,
            joint_velocity=outputs["joint_velocity"].copy(), frame_index=online_frame_index(self.calls),
            flags=flags, global_joints=self._fk.positions(pose, tran),
            contact_prob=(1.0 / (1.0 + np.exp(-logits))).astype(np.float32))

    def _refine(self, result: FrameResult) -> None:
        refine_result(result, self.physics)
        result.global_joints = self._fk.positions(result.pose, result.tran)

    def _repeat_last(self, flags: list[str]) -> FrameResult:
        last = self._last_result
        if last is None:  # nothing to repeat yet: the card's rest state, identity pose
            pose = np.broadcast_to(np.eye(3, dtype=np.float32), (len(self.skeleton.parents), 3, 3)).copy()
            tran = np.zeros(3, dtype=np.float32)
            last = FrameResult(pose, self.skeleton.rest_joints.copy(), tran, np.zeros(2, np.float32),
                               np.zeros((len(pose), 3), np.float32), 0, [],
                               self._fk.positions(pose, tran), np.full(2, 0.5, np.float32))
        return FrameResult(last.pose.copy(), last.joints.copy(), last.tran.copy(), last.contact_logits.copy(),
                           last.joint_velocity.copy(), online_frame_index(self.calls), flags,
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
            if not self._advance(filler):
                flags.append("output_nonfinite")
        flags.append(f"gap_filled:{missing}")

    def _reset_state(self, flags: list[str]) -> None:
        """Start the graph state afresh (not the call count: rows still follow the input)."""
        for s in self.card.states:
            self._states[0][s.name][...] = s.initial
        self._current = 0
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
    def _check_sequence(imu) -> np.ndarray:
        imu = np.asarray(imu)
        if not (np.issubdtype(imu.dtype, np.floating) or np.issubdtype(imu.dtype, np.integer)):
            raise InputError(None, "imu", f"expected float32 numbers, got dtype {imu.dtype}")
        if imu.ndim != 2 or imu.shape[1] != IMU_DIM:
            raise InputError(None, "imu", f"expected shape (T, {IMU_DIM}), got {imu.shape}")
        return imu.astype(np.float32, copy=False)


def stack_runtime_results(results: list[FrameResult]) -> dict[str, np.ndarray]:
    """stack_results plus what the runtime adds: flags, global joints, contact probabilities, velocity."""
    out = stack_results(results)
    out["flags"] = stack_flags(results)
    out["joint_velocity"] = np.stack([r.joint_velocity for r in results]).astype(np.float32)
    out["global_joints"] = np.stack([r.global_joints for r in results]).astype(np.float32)
    out["contact_prob"] = np.stack([r.contact_prob for r in results]).astype(np.float32)
    return out
