"""Loading the video-diffusion feature dump that drives the fit.

The torch pipeline saves one feature map per video frame as a tensor ``[L, A, h, w]``:
L frames, A feature channels, an h x w grid. This module reads that array from .npy, .npz,
.safetensors or .pt files, memory-mapped where the format allows, and checks it thoroughly
so that a wrong file fails here with one clear message rather than deep inside the fit.
"""
from __future__ import annotations

import os
import struct
import zipfile

import numpy as np

from md_classic.errors import InputError, require_file
from md_classic.io._archive import BoundedZip, check_claim, read_npy_header, read_npz_member
from md_classic.errors import reading, require_regular_file
from md_classic.io.safe_pickle import load_torch_file
from md_classic.io.safetensors import load_safetensors

SUPPORTED_EXTENSIONS = (".npy", ".npz", ".safetensors", ".pt", ".pth")
LAYOUT = "[L, A, h, w] (frames, feature channels, height, width)"

# Bytes of features examined at a time by the NaN/inf scan: bounds the temporary arrays
# regardless of how large a memory-mapped file is.
_SCAN_BYTES = 64 * 2**20


def _pick(path: str, keys: list[str], what: str) -> str:
    """Choose the features array among ``keys``: the one named 'features', or the only one."""
    if "features" in keys:
        return "features"
    if len(keys) == 1:
        return keys[0]
    listed = ", ".join(repr(k) for k in keys) if keys else "none"
    raise InputError(path, f"no 'features' {what} and not exactly one array in the file "
                           f"(found: {listed})")


