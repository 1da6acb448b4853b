"""``tf.train.Example`` protocol buffers, decoded and encoded by hand.

Only the wire format is needed (no protobuf package)::

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }      # entries: key = 1, value = 2
    Feature  { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    BytesList { repeated bytes value = 1; }
    FloatList { repeated float value = 1 [packed = true]; }
    Int64List { repeated int64 value = 1 [packed = true]; }

Packed and unpacked repeated scalars are both accepted, as protobuf parsers
must. Packed varints are decoded with numpy, so large integer tensors are fast.

Example:
    >>> data = encode_example({"a": [b"x", b"yz"], "b": np.array([1.5], np.float32), "c": np.array([-3, 7])})
    >>> feats = parse_example(data)
    >>> feats["a"], feats["b"], feats["c"]
    (Feature(kind='bytes', value=[b'x', b'yz']), Feature(kind='float', value=array([1.5], dtype=float32)), Feature(kind='int64', value=array([-3,  7])))
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("bytes", "float", "int64")
_WIRE_VARINT, _WIRE_FIXED64, _WIRE_LEN, _WIRE_FIXED32 = 0, 1, 2, 5


class ProtoError(ValueError):
    """The bytes are not a valid ``tf.train.Example``."""


@dataclass
class Feature:
    """One decoded feature: ``kind`` in ``KINDS`` and its values.

    ``value`` is a list of ``bytes`` (or ``memoryview``, see :func:`parse_example`) for ``"bytes"``, a float32 array for
    ``"float"`` and an int64 array for ``"int64"``.
    """

    kind: str
    value: list | np.ndarray

    def __len__(self) -> int:
        return len(self.value)


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    n = len(buf)
    while True:
        if pos >= n:
            raise ProtoError(f"truncated varint at byte {pos}")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise ProtoError(f"varint longer than 10 bytes ending at byte {pos}")


def _fields(buf: memoryview, start: int = 0, stop: int | None = None):
    """Yield ``(field_number, wire_type, value)``; LEN values are memoryviews."""
    pos, stop = start, len(buf) if stop is None else stop
    while pos < stop:
        key, pos = _varint(buf, pos)
        field, wire = key >> 3, key & 7
        if wire == _WIRE_VARINT:
            value, pos = _varint(buf, pos)
        elif wire == _WIRE_LEN:
            size, pos = _varint(buf, pos)
            if pos + size > stop:
                raise ProtoError(
                    f"field {field}: length {size} at byte {pos} runs past the message end {stop}"
                )
            value = buf[pos : pos + size]
            pos += size
        elif wire == _WIRE_FIXED32:
            value = buf[pos : pos + 4]
            pos += 4
        elif wire == _WIRE_FIXED64:
            value = buf[pos : pos + 8]
            pos += 8
        else:
            raise ProtoError(f"field {field}: unsupported wire type {wire} at byte {pos}")
        if pos > stop:
            raise ProtoError(f"field {field}: truncated at byte {stop}")
        yield field, wire, value


def decode_packed_varints(data: bytes | memoryview) -> np.ndarray:
    """(N,) int64 from concatenated varints (two's complement for negatives), vectorised."""
    b = np.frombuffer(data, dtype=np.uint8)
    if len(b) == 0:
        return np.zeros(0, dtype=np.int64)
    if b[-1] & 0x80:
        raise ProtoError("packed varints: the last varint is truncated")
    ends = np.flatnonzero(b < 0x80)  # (N,) last byte of every varint
    starts = np.concatenate(([0], ends[:-1] + 1))
    group = np.repeat(np.arange(len(ends)), ends - starts + 1)
    pos = np.arange(len(b)) - starts[group]
    if pos.max() > 9:
        raise ProtoError("packed varints: a varint is longer than 10 bytes")
    parts = (b & 0x7F).astype(np.uint64) << (7 * pos).astype(np.uint64)
    return np.add.reduceat(parts, starts).view(np.int64)


def _parse_list(kind: str, buf: memoryview, copy: bool = True) -> list | np.ndarray:
    if kind == "bytes":
        return [bytes(v) if copy else v for f, w, v in _fields(buf) if f == 1 and w == _WIRE_LEN]
    chunks = []
    for f, w, v in _fields(buf):
        if f != 1:
            continue
        if kind == "float":
            if w == _WIRE_LEN:
                if len(v) % 4:
                    raise ProtoError(f"packed float list of {len(v)} bytes is not a multiple of 4")
                chunks.append(np.frombuffer(v, dtype="<f4"))
            elif w == _WIRE_FIXED32:
                chunks.append(np.frombuffer(v, dtype="<f4"))
            else:
                raise ProtoError(f"float list: unexpected wire type {w}")
        else:
            if w == _WIRE_LEN:
                chunks.append(decode_packed_varints(v))
            elif w == _WIRE_VARINT:
                chunks.append(np.array([v], dtype=np.uint64).view(np.int64))
            else:
                raise ProtoError(f"int64 list: unexpected wire type {w}")
    dtype = np.float32 if kind == "float" else np.int64
    return np.concatenate(chunks).astype(dtype, copy=False) if chunks else np.zeros(0, dtype=dtype)


def _parse_feature(buf: memoryview, copy: bool) -> Feature:
    found = None
    for f, w, v in _fields(buf):
        if w == _WIRE_LEN and f in (1, 2, 3):
            found = Feature(KINDS[f - 1], _parse_list(KINDS[f - 1], v, copy))  # the last oneof wins
    return found if found is not None else Feature("bytes", [])


def parse_example(data: bytes | memoryview, *, copy: bool = True) -> dict[str, Feature]:
    """Decode a serialised ``tf.train.Example`` into ``{name: Feature}``.

    With ``copy=False`` bytes values are ``memoryview`` slices of ``data`` (no
    copy of large encoded images; they keep ``data`` alive).
    """
    buf = memoryview(data)
    out: dict[str, Feature] = {}
    for f, w, features in _fields(buf):
        if f != 1 or w != _WIRE_LEN:
            continue
        for g, x, entry in _fields(features):
            if g != 1 or x != _WIRE_LEN:
                continue
            key, value = "", None
            for h, y, v in _fields(entry):
                if h == 1 and y == _WIRE_LEN:
                    key = bytes(v).decode("utf-8")
                elif h == 2 and y == _WIRE_LEN:
                    value = _parse_feature(v, copy)
            out[key] = value if value is not None else Feature("bytes", [])
    return out


# --- encoding (tests and tools that write RLDS datasets) ---------------------------------


def _encode_varint(value: int) -> bytes:
    value &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(field: int, payload: bytes) -> bytes:
    return _encode_varint(field << 3 | _WIRE_LEN) + _encode_varint(len(payload)) + payload


def encode_feature(value) -> bytes:
    """A serialised ``Feature`` from a list of bytes/str, a float array or an int array."""
    if isinstance(value, (list, tuple)) and all(isinstance(v, (bytes, str)) for v in value):
        items = b"".join(_len_field(1, v.encode() if isinstance(v, str) else v) for v in value)
        return _len_field(1, items)
    arr = np.asarray(value).reshape(-1)
    if arr.dtype.kind == "f":
        return _len_field(2, _len_field(1, arr.astype("<f4").tobytes()) if len(arr) else b"")
    if arr.dtype.kind in "iub":
        packed = b"".join(_encode_varint(int(v)) for v in arr.astype(np.int64))
        return _len_field(3, _len_field(1, packed) if len(arr) else b"")
    raise ValueError(
        f"cannot encode a feature of dtype {arr.dtype}; expected bytes, float or int values"
    )


def encode_example(features: dict) -> bytes:
    """A serialised ``tf.train.Example`` from ``{name: values}`` (see :func:`encode_feature`)."""
    entries = b"".join(
        _len_field(1, _len_field(1, name.encode()) + _len_field(2, encode_feature(value)))
        for name, value in features.items()
    )
    return _len_field(1, entries)
