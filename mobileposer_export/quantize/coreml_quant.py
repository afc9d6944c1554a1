"""Core ML weight compression with coremltools.optimize.coreml, applied to a converted .mlpackage.

- coreml-w8: weight-only int8 of the LSTMs, linear symmetric, per output channel
  (constexpr_affine_dequantize on iOS17, constexpr_blockwise_shift_scale on iOS18); the linear
  projections keep float weights, the rule that fixed ONNX int8 (see quantize_int8_dynamic).
- coreml-p6 / coreml-p4: 6- and 4-bit 1-D k-means palettization per tensor (kmeans_palette;
  constexpr_lut_to_dense) of the LSTMs, projections float as for w8; p4 keeps more bits where translation is made (NET_BITS), and
  both keep the incremental graph's joints net at 8 (INCREMENTAL_NET_BITS).
Compute stays as converted (fp32 or fp16); the Linux MIL interpreter executes the constexpr ops.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from reference_runtime.artifacts.config import COREML_COMPRESSIONS, Precision
from reference_runtime.artifacts.manifest import CARD_KEY
from reference_runtime.artifacts.card import parse_model_card
from reference_runtime.constants import INCREMENTAL

from mobileposer_export.export.coreml_export import quiet_coremltools, save_mlpackage

# Bits per network where a palettization keeps more than its own. Measured on the demo checkpoint's 13
# golden sequences (stream): every LSTM at 4 bits drifts 10.8 cm per 10 s (the joints net places the
# feet that carry translation); the joints net at 6 bits 1.0 cm with contact and velocity at 8.
PALETTE_BITS = {Precision.COREML_P6: 6, Precision.COREML_P4: 4}
NET_BITS = {Precision.COREML_P6: {}, Precision.COREML_P4: {"joints_net": 6, "contact_net": 8, "velocity_net": 8}}
# The incremental mode reads the joints net with at most L frames after the output (none at L = 0):
# there its joints net at 6 bits drifts 14.7 (p6) and 15.3 (p4) cm per 10 s at L = 0 (demo checkpoint,
# walk_lw_rp_h), at 8 bits 0.25 (p6).
INCREMENTAL_NET_BITS = {Precision.COREML_P6: {"joints_net": 8},
                        Precision.COREML_P4: {"joints_net": 8, "contact_net": 8, "velocity_net": 8}}


def _network_of_weight(weight: str) -> str | None:
    """The network ("joints_net", ...) a converted weight belongs to: <net>_linear1_weight in the window
    graphs, blocks_<block>_linear1_weight in the incremental one (its blocks wrap <block>_net);
    prefixed step_ inside the MLState wrapper."""
    name = weight.removeprefix("step_")
    if name.startswith("blocks_"):
        return name.removeprefix("blocks_").split("_")[0] + "_net"
    return name[:name.index("_net_") + 4] if "_net_" in name else None


def lstm_networks(package) -> tuple[dict[str, str], set[str]]:
    """Op name -> network ("joints_net", ...) of every LSTM in a package, found by following its input
    back (through slices, reversals and concatenations) to the network's first linear layer; and the
    op names of the constants that feed LSTM initial states."""
    from reference_runtime.backends.coreml_mil import load_model_proto

    function = load_model_proto(package).mlProgram.functions["main"]
    ops = function.block_specializations[function.opset].operations
    producer = {out.name: op for op in ops for out in op.outputs}

    def operands(op, key):
        return [b.name for b in op.inputs[key].arguments if b.name] if key in op.inputs else []

    def network(value):
        op = producer.get(value)
        if op is None:
            return None
        if op.type == "linear":
            return _network_of_weight(operands(op, "weight")[0])
        return next((net for name in operands(op, "x") + operands(op, "values") if (net := network(name))), None)

    def op_name(op):  # what OptimizationConfig's op_name_configs match; a const's output may be named otherwise
        return op.attributes["name"].immediateValue.tensor.strings.values[0]

    nets, states = {}, set()
    for op in ops:
        if op.type == "lstm":
            nets[op_name(op)] = network(operands(op, "x")[0])
            states.update(op_name(producer[v]) for v in operands(op, "initial_h") + operands(op, "initial_c")
                          if producer.get(v) is not None and producer[v].type == "const")
    return nets, states


PALETTE_ITERATIONS = 1000  # Lloyd steps at most; each is O(entries log n) on the sorted values


def _kmeans_plus_plus(ordered, entries: int, rng):
    """Greedy k-means++ starting entries (as scikit-learn seeds): each next one the best, by squared
    error, of 2 + log(entries) values drawn in proportion to their squared distance to the nearest."""
    centres = [ordered[rng.integers(len(ordered))]]
    nearest = (ordered - centres[0]) ** 2
    draws = 2 + int(np.log(entries))
    for _ in range(entries - 1):
        picks = np.minimum(np.searchsorted(np.cumsum(nearest), rng.random(draws) * nearest.sum()), len(ordered) - 1)
        best_error, best_pick, best_nearest = np.inf, None, None
        for pick in picks:  # one draw at a time: memory stays one array of the tensor's size
            after = np.minimum(nearest, (ordered - ordered[pick]) ** 2)
            error = after.sum()
            if error < best_error:
                best_error, best_pick, best_nearest = error, pick, after
        centres.append(ordered[best_pick])
        nearest = best_nearest
    return np.sort(np.array(centres))


def kmeans_palette(bits: int):
    """A coremltools lut_function: 1-D k-means of a tensor's values into 2**bits entries (Lloyd's
    iterations from two starts); the tensor's own values when it has no more than that.
    coremltools' kmeans mode runs scikit-learn's k-means on fp32 weights, whose every Lloyd step
    measures every value against every entry: 76 s for the incremental graph's coreml-p4 on a 2-core
    Zen 3, most of it the 256-entry palettes of its 8-bit networks; 27 s here, with a lower squared
    error on every LSTM weight of the demo checkpoint. On sorted values a cluster is a run and its mean
    a difference of prefix sums, so a Lloyd step costs a binary search per entry. Deterministic (a fixed
    seed), with an iteration limit rather than a time limit."""

    def lut_function(weight):
        values = weight.reshape(-1).astype(np.float64)
        ordered = np.sort(values)
        distinct = np.unique(ordered)
        lut = np.zeros(1 << bits, dtype=weight.dtype)
        if len(distinct) <= len(lut):
            lut[:len(distinct)] = distinct
            return lut, np.searchsorted(distinct, values).astype(np.uint8)
        prefix = np.concatenate(([0.0], np.cumsum(ordered)))
        squares = np.concatenate(([0.0], np.cumsum(ordered ** 2)))

        def runs(centres):
            """Each entry's run of the sorted values (the values nearest it): (starts, ends)."""
            cuts = np.searchsorted(ordered, (centres[1:] + centres[:-1]) / 2)
            return np.concatenate(([0], cuts)), np.concatenate((cuts, [len(ordered)]))

        def lloyd(centres):
            """Centres at a fixed point (or the iteration limit) and their squared error."""
            for _ in range(PALETTE_ITERATIONS):
                starts, ends = runs(centres)
                counts = ends - starts
                moved = np.where(counts > 0, (prefix[ends] - prefix[starts]) / np.maximum(counts, 1), centres)
                if np.array_equal(moved, centres):
                    break
                centres = moved
            starts, ends = runs(centres)
            sums, counts = prefix[ends] - prefix[starts], ends - starts
            return centres, float(np.sum(squares[ends] - squares[starts] - 2 * centres * sums + counts * centres ** 2))

        # two starts, the better kept: k-means++ (best on the networks' 256-entry palettes) and where a
        # mean-square quantizer of many entries puts them, density ~ p(x)^(1/3) (best on a few entries)
        histogram, edges = np.histogram(ordered, bins=16 * len(lut))
        share = np.concatenate(([0.0], np.cumsum(np.cbrt(histogram))))
        starts = (_kmeans_plus_plus(ordered, len(lut), np.random.default_rng(0)),
                  np.interp((np.arange(len(lut)) + 0.5) / len(lut) * share[-1], share, edges))
        centres = min((lloyd(start) for start in starts), key=lambda fitted: fitted[1])[0]
        lut[:] = centres
        return lut, np.searchsorted((centres[1:] + centres[:-1]) / 2, values).astype(np.uint8)
    return lut_function


