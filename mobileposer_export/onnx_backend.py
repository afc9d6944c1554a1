"""A thin ONNX Runtime backend over an exported step graph (.onnx or .ort), with the common interface.

The model card inside the artifact says everything about the state loop: which inputs are states,
their initial values and which output carries each one's next value.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from reference_runtime.artifacts.manifest import CARD_KEY
from reference_runtime.constants import IMU_DIM
from reference_runtime.errors import InputError
from reference_runtime.artifacts.precision import check_card, measure_artifact
from reference_runtime.backends.results import FrameResult, result_from_outputs, stack_results
from reference_runtime.runner import parse_model_card


def _session(path: Path, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # ORT raises its own Fail/InvalidGraph/InvalidProtobuf types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(path, None, f"not a loadable ONNX/ORT model (truncated or corrupt?): {first}") from None


def card_from_session(session, path) -> dict:
    return parse_model_card(session.get_modelmeta().custom_metadata_map.get(CARD_KEY), path).raw


class StateLoop:
    """Owns the state tensors of a step graph as the model card describes them."""

    def __init__(self, card: dict):
        self.specs = card["states"]
        self.reset()

    def reset(self) -> None:
        self.values = {s["input"]: np.asarray(s["initial"], dtype=np.float32).reshape(s["shape"]) for s in self.specs}

    def advance(self, outputs: dict[str, np.ndarray]) -> None:
        for s in self.specs:
            self.values[s["input"]] = np.asarray(outputs[s["output"]], dtype=np.float32).reshape(s["shape"])


class OnnxBackend:
    """reset(), step(frame (60,)) -> FrameResult, run(imu (T, 60)) -> dict of stacked arrays."""

    backend = "onnx"

    def __init__(self, artifact, threads: int = 1):
        self.path = Path(artifact)
        if not self.path.is_file():
            raise InputError(self.path, None, "artifact file not found")
        self.session = _session(self.path, threads)
        self.card = card_from_session(self.session, self.path)
        self.measured = measure_artifact(self.path)
        check_card(self.path, self.card, self.measured)
        self.mode = self.card["mode"]
        self.precision = self.measured.precision
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.loop = StateLoop(self.card)
        self.reset()

    def reset(self) -> None:
        self.loop.reset()
        self.calls = 0

    def step(self, frame) -> FrameResult:
        x = np.asarray(frame, dtype=np.float32).reshape(1, IMU_DIM)
        values = self.session.run(self.output_names, {"imu": x, **self.loop.values})
        out = dict(zip(self.output_names, values))
        self.loop.advance(out)
        result = result_from_outputs(out, self.calls)
        self.calls += 1
        return result

    def run(self, imu) -> dict[str, np.ndarray]:
        self.reset()
        return stack_results([self.step(frame) for frame in np.asarray(imu, dtype=np.float32)])
