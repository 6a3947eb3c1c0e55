"""A minimal reader of ONNX files' protobuf wire format (protobuf encoding spec: varints, wire types
0/1/2/5): the runtime reads a graph's metadata and its embedding table's size without the onnx package
(an offline dependency) and without decoding any weight. Standard library only.

Each caller passes its own error type (``error=``), as ``clon.decode_check``'s readers do.
"""

from __future__ import annotations


def varint(buf, i: int, error) -> tuple[int, int]:
    """(value, next offset) of the base-128 varint at ``buf[i]``."""
    shift = value = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise error("ONNX file: truncated or malformed varint")
        b = buf[i]
        value |= (b & 0x7F) << shift
        i += 1
        if b < 0x80:
            return value, i
        shift += 7


def fields(buf, start: int, end: int, error):
    """(field number, wire type, value) of the protobuf message in ``buf[start:end]``: an int for varint and
    fixed fields, the (start, end) span for length-delimited ones (nothing is copied)."""
    i = start
    while i < end:
        key, i = varint(buf, i, error)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, i = varint(buf, i, error)
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = int.from_bytes(buf[i : i + n], "little"), i + n
        elif wire == 2:
            n, i = varint(buf, i, error)
            value, i = (i, i + n), i + n
        else:
            raise error(f"ONNX file: unsupported protobuf wire type {wire}")
        if i > end:
            raise error("ONNX file: truncated field")
        yield field, wire, value
