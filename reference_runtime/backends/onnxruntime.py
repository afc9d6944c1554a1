"""The onnxruntime step backend: an exported .onnx/.ort step graph and the state loop its card describes.

The card alone drives the loop: each state's initial value, which graph input it feeds and which
output carries its next value. States live in two preallocated buffer sets bound to the session
with io_binding, one set read and the other written on each call, then swapped: no allocation and
no copy of the states per frame. A call whose outputs are not finite is not swapped in, so the
previous state survives.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort

from reference_runtime.artifacts.card import ArtifactRef, check_listed_labels, parse_model_card, resolve_artifact
from reference_runtime.artifacts.manifest import CARD_KEY
from reference_runtime.artifacts.precision import check_card, check_claim, measure_artifact, plan_nodes
from reference_runtime.backends.results import FrameResult, online_frame_index
from reference_runtime.constants import IMU_DIM, ONLINE_MODES
from reference_runtime.errors import InputError
from reference_runtime.machine import saturates_u8s8_products

RESULT_NAMES = ("pose", "joints", "tran", "contact_logits", "joint_velocity")


class SaturationWarning(RuntimeWarning):
    """The artifact computes another function on this CPU than the one it was verified as."""


def saturation_warning(path: Path, measured) -> str | None:
    """The warning for a graph whose dynamic-int8 kernels hold signed int8 weights, on a CPU whose
    kernels saturate their products (None otherwise)."""
    if not measured.signed_dynamic_weights or not saturates_u8s8_products():
        return None
    return (f"{path}: its int8 kernels hold {measured.signed_dynamic_weights} signed int8 weights, and on this "
            f"CPU (x86 without VNNI) onnxruntime saturates their products, so the outputs are not the model's; "
            f"re-quantize it: mpx quantize {path} --precision int8 --out NEW.onnx stores them as uint8 + 128")


class OnnxRuntimeBackend:
    """StepBackend over an .onnx/.ort file or an export directory (its `mode`/`precision` artifact)."""

    name = "onnxruntime"

    def __init__(self, artifact, mode: str | None = None, precision: str | None = None, threads: int = 1):
        if mode is not None and mode not in ONLINE_MODES:
            raise InputError(None, "--mode", f"expected one of {', '.join(ONLINE_MODES)}, got {mode!r}")
        self.ref: ArtifactRef = resolve_artifact(artifact, mode, precision)
        self.path = self.ref.path
        self.session = self._open_session(self.ref.path, threads)
        meta = self.session.get_modelmeta().custom_metadata_map
        self.card = parse_model_card(meta.get(CARD_KEY), self.ref.path)
        if mode is not None and self.card.mode != mode:
            raise InputError(self.ref.path, "model_card.mode", f"the artifact is a {self.card.mode!r} graph, not {mode!r}")
        check_listed_labels(self.ref, self.card)
        self.mode = self.card.mode
        # the precision is the graph's, measured; a card or manifest claiming another is refused
        self.measured = measure_artifact(self.ref.path)
        check_card(self.ref.path, self.card.raw, self.measured)
        if self.ref.precision is not None:
            check_claim(self.ref.manifest, f"artifacts[{self.ref.path.name}].precision", self.ref.precision,
                        self.measured, plan_nodes(self.card.raw))
        self.precision = self.measured.precision
        self.saturation_warning = saturation_warning(self.ref.path, self.measured)
        if self.saturation_warning:
            warnings.warn(self.saturation_warning, SaturationWarning, stacklevel=2)
        self.skeleton = self.card.skeleton
        self.lookahead = self.card.lookahead
        self.threads = threads
        self._check_signature()
        self._allocate()
        self.reset()

    @staticmethod
    def _open_session(path: Path, threads: int) -> ort.InferenceSession:
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # idle worker threads would spin between the 60 Hz calls, taking the cores the app (or the
        # other engines of an interleaved bench) needs
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(path, None, f"onnxruntime cannot load this model (truncated or corrupt?): {first}") from None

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
        """Two state sets (ping-pong) and one binding per direction, all made once. Each state set and
        the results are views of one contiguous block, so a call's outputs are checked in two passes."""
        self._imu = np.zeros((1, IMU_DIM), dtype=np.float32)
        state_shapes = {s.name: s.shape for s in self.card.states}
        self._state_blocks, self._states = zip(*(_views(state_shapes) for _ in range(2)))
        state_of_output = {s.output: s.name for s in self.card.states}
        self._result_block, self._results = _views({name: shape for name, shape in self._output_shapes.items()
                                                    if name not in state_of_output})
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

    def reset(self) -> None:
        """Initial states from the card."""
        for s in self.card.states:
            self._states[0][s.name][...] = s.initial
        self._current = 0
        self.calls = 0

    def step(self, frame: np.ndarray) -> FrameResult | None:
        """One graph call; swaps the state sets only if every output, states too, is finite (else None)."""
        self._imu[0] = frame
        self.session.run_with_iobinding(self._bindings[self._current])
        outputs = self._outputs[self._current]
        # every output is a view of these two blocks: the next states and the results
        if not (np.isfinite(self._state_blocks[1 - self._current]).all() and np.isfinite(self._result_block).all()):
            return None
        self._current = 1 - self._current
        result = FrameResult(pose=outputs["pose"].copy(), joints=outputs["joints"].copy(), tran=outputs["tran"].copy(),
                             contact_logits=outputs["contact_logits"].copy(),
                             joint_velocity=outputs["joint_velocity"].copy(),
                             frame_index=online_frame_index(self.calls, self.lookahead))
        self.calls += 1
        return result


def _views(shapes: dict[str, tuple[int, ...]]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One zeroed float32 block and a C-contiguous view of it per name, in the dict's order."""
    sizes = [int(np.prod(shape)) for shape in shapes.values()]
    block = np.zeros(sum(sizes), dtype=np.float32)
    starts = np.cumsum([0] + sizes)
    return block, {name: block[start:start + size].reshape(shape)
                   for (name, shape), start, size in zip(shapes.items(), starts, sizes)}
