"""The Core ML Model / MIL protobuf, decoded from its wire format without coremltools or protobuf.

Only the messages and fields that the MIL interpreter, measure_precision and the card reader use are in
the schema below (field numbers from Apple's Model.proto, MIL.proto and Metadata in Model.proto); any
other field is skipped, as protobuf itself skips unknown fields. Decoded messages read like the
generated protobuf classes: fields by their proto names, unset fields give their defaults, HasField and
WhichOneof; a map is a dict, a repeated field a list, an enum its int, a bytes field bytes.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from reference_runtime.artifacts.protobuf import FIXED32, FIXED64, LENGTH_DELIMITED, VARINT, _varint, _wire_fields
from reference_runtime.errors import InputError
from reference_runtime.io.files import read_bytes

# MIL.proto's DataType enum
DATA_TYPES = {"UNUSED_TYPE": 0, "BOOL": 1, "STRING": 2, "FLOAT8E4M3FN": 40, "FLOAT8E5M2": 41, "FLOAT16": 10,
              "FLOAT32": 11, "FLOAT64": 12, "BFLOAT16": 13, "INT8": 21, "INT16": 22, "INT32": 23, "INT64": 24,
              "INT4": 25, "UINT8": 31, "UINT16": 32, "UINT32": 33, "UINT64": 34, "UINT4": 35, "UINT2": 36,
              "UINT1": 37, "UINT6": 38, "UINT3": 39}
DATA_TYPE_NAMES = {number: name for name, number in DATA_TYPES.items()}

# scalar kinds: how the wire value becomes a python value, and the wire type an unpacked element has
_SIGNED = {"int32": 32, "int64": 64, "enum": 32}  # bits
_SCALARS = {"int32": VARINT, "int64": VARINT, "uint64": VARINT, "bool": VARINT, "enum": VARINT,
            "float": FIXED32, "double": FIXED64, "string": LENGTH_DELIMITED, "bytes": LENGTH_DELIMITED}
_DEFAULTS = {"int32": 0, "int64": 0, "uint64": 0, "bool": False, "enum": 0, "float": 0.0, "double": 0.0,
             "string": "", "bytes": b""}


def _field(name, kind, repeated=False, oneof=None):
    return name, kind, repeated, oneof


def _map(name, value_kind):
    """map<string, value_kind>: on the wire a repeated entry message with key (1) and value (2)."""
    return name, ("map", value_kind), True, None


_VALUE_ONEOF = "value"
# message -> {field number: (name, kind, repeated, oneof)}; a kind is a scalar kind or a message name
SCHEMA = {
    "Model": {1: _field("specificationVersion", "int32"), 2: _field("description", "ModelDescription"),
              502: _field("mlProgram", "Program", oneof="Type")},
    "ModelDescription": {1: _field("input", "FeatureDescription", True),
                         10: _field("output", "FeatureDescription", True),
                         13: _field("state", "FeatureDescription", True),
                         100: _field("metadata", "Metadata")},
    # its type (FeatureTypes.proto) is not needed: the program's own function inputs are read instead
    "FeatureDescription": {1: _field("name", "string"), 2: _field("shortDescription", "string")},
    "Metadata": {1: _field("shortDescription", "string"), 2: _field("versionString", "string"),
                 3: _field("author", "string"), 4: _field("license", "string"),
                 100: _map("userDefined", "string")},
    "Program": {1: _field("version", "int64"), 2: _map("functions", "Function"), 3: _field("docString", "string"),
                4: _map("attributes", "Value")},
    "Function": {1: _field("inputs", "NamedValueType", True), 2: _field("opset", "string"),
                 3: _map("block_specializations", "Block"), 4: _map("attributes", "Value")},
    "Block": {1: _field("inputs", "NamedValueType", True), 2: _field("outputs", "string", True),
              3: _field("operations", "Operation", True), 4: _map("attributes", "Value")},
    "Operation": {1: _field("type", "string"), 2: _map("inputs", "Argument"),
                  3: _field("outputs", "NamedValueType", True), 4: _field("blocks", "Block", True),
                  5: _map("attributes", "Value")},
    "Argument": {1: _field("arguments", "Binding", True)},
    "Binding": {1: _field("name", "string", oneof="binding"), 2: _field("value", "Value", oneof="binding")},
    "NamedValueType": {1: _field("name", "string"), 2: _field("type", "ValueType")},
    "ValueType": {1: _field("tensorType", "TensorType", oneof="type"), 2: _field("listType", "ListType", oneof="type"),
                  3: _field("tupleType", "TupleType", oneof="type"),
                  4: _field("dictionaryType", "DictionaryType", oneof="type"),
                  5: _field("stateType", "StateType", oneof="type")},
    "TensorType": {1: _field("dataType", "enum"), 2: _field("rank", "int64"),
                   3: _field("dimensions", "Dimension", True), 4: _map("attributes", "Value")},
    "Dimension": {1: _field("constant", "ConstantDimension", oneof="dimension"),
                  2: _field("unknown", "UnknownDimension", oneof="dimension")},
    "ConstantDimension": {1: _field("size", "uint64")},
    "UnknownDimension": {1: _field("variadic", "bool")},
    "ListType": {1: _field("type", "ValueType"), 2: _field("length", "Dimension")},
    "TupleType": {1: _field("types", "ValueType", True)},
    "DictionaryType": {1: _field("keyType", "ValueType"), 2: _field("valueType", "ValueType")},
    "StateType": {1: _field("wrappedType", "ValueType")},
    "Value": {1: _field("docString", "string"), 2: _field("type", "ValueType"),
              3: _field("immediateValue", "ImmediateValue", oneof=_VALUE_ONEOF),
              5: _field("blobFileValue", "BlobFileValue", oneof=_VALUE_ONEOF)},
    "ImmediateValue": {1: _field("tensor", "TensorValue", oneof=_VALUE_ONEOF),
                       2: _field("tuple", "TupleValue", oneof=_VALUE_ONEOF),
                       3: _field("list", "ListValue", oneof=_VALUE_ONEOF),
                       4: _field("dictionary", "DictionaryValue", oneof=_VALUE_ONEOF)},
    "TensorValue": {1: _field("floats", "RepeatedFloats", oneof=_VALUE_ONEOF),
                    2: _field("ints", "RepeatedInts", oneof=_VALUE_ONEOF),
                    3: _field("bools", "RepeatedBools", oneof=_VALUE_ONEOF),
                    4: _field("strings", "RepeatedStrings", oneof=_VALUE_ONEOF),
                    5: _field("longInts", "RepeatedLongInts", oneof=_VALUE_ONEOF),
                    6: _field("doubles", "RepeatedDoubles", oneof=_VALUE_ONEOF),
                    7: _field("bytes", "RepeatedBytes", oneof=_VALUE_ONEOF)},
    "RepeatedFloats": {1: _field("values", "float", True)},
    "RepeatedInts": {1: _field("values", "int32", True)},
    "RepeatedBools": {1: _field("values", "bool", True)},
    "RepeatedStrings": {1: _field("values", "string", True)},
    "RepeatedLongInts": {1: _field("values", "int64", True)},
    "RepeatedDoubles": {1: _field("values", "double", True)},
    "RepeatedBytes": {1: _field("values", "bytes")},  # one bytes field, not repeated
    "TupleValue": {1: _field("values", "Value", True)},
    "ListValue": {1: _field("values", "Value", True)},
    "DictionaryValue": {1: _field("values", "KeyValuePair", True)},
    "KeyValuePair": {1: _field("key", "Value"), 2: _field("value", "Value")},
    "BlobFileValue": {1: _field("fileName", "string"), 2: _field("offset", "uint64")},
}
_BY_NAME = {message: {spec[0]: spec for spec in fields.values()} for message, fields in SCHEMA.items()}
_PACKED_FORMAT = {"float": "<f", "double": "<d"}


class Message:
    """One message, decoded on first use: a program's const values are many and measure_precision or the
    card reader need few of them. A malformed message raises InputError naming the file when it is
    decoded; the top level is decoded at once, so a truncated file is refused as it is read."""

    def __init__(self, message_type: str, raw: bytes, source):
        self._type = message_type
        self._raw = raw
        self._source = source

    def _decoded(self) -> dict:
        values = self.__dict__
        raw = values.get("_raw")
        if raw is not None:
            try:
                _decode_fields(self, raw)
            except (ValueError, IndexError, UnicodeDecodeError, struct.error) as exc:
                for name in [name for name in values if name not in ("_type", "_raw", "_source")]:
                    del values[name]  # left undecoded, so every later use is refused too
                raise InputError(self._source, None,
                                 f"not a readable Core ML model protobuf (truncated or corrupt?): {exc}") from None
            del values["_raw"]
        return values

    def __getattr__(self, name):  # fields absent from __dict__: not decoded yet, or not on the wire
        if name.startswith("_"):
            raise AttributeError(name)
        values = self._decoded()
        if name in values:
            return values[name]
        spec = _BY_NAME[self._type].get(name)
        if spec is None:
            raise AttributeError(f"{self._type} has no field {name!r}")
        _name, kind, repeated, _oneof = spec
        if isinstance(kind, tuple):
            return {}
        if repeated:
            return []
        return Message(kind, b"", self._source) if kind in SCHEMA else _DEFAULTS[kind]

    def HasField(self, name: str) -> bool:  # noqa: N802 - protobuf's name
        spec = _BY_NAME[self._type].get(name)
        if spec is None or spec[2]:
            raise ValueError(f"{self._type} has no singular field {name!r}")
        return name in self._decoded()

    def WhichOneof(self, oneof: str) -> str | None:  # noqa: N802 - protobuf's name
        return self._decoded().get("_oneofs", {}).get(oneof)

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in self._decoded().items() if not k.startswith("_"))
        return f"{self._type}({fields})"


def _signed(value: int, bits: int) -> int:
    """int32 / int64 are two's complement on the wire (negative ones as 10-byte varints); like protobuf,
    an int32 keeps its low 32 bits."""
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >> (bits - 1) else value


def _scalar(kind: str, wire: int, value):
    if wire != _SCALARS[kind]:
        raise ValueError(f"a {kind} field has wire type {wire}")
    if kind == "string":
        return bytes(value).decode("utf-8")
    if kind in _SIGNED:
        return _signed(value, _SIGNED[kind])
    if kind == "uint64":
        return value & (1 << 64) - 1
    if kind == "bool":
        return value != 0
    if kind in _PACKED_FORMAT:
        return struct.unpack(_PACKED_FORMAT[kind], value)[0]
    return bytes(value)  # bytes


def _packed(kind: str, buf) -> list:
    """A packed repeated scalar field: varints or fixed-size values back to back."""
    if kind in _PACKED_FORMAT:
        dtype = np.dtype(_PACKED_FORMAT[kind])
        if len(buf) % dtype.itemsize:
            raise ValueError(f"packed {kind} field of {len(buf)} bytes")
        return np.frombuffer(buf, dtype=dtype).tolist()
    values, pos = [], 0
    while pos < len(buf):
        value, pos = _varint(buf, pos)
        values.append(_scalar(kind, VARINT, value))
    return values


# how decode treats a field, by what its kind and label make it
_SCALAR, _REPEATED_SCALAR, _MESSAGE, _REPEATED_MESSAGE, _MAP = range(5)


def _mode(kind, repeated) -> int:
    if isinstance(kind, tuple):
        return _MAP
    if kind in SCHEMA:
        return _REPEATED_MESSAGE if repeated else _MESSAGE
    # strings and bytes are never packed: each element is its own field
    return _REPEATED_SCALAR if repeated and kind not in ("string", "bytes") else (
        _REPEATED_MESSAGE if repeated else _SCALAR)


_PLAN = {message: {number: (name, _mode(kind, repeated), kind[1] if isinstance(kind, tuple) else kind, oneof)
                   for number, (name, kind, repeated, oneof) in fields.items()}
         for message, fields in SCHEMA.items()}


def decode(message_type: str, data, source=None) -> Message:
    """A serialized `message_type` (a SCHEMA name); its top level decoded now, the rest on first use."""
    message = Message(message_type, bytes(data), source)
    message._decoded()
    return message


def _decode_fields(message: Message, buf) -> None:
    """One level of a message into its __dict__: scalars decoded, submessages left for their first use."""
    message_type = message._type
    plan = _PLAN[message_type]
    values = message.__dict__
    source = message._source
    for number, wire, value in _wire_fields(buf):
        spec = plan.get(number)
        if spec is None:  # not in the schema: skipped, as protobuf skips unknown fields
            continue
        name, mode, kind, oneof = spec
        if mode == _REPEATED_MESSAGE:  # also repeated strings
            items = values.get(name)
            if items is None:
                items = values[name] = []
            items.append(_value_of(kind, wire, value, source))
        elif mode == _SCALAR:
            values[name] = _scalar(kind, wire, value)
        elif mode == _MESSAGE:
            previous = values.get(name)
            if previous is not None:  # a message field seen twice is the merge of both: their bytes joined
                value = previous._raw + value
            values[name] = _value_of(kind, wire, value, source)
        elif mode == _MAP:  # on the wire, a repeated entry message: key (1), value (2)
            if wire != LENGTH_DELIMITED:
                raise ValueError(f"map {message_type}.{name} has wire type {wire}")
            key, item = "", None
            for entry_number, entry_wire, entry_value in _wire_fields(value):
                if entry_number == 1:
                    key = _scalar("string", entry_wire, entry_value)
                elif entry_number == 2:
                    item = _value_of(kind, entry_wire, entry_value, source)
            if item is None:
                item = Message(kind, b"", source) if kind in SCHEMA else _DEFAULTS[kind]
            values.setdefault(name, {})[key] = item
        else:  # repeated scalar, packed (one length-delimited run) or not (one field per element)
            items = values.setdefault(name, [])
            if wire == LENGTH_DELIMITED:
                items.extend(_packed(kind, value))
            else:
                items.append(_scalar(kind, wire, value))
        if oneof is not None:  # setting one member of a oneof clears the others
            chosen = values.setdefault("_oneofs", {})
            previous = chosen.get(oneof)
            if previous is not None and previous != name:
                del values[previous]
            chosen[oneof] = name


def _value_of(kind: str, wire: int, value, source):
    if kind in SCHEMA:
        if wire != LENGTH_DELIMITED:
            raise ValueError(f"a {kind} message has wire type {wire}")
        return Message(kind, value, source)
    return _scalar(kind, wire, value)


def parse_model(data: bytes, source=None) -> Message:
    """The Model message of a serialized model.mlmodel; InputError naming `source` if it is not one."""
    return decode("Model", data, source)


_last_read: tuple[str, bytes, Message] | None = None


def read_model(path) -> Message:
    """The Model in a model.mlmodel file. Opening a package reads it three times (card, precision,
    program): the last file's decode is reused while its bytes are the same, so it is decoded once."""
    global _last_read
    path = Path(path)
    data = read_bytes(path, "the model")
    if _last_read is not None and _last_read[0] == str(path) and _last_read[1] == data:
        return _last_read[2]
    model = parse_model(data, path)
    _last_read = (str(path), data, model)
    return model
