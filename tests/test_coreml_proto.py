"""The torch-free runtime's own Core ML protobuf decoder (reference_runtime.backends.coreml_proto),
checked against coremltools' generated protobuf classes parsing the same bytes.

The packages are real exports of the seeded model (stream mode, iOS17 and iOS18): fp32 and the compressed
coreml-w8 and coreml-p4 forms (p4 keeps some networks at 6 and 8 bits, and holds float16 values as bytes),
so the decoder meets every op type, binding, immediate value kind and blob reference the exporter writes.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from mobileposer_export.export.parity import plausible_imu
from reference_runtime.errors import InputError

PRECISIONS = ("fp32", "coreml-w8", "coreml-p4")
TARGETS = ("ios17", "ios18")
# fields the decoder leaves out on purpose (nothing in the runtime reads a feature's type)
SKIPPED = {("FeatureDescription", "type")}


@pytest.fixture(scope="module")
def packages(seeded_coreml_export):
    return {(p, t): seeded_coreml_export / f"stream_{p}_{t}.mlpackage" for p in PRECISIONS for t in TARGETS}


def _pb2():
    from coremltools.proto import MIL_pb2, Model_pb2
    return Model_pb2, MIL_pb2


def _model_bytes(package) -> bytes:
    from reference_runtime.backends.coreml_mil import MODEL_FILE
    return (package / MODEL_FILE).read_bytes()


def assert_same(mine, theirs, where: str, seen: dict) -> None:
    """Every schema field of `mine` equals the protobuf library's `theirs` (presence, oneof choice and
    value), and every field the library found set is one the schema decodes."""
    from reference_runtime.backends.coreml_proto import SCHEMA

    fields = SCHEMA[mine._type]
    schema_names = {spec[0] for spec in fields.values()}
    for descriptor, _ in theirs.ListFields():
        assert descriptor.name in schema_names or (mine._type, descriptor.name) in SKIPPED, \
            f"{where}: {mine._type}.{descriptor.name} is set in the file but not decoded"
    for oneof in theirs.DESCRIPTOR.oneofs_by_name:
        assert mine.WhichOneof(oneof) == theirs.WhichOneof(oneof), f"{where}: oneof {oneof}"
    for name, kind, repeated, _oneof in fields.values():
        a, b = getattr(mine, name), getattr(theirs, name)
        here = f"{where}.{name}"
        seen.setdefault((mine._type, name), 0)
        if isinstance(kind, tuple):  # map
            assert sorted(a) == sorted(b.keys()), here
            for key in a:
                _same_value(kind[1], a[key], b[key], f"{here}[{key!r}]", seen)
        elif repeated:
            assert len(a) == len(b), here
            for i, (x, y) in enumerate(zip(a, b)):
                _same_value(kind, x, y, f"{here}[{i}]", seen)
        elif kind in SCHEMA:
            assert mine.HasField(name) == theirs.HasField(name), here
            if mine.HasField(name):  # an unset message field is its empty default (types nest: stop)
                _same_value(kind, a, b, here, seen)
        else:
            _same_value(kind, a, b, here, seen)
        if mine.HasField(name) if kind in SCHEMA and not repeated else a:
            seen[(mine._type, name)] += 1


def _same_value(kind, a, b, where, seen) -> None:
    from reference_runtime.backends.coreml_proto import SCHEMA

    if kind in SCHEMA:
        assert_same(a, b, where, seen)
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def test_decoder_matches_protobuf_on_exported_packages(packages):
    from reference_runtime.backends.coreml_mil import load_model_proto

    Model_pb2, _ = _pb2()
    seen: dict = {}
    kinds, op_types, blobs, negative = set(), set(), 0, 0
    for (precision, target), package in packages.items():
        expected = Model_pb2.Model.FromString(_model_bytes(package))
        model = load_model_proto(package)
        assert_same(model, expected, f"{precision}_{target}", seen)
        function = model.mlProgram.functions["main"]
        for op in function.block_specializations[function.opset].operations:
            op_types.add(op.type)
            values = list(op.attributes.values()) + [b.value for a in op.inputs.values()
                                                     for b in a.arguments if b.HasField("value")]
            for value in values:
                blobs += value.HasField("blobFileValue")
                kind = value.immediateValue.tensor.WhichOneof("value")
                if kind is not None:
                    kinds.add(kind)
                    negative += kind in ("ints", "longInts") and any(
                        v < 0 for v in getattr(value.immediateValue.tensor, kind).values)
    # the comparison above met what the interpreter reads, in both the iOS17 and the iOS18 forms
    assert {"lstm", "linear", "const", "constexpr_affine_dequantize", "constexpr_blockwise_shift_scale",
            "constexpr_lut_to_dense", "read_state", "write_state"} <= op_types, op_types
    assert {"floats", "ints", "bools", "strings", "bytes"} <= kinds, kinds
    assert blobs > 0 and negative > 0
    for field in (("Model", "mlProgram"), ("Metadata", "userDefined"), ("Binding", "name"), ("Binding", "value"),
                  ("StateType", "wrappedType"), ("BlobFileValue", "offset"), ("ConstantDimension", "size")):
        assert seen[field] > 0, field


def test_data_type_enum_matches_mil_proto():
    from reference_runtime.backends.coreml_proto import DATA_TYPES

    _, MIL_pb2 = _pb2()
    assert DATA_TYPES == dict(MIL_pb2.DataType.items())


def _key(number: int, wire: int) -> bytes:
    return _varint((number << 3) | wire)


def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative ints are two's complement, 10 bytes
    out = bytearray()
    while True:
        out.append((value & 0x7F) | (0x80 if value > 0x7F else 0))
        value >>= 7
        if not value:
            return bytes(out)


def _message(number: int, body: bytes) -> bytes:
    return _key(number, 2) + _varint(len(body)) + body


def test_unpacked_repeated_scalars_and_edge_values_match_protobuf():
    """Writers may send repeated scalars unpacked (one key per element); protobuf accepts both forms.
    Values built by hand, so the forms coremltools never writes are covered too."""
    import struct

    from reference_runtime.backends.coreml_proto import decode

    _, MIL_pb2 = _pb2()
    longs = [-1, 5, -(1 << 40), (1 << 62)]
    ints = [-7, 0, 2 ** 31 - 1, -2 ** 31]
    floats = [1.5, -0.0, 3.4e38, float("inf")]
    doubles = [1e-300, -2.5]
    half = np.array([1.0, -2.0, 65504.0], dtype=np.float16)
    shape = _message(3, _message(1, _key(1, 0) + _varint(3)))  # TensorType.dimensions[0].constant.size = 3
    tensors = {
        "longInts": (5, 24, b"".join(_key(1, 0) + _varint(v) for v in longs),
                     _message(1, b"".join(_varint(v) for v in longs))),
        # the last: -7 as a 5-byte varint, which protobuf reads as int32 by its low 32 bits
        "ints": (2, 23, b"".join(_key(1, 0) + _varint(v) for v in ints + [0xFFFFFFF9]),
                 _message(1, b"".join(_varint(v) for v in ints))),
        "floats": (1, 11, b"".join(_key(1, 5) + struct.pack("<f", v) for v in floats),
                   _message(1, struct.pack("<4f", *floats))),
        "doubles": (6, 12, b"".join(_key(1, 1) + struct.pack("<d", v) for v in doubles),
                    _message(1, struct.pack("<2d", *doubles))),
        "bools": (3, 1, b"".join(_key(1, 0) + _varint(v) for v in (1, 0, 1)), _message(1, bytes([1, 0, 1]))),
        "bytes": (7, 10, _message(1, half.tobytes()), None),
    }
    for kind, (number, dtype, unpacked, packed) in tensors.items():
        for body in (unpacked, packed):
            if body is None:
                continue
            value = (_message(2, _message(1, _key(1, 0) + _varint(dtype) + shape))  # type.tensorType
                     + _message(3, _message(1, _message(number, body)))  # immediateValue.tensor.<kind>
                     + _message(2, _message(1, _key(2, 0) + _varint(1))))  # type again: merged (rank 1)
            mine, theirs = decode("Value", value), MIL_pb2.Value.FromString(value)
            assert_same(mine, theirs, kind, {})
            assert mine.immediateValue.tensor.WhichOneof("value") == kind
            assert (mine.type.tensorType.dataType, mine.type.tensorType.rank) == (dtype, 1)
    got = decode("Value", _message(3, _message(1, _message(7, _message(1, half.tobytes())))))
    assert np.frombuffer(got.immediateValue.tensor.bytes.values, np.float16).tolist() == half.tolist()
    # a nested map: an op's inputs (map of Argument) whose binding is a value, and a later oneof member
    # replacing an earlier one, as protobuf does
    argument = _message(1, _key(1, 2) + _varint(1) + b"x" + _message(2, _key(1, 2) + _varint(3) + b"doc"))
    op = _message(2, _key(1, 2) + _varint(1) + b"y" + _message(2, argument)) + _key(1, 2) + _varint(3) + b"add"
    mine, theirs = decode("Operation", op), MIL_pb2.Operation.FromString(op)
    assert_same(mine, theirs, "op", {})
    assert mine.inputs["y"].arguments[0].WhichOneof("binding") == "value"


@pytest.mark.parametrize("target", TARGETS)
def test_interpreter_runs_without_coremltools_or_torch(packages, tmp_path, monkeypatch, target):
    """In a process where neither coremltools nor torch can be imported, the interpreter gives the same
    bytes as the same interpreter fed coremltools' own parse of the package."""
    from reference_runtime.backends import coreml_mil
    from reference_runtime.backends.coreml import CoreMLBackend
    from reference_runtime.stream import StreamRunner

    package = packages[("coreml-p4", target)]
    imu = plausible_imu(12, "lw_rp_h", seed=5)
    np.save(tmp_path / "imu.npy", imu)
    script = (
        "import sys\n"
        "sys.modules['coremltools'] = None\n"
        "sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from reference_runtime.backends.coreml import CoreMLBackend\n"
        "from reference_runtime.stream import StreamRunner\n"
        f"out = StreamRunner(CoreMLBackend({str(package)!r}, use_coreml=False)).run(np.load(sys.argv[1]))\n"
        "np.savez(sys.argv[2], **out)\n")
    result = subprocess.run([sys.executable, "-c", script, str(tmp_path / "imu.npy"), str(tmp_path / "out.npz")],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]

    Model_pb2, _ = _pb2()
    monkeypatch.setattr(coreml_mil, "load_model_proto",
                        lambda p: Model_pb2.Model.FromString(_model_bytes(p)))
    expected = StreamRunner(CoreMLBackend(package, use_coreml=False)).run(imu)
    with np.load(tmp_path / "out.npz") as got:
        assert sorted(got.files) == sorted(expected)
        for name, value in expected.items():
            assert got[name].dtype == value.dtype and got[name].shape == value.shape, name
            assert got[name].tobytes() == value.tobytes(), name


