"""The model card: everything a runner needs to own the state loop, stored inside each artifact."""

from __future__ import annotations

import json
from importlib import metadata

from reference_runtime.artifacts.manifest import CARD_FORMAT_VERSION
from reference_runtime.constants import (
    ACC_SCALE, COMBOS, FPS, OUTPUT_INDEX, OUTPUT_LAG_FRAMES, SITES, VEL_SCALE, WINDOW,
)
from reference_runtime.body.skeleton import Skeleton

from mobileposer_export.export.step_graph import INPUT_NAMES, OUTPUT_NAMES, RESULT_SHAPES, STATE_SPECS, initial_states


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


def exporter_versions() -> dict[str, str]:
    return {name: _version(dist) for name, dist in (
        ("torch", "torch"), ("onnx", "onnx"), ("onnxruntime", "onnxruntime"), ("coremltools", "coremltools"),
        ("mobileposer_export", "mobileposer-export"))}


def states_entry(skeleton: Skeleton) -> list[dict]:
    initial = initial_states(skeleton)
    return [{"name": s.name, "input": s.name, "output": s.output, "shape": list(s.shape), "dtype": "float32",
             "initial": initial[s.name].tolist()} for s in STATE_SPECS]


def build_model_card(*, mode: str, precision: str, checkpoint_sha256: str, skeleton: Skeleton,
                     pruned: bool = True) -> dict:
    return {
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
        "inputs": {"imu": [1, 60], **{s.name: list(s.shape) for s in STATE_SPECS}},
        "input_order": list(INPUT_NAMES),
        "outputs": {**{k: list(v) for k, v in RESULT_SHAPES.items()},
                    **{s.output: list(s.shape) for s in STATE_SPECS if s.output != "tran"}},
        "output_order": list(OUTPUT_NAMES),
        "states": states_entry(skeleton),
    }


def card_json(card: dict) -> str:
    return json.dumps(card, sort_keys=False, separators=(",", ":"))
