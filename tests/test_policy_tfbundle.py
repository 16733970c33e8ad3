"""The TensorFlow tensor-bundle reader: CRC32C, snappy, the SSTable, and the shipped checkpoints."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest

from dishctl.errors import ArtifactError, DataError
from dishctl.rl import tfbundle
from dishctl.rl.deepmimic import list_policies, policy_dir
from dishctl.rl.tfbundle import TensorBundle, crc32c, read_checkpoint, snappy_decompress

MASK_DELTA = 0xA282EAD8


# ---------------------------------------------------------------- a minimal writer, for tests only
def _mask(crc: int) -> int:
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + MASK_DELTA) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _block(pairs: list[tuple[bytes, bytes]], restart_interval: int = 2) -> bytes:
    out = bytearray()
    restarts = []
    prev = b""
    for i, (k, v) in enumerate(pairs):
        if i % restart_interval == 0:
            restarts.append(len(out))
            shared = 0
        else:
            shared = 0
            while shared < min(len(k), len(prev)) and k[shared] == prev[shared]:
                shared += 1
        out += _varint(shared) + _varint(len(k) - shared) + _varint(len(v)) + k[shared:] + v
        prev = k
    for r in restarts or [0]:
        out += struct.pack("<I", r)
    out += struct.pack("<I", len(restarts or [0]))
    return bytes(out)


def _snappy_literal(data: bytes) -> bytes:
    """A valid snappy block made of one literal (the simplest compressor)."""
    n = len(data)
    if n <= 60:
        return _varint(n) + bytes([(n - 1) << 2]) + data
    return _varint(n) + bytes([61 << 2]) + struct.pack("<H", n - 1) + data


def _write_table(path, pairs, snappy: bool, per_block: int = 2) -> None:
    raw = bytearray()

    def put(contents: bytes) -> bytes:
        ctype = 1 if snappy else 0
        stored = _snappy_literal(contents) if snappy else contents
        handle = _varint(len(raw)) + _varint(len(stored))
        raw.extend(stored + bytes([ctype]) + struct.pack("<I", _mask(crc32c(stored + bytes([ctype])))))
        return handle

    index = []
    for i in range(0, len(pairs), per_block):
        chunk = pairs[i : i + per_block]
        index.append((chunk[-1][0], put(_block(chunk))))
    meta = put(_block([]))
    idx = put(_block(index, restart_interval=1))
    footer = (meta + idx).ljust(40, b"\0") + struct.pack("<Q", 0xDB4775248B80FB57)
    path.write_bytes(bytes(raw) + footer)


def _entry(dtype: int, shape: tuple[int, ...], offset: int, data: bytes) -> bytes:
    dims = b"".join(b"\x12" + _varint(len(d)) + d for d in (b"\x08" + _varint(s) for s in shape))
    return (
        b"\x08" + _varint(dtype) + b"\x12" + _varint(len(dims)) + dims
        + b"\x20" + _varint(offset) + b"\x28" + _varint(len(data))
        + b"\x35" + struct.pack("<I", _mask(crc32c(data)))
    )  # fmt: skip


def _write_bundle(prefix, tensors: dict[str, np.ndarray], snappy: bool = False, strings: dict[str, bytes] | None = None) -> None:
    dtypes = {np.dtype("float32"): 1, np.dtype("int32"): 3, np.dtype("int64"): 9, np.dtype("float64"): 2}
    data = bytearray()
    pairs = [(b"", b"\x08\x01\x1a\x02\x08\x01")]  # num_shards 1, version {producer 1}
    items = {**tensors, **(strings or {})}
    for name in sorted(items):
        if isinstance(items[name], bytes):  # DT_STRING, stored opaque here
            pairs.append((name.encode(), _entry(7, (1,), len(data), items[name])))
            data += items[name]
            continue
        arr = np.ascontiguousarray(items[name])
        pairs.append((name.encode(), _entry(dtypes[arr.dtype], arr.shape, len(data), arr.tobytes())))
        data += arr.tobytes()
    _write_table(prefix.parent / (prefix.name + ".index"), pairs, snappy)
    (prefix.parent / (prefix.name + ".data-00000-of-00001")).write_bytes(bytes(data))


# ---------------------------------------------------------------- tests
def test_crc32c_known_vector_and_vectorised_path():
    assert crc32c(b"123456789") == 0xE3069283  # the standard CRC-32C check value
    assert crc32c(b"") == 0
    rng = np.random.default_rng(1)
    for n in (8192, 50_001, 300_000):  # the chunked numpy path, odd lengths included
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c(data) == tfbundle._crc32c_small(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


def test_snappy_literals_and_overlapping_copies():
    # "abcd" literal, then a copy of 8 bytes at offset 4 (overlaps itself), then literal "X".
    block = _varint(13) + b"\x0cabcd" + b"\x11\x04" + b"\x00X"
    assert snappy_decompress(block) == b"abcdabcdabcdX"
    # 2-byte-offset copy: len = (tag >> 2) + 1 = 3 at offset 5
    block = _varint(8) + b"\x10hello" + bytes([(2 << 2) | 2]) + struct.pack("<H", 5)
    assert snappy_decompress(block) == b"hellohel"
    with pytest.raises(DataError, match="offset"):
        snappy_decompress(_varint(4) + b"\x00a" + b"\x01\x09")  # copy reaching before the start
    with pytest.raises(DataError, match="header says"):
        snappy_decompress(_varint(5) + b"\x00a")


@pytest.mark.parametrize("snappy", [False, True])
def test_roundtrip_of_a_written_bundle(tmp_path, snappy):
    rng = np.random.default_rng(0)
    tensors = {
        "net/layer_a/kernel": rng.standard_normal((7, 5)).astype(np.float32),
        "net/layer_a/bias": rng.standard_normal(5).astype(np.float32),
        "net/layer_b/kernel": rng.standard_normal((3, 2, 4)),  # float64
        "norm/count": np.array([123456], dtype=np.int32),
        "norm/steps": np.array([2**40, -3], dtype=np.int64),
        "norm/empty": np.zeros((0,), np.float32),
    }
    _write_bundle(tmp_path / "m.ckpt", tensors, snappy=snappy)
    bundle = TensorBundle(tmp_path / "m.ckpt")
    assert sorted(bundle.names()) == sorted(tensors)
    for name, arr in tensors.items():
        got = bundle.read(name)
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)


def test_an_unsupported_dtype_fails_only_for_that_tensor(tmp_path):
    _write_bundle(tmp_path / "m.ckpt", {"w": np.ones(3, np.float32)}, strings={"meta/name": b"\x05hello"})
    bundle = TensorBundle(tmp_path / "m.ckpt")
    assert set(bundle.read_all()) == {"w"}
    with pytest.raises(DataError, match="'meta/name' has dtype DT_STRING"):
        bundle.read("meta/name")


def test_corrupt_files_are_named(tmp_path):
    tensors = {"w": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.ones(4, np.float32)}
    _write_bundle(tmp_path / "m.ckpt", tensors)
    data_path = tmp_path / "m.ckpt.data-00000-of-00001"
    raw = bytearray(data_path.read_bytes())
    raw[-1] ^= 0x40  # flips a bit of 'w' (sorted after 'b')
    data_path.write_bytes(bytes(raw))
    bundle = TensorBundle(tmp_path / "m.ckpt")
    np.testing.assert_array_equal(bundle.read("b"), tensors["b"])
    with pytest.raises(DataError, match=r"'w' fails its CRC32C"):
        bundle.read("w")
    assert not np.array_equal(TensorBundle(tmp_path / "m.ckpt", verify=False).read("w"), tensors["w"])

    index_path = tmp_path / "m.ckpt.index"
    raw = bytearray(index_path.read_bytes())
    raw[3] ^= 0x01
    index_path.write_bytes(bytes(raw))
    with pytest.raises(DataError, match="m.ckpt.index: block at byte 0 fails its CRC32C"):
        TensorBundle(tmp_path / "m.ckpt")
    index_path.write_bytes(b"\0" * 64)
    with pytest.raises(DataError, match="bad magic"):
        TensorBundle(tmp_path / "m.ckpt")
    with pytest.raises(ArtifactError, match="does not exist"):
        TensorBundle(tmp_path / "missing.ckpt")


def test_every_shipped_checkpoint_reads_and_verifies():
    names = list_policies()
    assert {"humanoid3d_walk", "humanoid3d_backflip", "humanoid3d_jump", "humanoid3d_spinkick"} <= set(names)
    for name in names:
        t = read_checkpoint(policy_dir() / f"{name}.ckpt")  # verifies every CRC32C
        assert t["agent/main/actor/0/dense/kernel"].shape == (197, 1024)
        assert t["agent/main/actor/1/dense/kernel"].shape == (1024, 512)
        assert t["agent/main/actor/dense/kernel"].shape == (512, 36)
        assert t["agent/main/critic/dense/kernel"].shape == (512, 1)
        assert t["agent/resource/s_norm/count"].dtype == np.int32
        assert t["agent/resource/s_norm/count"][0] > 0  # a trained normaliser
        assert np.all(t["agent/resource/s_norm/std"] >= 0.02 - 1e-7)  # DeepMimic's eps
        assert all(np.all(np.isfinite(v)) for v in t.values() if v.dtype.kind == "f")


def test_a_copied_checkpoint_with_a_flipped_weight_is_caught(tmp_path):
    src = policy_dir() / "humanoid3d_walk.ckpt"
    for suffix in (".index", ".data-00000-of-00001"):
        shutil.copy(f"{src}{suffix}", tmp_path / f"walk.ckpt{suffix}")
    data_path = tmp_path / "walk.ckpt.data-00000-of-00001"
    raw = bytearray(data_path.read_bytes())
    raw[5000] ^= 0x01  # inside agent/main/actor/0/dense/kernel (offset 4096, 806912 bytes)
    data_path.write_bytes(bytes(raw))
    bundle = TensorBundle(tmp_path / "walk.ckpt")
    bundle.read("agent/main/actor/0/dense/bias")
    with pytest.raises(DataError, match="actor/0/dense/kernel"):
        bundle.read("agent/main/actor/0/dense/kernel")