def compress_mlpackage(src, dst, precision: Precision) -> Path:
    """Write `dst` (.mlpackage) as `src` with weights compressed per `precision`; atomic."""
    if precision not in COREML_COMPRESSIONS:
        raise ValueError(f"unknown Core ML compression {precision!r}; expected one of {COREML_COMPRESSIONS}")
    precision = Precision(precision)
    with quiet_coremltools():
        import coremltools as ct
        from coremltools.optimize.coreml import (
            OpLinearQuantizerConfig, OpPalettizerConfig, OptimizationConfig, linear_quantize_weights, palettize_weights,
        )

        model = ct.models.MLModel(str(src), skip_model_load=True)
        card = parse_model_card(model.user_defined_metadata.get(CARD_KEY), src)
        if precision is Precision.COREML_W8:
            # linear1/linear2 of every net (3% of the weights) in int8 drift 2.9 cm per 10 s over the
            # demo checkpoint's 13 golden sequences; the LSTMs alone in int8 drift 0.26-0.29 cm
            config = OptimizationConfig(global_config=OpLinearQuantizerConfig(mode="linear_symmetric", granularity="per_channel"),
                                        op_type_configs={"linear": None})
            compressed = linear_quantize_weights(model, config)
        else:
            nbits = PALETTE_BITS[precision]

            palettes = {}

            def palette(bits):
                # one config per bit width: ops that share a weight (the incremental graph's forward LSTM
                # at o and past o) must carry equal configs, and a new lut_function is never equal
                if bits not in palettes:
                    palettes[bits] = OpPalettizerConfig(mode="custom", lut_function=kmeans_palette(bits), granularity="per_tensor")
                return palettes[bits]
            net_bits = (INCREMENTAL_NET_BITS if card.mode == INCREMENTAL else NET_BITS)[precision]
            nets, state_constants = lstm_networks(src)
            by_name = {op: palette(net_bits[net]) for op, net in nets.items() if net in net_bits}
            if by_name:  # LSTM initial states share one zero constant across nets: it is left alone
                by_name.update({name: None for name in state_constants})
            config = OptimizationConfig(global_config=palette(nbits), op_type_configs={"linear": None},
                                        op_name_configs=by_name)
            compressed = palettize_weights(model, config)
    raw = dict(card.raw)
    raw["precision"] = precision
    compressed.user_defined_metadata[CARD_KEY] = json.dumps(raw)
    compressed.author = model.author
    compressed.version = model.version
    compressed.short_description = f"{model.short_description} Weights compressed: {precision}."
    dst = Path(dst)
    staging = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", dir=dst.parent))
    try:
        save_mlpackage(compressed, staging / dst.name)
        if dst.exists():
            shutil.rmtree(dst)
        (staging / dst.name).rename(dst)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dst
