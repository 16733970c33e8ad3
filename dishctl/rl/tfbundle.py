"""A reader for TensorFlow's tensor-bundle checkpoints (``<prefix>.index`` + ``<prefix>.data-*``).

No TensorFlow or protobuf dependency: the pieces of the format are decoded here by hand.

* ``<prefix>.index`` is an SSTable (TensorFlow's copy of the LevelDB table format): data blocks of
  prefix-compressed key/value entries with restart points, a (here empty) metaindex block, an
  index block whose values are handles of the data blocks, and a 48-byte footer (two block handles,
  padding, magic ``0xdb4775248b80fb57``). Every block is followed by a 5-byte trailer: compression
  type (0 none, 1 snappy) and a masked CRC32C of the block plus that type byte.
* The entry with the empty key is a ``BundleHeaderProto`` (number of shards, endianness, version);
  every other key is a tensor name whose value is a ``BundleEntryProto`` (dtype, shape, shard id,
  byte offset and size in the data file, masked CRC32C of the tensor bytes).
* ``<prefix>.data-SSSSS-of-NNNNN`` holds the raw tensor bytes, in row-major (C) order.

The checkpoints pybullet_data ships (DeepMimic's policies) use no compression; snappy blocks are
still decoded (a short pure-Python decoder) so that other TF checkpoints read as well.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dishctl.errors import ArtifactError, DataError

__all__ = [
    "TensorEntry",
    "TensorBundle",
    "read_checkpoint",
    "crc32c",
    "snappy_decompress",
]

_TABLE_MAGIC = 0xDB4775248B80FB57
_FOOTER_LEN = 48  # 2 block handles padded to 40 bytes + 8-byte magic
_BLOCK_TRAILER_LEN = 5  # compression type (1) + masked crc32c (4)
_MASK_DELTA = 0xA282EAD8

# tensorflow/core/framework/types.proto DataType -> numpy dtype (little-endian).
_TF_DTYPES: dict[int, np.dtype] = {
    1: np.dtype("<f4"),  # DT_FLOAT
    2: np.dtype("<f8"),  # DT_DOUBLE
    3: np.dtype("<i4"),  # DT_INT32
    4: np.dtype("u1"),  # DT_UINT8
    5: np.dtype("<i2"),  # DT_INT16
    6: np.dtype("i1"),  # DT_INT8
    8: np.dtype("<c8"),  # DT_COMPLEX64
    9: np.dtype("<i8"),  # DT_INT64
    10: np.dtype("?"),  # DT_BOOL
    17: np.dtype("<u2"),  # DT_UINT16
    18: np.dtype("<c16"),  # DT_COMPLEX128
    19: np.dtype("<f2"),  # DT_HALF
    22: np.dtype("<u4"),  # DT_UINT32
    23: np.dtype("<u8"),  # DT_UINT64
}
_TF_DTYPE_NAMES = {7: "DT_STRING", 14: "DT_BFLOAT16", 20: "DT_RESOURCE", 21: "DT_VARIANT"}


# --------------------------------------------------------------------------------------------
# CRC32C (Castagnoli), as used by LevelDB/TensorFlow, plus their "mask" for stored CRCs.
# --------------------------------------------------------------------------------------------
def _make_crc_table() -> np.ndarray:
    poly = 0x82F63B78  # reflected Castagnoli polynomial
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ poly if c & 1 else c >> 1
        table[i] = c
    return table


_CRC_TABLE = _make_crc_table()
_CRC_TABLE_LIST = [int(v) for v in _CRC_TABLE]


def _apply_op(op: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Apply a GF(2)-linear map of 32-bit words, given by the images of the 32 unit vectors
    `op` (32,), to every word of `x` (n,)."""
    out = np.zeros_like(x)
    for i in range(32):
        out ^= op[i] * ((x >> np.uint32(i)) & np.uint32(1))
    return out


