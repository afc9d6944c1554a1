"""ONNX export of a step graph, and its ONNX Runtime Mobile (.ort) form."""

from __future__ import annotations

import contextlib
import io
import logging
import shutil
import tempfile
import warnings
from pathlib import Path

import onnx
import torch

from reference_runtime.artifacts import CARD_KEY

from .card import card_json
from .step_graph import INPUT_NAMES, OUTPUT_NAMES, StepGraph, example_inputs

OPSET = 18
REQUIRED_OPERATORS_SUFFIX = ".required_operators.config"


def export_onnx(step: StepGraph, initial: dict, path: Path, card: dict) -> Path:
    """Trace `step` to ONNX at `path` with static shapes, the contract's names and the model card."""
    path = Path(path)
    with warnings.catch_warnings(), torch.no_grad():
        # the TorchScript exporter maps nn.LSTM onto ONNX LSTM nodes (the dynamo one is ~15x slower here);
        # its deprecation and batch-size warnings do not apply to these fixed-shape graphs
        warnings.simplefilter("ignore")
        torch.onnx.export(step.eval(), example_inputs(initial), str(path), input_names=list(INPUT_NAMES),
                          output_names=list(OUTPUT_NAMES), opset_version=OPSET, dynamo=False,
                          do_constant_folding=True)
    model = onnx.load(str(path))
    model = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True, data_prop=True)
    model.producer_name = "mobileposer-export"
    model.doc_string = f"MobilePoser {card['mode']} step graph ({card['precision']}): one call per IMU frame"
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = CARD_KEY, card_json(card)
    check_static(model)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def check_static(model: onnx.ModelProto) -> None:
    """Every graph input and output has a fully known static shape."""
    for value in list(model.graph.input) + list(model.graph.output):
        tensor = value.type.tensor_type
        if not tensor.HasField("shape") or not all(d.HasField("dim_value") for d in tensor.shape.dim):
            raise ValueError(f"ONNX value {value.name} lacks a static shape")


@contextlib.contextmanager
def _quiet_logger(name: str):
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


def convert_to_ort(onnx_path: Path, ort_path: Path) -> tuple[Path, Path]:
    """Write the ORT Mobile form of `onnx_path` and, beside it, its required-operators config."""
    from onnxruntime.tools.convert_onnx_models_to_ort import OptimizationStyle, convert_onnx_models_to_ort

    ort_path = Path(ort_path)
    config_path = ort_path.with_name(ort_path.stem + REQUIRED_OPERATORS_SUFFIX)
    with tempfile.TemporaryDirectory(dir=ort_path.parent, prefix=".ort-") as tmp:
        source = Path(tmp) / "model.onnx"
        shutil.copyfile(onnx_path, source)
        out_dir = Path(tmp) / "out"
        # the converter narrates on stdout; keep the CLI's own output clean
        with contextlib.redirect_stdout(io.StringIO()), _quiet_logger("ort_format_model.utils"):
            convert_onnx_models_to_ort(source, output_dir=out_dir, optimization_styles=[OptimizationStyle.Fixed])
        produced = list(out_dir.glob("*.ort"))
        configs = list(out_dir.glob("*.config"))
        if len(produced) != 1 or len(configs) != 1:
            raise RuntimeError(f"ORT conversion produced {produced} and {configs}; expected one model and one config")
        shutil.move(str(produced[0]), ort_path)
        # the generated header names the temporary model; name the real one instead
        lines = [f"# - {ort_path.name}" if line.startswith("# - ") else line
                 for line in configs[0].read_text().splitlines()]
        config_path.write_text("\n".join(lines) + "\n")
    return ort_path, config_path
