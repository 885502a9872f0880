"""The restricted unpickler and the torch-free .pt reader.

Most tests build torch zip files by hand (``write_fake_pt``) so they run without torch; a
few compare against files written by real torch when it is installed.
"""
from __future__ import annotations

import collections
import io
import json
import mmap
import os
import pickle
import struct
import zipfile

import numpy as np
import pytest

from md_classic.errors import InputError
from md_classic.io.safe_pickle import (load_torch_file, numpy_globals, restricted_load,
                                       torch_globals)

# ---------------------------------------------------------------------------------------------
# A tiny torch.save look-alike. The pure-Python pickler is subclassed so that stand-in objects
# are written as GLOBAL opcodes naming torch, without a fake "torch" module in sys.modules.


class FakeGlobal:
    def __init__(self, module: str, name: str):
        self.module, self.name = module, name

    def __call__(self, *args):  # pickle only accepts callables as REDUCE targets
        raise AssertionError("never called")


class FakeStorage:
    def __init__(self, flat: np.ndarray, storage_type: str):
        self.flat, self.storage_type = flat, storage_type


_STORAGE_TYPES = {"f8": "DoubleStorage", "f4": "FloatStorage", "f2": "HalfStorage",
                  "i8": "LongStorage", "i4": "IntStorage", "u1": "ByteStorage"}


class FakeTensor:
    """A tensor record: ``storage`` viewed with (offset, size, stride) in elements."""

    def __init__(self, array=None, *, storage: FakeStorage | None = None, offset=0, size=None,
                 stride=None, bf16=False, parameter=False):
        if storage is None:
            a = np.ascontiguousarray(array)
            if bf16:  # bfloat16 is the top half of a float32
                storage = FakeStorage((a.astype("<f4").view("<u4") >> 16).astype("<u2").ravel(),
                                      "BFloat16Storage")
            else:
                storage = FakeStorage(a.ravel(), _STORAGE_TYPES[a.dtype.str[1:]])
            size = a.shape if size is None else size
        self.storage, self.offset, self.size = storage, offset, tuple(size)
        if stride is None:
            stride = [int(np.prod(self.size[i + 1:])) for i in range(len(self.size))]
        self.stride, self.parameter = tuple(stride), parameter

    def __reduce__(self):
        args = (self.storage, self.offset, self.size, self.stride, False,
                collections.OrderedDict())
        rebuilt = (FakeGlobal("torch._utils", "_rebuild_tensor_v2"), args)
        if self.parameter:
            return (FakeGlobal("torch._utils", "_rebuild_parameter"),
                    (_Reduced(*rebuilt), True, collections.OrderedDict()))
        return rebuilt


class _Reduced:
    def __init__(self, func, args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


class _TorchPickler(pickle._Pickler):
    def __init__(self, fh):
        super().__init__(fh, protocol=2)
        self.storages: dict[int, tuple[str, FakeStorage]] = {}

    def save(self, obj, save_persistent_id=True):
        if isinstance(obj, FakeGlobal):
            self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())
            return
        super().save(obj, save_persistent_id)

    def persistent_id(self, obj):
        if not isinstance(obj, FakeStorage):
            return None
        key = self.storages.setdefault(id(obj), (str(len(self.storages)), obj))[0]
        return ("storage", FakeGlobal("torch", obj.storage_type), key, "cpu", obj.flat.size)


def write_fake_pt(path, obj, *, prefix="archive", compress=False, raw_pickle=None,
                  byteorder="little"):
    """Write ``obj`` (containing FakeTensors) in torch's zip layout; returns path."""
    buf = io.BytesIO()
    pickler = _TorchPickler(buf)
    pickler.dump(obj)
    data = buf.getvalue() if raw_pickle is None else raw_pickle
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=mode) as zf:
        zf.writestr(f"{prefix}/data.pkl", data)
        if byteorder is not None:
            zf.writestr(f"{prefix}/byteorder", byteorder)
        for key, storage in pickler.storages.values():
            flat = storage.flat
            if byteorder == "big":
                flat = flat.astype(flat.dtype.newbyteorder(">"))
            zf.writestr(f"{prefix}/data/{key}", flat.tobytes())
        zf.writestr(f"{prefix}/version", "3\n")
    return path