def _zero_shift_op(n_bytes: int) -> np.ndarray:
    """The linear map 'feed `n_bytes` zero bytes into the CRC register' as 32 unit-vector images.

    Built by binary exponentiation of the one-byte map (register -> T[reg & 255] ^ reg >> 8)."""
    unit = np.array([1 << i for i in range(32)], dtype=np.uint32)
    power = _CRC_TABLE[unit & np.uint32(0xFF)] ^ (unit >> np.uint32(8))  # one zero byte
    result = unit.copy()  # identity
    k = n_bytes
    while k:
        if k & 1:
            result = _apply_op(power, result)
        k >>= 1
        if k:
            power = _apply_op(power, power)
    return result


def _crc32c_small(data: bytes, reg: int) -> int:
    table = _CRC_TABLE_LIST
    for b in data:
        reg = table[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


def crc32c(data: bytes | bytearray | memoryview | np.ndarray) -> int:
    """Standard CRC32C (init and final xor 0xFFFFFFFF) of `data`.

    Large inputs are split into n equal chunks whose zero-initialised registers are computed in
    lockstep with numpy and then combined pairwise (reg(A||B) = shift_|B|(reg(A)) ^ reg(B), CRC
    being linear over GF(2)), so a few MB take well under a second in pure numpy.
    """
    buf = np.frombuffer(bytes(data) if not isinstance(data, np.ndarray) else data.tobytes(), np.uint8)
    n_total = buf.size
    if n_total < 8192:
        return _crc32c_small(buf.tobytes(), 0xFFFFFFFF) ^ 0xFFFFFFFF
    chunk = 1024
    n_chunks = 1 << int(np.ceil(np.log2(-(-n_total // chunk))))
    # Leading zero bytes leave a zero register unchanged, so front padding is harmless.
    padded = np.zeros(n_chunks * chunk, dtype=np.uint8)
    padded[n_chunks * chunk - n_total :] = buf
    blocks = padded.reshape(n_chunks, chunk)  # (n_chunks, chunk)
    reg = np.zeros(n_chunks, dtype=np.uint32)
    mask = np.uint32(0xFF)
    eight = np.uint32(8)
    for j in range(chunk):
        reg = _CRC_TABLE[(reg ^ blocks[:, j]) & mask] ^ (reg >> eight)
    op = _zero_shift_op(chunk)
    while reg.size > 1:
        reg = _apply_op(op, reg[0::2]) ^ reg[1::2]
        op = _apply_op(op, op)  # the right half is now twice as long
    init = _apply_op(_zero_shift_op(n_total), np.array([0xFFFFFFFF], dtype=np.uint32))
    return int(init[0] ^ reg[0]) ^ 0xFFFFFFFF


def _unmask_crc(masked: int) -> int:
    rot = (masked - _MASK_DELTA) & 0xFFFFFFFF
    return ((rot >> 17) | (rot << 15)) & 0xFFFFFFFF


# --------------------------------------------------------------------------------------------
# Snappy (raw block format, as LevelDB stores it).
# --------------------------------------------------------------------------------------------
def _varint(buf: bytes, pos: int, where: str) -> tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= len(buf):
            raise DataError(f"{where}: truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise DataError(f"{where}: varint longer than 10 bytes")


def snappy_decompress(data: bytes, where: str = "snappy block") -> bytes:
    """Decode a raw snappy block: a varint length, then literals and back-references."""
    n_out, pos = _varint(data, 0, where)
    out = bytearray()
    while pos < len(data):
        tag = data[pos]
        pos += 1
        kind = tag & 3
        if kind == 0:  # literal
            length = tag >> 2
            if length >= 60:
                n_len_bytes = length - 59
                length = int.from_bytes(data[pos : pos + n_len_bytes], "little")
                pos += n_len_bytes
            length += 1
            if pos + length > len(data):
                raise DataError(f"{where}: literal runs past the end of the block")
            out += data[pos : pos + length]
            pos += length
            continue
        if kind == 1:  # copy, 1-byte offset
            length = 4 + ((tag >> 2) & 7)
            offset = ((tag >> 5) << 8) | data[pos]
            pos += 1
        elif kind == 2:  # copy, 2-byte offset
            length = (tag >> 2) + 1
            offset = int.from_bytes(data[pos : pos + 2], "little")
            pos += 2
        else:  # copy, 4-byte offset
            length = (tag >> 2) + 1
            offset = int.from_bytes(data[pos : pos + 4], "little")
            pos += 4
        if offset == 0 or offset > len(out):
            raise DataError(f"{where}: back-reference offset {offset} outside the output")
        start = len(out) - offset
        if offset >= length:
            out += out[start : start + length]
        else:  # overlapping copy repeats the last `offset` bytes
            for i in range(length):
                out.append(out[start + i])
    if len(out) != n_out:
        raise DataError(f"{where}: decoded {len(out)} bytes, header says {n_out}")
    return bytes(out)


# --------------------------------------------------------------------------------------------
# Protobuf wire format (only what the bundle messages need).
# --------------------------------------------------------------------------------------------
def _proto_fields(buf: bytes, where: str) -> list[tuple[int, int, int | bytes]]:
    """Decode one message into (field number, wire type, value) triples in order.

    Varints come back as int, fixed32/64 as unsigned int, length-delimited fields as bytes."""
    fields: list[tuple[int, int, int | bytes]] = []
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos, where)
        field, wire = key >> 3, key & 7
        value: int | bytes
        if wire == 0:
            value, pos = _varint(buf, pos, where)
        elif wire == 1:
            value = struct.unpack_from("<Q", buf, pos)[0]
            pos += 8
        elif wire == 2:
            length, pos = _varint(buf, pos, where)
            value = bytes(buf[pos : pos + length])
            if len(value) != length:
                raise DataError(f"{where}: field {field} runs past the end of the message")
            pos += length
        elif wire == 5:
            value = struct.unpack_from("<I", buf, pos)[0]
            pos += 4
        else:
            raise DataError(f"{where}: unsupported protobuf wire type {wire} (field {field})")
        fields.append((field, wire, value))
    return fields


def _int(value: int | bytes, field: int, where: str) -> int:
    """A numeric (varint / fixed) field's value; a length-delimited one there means a corrupt message."""
    if isinstance(value, bytes):
        raise DataError(f"{where}: field {field} is length-delimited, expected a number")
    return value


def _bytes(value: int | bytes, field: int, where: str) -> bytes:
    """A length-delimited field's value (a sub-message); a number there means a corrupt message."""
    if not isinstance(value, bytes):
        raise DataError(f"{where}: field {field} is a number, expected a length-delimited value")
    return value


def _signed64(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


@dataclass(frozen=True)
class TensorEntry:
    """One ``BundleEntryProto``: where a tensor lives in the data file and what it is."""

    name: str
    dtype: np.dtype | None  # None: a TF dtype this reader cannot decode (string, bfloat16, ...)
    shape: tuple[int, ...]
    shard_id: int
    offset: int
    size: int
    crc32c: int | None  # unmasked CRC32C of the tensor bytes, None where not stored
    tf_dtype: int = 1  # tensorflow DataType enum value


def _parse_shape(buf: bytes, where: str) -> tuple[int, ...]:
    dims = []
    for field, _, value in _proto_fields(buf, where):
        if field == 2:  # repeated Dim { int64 size = 1; string name = 2; }
            size = 0
            for f2, _, v2 in _proto_fields(_bytes(value, field, where), where):
                if f2 == 1:
                    size = _signed64(_int(v2, f2, where))
            if size < 0:
                raise DataError(f"{where}: tensor has an unknown dimension ({size})")
            dims.append(size)
        elif field == 3 and value:
            raise DataError(f"{where}: tensor shape has unknown rank")
    return tuple(dims)


def _parse_entry(name: str, buf: bytes, where: str) -> TensorEntry:
    dtype_id = 0
    shape: tuple[int, ...] = ()
    shard_id = offset = size = 0
    crc = None
    for field, _, value in _proto_fields(buf, where):
        if field == 1:
            dtype_id = _int(value, field, where)
        elif field == 2:
            shape = _parse_shape(_bytes(value, field, where), where)
        elif field == 3:
            shard_id = _int(value, field, where)
        elif field == 4:
            offset = _int(value, field, where)
        elif field == 5:
            size = _int(value, field, where)
        elif field == 6:
            crc = _unmask_crc(_int(value, field, where))
        elif field == 7:
            raise DataError(f"{where}: tensor {name!r} is stored as slices, which this reader does not support")
    dtype = _TF_DTYPES.get(dtype_id)
    if dtype is not None:
        n_expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if n_expected != size:
            raise DataError(f"{where}: tensor {name!r} of shape {shape} {dtype} needs {n_expected} bytes, entry says {size}")
    return TensorEntry(name, dtype, shape, shard_id, offset, size, crc, dtype_id)


# --------------------------------------------------------------------------------------------
# SSTable
# --------------------------------------------------------------------------------------------
def _read_block(raw: bytes, offset: int, size: int, where: str, verify: bool) -> bytes:
    end = offset + size
    if end + _BLOCK_TRAILER_LEN > len(raw):
        raise DataError(f"{where}: block at {offset} (+{size}) runs past the end of the file")
    contents = raw[offset:end]
    ctype = raw[end]
    if verify:
        stored = _unmask_crc(struct.unpack_from("<I", raw, end + 1)[0])
        actual = crc32c(raw[offset : end + 1])
        if stored != actual:
            raise DataError(f"{where}: block at byte {offset} fails its CRC32C (stored {stored:#010x}, computed {actual:#010x})")
    if ctype == 0:
        return contents
    if ctype == 1:
        return snappy_decompress(contents, f"{where}: block at byte {offset}")
    raise DataError(f"{where}: block at byte {offset} has unknown compression type {ctype}")


def _block_entries(block: bytes, where: str) -> list[tuple[bytes, bytes]]:
    """Decode a table block: entries (shared, non_shared, value_len, key delta, value), then the
    uint32 restart offsets and their count. Keys at restart points must not share a prefix."""
    if len(block) < 4:
        raise DataError(f"{where}: block shorter than its restart count")
    n_restarts = struct.unpack_from("<I", block, len(block) - 4)[0]
    restarts_at = len(block) - 4 - 4 * n_restarts
    if restarts_at < 0:
        raise DataError(f"{where}: block claims {n_restarts} restart points, more than fit")
    restarts = set(struct.unpack_from(f"<{n_restarts}I", block, restarts_at))
    entries = []
    key = b""
    pos = 0
    while pos < restarts_at:
        entry_at = pos
        shared, pos = _varint(block, pos, where)
        non_shared, pos = _varint(block, pos, where)
        value_len, pos = _varint(block, pos, where)
        if entry_at in restarts and shared:
            raise DataError(f"{where}: entry at restart point {entry_at} shares {shared} key bytes")
        if shared > len(key) or pos + non_shared + value_len > restarts_at:
            raise DataError(f"{where}: corrupt entry at byte {entry_at} of a block")
        key = key[:shared] + block[pos : pos + non_shared]
        pos += non_shared
        entries.append((key, block[pos : pos + value_len]))
        pos += value_len
    return entries


def _block_handle(buf: bytes, pos: int, where: str) -> tuple[int, int, int]:
    offset, pos = _varint(buf, pos, where)
    size, pos = _varint(buf, pos, where)
    return offset, size, pos


def _read_table(path: Path, verify: bool) -> list[tuple[bytes, bytes]]:
    """All (key, value) pairs of an SSTable file, in key order."""
    where = str(path)
    raw = path.read_bytes()
    if len(raw) < _FOOTER_LEN:
        raise DataError(f"{where}: too short for an SSTable ({len(raw)} bytes)")
    footer = raw[-_FOOTER_LEN:]
    if struct.unpack_from("<Q", footer, 40)[0] != _TABLE_MAGIC:
        raise DataError(f"{where}: not an SSTable (bad magic number in the footer)")
    _, _, pos = _block_handle(footer, 0, where)  # metaindex: filters only, unused here
    index_off, index_size, _ = _block_handle(footer, pos, where)
    index = _block_entries(_read_block(raw, index_off, index_size, where, verify), where)
    out = []
    for _, handle in index:
        off, size, _ = _block_handle(handle, 0, where)
        out.extend(_block_entries(_read_block(raw, off, size, where, verify), where))
    keys = [k for k, _ in out]
    if keys != sorted(keys):
        raise DataError(f"{where}: keys are not in sorted order")
    return out


# --------------------------------------------------------------------------------------------
# Bundle
# --------------------------------------------------------------------------------------------
class TensorBundle:
    """A TensorFlow checkpoint, opened by its prefix (e.g. ``.../humanoid3d_walk.ckpt``).

    `entries` maps tensor names to `TensorEntry`; `read(name)` returns a numpy array.
    """

    def __init__(self, prefix: str | Path, verify: bool = True):
        self.prefix = Path(prefix)
        self.verify = verify
        index_path = Path(f"{self.prefix}.index")
        if not index_path.is_file():
            raise ArtifactError(f"TensorFlow checkpoint index {index_path} does not exist")
        self.index_path = index_path
        pairs = _read_table(index_path, verify)
        if not pairs or pairs[0][0] != b"":
            raise DataError(f"{index_path}: no BundleHeaderProto (entry with the empty key)")
        header = {f: v for f, _, v in _proto_fields(pairs[0][1], f"{index_path}: header")}
        self.num_shards = int(header.get(1, 1))
        if header.get(2, 0) != 0:
            raise DataError(f"{index_path}: big-endian bundles are not supported")
        self.entries: dict[str, TensorEntry] = {}
        for key, value in pairs[1:]:
            name = key.decode("utf-8")
            entry = _parse_entry(name, value, f"{index_path}: entry {name!r}")
            if entry.shard_id >= self.num_shards:
                raise DataError(f"{index_path}: tensor {name!r} is in shard {entry.shard_id} of {self.num_shards}")
            self.entries[name] = entry
        self._shards: dict[int, bytes] = {}

    def data_path(self, shard_id: int) -> Path:
        return Path(f"{self.prefix}.data-{shard_id:05d}-of-{self.num_shards:05d}")

    def _shard(self, shard_id: int) -> bytes:
        if shard_id not in self._shards:
            path = self.data_path(shard_id)
            if not path.is_file():
                raise ArtifactError(f"TensorFlow checkpoint data file {path} does not exist")
            self._shards[shard_id] = path.read_bytes()
        return self._shards[shard_id]

    def names(self) -> list[str]:
        return list(self.entries)

    def read(self, name: str) -> np.ndarray:
        """The tensor `name` as a writable numpy array of its dtype and shape."""
        if name not in self.entries:
            raise ArtifactError(f"{self.index_path}: no tensor named {name!r}")
        e = self.entries[name]
        if e.dtype is None:
            label = _TF_DTYPE_NAMES.get(e.tf_dtype, f"DataType {e.tf_dtype}")
            raise DataError(f"{self.index_path}: tensor {name!r} has dtype {label}, which this reader does not support")
        data = self._shard(e.shard_id)
        if e.offset + e.size > len(data):
            raise DataError(f"{self.data_path(e.shard_id)}: tensor {name!r} runs past the end of the file")
        raw = data[e.offset : e.offset + e.size]
        if self.verify and e.crc32c is not None:
            actual = crc32c(raw)
            if actual != e.crc32c:
                raise DataError(
                    f"{self.data_path(e.shard_id)}: tensor {name!r} fails its CRC32C "
                    f"(stored {e.crc32c:#010x}, computed {actual:#010x})"
                )
        return np.frombuffer(raw, dtype=e.dtype).reshape(e.shape).copy()

    def read_all(self) -> dict[str, np.ndarray]:
        """Every tensor of a supported dtype (others, e.g. strings, are left out)."""
        return {name: self.read(name) for name, e in self.entries.items() if e.dtype is not None}


def read_checkpoint(prefix: str | Path, verify: bool = True) -> dict[str, np.ndarray]:
    """All tensors of the TF checkpoint at `prefix`, by variable name."""
    return TensorBundle(prefix, verify=verify).read_all()
