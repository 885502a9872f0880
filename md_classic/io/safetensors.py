"""A dependency-free reader (and writer) for the safetensors format.

Layout: an 8-byte little-endian unsigned header length ``n``, ``n`` bytes of UTF-8 JSON, then
the data. The JSON maps each tensor name to ``{"dtype", "shape", "data_offsets": [begin,
end]}`` with offsets relative to the start of the data; an optional ``"__metadata__"`` entry
maps strings to strings. Tensors are row-major and little-endian.
"""
from __future__ import annotations

import json
import math
import os
from typing import Mapping

import numpy as np

from md_classic.errors import InputError
from md_classic.errors import reading

_DTYPES = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "BF16": np.dtype("<u2"),  # raw bits; widened to float32 on load (numpy has no bfloat16)
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_NAMES = {dt: name for name, dt in _DTYPES.items() if name != "BF16"}

# The reference implementation refuses headers above 100 MB; a larger length is corruption.
_MAX_HEADER = 100_000_000


def _parse_header(path: str, header_bytes: bytes) -> dict:
    try:
        header = json.loads(header_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"corrupt safetensors header (not valid JSON): {e}") from None
    except RecursionError:
        # A real header is two levels deep; the C JSON parser gives up cleanly on deep input.
        raise InputError(path, "corrupt safetensors header (JSON nested too deeply)") from None
    if not isinstance(header, dict):
        raise InputError(path, "corrupt safetensors header (not a JSON object)")
    return header


def _checked_entry(path: str, name: str, entry: object, data_size: int):
    """Validate one header entry -> (dtype code, shape tuple, begin, end)."""
    if not isinstance(entry, dict) or not {"dtype", "shape", "data_offsets"} <= entry.keys():
        raise InputError(path, f"corrupt safetensors header: entry {name!r} lacks "
                               "dtype/shape/data_offsets")
    code, shape, offsets = entry["dtype"], entry["shape"], entry["data_offsets"]
    if code not in _DTYPES:
        raise InputError(path, f"tensor {name!r} has unsupported dtype {code!r} "
                               f"(supported: {', '.join(_DTYPES)})")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool)
                                              and d >= 0 for d in shape):
        raise InputError(path, f"corrupt safetensors header: tensor {name!r} has bad shape "
                               f"{shape!r}")
    if not (isinstance(offsets, list) and len(offsets) == 2
            and all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)):
        raise InputError(path, f"corrupt safetensors header: tensor {name!r} has bad "
                               f"data_offsets {offsets!r}")
    nonzero = math.prod(d for d in shape if d)
    if nonzero > 2 ** 62:
        raise InputError(path, f"corrupt safetensors header: tensor {name!r} has shape "
                               f"{shape}, more elements than any file can hold")
    begin, end = offsets
    if not 0 <= begin <= end <= data_size:
        raise InputError(path, f"corrupt safetensors file: tensor {name!r} data_offsets "
                               f"[{begin}, {end}] lie outside the {data_size} data bytes "
                               "(truncated?)")
    expected = math.prod(shape) * _DTYPES[code].itemsize
    if end - begin != expected:
        raise InputError(path, f"corrupt safetensors header: tensor {name!r} of shape {shape} "
                               f"and dtype {code} needs {expected} bytes, data_offsets give "
                               f"{end - begin}")
    return code, tuple(shape), begin, end


def _refuse_overlaps(path: str, entries: list) -> None:
    """Refuse tensors whose byte ranges overlap (one file region read as two tensors).

    entries: (name, code, shape, begin, end). The reference writer packs tensors back to back;
    empty tensors occupy no bytes and cannot overlap.
    """
    spans = sorted((begin, end, name) for name, _, _, begin, end in entries if end > begin)
    for (b0, e0, n0), (b1, e1, n1) in zip(spans, spans[1:]):
        if b1 < e0:
            raise InputError(path, f"corrupt safetensors header: tensors {n0!r} [{b0}, {e0}] and "
                                   f"{n1!r} [{b1}, {e1}] overlap")