def is_memory_mapped(a: np.ndarray) -> bool:
    """Whether ``a`` views a memory map (through slices, views and as_strided wrappers)."""
    while a is not None:
        if isinstance(a, (np.memmap, mmap.mmap)):
            return True
        a = getattr(a, "base", None)
    return False


class Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"echo pwned > {self.marker}",))


# ---------------------------------------------------------------------------------------------
# hand-built files


def test_fake_pt_roundtrip_dtypes(tmp_path):
    rng = np.random.default_rng(0)
    f16 = rng.standard_normal((2, 3, 4)).astype(np.float16)
    f32 = rng.standard_normal((5,)).astype(np.float32)
    f64 = rng.standard_normal((2, 2))
    i64 = np.arange(6, dtype=np.int64).reshape(2, 3)
    p = write_fake_pt(tmp_path / "a.pt", {"h": FakeTensor(f16), "f": FakeTensor(f32),
                                          "d": FakeTensor(f64), "i": FakeTensor(i64),
                                          "nested": [FakeTensor(f32), (1, "x")]})
    out = load_torch_file(p)
    for key, ref in [("h", f16), ("f", f32), ("d", f64), ("i", i64)]:
        assert out[key].dtype == ref.dtype
        np.testing.assert_array_equal(out[key], ref)
        assert is_memory_mapped(out[key])
        assert not out[key].flags.writeable
    np.testing.assert_array_equal(out["nested"][0], f32)
    assert out["nested"][1] == (1, "x")


def test_bfloat16_becomes_float32(tmp_path):
    vals = np.array([1.0, -2.5, 3.140625, 0.0, 2.0 ** 100], dtype=np.float32)  # exact in bf16
    out = load_torch_file(write_fake_pt(tmp_path / "b.pt", FakeTensor(vals, bf16=True)))
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, vals)


def test_strided_views_and_shared_storage(tmp_path):
    base = np.arange(24, dtype=np.float32)
    storage = FakeStorage(base, "FloatStorage")
    # a transposed [4, 6] view and a column starting at element 1, sharing one storage
    t = FakeTensor(storage=storage, size=(6, 4), stride=(1, 6))
    col = FakeTensor(storage=storage, offset=1, size=(4,), stride=(6,))
    out = load_torch_file(write_fake_pt(tmp_path / "s.pt", {"t": t, "col": col}))
    np.testing.assert_array_equal(out["t"], base.reshape(4, 6).T)
    np.testing.assert_array_equal(out["col"], base.reshape(4, 6)[:, 1])
    with zipfile.ZipFile(tmp_path / "s.pt") as zf:
        assert len([n for n in zf.namelist() if "/data/" in n]) == 1


def test_parameter_and_other_prefix(tmp_path):
    x = np.ones((3,), np.float32)
    out = load_torch_file(write_fake_pt(tmp_path / "p.pt", {"w": FakeTensor(x, parameter=True)},
                                        prefix="my_model"))
    np.testing.assert_array_equal(out["w"], x)


def test_compressed_members_are_read(tmp_path):
    x = np.arange(10, dtype=np.float32)
    out = load_torch_file(write_fake_pt(tmp_path / "c.pt", FakeTensor(x), compress=True))
    np.testing.assert_array_equal(out, x)
    assert not is_memory_mapped(out)


def test_big_endian_file(tmp_path):
    x = np.arange(6, dtype=np.float32).reshape(2, 3)
    out = load_torch_file(write_fake_pt(tmp_path / "be.pt", FakeTensor(x), byteorder="big"))
    np.testing.assert_array_equal(out, x)
    assert out.dtype.isnative


def test_missing_byteorder_means_little(tmp_path):
    x = np.arange(3, dtype=np.float64)
    np.testing.assert_array_equal(
        load_torch_file(write_fake_pt(tmp_path / "o.pt", FakeTensor(x), byteorder=None)), x)


