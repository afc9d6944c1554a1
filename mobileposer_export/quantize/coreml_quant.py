"""Core ML weight compression with coremltools.optimize.coreml, applied to a converted .mlpackage.

- coreml-w8: weight-only int8 of the LSTMs, linear symmetric, per output channel
  (constexpr_affine_dequantize on iOS17, constexpr_blockwise_shift_scale on iOS18); the linear
  projections keep float weights, the rule that fixed ONNX int8 (see quantize_int8_dynamic).
- coreml-p6 / coreml-p4: 6- and 4-bit k-means palettization per tensor (constexpr_lut_to_dense).
Compute stays as converted (fp32 or fp16); the Linux MIL interpreter executes the constexpr ops.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from ..export.card import CARD_KEY
from ..export.coreml_export import _quiet

COREML_COMPRESSIONS = ("coreml-w8", "coreml-p6", "coreml-p4")


def compress_mlpackage(src, dst, precision: str) -> Path:
    """Write `dst` (.mlpackage) as `src` with weights compressed per `precision`; atomic."""
    if precision not in COREML_COMPRESSIONS:
        raise ValueError(f"unknown Core ML compression {precision!r}; expected one of {COREML_COMPRESSIONS}")
    with _quiet():
        import coremltools as ct
        from coremltools.optimize.coreml import (
            OpLinearQuantizerConfig, OpPalettizerConfig, OptimizationConfig, linear_quantize_weights, palettize_weights,
        )

        model = ct.models.MLModel(str(src), skip_model_load=True)
        if precision == "coreml-w8":
            # linear1/linear2 of every net (3% of the weights) in int8 drift 2.9 cm per 10 s over the
            # demo checkpoint's 13 golden sequences; the LSTMs alone in int8 drift 0.26-0.29 cm
            config = OptimizationConfig(global_config=OpLinearQuantizerConfig(mode="linear_symmetric", granularity="per_channel"),
                                        op_type_configs={"linear": None})
            compressed = linear_quantize_weights(model, config)
        else:
            nbits = int(precision[-1])
            config = OptimizationConfig(global_config=OpPalettizerConfig(nbits=nbits, mode="kmeans", granularity="per_tensor"))
            compressed = palettize_weights(model, config)
    card = json.loads(model.user_defined_metadata[CARD_KEY])
    card["precision"] = precision
    compressed.user_defined_metadata[CARD_KEY] = json.dumps(card)
    compressed.author = model.author
    compressed.version = model.version
    compressed.short_description = f"{model.short_description} Weights compressed: {precision}."
    dst = Path(dst)
    staging = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", dir=dst.parent))
    try:
        with _quiet():
            compressed.save(str(staging / dst.name))
        if dst.exists():
            shutil.rmtree(dst)
        (staging / dst.name).rename(dst)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dst