def test_truncated_model_file_is_an_input_error_naming_it(packages, tmp_path):
    from reference_runtime.backends.coreml import CoreMLBackend
    from reference_runtime.backends.coreml_mil import MODEL_FILE, measure_precision

    source = packages[("coreml-w8", "ios18")]
    data = _model_bytes(source)
    for cut in (1, 777, len(data) // 2, len(data) - 1):
        package = tmp_path / f"cut{cut}.mlpackage"
        shutil.copytree(source, package)
        (package / MODEL_FILE).write_bytes(data[:cut])
        for opener in (CoreMLBackend, measure_precision):
            with pytest.raises(InputError, match="not a readable Core ML model protobuf") as error:
                opener(package)
            assert str(package / MODEL_FILE) in str(error.value), error.value


def test_interpreter_reverse_op(tmp_path):
    """MIL `reverse` (what torch.flip converts to; the incremental graph's backward directions run over
    flipped frames): along the given axes, and along every axis when none are given."""
    import coremltools as ct
    from coremltools.converters.mil import Builder as mb

    from reference_runtime.backends.coreml_mil import MILProgram

    x = np.arange(24, dtype=np.float32).reshape(2, 3, 4)

    @mb.program(input_specs=[mb.TensorSpec(shape=(2, 3, 4))], opset_version=ct.target.iOS17)
    def program(x):
        return mb.reverse(x=x, axes=[0]), mb.reverse(x=x, axes=[-1, 1]), mb.reverse(x=x)

    model = ct.convert(program, convert_to="mlprogram", minimum_deployment_target=ct.target.iOS17,
                       compute_precision=ct.precision.FLOAT32)
    model.save(str(tmp_path / "reverse.mlpackage"))
    interpreted = MILProgram(tmp_path / "reverse.mlpackage")
    assert [op.type for op in interpreted.block.operations].count("reverse") == 3
    first, second, every = interpreted.run({next(iter(interpreted.inputs)): x}).values()
    np.testing.assert_array_equal(first[0, 0], [12, 13, 14, 15])
    np.testing.assert_array_equal(first[1, 2], [8, 9, 10, 11])
    np.testing.assert_array_equal(second[0, 0], [11, 10, 9, 8])
    np.testing.assert_array_equal(second[1, 2], [15, 14, 13, 12])
    np.testing.assert_array_equal(every[0, 0], [23, 22, 21, 20])
    np.testing.assert_array_equal(every[1, 2], [3, 2, 1, 0])


def test_a_weight_file_outside_the_package_is_refused(packages, tmp_path):
    """model.mlmodel names its weight file; one that leads out of the package (the manifest hashes only
    what is inside) was read and run: verify passed, and an edit to that outside file changed the outputs."""
    from reference_runtime.backends.coreml import CoreMLBackend
    from reference_runtime.backends.coreml_mil import MODEL_FILE

    source = packages[("fp32", "ios18")]
    inside, outside = b"@model_path/weights/weight.bin", b"@model_path/../../../../ww.bin"  # same length
    package = tmp_path / "a" / "b" / "escaped.mlpackage"
    shutil.copytree(source, package)
    data = _model_bytes(package)
    assert inside in data and len(inside) == len(outside)
    (package / MODEL_FILE).write_bytes(data.replace(inside, outside))
    (package / "Data" / "com.apple.CoreML" / "weights" / "weight.bin").rename(tmp_path / "a" / "ww.bin")  # where it leads
    with pytest.raises(InputError) as error:
        CoreMLBackend(package).step(np.zeros(60, dtype=np.float32))
    assert error.value.field == "blobFileValue.fileName" and "outside the package" in error.value.problem