def test_tensor_reaching_past_storage_is_refused(tmp_path):
    storage = FakeStorage(np.zeros(4, np.float32), "FloatStorage")
    p = write_fake_pt(tmp_path / "oob.pt", FakeTensor(storage=storage, size=(3, 3), stride=(3, 1)))
    with pytest.raises(InputError, match=r"oob\.pt: tensor of size \[3, 3\] reaches element 8"):
        load_torch_file(p)


def test_storage_shorter_than_numel_is_refused(tmp_path):
    p = write_fake_pt(tmp_path / "short.pt", FakeTensor(np.zeros(4, np.float32)))
    # rewrite the archive with a truncated storage member
    with zipfile.ZipFile(p) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    members["archive/data/0"] = members["archive/data/0"][:8]
    with zipfile.ZipFile(p, "w") as zf:
        for n, b in members.items():
            zf.writestr(n, b)
    with pytest.raises(InputError, match=r"short\.pt: storage 'archive/data/0' has 8 bytes"):
        load_torch_file(p)


def test_missing_storage_member(tmp_path):
    p = tmp_path / "nostorage.pt"
    buf = io.BytesIO()
    _TorchPickler(buf).dump(FakeTensor(np.zeros(2, np.float32)))
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("archive/data.pkl", buf.getvalue())
    with pytest.raises(InputError, match=r"nostorage\.pt: storage 'archive/data/0' is missing"):
        load_torch_file(p)


def test_not_a_torch_zip(tmp_path):
    p = tmp_path / "other.pt"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("readme.txt", "hi")
    with pytest.raises(InputError, match=r"other\.pt: zip file has no data\.pkl"):
        load_torch_file(p)


def test_corrupt_and_legacy_and_missing(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04 this is not really a zip")
    with pytest.raises(InputError, match=r"bad\.pt: corrupt torch file"):
        load_torch_file(bad)
    legacy = tmp_path / "legacy.pt"
    legacy.write_bytes(pickle.dumps({"a": 1}, protocol=2))
    with pytest.raises(InputError, match=r"legacy\.pt: legacy torch serialization not supported; "
                                         r"re-save with torch\.save\(\.\.\., "
                                         r"_use_new_zipfile_serialization=True\)"):
        load_torch_file(legacy)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"hello")
    with pytest.raises(InputError, match=r"junk\.pt: not a torch file"):
        load_torch_file(junk)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty\.pt: file is empty"):
        load_torch_file(empty)
    with pytest.raises(InputError, match=r"nope\.pt: file not found"):
        load_torch_file(tmp_path / "nope.pt")


def test_truncated_pickle(tmp_path):
    data = pickle.dumps({"a": [1, 2, 3], "b": "text"}, protocol=2)
    p = write_fake_pt(tmp_path / "trunc.pt", None, raw_pickle=data[:-4])
    with pytest.raises(InputError, match=r"trunc\.pt: corrupt or unreadable pickle"):
        load_torch_file(p)


# ---------------------------------------------------------------------------------------------
# malicious pickles


def test_malicious_pickle_in_pt_zip(tmp_path):
    marker = tmp_path / "marker"
    payload = pickle.dumps({"features": Evil(marker)}, protocol=2)
    p = write_fake_pt(tmp_path / "evil.pt", None, raw_pickle=payload)
    with pytest.raises(InputError, match=r"evil\.pt: refusing to load 'posix\.system' from pickle"):
        load_torch_file(p)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [0, 2, pickle.HIGHEST_PROTOCOL])
def test_malicious_plain_pickle(tmp_path, protocol):
    marker = tmp_path / "marker"
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps([1, Evil(marker)], protocol=protocol))
    for allowed in ({}, torch_globals(str(p)), numpy_globals()):
        with p.open("rb") as fh, pytest.raises(InputError, match=r"evil\.pkl: refusing to load "
                                                                 r"'posix\.system'"):
            restricted_load(fh, allowed, p)
    assert not marker.exists()


