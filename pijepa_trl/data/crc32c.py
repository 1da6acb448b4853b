"""CRC-32C (Castagnoli), the checksum of TFRecord framing, in numpy.

No compiled extension: short inputs go through a byte-wise table loop, long
ones are cut into equal lanes whose CRCs are computed side by side with numpy
(one vectorised table step per lane byte) and then combined with the linear
"append n zero bytes" operator, in a binary tree. This runs at tens of MB/s,
enough to verify every record of a multi-GB dataset while it is read.

Example:
    >>> hex(crc32c(b"123456789"))
    '0xe3069283'
    >>> crc32c(b"6789", crc32c(b"12345")) == crc32c(b"123456789")
    True
    >>> hex(masked_crc32c(b""))
    '0xa282ead8'
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_POLY = 0x82F63B78  # reflected Castagnoli polynomial
_MASK_DELTA = 0xA282EAD8
#: Below this many bytes the scalar loop is faster than the lane method.
_SCALAR_MAX = 2048
#: Long inputs are processed in blocks of this many bytes.
_BLOCK = 1 << 22


def _make_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _POLY if c & 1 else c >> 1
        table[i] = c
    return table


_TABLE = _make_table()
_TABLE_LIST = [int(v) for v in _TABLE]
_BITS = ((np.arange(256)[:, None] >> np.arange(8)[None, :]) & 1).astype(bool)  # (256, 8)


def _raw_scalar(reg: int, data) -> int:
    """Raw register update (no init / final xor) over ``data``, one byte at a time."""
    table = _TABLE_LIST
    for b in data:
        reg = table[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


def _apply(tables: np.ndarray, reg: np.ndarray) -> np.ndarray:
    """Apply a linear register map given as 4 byte tables (4, 256) to registers (N,)."""
    return (
        tables[0][reg & 0xFF]
        ^ tables[1][(reg >> 8) & 0xFF]
        ^ tables[2][(reg >> 16) & 0xFF]
        ^ tables[3][reg >> 24]
    )


def _tables_from_images(images: np.ndarray) -> np.ndarray:
    """(32,) images of the register's basis bits -> (4, 256) byte tables of the map."""
    out = np.zeros((4, 256), dtype=np.uint32)
    for p in range(4):
        masked = np.where(_BITS, images[8 * p : 8 * p + 8][None, :], np.uint32(0))  # (256, 8)
        out[p] = np.bitwise_xor.reduce(masked, axis=1)
    return out


@lru_cache(maxsize=64)
def _zeros_operator(n_bytes: int) -> np.ndarray:
    """(4, 256) tables of the map ``reg -> raw(reg, n_bytes zero bytes)``; n_bytes a power of 2."""
    if n_bytes == 1:
        basis = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)
        images = _TABLE[basis & 0xFF] ^ (basis >> 8)
        return _tables_from_images(images)
    half = _zeros_operator(n_bytes // 2)
    basis = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)
    return _tables_from_images(_apply(half, _apply(half, basis)))


def _raw_lanes(reg: int, buf: np.ndarray) -> int:
    """Raw register update over a long buffer, with numpy lanes."""
    n = len(buf)
    # Bytes per lane: a power of 2 giving ~8k lanes (numpy works on wide rows, few Python steps).
    lane = 1 << min(12, max(6, (n // 8192).bit_length()))
    lanes = -(-n // lane)
    # Fold the initial register into the first 4 bytes (valid for reflected CRCs), then
    # prepend zeros: leading zeros do not change a raw CRC started from 0.
    head = np.frombuffer(int(reg).to_bytes(4, "little"), dtype=np.uint8)
    padded = np.zeros(lanes * lane, dtype=np.uint8)
    padded[-n:] = buf
    padded[-n : -n + 4] ^= head
    # Four bytes at a time: raw(r, b0 b1 b2 b3) = Z4(r ^ le32(b0..b3)), Z4 = "append 4 zero bytes".
    words = np.ascontiguousarray(padded.view("<u4").reshape(lanes, lane // 4).T)  # (lane/4, lanes)
    del padded
    t0, t1, t2, t3 = _zeros_operator(4)
    crc = np.zeros(lanes, dtype=np.uint32)
    reg = np.empty(lanes, dtype=np.uint32)
    idx = np.empty(lanes, dtype=np.uint32)
    for j in range(lane // 4):
        np.bitwise_xor(crc, words[j], out=reg)
        np.bitwise_and(reg, 0xFF, out=idx)
        crc = t0[idx]
        np.right_shift(reg, 8, out=idx)
        np.bitwise_and(idx, 0xFF, out=idx)
        crc ^= t1[idx]
        np.right_shift(reg, 16, out=idx)
        np.bitwise_and(idx, 0xFF, out=idx)
        crc ^= t2[idx]
        np.right_shift(reg, 24, out=idx)
        crc ^= t3[idx]
    # Binary tree: crc(A || B) = zeros_|B|(crc(A)) ^ crc(B), |A| = |B| = span; an odd
    # count gets a zero lane in front (leading zeros again).
    span = lane
    while len(crc) > 1:
        if len(crc) % 2:
            crc = np.concatenate((np.zeros(1, dtype=np.uint32), crc))
        crc = _apply(_zeros_operator(span), crc[0::2]) ^ crc[1::2]
        span *= 2
    return int(crc[0])


def crc32c(data: bytes | bytearray | memoryview | np.ndarray, crc: int = 0) -> int:
    """CRC-32C of ``data``, continuing from a previous ``crc`` (0 to start)."""
    buf = (
        np.frombuffer(data, dtype=np.uint8)
        if not isinstance(data, np.ndarray)
        else data.view(np.uint8).ravel()
    )
    reg = (crc ^ 0xFFFFFFFF) & 0xFFFFFFFF
    if len(buf) <= _SCALAR_MAX:
        reg = _raw_scalar(reg, buf.tobytes())
    else:
        # Blocks bound the lane method's temporary copies to ~2 blocks.
        for start in range(0, len(buf), _BLOCK):
            block = buf[start : start + _BLOCK]
            reg = (
                _raw_scalar(reg, block.tobytes())
                if len(block) <= _SCALAR_MAX
                else _raw_lanes(reg, block)
            )
    return reg ^ 0xFFFFFFFF


def mask_crc(crc: int) -> int:
    """TFRecord's masking of a CRC: rotate right by 15 bits and add a constant."""
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def masked_crc32c(data: bytes | bytearray | memoryview | np.ndarray) -> int:
    """The masked CRC-32C that TFRecord stores after a record's length and data."""
    return mask_crc(crc32c(data))
