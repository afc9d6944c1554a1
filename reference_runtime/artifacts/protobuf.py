"""A minimal protobuf wire-format reader, shared by the ONNX (artifacts.precision) and Core ML
(backends.coreml_proto) readers, so the runtime needs neither generated modules nor the protobuf package.

Malformed input raises ValueError or IndexError; the callers turn those into an InputError naming the file.
"""

from __future__ import annotations

VARINT, FIXED64, LENGTH_DELIMITED, FIXED32 = 0, 1, 2, 5


def _varint(buf, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7
        if shift >= 70:  # a varint has at most 10 bytes
            raise ValueError("varint longer than 10 bytes")


def _fields(buf):
    """(field number, value) of one message: ints for varints, memoryview slices for the rest."""
    for field, _wire, value in _wire_fields(buf):
        yield field, value


def _wire_fields(buf):
    """(field number, wire type, value) of one message, as _fields. One-byte keys, varints and lengths,
    by far the most common, skip the _varint call."""
    pos, end = 0, len(buf)
    while pos < end:
        key = buf[pos]
        if key < 0x80:
            pos += 1
        else:
            key, pos = _varint(buf, pos)
        wire = key & 7
        if wire == VARINT or wire == LENGTH_DELIMITED:
            value = buf[pos]
            if value < 0x80:
                pos += 1
            else:
                value, pos = _varint(buf, pos)
            if wire == LENGTH_DELIMITED:
                value, pos = buf[pos:pos + value], pos + value
        elif wire == FIXED64 or wire == FIXED32:
            size = 8 if wire == FIXED64 else 4
            value, pos = buf[pos:pos + size], pos + size
        else:
            raise ValueError(f"unsupported wire type {wire}")
        if pos > end:
            raise ValueError("message runs past its end")
        yield key >> 3, wire, value