def test_python2_builtin_names_are_refused_too(tmp_path):
    # "__builtin__" is how a Python 2 pickle names builtins; the compat mapping must not
    # open a back door.
    data = b"c__builtin__\neval\n(S'1+1'\ntR."
    with pytest.raises(InputError, match=r"x\.pkl: refusing to load '__builtin__\.eval'"):
        restricted_load(io.BytesIO(data), {}, "x.pkl")


def test_persistent_ids_refused_without_handler():
    data = b"\x80\x02X\x01\x00\x00\x00aQ."
    with pytest.raises(InputError, match=r"x\.pkl: pickle uses persistent ids"):
        restricted_load(io.BytesIO(data), {}, "x.pkl")


def test_allowlist_substitutes():
    class Substitute:
        def __init__(self, *args):
            self.args = args

    data = b"cchumpy.ch\nCh\n(I1\nI2\ntR."
    out = restricted_load(io.BytesIO(data), {("chumpy.ch", "Ch"): Substitute}, "m.pkl")
    assert isinstance(out, Substitute) and out.args == (1, 2)


def test_numpy_globals_rebuild_arrays():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    for proto in (2, pickle.HIGHEST_PROTOCOL):
        out = restricted_load(io.BytesIO(pickle.dumps({"a": a, "s": np.float64(2.5)}, proto)),
                              numpy_globals(), "n.pkl")
        np.testing.assert_array_equal(out["a"], a)
        assert out["s"] == 2.5


def test_numpy_dtype_substitute_always_copies():
    before = np.dtype("f8").byteorder
    # np.dtype('f8', False, False) then BUILD with a big-endian state: on the shared builtin
    # dtype this would corrupt numpy for the whole process.
    state = (3, ">", None, None, None, -1, -1, 0)
    data = pickle.dumps(state, protocol=2)[2:-1]  # the state tuple's opcodes only
    payload = (b"\x80\x02cnumpy\ndtype\nX\x02\x00\x00\x00f8\x89\x89\x87R" + data + b"b.")
    out = restricted_load(io.BytesIO(payload), numpy_globals(), "d.pkl")
    assert out.byteorder == ">"
    assert np.dtype("f8").byteorder == before


# ---------------------------------------------------------------------------------------------
# files written by real torch


def test_real_torch_file(tmp_path):
    torch = pytest.importorskip("torch")
    t16 = torch.randn(2, 3, 4).to(torch.float16)
    tbf = torch.tensor([1.0, -2.5, 3.140625], dtype=torch.bfloat16)
    t32 = torch.randn(4, 5)
    tagged = torch.zeros(2)
    tagged.note = "attr"  # saved through _rebuild_from_type_v2
    obj = {"features": t16, "bf": tbf, "t": t32.t(), "col": t32[:, 2],
           "param": torch.nn.Parameter(torch.ones(3)), "i": torch.arange(5),
           "tagged": tagged, "dtype": torch.float32, "meta": {"fps": 8, "name": "x"}}
    p = tmp_path / "real.pt"
    torch.save(obj, p)
    out = load_torch_file(p)
    np.testing.assert_array_equal(out["features"], t16.numpy())
    assert out["features"].dtype == np.float16 and is_memory_mapped(out["features"])
    np.testing.assert_array_equal(out["bf"], tbf.float().numpy())
    np.testing.assert_array_equal(out["t"], t32.t().numpy())
    np.testing.assert_array_equal(out["col"], t32[:, 2].numpy())
    np.testing.assert_array_equal(out["param"], np.ones(3, np.float32))
    np.testing.assert_array_equal(out["i"], np.arange(5))
    np.testing.assert_array_equal(out["tagged"], np.zeros(2, np.float32))
    assert out["dtype"] == "float32"
    assert out["meta"] == {"fps": 8, "name": "x"}


def test_real_torch_legacy_format_refused(tmp_path):
    torch = pytest.importorskip("torch")
    p = tmp_path / "old.pt"
    torch.save(torch.ones(3), p, _use_new_zipfile_serialization=False)
    with pytest.raises(InputError, match=r"old\.pt: legacy torch serialization not supported"):
        load_torch_file(p)


