"""Restricted unpickling, and reading torch ``.pt`` files without torch.

A pickle can call any importable function while it loads, so a downloaded pickle is code.
:class:`RestrictedUnpickler` resolves globals only through an explicit allowlist; any other
global is refused with an :class:`~md_classic.errors.InputError` before it is imported.

:func:`load_torch_file` reads torch's zip serialization (``torch.save`` since 1.6)::

    <prefix>/data.pkl        pickle of the saved object (protocol 2)
    <prefix>/data/<key>      raw bytes of each storage, stored uncompressed
    <prefix>/byteorder       "little" or "big" (absent in old files: little)

Tensors appear in the pickle as ``torch._utils._rebuild_tensor_v2(storage, offset, size,
stride, requires_grad, backward_hooks[, metadata])``; storages as persistent ids
``('storage', storage_type, key, location, numel)`` where ``storage_type`` is a typed-storage
class such as ``torch.FloatStorage`` (torch 2.x still writes these for tensors) or
``torch.storage.UntypedStorage`` (raw bytes, for a saved bare storage). Each tensor becomes a
read-only numpy array that views a memory map of the file, so large feature dumps are not
read into memory; bfloat16 (which numpy lacks) is widened to float32.
"""
from __future__ import annotations

import _compat_pickle
import collections
import io
import os
import pickle
import pickletools
import zipfile
from typing import Any, BinaryIO, Callable, Mapping

import numpy as np

from md_classic.errors import InputError
from md_classic.io._archive import BoundedZip, read_exactly
from md_classic.errors import reading