def _load_npy(path: str, mmap: bool) -> np.ndarray:
    # np.load treats anything without the .npy magic as a pickle, and trusts the header's
    # shape: read the header here and check its claim against the file size first.
    try:
        with open(path, "rb") as fh:
            shape, fortran, dtype = read_npy_header(fh, path, "the .npy")
            offset = fh.tell()
            if dtype.hasobject:
                raise InputError(path, "the .npy holds Python objects, not a numeric array")
            size = os.fstat(fh.fileno()).st_size
            nbytes = check_claim(path, "the .npy", shape, dtype, size - offset)
            order = "F" if fortran else "C"
            if mmap and nbytes > 0:
                return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape,
                                 order=order)
            data = np.fromfile(fh, dtype=dtype, count=nbytes // max(1, dtype.itemsize))
            return data.reshape(shape, order=order)
    except InputError as e:
        if e.problem.startswith("the .npy holds"):
            raise
        problem = e.problem.removeprefix("corrupt or unreadable file ")
        raise InputError(path, f"corrupt or unreadable .npy file: {problem}") from None
    except (OSError, ValueError, EOFError, struct.error, MemoryError) as e:
        raise InputError(path, f"corrupt or unreadable .npy file: {e}") from None


def _load_npz(path: str, mmap: bool) -> np.ndarray:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise InputError(path, f"corrupt or unreadable .npz file: {e}") from None
    # Only the chosen member is read: others (however large they claim to be) are not touched.
    with zf:
        bz = BoundedZip(path, zf)
        try:
            with reading(path):
                members = {n[:-4]: zf.getinfo(n) for n in zf.namelist() if n.endswith(".npy")}
                key = _pick(path, list(members), "array")
                got = read_npz_member(bz, members[key], f"npz member '{key}'", mmap=mmap)
            if not isinstance(got, np.ndarray):
                raise InputError(path, "the .npz holds Python objects, not a numeric array")
            return got
        except InputError as e:
            if e.problem.startswith(("the .npz holds", "no 'features'")):
                raise
            problem = e.problem.removeprefix("corrupt or unreadable file ")
            raise InputError(path, f"corrupt or unreadable .npz file: {problem}") from None
        finally:
            bz.close()


def _load_safetensors(path: str, mmap: bool) -> np.ndarray:
    tensors = load_safetensors(path, mmap=mmap)
    return tensors[_pick(path, list(tensors), "tensor")]


def _load_pt(path: str) -> np.ndarray:
    obj = load_torch_file(path)
    if isinstance(obj, np.ndarray):
        return obj
    if isinstance(obj, dict):
        if "features" in obj:
            if not isinstance(obj["features"], np.ndarray):
                raise InputError(path, f"'features' holds a {type(obj['features']).__name__}, "
                                       "not a tensor")
            return obj["features"]
        tensors = [k for k, v in obj.items() if isinstance(v, np.ndarray)]
        if len(tensors) == 1:
            return obj[tensors[0]]
        listed = ", ".join(repr(k) for k in obj) or "none"
        raise InputError(path, f"no 'features' key and not exactly one tensor in the file "
                               f"(keys: {listed})")
    raise InputError(path, f"the file holds a {type(obj).__name__}; expected a tensor or a dict "
                           "with a 'features' tensor")


def _check_values(path: str, x: np.ndarray, target: np.dtype) -> None:
    """Refuse NaN/inf, values beyond ``target``'s range, and a constant video; x [L, A, h, w].

    Scans in chunks of about ``_SCAN_BYTES`` so the temporaries stay small however large a
    memory-mapped file is; no numpy warning is emitted. Constant means every pixel of every
    frame holds the same feature vector (e.g. all zeros): nothing to match.
    """
    limit = float(np.finfo(target).max) if x.dtype.itemsize > target.itemsize else None
    frame_bytes = max(1, x[0].nbytes)
    step = max(1, _SCAN_BYTES // frame_bytes)
    first = np.asarray(x[0, :, 0, 0])[None, :, None, None]  # [1, A, 1, 1]
    constant = True
    with np.errstate(all="ignore"):
        for start in range(0, x.shape[0], step):
            block = np.asarray(x[start:start + step])
            ok = np.isfinite(block).reshape(block.shape[0], -1).all(axis=1)
            if not ok.all():
                raise InputError(path, f"features contain NaN or inf (first in frame "
                                       f"{start + int(np.argmin(ok))})")
            if limit is not None:
                big = (np.abs(block) > limit).reshape(block.shape[0], -1).any(axis=1)
                if big.any():
                    f = int(np.argmax(big))
                    value = float(np.abs(block[f]).max())
                    raise InputError(path, f"features hold values out of {target} range "
                                           f"(|x| up to {value:.3g} in frame {start + f}; "
                                           f"{target} holds at most {limit:.3g})")
            if constant:
                constant = not np.any(block != first)
    if constant:
        what = "all zero" if not np.any(first) else "constant"
        raise InputError(path, f"features are {what}: every pixel of every frame holds the same "
                               "feature vector, so there is nothing to match")


def load_features(path: str | os.PathLike, *, n_frames: int | None = None,
                  mmap: bool = True) -> np.ndarray:
    """Load a feature video as ``[L, A, h, w]`` float16 or float32.

    path: .npy, .npz (array 'features' or the single array), .safetensors (tensor 'features'
          or the single tensor), or .pt/.pth (a tensor, or a dict with a 'features' tensor or
          exactly one tensor). A leading batch axis of 1, ``[1, L, A, h, w]``, is dropped.
    n_frames: if given, the number of frames L must equal it.
    mmap: memory-map the data where the format allows (npy, uncompressed npz, safetensors,
          pt); otherwise read it into memory.

    float64 input is converted to float32; bfloat16 arrives as float32. Refused, each with
    one InputError naming the file: headers claiming more data than the file holds,
    decompression bombs, NaN/inf, values out of float32 range, a single channel (A = 1), and
    constant (e.g. all-zero) features.
    """
    path, ext = require_file(path, "features", SUPPORTED_EXTENSIONS)
    require_regular_file(path)
    with reading(path):
        return _load_checked(path, ext, n_frames, mmap)


def _load_checked(path: str, ext: str, n_frames: int | None, mmap: bool) -> np.ndarray:
    if ext == ".npy":
        x = _load_npy(path, mmap)
    elif ext == ".npz":
        x = _load_npz(path, mmap)
    elif ext == ".safetensors":
        x = _load_safetensors(path, mmap)
    else:
        x = _load_pt(path)  # torch storages are always mapped: copy them out if asked
        if not mmap:
            x = np.array(x)

    if x.ndim == 5 and x.shape[0] == 1:
        x = x[0]
    if x.ndim != 4:
        raise InputError(path, f"features have shape {tuple(x.shape)}; expected {LAYOUT}")
    if 0 in x.shape:
        raise InputError(path, f"features have shape {tuple(x.shape)} with an empty dimension; "
                               f"expected {LAYOUT}")
    if x.dtype.kind != "f":
        raise InputError(path, f"features have dtype {x.dtype}; expected a floating-point "
                               "type (float16 or float32)")
    if n_frames is not None and x.shape[0] != n_frames:
        hint = ""
        other = [i for i in range(1, 4) if x.shape[i] == n_frames]
        if other:
            hint = f"; axis {other[0]} has length {n_frames}, so the array may be transposed"
        raise InputError(path, f"features have {x.shape[0]} frames (shape {tuple(x.shape)} read "
                               f"as {LAYOUT}) but {n_frames} were expected: the layout does "
                               f"not match{hint}")
    if x.shape[1] == 1:
        raise InputError(path, f"features have a single channel (shape {tuple(x.shape)} read as "
                               f"{LAYOUT}); matching needs feature vectors, A >= 2")
    target = np.dtype(np.float16 if x.dtype == np.float16 else np.float32)
    # Values are checked before any conversion: a float64 1e300 is out of float32 range,
    # not "inf" after an overflow warning.
    _check_values(path, x, target)
    if x.dtype != target:
        x = x.astype(target)
    if not x.dtype.isnative:
        x = x.astype(x.dtype.newbyteorder("="))
    return x


def normalize_features(frame: np.ndarray) -> np.ndarray:
    """One frame's features [A, h, w] -> [h, w, A] float32, each pixel's vector unit length.

    Like torch's ``F.normalize`` (divide by ``max(norm, 1e-12)``): all-zero vectors stay zero.
    """
    f = np.moveaxis(np.asarray(frame, dtype=np.float32), 0, -1)
    norm = np.sqrt(np.einsum("hwa,hwa->hw", f, f))[..., None]
    # An explicit C-order output: dividing the transposed view would keep its [A, h, w]
    # memory layout, making every later per-pixel access strided.
    out = np.empty(f.shape, dtype=np.float32)
    return np.divide(f, np.maximum(norm, np.float32(1e-12)), out=out)


def select_reference_frame(L: int, reference_frame: int) -> int:
    """Validate a reference-frame index against ``L`` frames; returns it in ``0..L-1``.

    Negative indices count from the end, as in Python.
    """
    if isinstance(reference_frame, bool) or not isinstance(reference_frame, (int, np.integer)):
        raise InputError(None, f"reference frame must be an integer, got {reference_frame!r}")
    r = int(reference_frame)
    if not -L <= r < L:
        raise InputError(None, f"reference frame {r} is out of range for {L} frames "
                               f"(valid: 0..{L - 1})")
    return r % L


def reference_frame_from_metadata(features) -> int | None:
    """The reference frame recorded in a feature file's metadata (``md-classic features`` writes
    it into safetensors), or None: not a path, not safetensors, or no such entry."""
    if not isinstance(features, (str, os.PathLike)) or \
            not os.fspath(features).lower().endswith(".safetensors") or not os.path.isfile(features):
        return None
    from md_classic.io.safetensors import load_safetensors_metadata

    value = load_safetensors_metadata(features).get("reference_frame")
    try:
        return None if value is None else int(value)
    except ValueError:
        raise InputError(features, f"metadata reference_frame {value!r} is not an integer") from None