def test_real_torch_module_object_refused(tmp_path):
    torch = pytest.importorskip("torch")
    p = tmp_path / "module.pt"
    torch.save(torch.nn.Linear(2, 2), p)  # a whole nn.Module: arbitrary classes
    with pytest.raises(InputError, match=r"module\.pt: refusing to load 'torch\.nn\.modules"):
        load_torch_file(p)


# ---------------------------------------------------------------------------------------------
# issue 13: resource bombs and one-line errors

import pickletools  # noqa: E402
import types  # noqa: E402
import warnings  # noqa: E402
import zlib  # noqa: E402

from hostile_files import deflate_bomb, load_capped, raw_zip  # noqa: E402

from md_classic.errors import reading  # noqa: E402
from md_classic.io.safe_pickle import check_memo_indices  # noqa: E402

# PROTO 2, NONE, LONG_BINPUT 2**28 - 1, STOP: 9 bytes that make the C unpickler size its
# memo for 2**28 entries (4 GB).
MEMO_BOMB = b"\x80\x02N" + b"r" + struct.pack("<I", 2 ** 28 - 1) + b"."


def _pt_with_pickle(path, data: bytes):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", data)
        zf.writestr("archive/byteorder", "little")
    return path


def test_memo_bomb_is_nine_bytes():
    assert len(MEMO_BOMB) == 9
    ops = [op.name for op, _, _ in pickletools.genops(MEMO_BOMB)]
    assert ops == ["PROTO", "NONE", "LONG_BINPUT", "STOP"]


@pytest.mark.parametrize("func", ["md_classic.io.safe_pickle.load_torch_file",
                                  "md_classic.io.features.load_features"])
def test_memo_bomb_in_pt_refused_within_memory_cap(tmp_path, func):
    p = _pt_with_pickle(tmp_path / "memo.pt", MEMO_BOMB)
    outcome, rss_mb = load_capped(func, str(p))
    assert outcome.startswith(f"REFUSED {p}: corrupt or hostile pickle: memo index 268435455 "
                              "but only 1 memo entries stored"), outcome
    assert rss_mb < 400, rss_mb  # nothing near the 4 GB memo was touched


def test_memo_index_bound_in_process(tmp_path):
    # beyond the number of memo stores: refused before the unpickler runs
    data = b"\x80\x02N" + b"r" + struct.pack("<I", 1000) + b"."
    with pytest.raises(InputError, match=r"x\.pt: corrupt or hostile pickle: memo index 1000"):
        load_torch_file(_pt_with_pickle(tmp_path / "x.pt", data))
    # every stock pickler numbers its memo entries 0, 1, 2 ...: accepted at every protocol
    obj = {"a": [1.5, "s", (2, 3)], "b": ["s", "t"] * 3, "c": {"k": b"bytes"}}
    obj["d"] = obj["a"]  # shared: written once, fetched from the memo
    for protocol in range(6):
        for dumps in (pickle.dumps, lambda o, protocol: pickle._dumps(o, protocol=protocol)):
            data = dumps(obj, protocol=protocol)
            check_memo_indices(data, "x")
            assert restricted_load(io.BytesIO(data), numpy_globals(), "x") == obj


def test_malformed_opcode_stream_is_one_line(tmp_path):
    for data in (b"\x80\x02\xff.", b"\x80\x02B\xff\xff\xff\x7f", b"\x80\x02]"):
        with pytest.raises(InputError, match=r"m\.pt: corrupt or unreadable pickle"):
            load_torch_file(_pt_with_pickle(tmp_path / "m.pt", data))


def _bomb_pt(path, shape, *, store_numel=None):
    """A .pt whose one float32 storage is a deflate bomb: zeros filling ``shape``."""
    numel = int(np.prod(shape))
    storage = FakeStorage(types.SimpleNamespace(size=store_numel or numel), "FloatStorage")
    buf = io.BytesIO()
    _TorchPickler(buf).dump(FakeTensor(storage=storage, size=shape))
    data, crc = deflate_bomb(4 * numel)
    return raw_zip(path, [("archive/data.pkl", 0, buf.getvalue(), 0, 0),
                          ("archive/byteorder", 0, b"little", 0, 0),
                          ("archive/data/0", 8, data, crc, 4 * numel)])