Allowlist = Mapping[tuple[str, str], Any]


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves globals only from ``allowed``.

    allowed: ``{(module, name): object}``; the object is what the pickle gets for that global
             (the real callable, or a safe substitute).
    path: the file being read, for error messages.
    persistent_load: optional handler for persistent ids (torch storages).
    """

    def __init__(self, file: BinaryIO, allowed: Allowlist, path: str | os.PathLike | None,
                 persistent_load: Callable[[Any], Any] | None = None, **kwargs):
        super().__init__(file, **kwargs)
        self._allowed = allowed
        self._path = path
        self._persistent = persistent_load

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key in self._allowed:
            return self._allowed[key]
        # Python 2 pickles (e.g. SMPL model files) name globals by their Python 2 modules;
        # map them the way the stock unpickler would so one allowlist serves both.
        mapped = _compat_pickle.NAME_MAPPING.get(key)
        if mapped is None and module in _compat_pickle.IMPORT_MAPPING:
            mapped = (_compat_pickle.IMPORT_MAPPING[module], name)
        if mapped is not None and mapped in self._allowed:
            return self._allowed[mapped]
        raise InputError(self._path, f"refusing to load '{module}.{name}' from pickle")

    def persistent_load(self, pid: Any) -> Any:
        if self._persistent is None:
            raise InputError(self._path, "pickle uses persistent ids, which this file type "
                                         "does not allow")
        return self._persistent(pid)


# Memo-storing opcodes. The pickler numbers memo entries 0, 1, 2 ... in the order it stores
# them, so no real pickle uses an index beyond the number of stores it makes.
_MEMO_PUT_OPS = frozenset(("PUT", "BINPUT", "LONG_BINPUT"))


def check_memo_indices(data: bytes, path: str | os.PathLike | None) -> None:
    """Refuse a pickle whose memo indices exceed its number of memo stores (before loading).

    The C unpickler sizes its memo table by the largest index it is given: the 9-byte pickle
    ``PROTO 2, NONE, LONG_BINPUT 2**28-1, STOP`` would make it allocate 4 GB. Scanning the
    opcode stream first (pickletools, no objects are built) bounds the memo by the opcode
    count, i.e. by the size of the pickle. Malformed opcodes are reported here too.
    """
    stores = 0
    largest = -1
    for opcode, arg, _pos in pickletools.genops(data):
        if opcode.name in _MEMO_PUT_OPS:
            stores += 1
            largest = max(largest, arg)
        elif opcode.name == "MEMOIZE":
            stores += 1
    if largest >= stores:
        raise InputError(path, f"corrupt or hostile pickle: memo index {largest} but only "
                               f"{stores} memo entries stored")


def restricted_load(fileobj: BinaryIO, allowed: Allowlist, path: str | os.PathLike | None,
                    *, persistent_load: Callable[[Any], Any] | None = None,
                    encoding: str = "ASCII", errors: str = "strict") -> Any:
    """Unpickle ``fileobj`` resolving globals only from ``allowed``.

    encoding/errors: as for :func:`pickle.load` (use ``encoding="latin1"`` for Python 2
    pickles holding numpy arrays). The whole stream is read and its opcodes checked first
    (:func:`check_memo_indices`), so memory stays bounded by a small multiple of its size.
    Any failure, refused global or corrupt data, is raised as one InputError naming ``path``.
    """
    with reading(path):
        data = fileobj.read()
    try:
        check_memo_indices(data, path)
    except InputError:
        raise
    except Exception as e:  # pickletools reports malformed opcodes as ValueError
        raise InputError(path, f"corrupt or unreadable pickle: {type(e).__name__}: "
                               f"{str(e)[:200]}") from None
    unpickler = RestrictedUnpickler(io.BytesIO(data), allowed, path, persistent_load,
                                    encoding=encoding, errors=errors)
    try:
        return unpickler.load()
    except InputError:
        raise
    except RecursionError:
        raise InputError(path, "pickle is nested too deeply to load") from None
    except MemoryError:
        raise InputError(path, "pickle is too large to load into memory") from None
    except Exception as e:  # a malformed pickle can raise nearly anything
        raise InputError(path, f"corrupt or unreadable pickle: {type(e).__name__}: "
                               f"{str(e)[:200]}") from None


def _fresh_dtype(obj: Any, align: bool = False, copy: bool = True) -> np.dtype:
    """``np.dtype`` that always copies.

    Pickled dtypes are rebuilt as ``np.dtype(spec, align, copy)`` followed by ``__setstate__``;
    with ``copy=False`` a crafted pickle could rewrite numpy's shared builtin dtypes.
    """
    return np.dtype(obj, bool(align), True)


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    """``_codecs.encode`` limited to latin-1: how protocol-2 pickles from Python 3 store bytes.

    The real function accepts any codec name; only the one pickle uses is let through.
    """
    if not isinstance(text, str) or encoding.lower().replace("-", "") not in ("latin1",
                                                                                "iso88591"):
        raise pickle.UnpicklingError(f"unexpected _codecs.encode({encoding!r}) in pickle")
    return text.encode("latin-1")


def _empty_reconstructor(real: Callable[..., Any]) -> Callable[..., Any]:
    """numpy's ``_reconstruct(ndarray, shape, typecode)`` limited to the empty shape.

    numpy pickles an array as ``_reconstruct(ndarray, (0,), b'b')`` followed by BUILD with its
    data; any other shape would allocate an array whose size the pickle data does not back.
    """
    def reconstruct(subtype, shape, typecode):
        if subtype is not np.ndarray or tuple(shape) != (0,):
            raise pickle.UnpicklingError(f"unexpected numpy array record "
                                         f"_reconstruct({subtype!r:.40}, {shape!r:.40})")
        return real(subtype, (0,), typecode)
    return reconstruct


def numpy_globals() -> dict[tuple[str, str], Any]:
    """Allowlist entries that let a pickle rebuild plain numpy arrays and scalars.

    Covers both the numpy 1.x (``numpy.core``) and 2.x (``numpy._core``) spellings; the
    reconstructors are taken from numpy's own ``__reduce__`` so they match this numpy. Also
    admits ``_codecs.encode`` for latin-1 only, which protocol 2 uses for bytes objects.
    """
    reconstruct = _empty_reconstructor(np.empty(0).__reduce__()[0])
    scalar = np.float64(0).__reduce__()[0]
    frombuffer = np.ones(1).__reduce_ex__(5)[0]  # what protocol 5 uses for array data
    out: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray,
                                       ("numpy", "dtype"): _fresh_dtype,
                                       ("_codecs", "encode"): _latin1_encode}
    for core in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(core, "_reconstruct")] = reconstruct
        out[(core, "scalar")] = scalar
    for numeric in ("numpy.core.numeric", "numpy._core.numeric"):
        out[(numeric, "_frombuffer")] = frombuffer
    return out


# ---------------------------------------------------------------------------------------------
# torch files

_TORCH_STORAGE_DTYPES = {
    "DoubleStorage": np.dtype("f8"),
    "FloatStorage": np.dtype("f4"),
    "HalfStorage": np.dtype("f2"),
    "BFloat16Storage": np.dtype("u2"),  # raw bits; widened to float32 after rebuilding
    "LongStorage": np.dtype("i8"),
    "IntStorage": np.dtype("i4"),
    "ShortStorage": np.dtype("i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
    "ComplexFloatStorage": np.dtype("c8"),
    "ComplexDoubleStorage": np.dtype("c16"),
}

# torch dtype objects (e.g. a saved ``torch.float32``) load as their names: immutable strings,
# so a crafted pickle cannot BUILD onto shared numpy dtype objects through them.
_TORCH_DTYPE_NAMES = ("float64", "double", "float32", "float", "float16", "half", "bfloat16",
                      "int64", "long", "int32", "int", "int16", "short", "int8", "uint8",
                      "bool", "complex64", "complex128")

_LEGACY_MESSAGE = ("legacy torch serialization not supported; re-save with "
                   "torch.save(..., _use_new_zipfile_serialization=True)")


class _StorageType:
    """Stand-in for a torch storage class global (``torch.FloatStorage`` ...)."""

    def __init__(self, name: str, dtype: np.dtype | None):
        self.name = name
        self.dtype = dtype  # None: untyped (bytes)
        self.bfloat16 = name == "BFloat16Storage"

    def __repr__(self) -> str:
        return f"<torch.{self.name} stand-in>"


class _TensorType:
    """Stand-in for ``torch.Tensor`` / ``torch.nn.Parameter`` in ``_rebuild_from_type_v2``."""


class _Storage:
    """A storage rebuilt from the zip: a flat read-only array of its dtype.

    data: [numel] array (a view of the file's memory map when the member is uncompressed).
    """

    def __init__(self, data: np.ndarray, bfloat16: bool):
        self.data = data
        self.bfloat16 = bfloat16


class _TorchZipReader:
    """Resolves storage persistent ids against one torch zip archive."""

    def __init__(self, path: str, bz: BoundedZip, prefix: str, byteorder: str):
        self.path = path
        self.bz = bz
        self.zf = bz.zf
        self.prefix = prefix
        self.byteorder = byteorder
        self._file_map: np.memmap | None = None
        self._cache: dict[str, _Storage] = {}

    def _whole_file(self) -> np.memmap:
        # One map of the whole file; every stored member is a slice of it, so thousands of
        # tensors do not each hold their own mapping.
        if self._file_map is None:
            self._file_map = np.memmap(self.path, dtype=np.uint8, mode="r")
        return self._file_map

    def _member_bytes(self, info: zipfile.ZipInfo, nbytes: int) -> np.ndarray:
        """The first ``nbytes`` of a storage member (checked: nbytes <= its size)."""
        with reading(self.path):
            start = self.bz.stored_offset(info)
            if start is not None:
                return self._whole_file()[start:start + nbytes]
            # Compressed (re-zipped by some tool): cannot be mapped. BoundedZip refuses
            # members inflating beyond its ratio bound; only the bytes the storage claims
            # are inflated.
            with self.bz.open(info) as fh:
                data = read_exactly(fh, nbytes, self.path, f"storage {info.filename!r}")
            return np.frombuffer(data, dtype=np.uint8)

    def persistent_load(self, pid: Any) -> _Storage:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise InputError(self.path, f"unexpected persistent id in torch pickle: {pid!r:.80}")
        _, storage_type, key, _location, numel = pid
        if not isinstance(storage_type, _StorageType):
            raise InputError(self.path, f"unexpected storage type {storage_type!r:.80}")
        if not isinstance(key, str) or not isinstance(numel, int) or numel < 0:
            raise InputError(self.path, f"malformed storage id {pid!r:.80}")
        if key in self._cache:
            return self._cache[key]
        dtype = storage_type.dtype or np.dtype("u1")
        dtype = dtype.newbyteorder("<" if self.byteorder == "little" else ">")
        name = f"{self.prefix}data/{key}"
        try:
            info = self.zf.getinfo(name)
        except KeyError:
            raise InputError(self.path, f"storage {name!r} is missing from the archive") from None
        nbytes = numel * dtype.itemsize
        if info.file_size < nbytes:
            raise InputError(self.path, f"storage {name!r} has {info.file_size} bytes, "
                                        f"expected {nbytes}")
        raw = self._member_bytes(info, nbytes) if nbytes else np.empty(0, np.uint8)
        data = raw.view(dtype)
        if not dtype.isnative:
            data = data.astype(dtype.newbyteorder("="))  # rare big-endian files: one copy
        storage = _Storage(data, storage_type.bfloat16)
        self._cache[key] = storage
        return storage


def _bfloat16_to_float32(bits: np.ndarray) -> np.ndarray:
    """uint16 bfloat16 bit patterns [...] -> float32 [...] (bfloat16 is float32's top half)."""
    return (bits.astype(np.uint32) << 16).view(np.float32)


def _int_tuple(x: Any) -> tuple[int, ...] | None:
    if isinstance(x, (tuple, list)) and all(isinstance(v, int) and not isinstance(v, bool)
                                            for v in x):
        return tuple(x)
    return None


def _non_overlapping(size: tuple[int, ...], stride: tuple[int, ...]) -> bool:
    """Whether strides (in elements) map distinct indices to distinct storage elements.

    Sufficient test: ordered by stride, each dimension's stride exceeds the furthest offset
    the smaller-stride dimensions reach. Contiguous, transposed, permuted and sliced
    (step > 1) tensors pass; any stride 0 on a dimension longer than 1 fails. A tensor that
    passes has at most as many elements as its storage.
    """
    reach = 0
    for s, n in sorted((s, n) for n, s in zip(size, stride) if n > 1):
        if s <= reach:
            return False
        reach += (n - 1) * s
    return True


def _make_rebuilders(path: str):
    def rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False,
                          backward_hooks=None, metadata=None):
        size_t, stride_t = _int_tuple(size), _int_tuple(stride)
        if not isinstance(storage, _Storage) or size_t is None or stride_t is None \
                or len(size_t) != len(stride_t) or not isinstance(storage_offset, int):
            raise InputError(path, "malformed tensor record in torch pickle")
        if storage_offset < 0 or any(s < 0 for s in size_t) or any(s < 0 for s in stride_t):
            raise InputError(path, "negative tensor offset, size or stride in torch pickle")
        if 0 not in size_t and not _non_overlapping(size_t, stride_t):
            # Several indices naming one element (stride 0: an expanded/broadcast tensor)
            # would let a few bytes of storage pose as an arbitrarily large array.
            raise InputError(path, f"tensor of size {list(size_t)} has overlapping strides "
                                   f"{list(stride_t)} (an expanded or broadcast tensor?); "
                                   "save it with .contiguous()")
        data = storage.data
        # as_strided does no bounds checking: make sure every element lies in the storage,
        # or a crafted file could read arbitrary memory.
        if 0 not in size_t:
            last = storage_offset + sum((n - 1) * s for n, s in zip(size_t, stride_t))
            if last >= data.shape[0]:
                raise InputError(path, f"tensor of size {list(size_t)} reaches element {last} "
                                       f"of a storage with {data.shape[0]} elements")
            base = data[storage_offset:]
        else:
            base = data[:0]
        item = data.dtype.itemsize
        arr = np.lib.stride_tricks.as_strided(base, shape=size_t,
                                              strides=tuple(s * item for s in stride_t),
                                              writeable=False)
        if storage.bfloat16:
            arr = _bfloat16_to_float32(arr)
        return arr

    def rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
        if not isinstance(data, np.ndarray):
            raise InputError(path, "malformed parameter record in torch pickle")
        return data

    def rebuild_from_type_v2(func, new_type, args, state=None):
        # Tensors carrying Python attributes are saved this way; keep the array, drop the
        # attributes. Only plain tensor rebuilding is allowed as ``func``.
        if func is not rebuild_tensor_v2 or not isinstance(new_type, _TensorType) \
                or not isinstance(args, tuple):
            raise InputError(path, "unsupported tensor subclass record in torch pickle")
        return func(*args)

    return rebuild_tensor_v2, rebuild_parameter, rebuild_from_type_v2


def torch_globals(path: str) -> dict[tuple[str, str], Any]:
    """The allowlist for a torch pickle: tensor rebuilders, storage classes, dtypes."""
    rebuild_tensor, rebuild_parameter, rebuild_from_type = _make_rebuilders(path)
    allowed: dict[tuple[str, str], Any] = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2"): rebuild_tensor,
        ("torch._utils", "_rebuild_parameter"): rebuild_parameter,
        ("torch._utils", "_rebuild_parameter_with_state"): rebuild_parameter,
        ("torch._tensor", "_rebuild_from_type_v2"): rebuild_from_type,
        ("torch", "Tensor"): _TensorType(),
        ("torch._tensor", "Tensor"): _TensorType(),
        ("torch.nn.parameter", "Parameter"): _TensorType(),
        ("torch", "UntypedStorage"): _StorageType("UntypedStorage", None),
        ("torch.storage", "UntypedStorage"): _StorageType("UntypedStorage", None),
    }
    for name, dtype in _TORCH_STORAGE_DTYPES.items():
        allowed[("torch", name)] = _StorageType(name, dtype)
    for name in _TORCH_DTYPE_NAMES:
        allowed[("torch", name)] = name
    return allowed


