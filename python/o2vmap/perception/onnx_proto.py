"""A minimal writer of ONNX models as protobuf bytes, for onnxruntime, without the ``onnx`` package.

Importing ``onnx`` costs about 1.7 s here, more than a whole cold text query; onnxruntime reads a model from bytes,
and the few messages a plain inference graph needs (``ModelProto``, ``GraphProto``, ``NodeProto``,
``AttributeProto``, ``TensorProto``, ``ValueInfoProto``) are short to encode by hand with the field numbers of
``onnx.proto3``. :class:`GraphWriter` collects nodes and float32/int64 initializers and :meth:`GraphWriter.model`
returns the serialized model. ``tests/test_perception_text_light.py`` parses the bytes with ``onnx`` and runs its
checker on them.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

_FLOAT, _INT64 = 1, 7  # TensorProto.DataType
_ATTR_FLOAT, _ATTR_INT, _ATTR_INTS = 1, 2, 7  # AttributeProto.AttributeType
_DTYPES = {np.dtype(np.float32): _FLOAT, np.dtype(np.int64): _INT64}


def _varint(value: int) -> bytes:
    if value < 0:
        value += 1 << 64  # two's complement, as protobuf writes negative int64
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _int(field: int, value: int) -> bytes:
    return _key(field, 0) + _varint(int(value))


def _bytes(field: int, value: bytes) -> bytes:
    return _key(field, 2) + _varint(len(value)) + value


def _text(field: int, value: str) -> bytes:
    return _bytes(field, value.encode("utf-8"))


def _attribute(name: str, value: int | float | Sequence[int]) -> bytes:
    if isinstance(value, bool) or not isinstance(value, (int, float, list, tuple)):
        raise TypeError(f"attribute {name}: expected an int, a float or a list of ints, got {value!r}")
    if isinstance(value, float):
        body = _key(2, 5) + struct.pack("<f", value) + _int(20, _ATTR_FLOAT)
    elif isinstance(value, int):
        body = _int(3, value) + _int(20, _ATTR_INT)
    else:
        body = b"".join(_int(8, int(v)) for v in value) + _int(20, _ATTR_INTS)
    return _text(1, name) + body


def _value_info(name: str, elem_type: int, shape: Sequence[int | str]) -> bytes:
    dims = b"".join(_bytes(1, _int(1, d) if isinstance(d, int) else _text(2, d)) for d in shape)
    tensor_type = _int(1, elem_type) + _bytes(2, dims)
    return _text(1, name) + _bytes(2, _bytes(1, tensor_type))


class GraphWriter:
    """Nodes and initializers of one ONNX graph, serialized by :meth:`model`.

    Example:
        >>> g = GraphWriter()
        >>> y = g.node("Add", ["x", g.const("one", np.ones(2, np.float32))], "y")
        >>> data = g.model("add_one", [("x", np.float32, [2])], [("y", np.float32, [2])])
        >>> isinstance(data, bytes)
        True
    """

    def __init__(self) -> None:
        """An empty graph."""
        self._nodes: list[bytes] = []
        self._inits: list[bytes] = []

    def const(self, name: str, value: np.ndarray) -> str:
        """Add a float32 or int64 initializer (stored as raw little-endian data); returns its name."""
        array = np.ascontiguousarray(value)
        if array.dtype not in _DTYPES:
            raise TypeError(f"initializer {name}: expected float32 or int64, got {array.dtype}")
        data = array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
        body = b"".join(_int(1, d) for d in array.shape) + _int(2, _DTYPES[array.dtype]) + _text(8, name)
        self._inits.append(_bytes(5, body + _bytes(9, data)))
        return name

    def node(
        self, op: str, inputs: Sequence[str], output: str | Sequence[str], **attrs: int | float | Sequence[int]
    ) -> str:
        """Add a node of the default domain; returns its (first) output's name."""
        outputs = [output] if isinstance(output, str) else list(output)
        body = b"".join(_text(1, i) for i in inputs) + b"".join(_text(2, o) for o in outputs)
        body += _text(3, f"n{len(self._nodes)}") + _text(4, op)
        body += b"".join(_bytes(5, _attribute(k, v)) for k, v in attrs.items())
        self._nodes.append(_bytes(1, body))
        return outputs[0]

    def model(
        self,
        name: str,
        inputs: Sequence[tuple[str, type, Sequence[int | str]]],
        outputs: Sequence[tuple[str, type, Sequence[int | str]]],
        opset: int = 17,
        ir_version: int = 8,
    ) -> bytes:
        """The serialized ``ModelProto``: inputs and outputs as ``(name, numpy dtype, shape)`` (a str = symbolic)."""

        def infos(field: int, values: Sequence[tuple[str, type, Sequence[int | str]]]) -> bytes:
            return b"".join(_bytes(field, _value_info(n, _DTYPES[np.dtype(t)], s)) for n, t, s in values)

        graph = b"".join(self._nodes) + _text(2, name) + b"".join(self._inits) + infos(11, inputs) + infos(12, outputs)
        opset_id = _text(1, "") + _int(2, opset)
        return _int(1, ir_version) + _text(2, "o2vmap") + _bytes(7, graph) + _bytes(8, opset_id)
