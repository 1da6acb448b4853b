"""TFRecord files, read and written without TensorFlow.

A TFRecord file is a sequence of records, each framed as::

    uint64 length (little endian)
    uint32 masked_crc32c(length bytes)
    byte   data[length]
    uint32 masked_crc32c(data)

:func:`read_records` streams the records of one file (one at a time, never the
whole file), verifying both checksums; a truncated or corrupted file raises
:class:`TFRecordError` naming the file and the byte offset of the bad record.

Example:
    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "x.tfrecord")
    >>> write_records(path, [b"hello", b"", b"world"])
    >>> [bytes(r) for _, r in read_records(path)]
    [b'hello', b'', b'world']
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator

from pijepa_trl.data.crc32c import masked_crc32c
from pijepa_trl.io import atomic_path

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")


class TFRecordError(ValueError):
    """A TFRecord file is truncated or corrupted; ``path`` and ``offset`` say where."""

    def __init__(self, path: str | os.PathLike, offset: int, message: str):
        self.path = str(path)
        self.offset = int(offset)
        super().__init__(f"{self.path}: record at byte offset {self.offset}: {message}")


def read_records(path: str | os.PathLike, *, verify: bool = True) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte_offset, data)`` for every record of the TFRecord file ``path``.

    Args:
        path: a TFRecord file (uncompressed).
        verify: check the masked CRC-32C of every length and payload.

    Raises:
        TFRecordError: on a short read or a checksum mismatch (with file and offset).
    """
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        offset = 0
        while True:
            header = f.read(_HEADER.size)
            if not header:
                return
            if len(header) < _HEADER.size:
                raise TFRecordError(
                    path,
                    offset,
                    f"truncated header: expected {_HEADER.size} bytes, found {len(header)} "
                    f"before the end of the file ({size} bytes)",
                )
            length, length_crc = _HEADER.unpack(header)
            if verify and masked_crc32c(header[:8]) != length_crc:
                raise TFRecordError(
                    path,
                    offset,
                    f"length checksum mismatch (length field reads {length}); the file is corrupted",
                )
            if offset + _HEADER.size + length + _FOOTER.size > size:
                raise TFRecordError(
                    path,
                    offset,
                    f"truncated record: expected {length} data bytes and a 4-byte checksum, "
                    f"found {max(0, size - offset - _HEADER.size)} bytes before the end of the file",
                )
            data = f.read(length)
            (data_crc,) = _FOOTER.unpack(f.read(_FOOTER.size))
            if verify and masked_crc32c(data) != data_crc:
                raise TFRecordError(
                    path,
                    offset,
                    f"data checksum mismatch over {length} bytes; the file is corrupted",
                )
            yield offset, data
            del data  # release before the next record is read
            offset += _HEADER.size + length + _FOOTER.size


def count_records(path: str | os.PathLike) -> int:
    """Number of records in ``path``, reading only the headers (no checksum of the data)."""
    size = os.path.getsize(path)
    n, offset = 0, 0
    with open(path, "rb") as f:
        while offset < size:
            header = f.read(_HEADER.size)
            if len(header) < _HEADER.size:
                raise TFRecordError(path, offset, "truncated header")
            length, _ = _HEADER.unpack(header)
            offset += _HEADER.size + length + _FOOTER.size
            if offset > size:
                raise TFRecordError(
                    path, offset - length - _HEADER.size - _FOOTER.size, "truncated record"
                )
            f.seek(offset)
            n += 1
    return n


def frame_record(data: bytes) -> bytes:
    """One record with its TFRecord framing."""
    length = struct.pack("<Q", len(data))
    return (
        length
        + struct.pack("<I", masked_crc32c(length))
        + data
        + struct.pack("<I", masked_crc32c(data))
    )


def write_records(path: str | os.PathLike, records: Iterable[bytes]) -> None:
    """Write ``records`` as a TFRecord file at ``path``, atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        for data in records:
            f.write(frame_record(bytes(data)))
