"""The Core ML step backend over an exported .mlpackage (torch-free).

iOS17 packages take their states as inputs and return the next ones (StateLoop, driven by the model
card); iOS18 packages keep them in MLState. On macOS Core ML runs the package; elsewhere the numpy
MIL interpreter (coreml_mil.py) does.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from reference_runtime.artifacts.card import ArtifactRef, ModelCard, StateEntry, check_listed_labels, parse_model_card
from reference_runtime.artifacts.manifest import CARD_KEY, listed_artifact
from reference_runtime.backends.base import all_finite
from reference_runtime.backends.coreml_mil import (
    CoreMLInterpreterModel, check_card_precision, load_model_proto, measure_precision, user_metadata,
)
from reference_runtime.backends.results import result_from_outputs
from reference_runtime.errors import InputError


# Core ML specification version -> the deployment target the exporter names (coremltools' iOS17 / iOS18)
TARGET_OF_SPECIFICATION = {8: "ios17", 9: "ios18"}


def model_card(package, proto=None) -> ModelCard:
    """The card in the package's user-defined metadata (of `proto`, its model, when already read),
    checked by the runtime's one card reader."""
    proto = load_model_proto(package) if proto is None else proto
    return parse_model_card(user_metadata(proto).get(CARD_KEY), package)


class StateLoop:
    """The state inputs of a step graph as its card describes them: initial values, and each next
    value taken from its output."""

    def __init__(self, states: tuple[StateEntry, ...]):
        self.states = states
        self.reset()

    def reset(self) -> None:
        self.values = {s.input: s.initial.copy() for s in self.states}

    def advance(self, outputs: dict[str, np.ndarray]) -> None:
        for s in self.states:
            self.values[s.input] = np.asarray(outputs[s.output], dtype=np.float32).reshape(s.shape)


class CoreMLBackend:
    """StepBackend over an .mlpackage (see the module docstring)."""

    name = "coreml"

    def __init__(self, package, use_coreml: bool | None = None):
        self.path = Path(package)
        if not self.path.is_dir():
            raise InputError(self.path, None, "Core ML package (.mlpackage directory) not found")
        proto = load_model_proto(self.path)
        self.card = model_card(self.path, proto)
        # what the package holds, not what its card or manifest says: MLState states, its Core ML target
        measured_state = "mlstate" if len(proto.description.state) else "explicit"
        if measured_state != ("mlstate" if self.card.raw.get("mlstate") else "explicit"):
            raise InputError(self.path, "model_card.mlstate", f"says {self.card.raw.get('mlstate')!r}, but the package "
                                                              f"holds {'MLState' if measured_state == 'mlstate' else 'no MLState'} states")
        listed = listed_artifact(self.path)
        if listed is not None:
            manifest, entry = listed
            check_listed_labels(ArtifactRef(self.path, entry.mode, entry.precision, manifest.path, entry.lookahead), self.card)
            measured_target = TARGET_OF_SPECIFICATION.get(proto.specificationVersion)
            for key, measured in (("state", measured_state), ("target", measured_target)):
                if entry.raw.get(key) != measured:
                    raise InputError(manifest.path, f"artifacts[{self.path.name}].{key}",
                                     f"says {entry.raw.get(key)!r}, but the package measures {measured!r}")
        self.measured = measure_precision(self.path)
        check_card_precision(self.path, self.card.raw, self.measured)
        if listed is not None:  # a manifest relabelling a w8 package fp32 opened as fp32
            check_card_precision(manifest.path, {"precision": entry.precision}, self.measured,
                                 field=f"artifacts[{self.path.name}].precision")
        self.mode = self.card.mode
        self.precision = self.measured.precision
        self.skeleton = self.card.skeleton
        self.lookahead = self.card.lookahead
        self.use_coreml = sys.platform == "darwin" if use_coreml is None else use_coreml
        if self.use_coreml:
            import coremltools as ct
            self.model = ct.models.MLModel(str(self.path))
        else:
            self.model = CoreMLInterpreterModel(self.path)
        self.stateful = bool(self.card.raw.get("mlstate"))
        self.loop = None if self.stateful else StateLoop(self.card.states)
        self.reset()

    def reset(self) -> None:
        # MLState starts zero-filled, which the step graph treats as "not started"
        self.state = self.model.make_state() if self.stateful else None
        if self.loop is not None:
            self.loop.reset()
        self.calls = 0

    def step(self, frame):
        """One call; None (state kept) when an output is not finite. The interpreter's MLState is a
        dict, run on a copy and kept only when finite; Core ML's own MLState cannot be copied, so on
        macOS a non-finite call of an iOS18 package is still flagged but its state is not rolled back."""
        inputs = {"imu": np.asarray(frame, dtype=np.float32).reshape(1, -1)}
        if self.loop is not None:
            inputs.update(self.loop.values)
        state = self.state
        if self.stateful and isinstance(state, dict):
            state = {name: value.copy() for name, value in state.items()}
        out = self.model.predict(inputs, state=state) if self.stateful else self.model.predict(inputs)
        out = {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}
        if not all_finite(list(out.values()) + (list(state.values()) if isinstance(state, dict) else [])):
            return None
        if self.loop is not None:
            self.loop.advance(out)
        self.state = state
        result = result_from_outputs(out, self.calls, self.lookahead)
        self.calls += 1
        return result