@pytest.mark.parametrize("func", ["md_classic.io.safe_pickle.load_torch_file",
                                  "md_classic.io.features.load_features"])
def test_deflate_bomb_pt_refused_within_memory_cap(tmp_path, func):
    shape = (32, 16, 1024, 1024)  # 2 GB of float32 zeros in about 2 MB
    p = _bomb_pt(tmp_path / "bomb.pt", shape)
    assert os.path.getsize(p) < 3 * 2 ** 20
    outcome, rss_mb = load_capped(func, str(p))
    assert outcome.startswith(f"REFUSED {p}: archive member 'archive/data/0' would inflate"), \
        outcome
    assert "decompression bomb" in outcome and rss_mb < 400, (outcome, rss_mb)


def test_compressed_storage_is_read_only_as_far_as_the_pickle_claims(tmp_path):
    # a legitimate compressed member (ratio well under the bound) whose storage claims fewer
    # elements than the member holds: only the claimed prefix is used
    x = np.random.default_rng(0).standard_normal(1000).astype(np.float32)
    p = write_fake_pt(tmp_path / "c.pt", FakeTensor(x), compress=True)
    np.testing.assert_array_equal(load_torch_file(p), x)


def test_member_claiming_more_compressed_bytes_than_the_file(tmp_path):
    x = np.arange(50, dtype=np.float32)
    buf = io.BytesIO()
    _TorchPickler(buf).dump(FakeTensor(x))
    c = zlib.compressobj(6, zlib.DEFLATED, -15)
    deflated = c.compress(x.tobytes()) + c.flush()
    p = raw_zip(tmp_path / "c.pt", [("archive/data.pkl", 0, buf.getvalue(), 0, 0),
                                    ("archive/data/0", 8, deflated, zlib.crc32(x.tobytes()),
                                     x.nbytes, 2 ** 30)])
    with pytest.raises(InputError, match=r"c\.pt: archive member 'archive/data/0' claims "
                                         r"1073741824 compressed bytes, beyond the"):
        load_torch_file(p)


@pytest.mark.parametrize("size, stride", [
    ((20000, 16, 64, 64), (0, 0, 0, 0)),  # 4 GB posing as a 594-byte file
    ((20000, 4), (0, 1)),  # every frame the same 4 values
    ((3, 3), (1, 1)),  # rows overlapping by two elements
    ((4, 4), (2, 1)),
])
def test_overlapping_strides_are_refused(tmp_path, size, stride):
    storage = FakeStorage(np.ones(16, np.float32), "FloatStorage")
    p = write_fake_pt(tmp_path / "s.pt", FakeTensor(storage=storage, size=size, stride=stride))
    assert os.path.getsize(p) < 1000
    with pytest.raises(InputError, match=r"s\.pt: tensor of size .* has overlapping strides"):
        load_torch_file(p)


def test_strided_but_distinct_layouts_are_accepted(tmp_path):
    base = np.arange(48, dtype=np.float32)
    storage = FakeStorage(base, "FloatStorage")
    tensors = {"every_other": FakeTensor(storage=storage, size=(4, 6), stride=(12, 2)),
               "permuted": FakeTensor(storage=storage, size=(4, 3, 4), stride=(1, 16, 4)),
               "broadcast_len1": FakeTensor(storage=storage, size=(1, 48), stride=(0, 1)),
               "empty": FakeTensor(storage=storage, size=(0, 5), stride=(0, 0))}
    out = load_torch_file(write_fake_pt(tmp_path / "v.pt", tensors))
    np.testing.assert_array_equal(out["every_other"], base.reshape(4, 12)[:, ::2])
    np.testing.assert_array_equal(out["permuted"], base.reshape(3, 4, 4).transpose(2, 0, 1))
    np.testing.assert_array_equal(out["broadcast_len1"], base[None])
    assert out["empty"].shape == (0, 5)