def load_safetensors(path: str | os.PathLike, *, mmap: bool = True) -> dict[str, np.ndarray]:
    """Read every tensor of a safetensors file.

    Returns ``{name: array}`` in header order; arrays are read-only views of one memory map
    of the file (``mmap=False``: in-memory copies). BF16 tensors are widened to float32
    copies. Raises InputError naming the file for a missing, truncated or corrupt file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "file not found")
    with reading(path):
        return _load(path, mmap)


def _load(path: str, mmap: bool) -> dict[str, np.ndarray]:
    try:
        file_size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head8 = fh.read(8)
            if len(head8) < 8:
                raise InputError(path, "corrupt safetensors file: shorter than its 8-byte "
                                       "header length")
            n = int.from_bytes(head8, "little")
            if n > _MAX_HEADER or 8 + n > file_size:
                raise InputError(path, f"corrupt safetensors file: header length {n} does not "
                                       f"fit the {file_size}-byte file")
            header_bytes = fh.read(n)
    except OSError as e:
        raise InputError(path, f"cannot read file: {e.strerror or e}") from None
    header = _parse_header(path, header_bytes)
    data_start = 8 + n
    data_size = file_size - data_start
    entries = []
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        entries.append((name, *_checked_entry(path, name, entry, data_size)))
    _refuse_overlaps(path, entries)
    out: dict[str, np.ndarray] = {}
    if not entries:
        return out
    whole: np.ndarray | None = None
    if data_size > 0:
        try:
            whole = (np.memmap(path, dtype=np.uint8, mode="r") if mmap
                     else np.fromfile(path, dtype=np.uint8))
        except (OSError, ValueError) as e:
            raise InputError(path, f"cannot read file: {e}") from None
    for name, code, shape, begin, end in entries:
        dtype = _DTYPES[code]
        if end == begin:
            arr = np.zeros(shape, dtype)
        else:
            arr = whole[data_start + begin:data_start + end].view(dtype).reshape(shape)
        if code == "BF16":
            arr = (arr.astype(np.uint32) << 16).view(np.float32)
        elif mmap:
            arr.flags.writeable = False
        out[name] = arr
    return out


def save_safetensors(path: str | os.PathLike, tensors: Mapping[str, np.ndarray],
                     metadata: Mapping[str, str] | None = None) -> None:
    """Write ``tensors`` ({name: array}) as a safetensors file (F64/F32/F16/int/bool dtypes)."""
    header: dict[str, object] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    arrays = []
    offset = 0
    for name, arr in tensors.items():
        a = np.asarray(arr)
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder not in "|" else a.dtype
        if dt not in _NAMES:
            raise ValueError(f"safetensors: unsupported dtype {a.dtype} for {name!r}")
        a = np.ascontiguousarray(a, dtype=dt)
        header[name] = {"dtype": _NAMES[dt], "shape": list(a.shape),
                        "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
        arrays.append(a)
    blob = json.dumps(header, separators=(",", ":")).encode("utf-8")
    # Pad the header with spaces so the data starts 8-byte aligned, as the reference writer does.
    blob += b" " * (-(8 + len(blob)) % 8)
    with open(path, "wb") as fh:
        fh.write(len(blob).to_bytes(8, "little"))
        fh.write(blob)
        for a in arrays:
            fh.write(a.tobytes())


def load_safetensors_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The ``__metadata__`` string map of a safetensors file ({} if it has none); reads the
    header only. Raises InputError naming the file for a corrupt header."""
    path = os.fspath(path)
    try:
        file_size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head8 = fh.read(8)
            n = int.from_bytes(head8, "little") if len(head8) == 8 else -1
            if n < 0 or n > _MAX_HEADER or 8 + n > file_size:
                raise InputError(path, "corrupt safetensors file: bad header length")
            header = _parse_header(path, fh.read(n))
    except OSError as e:
        raise InputError(path, f"cannot read file: {e.strerror or e}") from None
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise InputError(path, "corrupt safetensors header: __metadata__ must map strings to strings")
    return dict(meta)
