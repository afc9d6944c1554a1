"""Run a saved Core ML ML Program (.mlpackage) without Core ML: a numpy interpreter of its MIL ops.

coremltools cannot predict off macOS, so on Linux this reads the package's model.mlmodel protobuf (with
the wire-format decoder in coreml_proto) and weights/weight.bin blob file and executes the program op by
op. On macOS Core ML itself runs it.

Numerics: every op computes in float32 (float16 inputs are widened) and its result is rounded to the
output type the program declares, so a float16 program gets true float16 rounding after every op;
the LSTM also rounds its hidden and cell state to float16 after every step in a float16 program.

Torch-free and coremltools-free on purpose (numpy only), so the torch-free runtime can replay a package
on a machine without coremltools.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import contextlib

import numpy as np

from reference_runtime.backends.coreml_proto import DATA_TYPE_NAMES, DATA_TYPES, Message, read_model
from reference_runtime.errors import InputError

try:  # optional: keeps BLAS on one thread (see _one_blas_thread)
    import threadpoolctl
except ImportError:  # pragma: no cover - depends on the environment
    threadpoolctl = None

MODEL_FILE = Path("Data") / "com.apple.CoreML" / "model.mlmodel"
BLOB_SENTINEL = 0xDEADBEEF
BLOB_HEADER_BYTES = 64


def _dtype_tables():
    t = DATA_TYPES
    numpy_of = {t["FLOAT16"]: np.float16, t["FLOAT32"]: np.float32, t["FLOAT64"]: np.float64, t["INT8"]: np.int8,
                t["INT16"]: np.int16, t["INT32"]: np.int32, t["INT64"]: np.int64, t["UINT8"]: np.uint8,
                t["UINT16"]: np.uint16, t["UINT32"]: np.uint32, t["UINT64"]: np.uint64, t["BOOL"]: np.bool_}
    # sub-byte types, packed little-endian into bytes: bits per element, signed
    sub_byte = {t["INT4"]: (4, True), t["UINT4"]: (4, False), t["UINT2"]: (2, False), t["UINT1"]: (1, False),
                t["UINT3"]: (3, False), t["UINT6"]: (6, False)}
    return numpy_of, sub_byte


def _check_root_model(package: Path) -> None:
    """Core ML loads the model the package's Manifest.json names as its root: it must be MODEL_FILE, the
    one read here (a package whose root named another model, with zeroed weights, passed golden verify)."""
    from reference_runtime.io.files import read_json

    manifest_path = package / "Manifest.json"
    manifest = read_json(manifest_path, "Core ML package manifest")
    root = manifest.get("rootModelIdentifier") if isinstance(manifest, dict) else None
    entries = manifest.get("itemInfoEntries") if isinstance(manifest, dict) else None
    entry = entries.get(root) if isinstance(entries, dict) and isinstance(root, str) else None
    path = entry.get("path") if isinstance(entry, dict) else None
    if path != str(MODEL_FILE.relative_to("Data")):
        raise InputError(manifest_path, "rootModelIdentifier", f"names {path!r} as the model Core ML loads; expected "
                                                               f"{MODEL_FILE.relative_to('Data')}, the one this runtime reads")


def load_model_proto(package) -> Message:
    package = Path(package)
    model_path = package / MODEL_FILE
    if not model_path.is_file():
        raise InputError(package, None, f"not a Core ML package: {MODEL_FILE} is missing")
    _check_root_model(package)
    model = read_model(model_path)
    if not model.HasField("mlProgram"):
        raise InputError(model_path, None, "not an ML Program (neural-network models are not supported)")
    return model


def user_metadata(model) -> dict[str, str]:
    return dict(model.description.metadata.userDefined)


def _unpack_sub_byte(raw: bytes, bits: int, signed: bool, count: int) -> np.ndarray:
    data = np.frombuffer(raw, dtype=np.uint8)
    unpacked = np.unpackbits(data, bitorder="little").reshape(-1, bits) if bits in (1, 2, 4) else None
    if unpacked is None:  # 3 and 6 bits cross byte boundaries: read the bit stream directly
        stream = np.unpackbits(data, bitorder="little")
        unpacked = stream[: (len(stream) // bits) * bits].reshape(-1, bits)
    weights = (1 << np.arange(bits)).astype(np.int32)
    values = (unpacked[:count].astype(np.int32) * weights).sum(axis=1)
    if signed:
        values = np.where(values >= 1 << (bits - 1), values - (1 << bits), values)
    return values.astype(np.int8 if signed else np.uint8)


class _Blobs:
    """Reader of the MIL blob storage file (weights/weight.bin)."""

    def __init__(self, base_dir: Path):
        self.base_dir = base_dir
        self.files: dict[str, bytes] = {}

    def read(self, file_name: str, offset: int, count: int, dtype, sub_byte) -> np.ndarray:
        relative = file_name.removeprefix("@model_path/")
        path = self.base_dir / relative
        # a weight file outside the package is not what the export's manifest hashed
        if relative == file_name or not path.resolve().is_relative_to(self.base_dir.resolve()):
            raise InputError(self.base_dir / "model.mlmodel", "blobFileValue.fileName",
                             f"{file_name!r} lies outside the package; expected @model_path/weights/...")
        if relative not in self.files:
            if not path.is_file():
                raise InputError(path, None, "weight file referenced by the model is missing")
            self.files[relative] = path.read_bytes()
        data = self.files[relative]
        if offset + BLOB_HEADER_BYTES > len(data):
            raise InputError(path, None, f"truncated: blob metadata at offset {offset} lies past the end ({len(data)} bytes)")
        sentinel, _mil_dtype, size, data_offset = struct.unpack_from("<IIQQ", data, offset)
        if sentinel != BLOB_SENTINEL:
            raise InputError(path, None, f"corrupt: no blob sentinel at offset {offset}")
        if data_offset + size > len(data):
            raise InputError(path, None, f"truncated: blob at offset {data_offset} needs {size} bytes, file has {len(data)}")
        raw = data[data_offset:data_offset + size]
        if sub_byte is not None:
            return _unpack_sub_byte(raw, *sub_byte, count)
        values = np.frombuffer(raw, dtype=dtype)
        if values.size != count:
            raise InputError(path, None, f"corrupt: blob at offset {offset} holds {values.size} values, expected {count}")
        return values.copy()


def _sigmoid(v):
    """1 / (1 + exp(-v)) in one buffer (called ~450 times a frame)."""
    out = np.negative(v)
    np.exp(out, out=out)
    out += 1.0
    return np.reciprocal(out, out=out)


def _act(name: str):
    table = {
        "sigmoid": _sigmoid,
        "tanh": np.tanh,
        "relu": lambda v: np.maximum(v, 0),
        "linear": lambda v: v,
    }
    if name not in table:
        raise NotImplementedError(f"lstm activation {name!r} is not implemented in the MIL interpreter")
    return table[name]


def _lstm_directions(x_proj, w_hh_t, h, c, acts, half, clip):
    """Directions side by side (a bidirectional layer's two run in one loop, halving the per-step numpy
    calls), each over its own time order. x_proj (d, s, b, 4H) = x W_ih^T + bias in that order,
    w_hh_t (d, H, 4H) = W_hh^T, h and c (d, b, H); gates in MIL order i, f, o, z."""
    rec, cell_act, out_act = acts
    steps = x_proj.shape[1]
    hidden = h.shape[-1]
    outputs = np.empty((steps,) + h.shape, dtype=np.float32)
    for t in range(steps):
        gates = np.matmul(h, w_hh_t)
        gates += x_proj[:, t]
        if half:
            gates = gates.astype(np.float16).astype(np.float32)
        ifo = rec(gates[..., :3 * hidden])
        z = cell_act(gates[..., 3 * hidden:])
        c = ifo[..., hidden:2 * hidden] * c + ifo[..., :hidden] * z
        if clip is not None:
            c = np.clip(c, -clip, clip)
        if half:
            c = c.astype(np.float16).astype(np.float32)
        h = ifo[..., 2 * hidden:] * out_act(c)
        if half:
            h = h.astype(np.float16).astype(np.float32)
        outputs[t] = h
    return outputs, h, c


def _slices(shape, begin, end, stride, begin_mask, end_mask, squeeze_mask):
    """numpy index for slice_by_index / slice_update (python slicing rules; squeezed axes become integers)."""
    index = []
    for axis in range(len(shape)):
        if squeeze_mask is not None and squeeze_mask[axis]:
            index.append(int(begin[axis]))
            continue
        b = None if begin_mask is not None and begin_mask[axis] else int(begin[axis])
        e = None if end_mask is not None and end_mask[axis] else int(end[axis])
        index.append(slice(b, e, 1 if stride is None else int(stride[axis])))
    return tuple(index)


def _f32(v):
    return v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype == np.float16 else v


def _axes(value):
    return None if value is None else tuple(int(a) for a in np.atleast_1d(value))


_BLAS_CONTROLLER = None


def _one_blas_thread():
    """The interpreter's matmuls are tiny (1 x 256 by 256 x 1024 per LSTM step): BLAS threads only add
    hand-off cost, and on a loaded machine their spin-waits made a frame ~15x slower (950 vs 64 ms).
    The controller is made once: finding the loaded BLAS libraries cost ~1 ms a call."""
    global _BLAS_CONTROLLER
    if threadpoolctl is None:
        return contextlib.nullcontext()
    if _BLAS_CONTROLLER is None:
        _BLAS_CONTROLLER = threadpoolctl.ThreadpoolController()
    return _BLAS_CONTROLLER.limit(limits=1, user_api="blas")


class MILProgram:
    """A loaded ML Program; call run(inputs, states) with numpy arrays."""

    def __init__(self, package):
        self.package = Path(package)
        self.model = load_model_proto(self.package)
        self._numpy_of, self._sub_byte = _dtype_tables()
        program = self.model.mlProgram
        if "main" not in program.functions:
            raise InputError(self.package, "mlProgram", "has no 'main' function")
        function = program.functions["main"]
        self.block = function.block_specializations[function.opset]
        self.inputs = {}
        self.state_specs = {}
        for value in function.inputs:
            if value.type.HasField("stateType"):
                tensor = value.type.stateType.wrappedType.tensorType
                self.state_specs[value.name] = (self._shape(tensor), self._numpy_of[tensor.dataType])
            else:
                tensor = value.type.tensorType
                self.inputs[value.name] = (self._shape(tensor), self._numpy_of[tensor.dataType])
        self.output_names = list(self.block.outputs)
        self._blobs = _Blobs(self.package / MODEL_FILE.parent)
        self.constants: dict[str, object] = {}
        self._transposed: dict[tuple[int, ...], np.ndarray] = {}
        self._constant_ids: set[int] = set()
        self.plan = []
        self._prepare()

    # --- loading ---------------------------------------------------------------------------------
    @staticmethod
    def _shape(tensor) -> tuple[int, ...]:
        return tuple(int(d.constant.size) for d in tensor.dimensions)

    def _value(self, value):
        """A MIL Value (immediate or blob file) as numpy or a python scalar/string."""
        if value.type.HasField("listType") or value.type.HasField("tupleType"):
            raise NotImplementedError("list/tuple constants are not implemented in the MIL interpreter")
        tensor_type = value.type.tensorType
        shape = self._shape(tensor_type)
        count = int(np.prod(shape)) if shape else 1
        dt = tensor_type.dataType
        if value.HasField("blobFileValue"):
            blob = value.blobFileValue
            arr = self._blobs.read(blob.fileName, int(blob.offset), count, self._numpy_of.get(dt),
                                   self._sub_byte.get(dt))
            return arr.reshape(shape)
        tensor = value.immediateValue.tensor
        kind = tensor.WhichOneof("value")
        if kind == "strings":
            values = list(tensor.strings.values)
            return values[0] if not shape else np.array(values).reshape(shape)
        if kind == "bytes":
            raw = tensor.bytes.values
            arr = (_unpack_sub_byte(raw, *self._sub_byte[dt], count) if dt in self._sub_byte
                   else np.frombuffer(raw, dtype=self._numpy_of[dt]).copy())
        elif kind is None:
            arr = np.zeros(0)
        else:
            arr = np.array(list(getattr(tensor, kind).values))
        if dt in self._numpy_of:
            arr = arr.astype(self._numpy_of[dt])
        return arr.reshape(shape) if shape else arr.reshape(())

    def _out_dtype(self, named_value):
        t = named_value.type
        if t.HasField("tensorType"):
            return self._numpy_of.get(t.tensorType.dataType)
        return None

    def _prepare(self) -> None:
        """Evaluate const ops (and everything computed from constants only) once; plan the rest."""
        for op in self.block.operations:
            if op.type == "const":
                self.constants[op.outputs[0].name] = self._value(op.attributes["val"])
                continue
            # constexpr ops (iOS16/17) carry their constant operands as attributes, not inputs
            args = {key: [("const", self._value(value))] for key, value in op.attributes.items() if key != "name"}
            for key, argument in op.inputs.items():
                bindings = []
                for binding in argument.arguments:
                    if binding.HasField("value"):
                        bindings.append(("const", self._value(binding.value)))
                    else:
                        bindings.append(("name", binding.name))
                args[key] = bindings
            handler = getattr(self, "_op_" + op.type, None)
            if handler is None:
                raise NotImplementedError(
                    f"{self.package}: MIL op '{op.type}' (output {op.outputs[0].name if op.outputs else '?'}) "
                    "is not implemented in the numpy MIL interpreter")
            outputs = [(o.name, self._out_dtype(o)) for o in op.outputs]
            step = (op.type, handler, args, outputs)
            foldable = op.type not in ("read_state", "write_state") and all(
                kind == "const" or name in self.constants for bindings in args.values() for kind, name in bindings)
            if foldable:
                self._execute(step, self.constants, None)
            else:
                self.plan.append(step)
        # constants live as long as the program, so their ids name them
        self._constant_ids = {id(v) for v in self.constants.values()} | {
            id(value) for _, _, args, _ in self.plan for bindings in args.values() for kind, value in bindings
            if kind == "const"}

    def _weights_t(self, *weights) -> np.ndarray:
        """weight^T in float32 (several: stacked), made once for constant weights: transposing,
        widening and stacking the LSTM weights on every call was a fifth of a frame's time."""
        key = tuple(id(w) for w in weights)
        if key in self._transposed:
            return self._transposed[key]
        value = np.stack([_f32(w).T for w in weights]) if len(weights) > 1 else np.ascontiguousarray(_f32(weights[0]).T)
        if all(k in self._constant_ids for k in key):
            self._transposed[key] = value
        return value

    # --- running ---------------------------------------------------------------------------------
    def run(self, inputs: dict[str, np.ndarray], states: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Outputs for one call. `states` (name -> array) is updated in place by write_state."""
        env = dict(self.constants)
        for name, (shape, dtype) in self.inputs.items():
            if name not in inputs:
                raise InputError(self.package, name, "missing model input")
            env[name] = np.asarray(inputs[name]).astype(dtype).reshape(shape)
        with _one_blas_thread():
            for step in self.plan:
                self._execute(step, env, states)
        return {name: env[name] for name in self.output_names}

    def _execute(self, step, env, states) -> None:
        op_type, handler, args, outputs = step

        def resolve(bindings):
            values = [value if kind == "const" else env[value] for kind, value in bindings]
            return values

        state_op = op_type in ("read_state", "write_state")
        kwargs = {}
        for key, bindings in args.items():
            if state_op and key == "input":  # names a state, not a value
                kwargs["state_name"] = bindings[0][1]
                continue
            values = resolve(bindings)
            kwargs[key] = values if key == "values" else values[0]
        if state_op:
            kwargs["states"] = states
        result = handler(**kwargs)
        if op_type == "write_state":
            return
        results = result if isinstance(result, tuple) else (result,)
        for (name, dtype), value in zip(outputs, results):
            value = np.asarray(value)
            env[name] = value.astype(dtype) if dtype is not None and value.dtype != dtype else value

    # --- ops (keyword names follow the MIL op definitions) ---------------------------------------
    def _op_read_state(self, states, state_name):
        if states is None or state_name not in states:
            raise InputError(self.package, state_name, "state not supplied")
        return states[state_name].copy()

    def _op_write_state(self, data, states, state_name):
        shape, dtype = self.state_specs[state_name]
        states[state_name] = np.asarray(data).astype(dtype).reshape(shape)

    def _op_cast(self, x, dtype):
        table = {"fp16": np.float16, "fp32": np.float32, "int32": np.int32, "int16": np.int16, "int8": np.int8,
                 "uint8": np.uint8, "bool": np.bool_, "fp64": np.float64, "int64": np.int64}
        if dtype not in table:
            raise NotImplementedError(f"cast to {dtype!r} is not implemented in the MIL interpreter")
        return np.asarray(x).astype(table[dtype])

    def _op_identity(self, x):
        return x

    def _op_concat(self, values, axis, interleave=False):
        if interleave:
            raise NotImplementedError("concat(interleave=True) is not implemented in the MIL interpreter")
        return np.concatenate([_f32(v) for v in values], axis=int(axis))

    def _op_stack(self, values, axis):
        return np.stack([_f32(v) for v in values], axis=int(axis))

    def _op_split(self, x, axis, num_splits=None, split_sizes=None):
        axis = int(axis)
        if split_sizes is not None:
            edges = np.cumsum(np.asarray(split_sizes))[:-1]
            return tuple(np.split(x, edges, axis=axis))
        return tuple(np.split(x, int(num_splits), axis=axis))

    def _op_reshape(self, x, shape):
        return np.reshape(x, tuple(int(s) for s in np.atleast_1d(shape)))

    def _op_squeeze(self, x, axes=None):
        return np.squeeze(x, axis=_axes(axes))

    def _op_expand_dims(self, x, axes):
        return np.expand_dims(x, axis=_axes(axes))

    def _op_transpose(self, x, perm):
        return np.transpose(x, tuple(int(p) for p in perm))

    def _op_reverse(self, x, axes=None):
        # MIL: no axes reverses every axis, as np.flip(axis=None) does
        return np.ascontiguousarray(np.flip(x, axis=_axes(axes)))

    def _op_tile(self, x, reps):
        return np.tile(x, tuple(int(r) for r in reps))

    def _op_gather(self, x, indices, axis=0, batch_dims=0, validate_indices=False):
        if int(batch_dims) != 0:
            raise NotImplementedError("gather(batch_dims != 0) is not implemented in the MIL interpreter")
        axis = int(axis)
        indices = np.asarray(indices).astype(np.int64)
        indices = np.where(indices < 0, indices + x.shape[axis], indices)
        return np.take(x, indices, axis=axis)

    def _op_slice_by_index(self, x, begin, end, stride=None, begin_mask=None, end_mask=None, squeeze_mask=None):
        return x[_slices(x.shape, begin, end, stride, begin_mask, end_mask, squeeze_mask)]

    def _op_slice_update(self, x, update, begin, end, stride=None, begin_mask=None, end_mask=None,
                         squeeze_mask=None):
        index = _slices(x.shape, begin, end, stride, begin_mask, end_mask, squeeze_mask)
        out = np.array(x, copy=True)
        target_shape = out[index].shape
        out[index] = np.asarray(update).reshape(target_shape)
        return out

    def _op_select(self, cond, a, b):
        return np.where(cond, _f32(a), _f32(b))

    def _op_fill_like(self, ref_tensor, value=0.0):
        return np.full(np.shape(ref_tensor), value)

    def _op_fill(self, shape, value=0.0):
        return np.full(tuple(int(s) for s in shape), value)

    def _op_linear(self, x, weight, bias=None):
        out = _f32(x) @ self._weights_t(weight)
        return out if bias is None else out + _f32(bias)

    def _op_matmul(self, x, y, transpose_x=False, transpose_y=False):
        x, y = _f32(x), _f32(y)
        if transpose_x:
            x = np.swapaxes(x, -1, -2)
        if transpose_y:
            y = np.swapaxes(y, -1, -2)
        return np.matmul(x, y)

    def _op_lstm(self, x, initial_h, initial_c, weight_ih, weight_hh, bias=None, peephole=None,
                 weight_ih_back=None, weight_hh_back=None, bias_back=None, peephole_back=None,
                 direction="forward", output_sequence=False, recurrent_activation="sigmoid",
                 cell_activation="tanh", activation="tanh", clip=None):
        if peephole is not None or peephole_back is not None:
            raise NotImplementedError("lstm peepholes are not implemented in the MIL interpreter")
        half = np.asarray(x).dtype == np.float16
        acts = (_act(recurrent_activation), _act(cell_activation), _act(activation))
        clip = None if clip is None else float(clip)
        x = _f32(x)
        hidden = _f32(weight_hh).shape[-1]
        h0, c0 = _f32(initial_h), _f32(initial_c)

        def project(w_ih, b):
            # one (steps * batch, in) GEMM: a stacked (steps, batch, in) matmul runs one GEMV per step
            proj = (x.reshape(-1, x.shape[-1]) @ self._weights_t(w_ih)).reshape(x.shape[:-1] + (-1,))
            return proj if b is None else proj + _f32(b)

        if direction == "bidirectional":
            # the backward direction runs over the reversed sequence; its outputs are put back in order
            x_proj = np.stack((project(weight_ih, bias), project(weight_ih_back, bias_back)[::-1]))
            w_hh_t = self._weights_t(weight_hh, weight_hh_back)
            h_pair, c_pair = np.stack((h0[:, :hidden], h0[:, hidden:])), np.stack((c0[:, :hidden], c0[:, hidden:]))
            out, h_last, c_last = _lstm_directions(x_proj, w_hh_t, h_pair, c_pair, acts, half, clip)
            fwd, bwd = out[:, 0], out[::-1, 1]
            seq = np.concatenate((fwd, bwd), axis=-1)
            h, c = np.concatenate((h_last[0], h_last[1]), -1), np.concatenate((c_last[0], c_last[1]), -1)
            last = np.concatenate((fwd[-1], bwd[0]), axis=-1)[None]
        elif direction in ("forward", "reverse"):
            reverse = direction == "reverse"
            proj = project(weight_ih, bias)
            out, h_last, c_last = _lstm_directions((proj[::-1] if reverse else proj)[None], self._weights_t(weight_hh)[None],
                                                   h0[None], c0[None], acts, half, clip)
            seq, h, c = (out[::-1, 0] if reverse else out[:, 0]), h_last[0], c_last[0]
            last = seq[0 if reverse else -1][None]
        else:
            raise NotImplementedError(f"lstm direction {direction!r} is not implemented in the MIL interpreter")
        return (seq if output_sequence else last), h, c

    def _op_relu(self, x):
        return np.maximum(_f32(x), 0)

    def _op_sigmoid(self, x):
        return 1.0 / (1.0 + np.exp(-_f32(x)))

    def _op_tanh(self, x):
        return np.tanh(_f32(x))

    def _op_sqrt(self, x):
        return np.sqrt(_f32(x))

    def _op_exp(self, x):
        return np.exp(_f32(x))

    def _op_abs(self, x):
        return np.abs(_f32(x))

    def _op_clip(self, x, alpha, beta):
        return np.minimum(np.maximum(_f32(x), _f32(alpha)), _f32(beta))

    def _binary(fn):
        def op(self, x, y):
            return fn(_f32(x), _f32(y))
        return op

    _op_add = _binary(np.add)
    _op_sub = _binary(np.subtract)
    _op_mul = _binary(np.multiply)
    _op_real_div = _binary(np.divide)
    _op_maximum = _binary(np.maximum)
    _op_minimum = _binary(np.minimum)
    _op_pow = _binary(np.power)
    _op_greater = _binary(np.greater)
    _op_greater_equal = _binary(np.greater_equal)
    _op_less = _binary(np.less)
    _op_less_equal = _binary(np.less_equal)
    _op_equal = _binary(np.equal)
    _op_not_equal = _binary(np.not_equal)
    _op_logical_and = _binary(np.logical_and)
    _op_logical_or = _binary(np.logical_or)
    del _binary

    def _op_logical_not(self, x):
        return np.logical_not(x)

    def _reduce(fn):
        def op(self, x, axes=None, keep_dims=False):
            return fn(_f32(x), axis=_axes(axes), keepdims=bool(keep_dims))
        return op

    _op_reduce_max = _reduce(np.max)
    _op_reduce_min = _reduce(np.min)
    _op_reduce_sum = _reduce(np.sum)
    _op_reduce_mean = _reduce(np.mean)
    del _reduce

    def _op_reduce_l2_norm(self, x, axes=None, keep_dims=False):
        return np.sqrt(np.sum(np.square(_f32(x)), axis=_axes(axes), keepdims=bool(keep_dims)))

    def _op_reduce_argmax(self, x, axis=-1, keep_dims=False):
        out = np.argmax(_f32(x), axis=int(axis))
        return np.expand_dims(out, int(axis)) if keep_dims else out

    # --- compressed weights (constexpr ops are evaluated once, at load) --------------------------
    def _op_constexpr_affine_dequantize(self, quantized_data, zero_point, scale, axis):
        axis = int(axis)
        shape = [1] * quantized_data.ndim
        def along(v):
            v = np.asarray(v, dtype=np.float32)
            if v.ndim == 0:
                return v
            s = list(shape)
            s[axis] = -1
            return v.reshape(s)
        return (quantized_data.astype(np.float32) - along(zero_point)) * along(scale)

    def _op_constexpr_lut_to_dense(self, indices, lut, shape=None, vector_axis=None):
        if shape is not None:  # iOS16 form: flat lut of 2^n entries, n-bit indices packed LSB first, shape
            lut = np.asarray(lut)
            shape = tuple(int(s) for s in shape)
            bits = int(np.log2(lut.size))
            packed = np.asarray(indices).astype(np.uint8)
            flat = packed if bits == 8 else _unpack_sub_byte(packed.tobytes(), bits, False, int(np.prod(shape)))
            return lut[flat.astype(np.int64)].reshape(shape)
        # iOS18 form: indices (same rank as weight), lut (blocks..., n_entries, vector) per block of indices
        if vector_axis is not None:
            raise NotImplementedError("constexpr_lut_to_dense with vector_axis is not implemented in the MIL interpreter")
        indices = np.asarray(indices).astype(np.int64)
        lut = np.asarray(lut)
        out = np.empty(indices.shape, dtype=lut.dtype)
        blocks = lut.shape[:indices.ndim]
        block_size = [i // b for i, b in zip(indices.shape, blocks)]
        for block in np.ndindex(*blocks):
            sl = tuple(slice(b * s, (b + 1) * s) for b, s in zip(block, block_size))
            out[sl] = lut[block][..., 0][indices[sl]]
        return out

    def _op_constexpr_blockwise_shift_scale(self, data, scale, offset=None):
        data = np.asarray(data).astype(np.float32)

        def expand(v):
            v = np.asarray(v, dtype=np.float32)
            for axis, (d, s) in enumerate(zip(data.shape, v.shape)):
                v = np.repeat(v, d // s, axis=axis)
            return v
        shifted = data if offset is None else data - expand(offset)
        return shifted * expand(scale)


class CoreMLInterpreterModel:
    """predict(inputs) with Core ML's call shape; states live in a dict made by make_state()."""

    def __init__(self, package):
        self.program = MILProgram(package)
        self.metadata = user_metadata(self.program.model)

    def make_state(self) -> dict[str, np.ndarray]:
        return {name: np.zeros(shape, dtype=dtype) for name, (shape, dtype) in self.program.state_specs.items()}

    def predict(self, inputs: dict, state: dict | None = None) -> dict[str, np.ndarray]:
        return self.program.run(inputs, state)


# --- precision, measured from the program (here beside the MIL parser it shares) ---------------------
# ops whose float output says nothing about compute precision: constants, casts, identities (coremltools
# gives an unused input one), MLState reads
_NOT_COMPUTE = ("const", "cast", "identity", "read_state", "write_state")
# weight-bearing ops and their weight arguments
_WEIGHT_ARGS = {"linear": ("weight",), "lstm": ("weight_ih", "weight_hh"), "matmul": ("y",), "conv": ("weight",)}
_INT_BITS = {"INT8": 8, "UINT8": 8, "INT4": 4, "UINT4": 4}


@dataclass(frozen=True)
class MeasuredProgram:
    precision: str             # fp32 / fp16 / mixed / coreml-w<bits> / coreml-p<bits> / none
    compute: dict[str, str]    # float compute op (by its output name) -> fp32 / fp16
    weights: dict[str, str]    # weight-bearing op -> how its weights are stored: fp32 / fp16 / coreml-w8 / coreml-p4 ...


def measure_precision(package) -> MeasuredProgram:
    """The package's precision from its MIL program: compressed weights by the constexpr op that expands
    them (affine_dequantize / blockwise_shift_scale: int weights; lut_to_dense: palettized, its bits from
    the table size), otherwise the compute dtype of its float ops (all fp32, all fp16, or both: mixed).
    coremltools leaves weights under its size threshold uncompressed, so a compressed program may hold a
    few plain ones; two different compressions measure as mixed."""
    model = load_model_proto(package)
    dtype_name = DATA_TYPE_NAMES
    function = model.mlProgram.functions.get("main")
    if function is None:
        raise InputError(package, "mlProgram", "has no 'main' function")
    block = function.block_specializations[function.opset]
    producers = {o.name: op for op in block.operations for o in op.outputs}

    def tensor_of(op, key):
        """The type of a constexpr operand: an attribute (iOS16/17), an inline value or a const op's output."""
        if key in op.attributes:
            return op.attributes[key].type.tensorType
        for binding in op.inputs[key].arguments if key in op.inputs else ():
            if binding.HasField("value"):
                return binding.value.type.tensorType
            source = producers.get(binding.name)
            if source is not None:
                return source.outputs[0].type.tensorType
        return None

    def storage(name) -> str | None:
        op = producers.get(name)
        if op is None:
            return None
        out = op.outputs[0].type.tensorType
        if op.type in ("constexpr_affine_dequantize", "constexpr_blockwise_shift_scale"):
            data = tensor_of(op, "quantized_data" if op.type == "constexpr_affine_dequantize" else "data")
            return f"coreml-w{_INT_BITS.get(dtype_name.get(data.dataType), '?') if data is not None else '?'}"
        if op.type == "constexpr_lut_to_dense":
            lut = tensor_of(op, "lut")
            dims = [int(d.constant.size) for d in lut.dimensions] if lut is not None else []
            entries = dims[0] if len(dims) == 1 else (dims[-2] if len(dims) >= 2 else 0)
            return f"coreml-p{entries.bit_length() - 1}" if entries else "coreml-p?"
        if op.type == "const":
            return dtype_name.get(out.dataType, "other").lower().replace("float", "fp")
        return None

    compute, weights = {}, {}
    for op in block.operations:
        if op.type in _WEIGHT_ARGS:
            stored = [storage(b.name) for arg in _WEIGHT_ARGS[op.type] if arg in op.inputs
                      for b in op.inputs[arg].arguments if b.name]
            stored = [s for s in stored if s is not None]
            if stored:
                weights[op.outputs[0].name] = "+".join(sorted(set(stored)))
        if op.type in _NOT_COMPUTE or op.type.startswith("constexpr_") or not op.outputs:
            continue
        out = op.outputs[0].type
        if out.HasField("tensorType") and dtype_name.get(out.tensorType.dataType) in ("FLOAT32", "FLOAT16"):
            compute[op.outputs[0].name] = "fp32" if out.tensorType.dataType == DATA_TYPES["FLOAT32"] else "fp16"
    compressions = {s for s in weights.values() if s.startswith("coreml-")}
    palettes = {s for s in compressions if s.startswith("coreml-p") and s != "coreml-p?"}
    stored = set(weights.values())
    if len(compressions) == 1:
        precision = compressions.pop()
    elif compressions and palettes == compressions:
        # coreml_quant keeps the sensitive nets at more bits: the scheme is named by its fewest
        precision = min(palettes, key=lambda s: int(s[len("coreml-p"):]))
    elif compressions or any("+" in s for s in stored):
        precision = "mixed"
    else:
        # weightless ops that feed only the `pose` output (the 6D decode, kept fp32 so rotations stay
        # orthonormal) do not make a program mixed
        decode = {name for name, reached in _outputs_reached(block).items()
                  if reached == {"pose"} and name not in weights}
        kinds = stored | {kind for name, kind in compute.items() if name not in decode}
        precision = "none" if not kinds else (kinds.pop() if len(kinds) == 1 else "mixed")
    return MeasuredProgram(precision, compute, weights)


def _outputs_reached(block) -> dict[str, set[str]]:
    """For every value of the block, the block outputs it feeds (MIL ops are in topological order)."""
    reached: dict[str, set[str]] = {name: {name} for name in block.outputs}
    for op in reversed(block.operations):
        feeds = set().union(*(reached.get(o.name, set()) for o in op.outputs))
        for argument in op.inputs.values():
            for binding in argument.arguments:
                if binding.name:
                    reached.setdefault(binding.name, set()).update(feeds)
    return reached


def check_card_precision(package, card: dict, measured: MeasuredProgram, field: str = "model_card.precision") -> None:
    """The card's (or a manifest entry's: `field`) precision must be what the program measures; the
    error names an op that disagrees."""
    claim = card.get("precision")
    if claim == measured.precision:
        return
    if isinstance(claim, str) and claim.startswith("coreml-"):
        culprit = next((f"op {name} has {s} weights" for name, s in measured.weights.items() if s != claim), None)
    elif claim in ("fp32", "fp16"):
        culprit = next((f"op {name} computes in {p}" for name, p in measured.compute.items() if p != claim), None)
        culprit = culprit or next((f"op {name} has {s} weights" for name, s in measured.weights.items()
                                   if s.startswith("coreml-")), None)
    else:
        culprit = None
    raise InputError(package, field, f"says {claim!r}, but the program measures {measured.precision!r}"
                                                      + (f" ({culprit})" if culprit else ""))