def test_numpy_reconstruct_only_builds_empty_arrays():
    r = numpy_globals()[("numpy.core.multiarray", "_reconstruct")]
    assert r(np.ndarray, (0,), b"b").shape == (0,)
    # _reconstruct(ndarray, (10**6,), b'b') would allocate an array the pickle does not back
    data = (b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nJ\x40\x42\x0f\x00"
            b"\x85C\x01b\x87R.")
    with pytest.raises(InputError, match=r"p: corrupt or unreadable pickle: UnpicklingError: "
                                         r"unexpected numpy array record"):
        restricted_load(io.BytesIO(data), numpy_globals(), "p")


@pytest.mark.parametrize("exc, message", [
    (OSError(5, "Input/output error"), "cannot read file: Input/output error"),
    (FileNotFoundError(2, "No such file or directory"), "file not found"),
    (IsADirectoryError(21, "Is a directory"), "is a directory, expected a file"),
    (RecursionError("deep"), r"file is nested too deeply to read \(corrupt or hostile\)"),
    (MemoryError(), r"file is too large to read into memory \(corrupt\?\)"),
    (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), r"file is not UTF-8 text \(bad byte at offset 0\)"),
    (json.JSONDecodeError("Expecting value", "x", 0), r"file is not valid JSON \(Expecting value"),
    (OverflowError("too big"), r"corrupt or unreadable file \(OverflowError: too big\)"),
    (ValueError("bad value"), r"corrupt or unreadable file \(ValueError: bad value\)"),
    (zipfile.BadZipFile("File is not a zip file"), r"corrupt or unreadable file \(BadZipFile: File is not a zip file\)"),
    (pickle.UnpicklingError("bad opcode"), r"corrupt or unreadable file \(UnpicklingError: bad opcode\)"),
    (struct.error("unpack requires a buffer"), r"corrupt or unreadable file \(error: unpack requires a buffer\)"),
    (EOFError(), r"corrupt or unreadable file \(EOFError\)"),
])
def test_reading_turns_read_failures_into_one_input_error(exc, message):
    """One reader of every file kind (md_classic.errors.reading): each failure is one line."""
    with pytest.raises(InputError, match=r"^some/file\.bin: " + message) as info:
        with reading("some/file.bin"):
            raise exc
    assert info.value.path == "some/file.bin" and "\n" not in str(info.value)
    with pytest.raises(InputError, match=r"^f: kept as is$"):  # InputError passes through
        with reading("g"):
            raise InputError("f", "kept as is")
    with pytest.raises(KeyboardInterrupt):  # not a read failure
        with reading("g"):
            raise KeyboardInterrupt


def test_reading_names_the_kind_of_file_and_its_malformed_structure():
    with pytest.raises(InputError, match=r"^c\.json: cannot read camera file: Permission denied$"):
        with reading("c.json", "camera file"):
            raise PermissionError(13, "Permission denied")
    # a reader's own "malformed" types win over the generic binary failures (OverflowError)
    with pytest.raises(InputError, match=r"^m\.obj: malformed mesh file \(OverflowError: big\)$"):
        with reading("m.obj", "mesh file", malformed=(OverflowError,)):
            raise OverflowError("big")
    with pytest.raises(InputError, match=r"^g\.gltf: malformed glTF file \(KeyError: 'nodes'\)$"):
        with reading("g.gltf", "glTF file", malformed=(KeyError,)):
            raise KeyError("nodes")
    with pytest.raises(KeyError):  # not named malformed here: a bug, not the file's fault
        with reading("g.gltf", "glTF file"):
            raise KeyError("nodes")


def test_deeply_nested_pickle_is_one_line(tmp_path):
    # a list nested 200 000 deep (EMPTY_LIST x n, APPEND x n-1): built without recursion,
    # and refused as features in one line, without a RecursionError from any later step
    n = 200_000
    data = b"\x80\x02" + b"]" * n + b"a" * (n - 1) + b"."
    p = _pt_with_pickle(tmp_path / "d.pt", data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from md_classic.io.features import load_features
        with pytest.raises(InputError, match=r"d\.pt: the file holds a list; expected a tensor"):
            load_features(p)