def _find_data_pkl(path: str, names: list[str]) -> str:
    candidates = [n for n in names
                  if n == "data.pkl" or (n.count("/") == 1 and n.endswith("/data.pkl"))]
    if not candidates:
        if any(n.endswith("constants.pkl") for n in names):
            raise InputError(path, "this is a TorchScript archive (torch.jit.save), not a "
                                   "torch.save file")
        raise InputError(path, "zip file has no data.pkl; not a torch.save file")
    if len(candidates) > 1:
        raise InputError(path, f"zip file has several data.pkl records: {candidates}")
    return candidates[0]


def load_torch_file(path: str | os.PathLike) -> Any:
    """Load a ``torch.save`` file (zip format) without torch; tensors become numpy arrays.

    Returns the saved object with every tensor replaced by a read-only array (views of a
    memory map of the file where the storage is stored uncompressed; bfloat16 -> float32)
    and torch dtype objects replaced by their names (``torch.float32`` -> ``"float32"``).
    Anything else in the pickle beyond plain containers and tensors is refused.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "file not found")
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as e:
        raise InputError(path, f"cannot read file: {e.strerror or e}") from None
    if not head.startswith(b"PK"):
        if head[:1] == b"\x80":  # a bare pickle: torch's pre-1.6 format
            raise InputError(path, _LEGACY_MESSAGE)
        if len(head) == 0:
            raise InputError(path, "file is empty")
        raise InputError(path, "not a torch file (neither a zip archive nor a pickle)")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise InputError(path, f"corrupt torch file (bad zip archive): {e}") from None
    with zf:
        bz = BoundedZip(path, zf)
        try:
            with reading(path):
                names = zf.namelist()
                pkl_name = _find_data_pkl(path, names)
                prefix = pkl_name[: -len("data.pkl")]
                byteorder = "little"
                if f"{prefix}byteorder" in names:
                    with bz.open(zf.getinfo(f"{prefix}byteorder")) as fh:
                        byteorder = fh.read(16).decode("ascii", "replace").strip()
                    if byteorder not in ("little", "big"):
                        raise InputError(path, f"unknown byteorder record {byteorder!r}")
                with bz.open(zf.getinfo(pkl_name)) as fh:
                    pickle_bytes = fh.read()
            reader = _TorchZipReader(path, bz, prefix, byteorder)
            return restricted_load(io.BytesIO(pickle_bytes), torch_globals(path), path,
                                   persistent_load=reader.persistent_load)
        finally:
            bz.close()
