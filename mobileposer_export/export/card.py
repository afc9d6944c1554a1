"""The model card: everything a runner needs to own the state loop, stored inside each artifact."""

from __future__ import annotations

import json
from importlib import metadata

import numpy as np

from reference_runtime.artifacts.manifest import CARD_FORMAT_VERSION
from reference_runtime.constants import (
    ACC_SCALE, COMBOS, DEFAULT_LOOKAHEAD, FPS, IMU_DIM, INCREMENTAL, OUTPUT_INDEX, OUTPUT_LAG_FRAMES, SITES, VEL_SCALE,
    WINDOW,
)
from reference_runtime.body.skeleton import Skeleton

from mobileposer_export.export.step_graph import INPUT_NAMES, OUTPUT_NAMES, RESULT_SHAPES, STATE_SPECS, StateSpec, initial_states


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


def exporter_versions() -> dict[str, str]:
    return {name: _version(dist) for name, dist in (
        ("torch", "torch"), ("onnx", "onnx"), ("onnxruntime", "onnxruntime"), ("coremltools", "coremltools"),
        ("mobileposer_export", "mobileposer-export"))}


def graph_layout(mode: str, skeleton: Skeleton, lookahead: int | None = None
                 ) -> tuple[tuple[StateSpec, ...], dict[str, np.ndarray], tuple[str, ...], tuple[str, ...]]:
    """What the step graph of `mode` holds: (its state specs, their initial values, input names, output
    names). The window modes share one layout; the incremental graph's depends on its lookahead."""
    if mode == INCREMENTAL:
        from mobileposer_export.export.incremental_graph import (
            incremental_initial_states, incremental_names, incremental_state_specs,
        )
        lookahead = DEFAULT_LOOKAHEAD if lookahead is None else lookahead
        return (incremental_state_specs(lookahead), incremental_initial_states(skeleton, lookahead),
                *incremental_names(lookahead))
    if lookahead is not None and lookahead != OUTPUT_LAG_FRAMES:
        raise ValueError(f"the {mode} graph looks {OUTPUT_LAG_FRAMES} frames ahead; only {INCREMENTAL} takes a lookahead")
    return STATE_SPECS, initial_states(skeleton), INPUT_NAMES, OUTPUT_NAMES


def states_entry(skeleton: Skeleton, mode: str = "stream", lookahead: int | None = None) -> list[dict]:
    specs, initial, _, _ = graph_layout(mode, skeleton, lookahead)
    return [{"name": s.name, "input": s.name, "output": s.output, "shape": list(s.shape), "dtype": "float32",
             "initial": initial[s.name].tolist()} for s in specs]


def build_model_card(*, mode: str, precision: str, checkpoint_sha256: str, skeleton: Skeleton,
                     pruned: bool = True, lookahead: int | None = None) -> dict:
    """The card of the step graph of `mode` (incremental: of `lookahead`, default 4): its inputs,
    outputs and states as graph_layout gives them. pruned: the graph computes only what its output frame
    needs (the window graphs: step_graph's StepGraph; incremental: IncrementalStepGraph)."""
    specs, _, inputs, outputs = graph_layout(mode, skeleton, lookahead)
    incremental = mode == INCREMENTAL
    card = {
        "format_version": CARD_FORMAT_VERSION,
        "fps": FPS,
        "window": WINDOW,
        "output_index": OUTPUT_INDEX,
        "output_lag_frames": OUTPUT_LAG_FRAMES,
        "sites": list(SITES),
        "acc_scale": ACC_SCALE,
        "vel_scale": VEL_SCALE,
        "trained_combos": {name: list(sites) for name, sites in COMBOS.items()},
        "mode": mode,
        "precision": precision,
        "pruned": pruned,
        "source_checkpoint_sha256": checkpoint_sha256,
        "skeleton": skeleton.to_dict(),
        "floor_y": skeleton.floor_y,
        "exporter_versions": exporter_versions(),
        "inputs": {"imu": [1, IMU_DIM], **{s.name: list(s.shape) for s in specs}},
        "input_order": list(inputs),
        "outputs": {**{k: list(v) for k, v in RESULT_SHAPES.items()},
                    **{s.output: list(s.shape) for s in specs if s.output != "tran"}},
        "output_order": list(outputs),
        "states": states_entry(skeleton, mode, lookahead),
    }
    if incremental:
        lookahead = DEFAULT_LOOKAHEAD if lookahead is None else lookahead
        card["lookahead"] = lookahead
        card["output_lag_frames"] = lookahead
    return card


def card_json(card: dict) -> str:
    return json.dumps(card, sort_keys=False, separators=(",", ":"))
