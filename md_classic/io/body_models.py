"""Readers for the official SMPL, SMAL and FLAME model files, without chumpy or scipy pickles.

The model files are licence-restricted; md_classic never ships them, it only reads the files a
user downloaded. They are Python-2-era pickles (read with ``encoding="latin1"``) holding a dict
of numpy arrays plus two foreign object types:

* ``chumpy.ch.Ch`` (``shapedirs``, sometimes others). Chumpy's ``__getstate__`` is the instance
  ``__dict__`` minus two weak dicts, so the state is ``{'x': ndarray, '_dirty_vars': set(),
  '_itr': None, '_make_dense': False, '_make_sparse': False, '_depends_on_deps': {}, ...}``; a
  plain ``Ch`` keeps its value in ``'x'``. Derived expressions (``chumpy.reordering.Select``,
  ``chumpy.ch_ops.add`` ...) keep their operands under their term names (``'a'``, ``'b'``,
  ``'idxs'`` ...). The pickle rebuilds them with NEWOBJ (protocol 2) or
  ``copy_reg._reconstructor`` (protocol 0/1) followed by BUILD.
* ``scipy.sparse`` matrices (``J_regressor``): plain objects whose state is their ``__dict__``:
  ``data``, ``indices``, ``indptr`` and the shape (``_shape``; very old scipy: ``shape``), under
  the module ``scipy.sparse.csc`` (scipy < 1.8) or ``scipy.sparse._csc`` (scipy >= 1.8).

Neither package is imported while unpickling: :func:`body_model_globals` maps those classes to
inert stand-ins whose ``__setstate__`` only records the state, and numpy arrays are rebuilt
through :func:`~md_classic.io.safe_pickle.numpy_globals`. Every other global is refused with an
:class:`~md_classic.errors.InputError` before it is imported. After loading, the stand-ins are
turned into numpy arrays (chumpy) or a validated ``scipy.sparse.csr_array`` (sparse).

``.npz`` models (the same keys as arrays) are read member by member without ``allow_pickle``;
a member that holds a pickled object (e.g. ``np.savez`` of a dict with a sparse
``J_regressor``) goes through the same restricted unpickler.
"""
from __future__ import annotations

import collections
import contextvars
import io
import math
import os
import pickle
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np

from md_classic.errors import InputError, require_file
from md_classic.io._archive import BoundedZip, read_npz_member
from md_classic.errors import reading, require_regular_file
from md_classic.io.safe_pickle import numpy_globals, restricted_load

KINDS = ("smpl", "smal", "flame")

# FLAME's shapedirs hold 300 identity components followed by 100 expression components.
FLAME_SHAPE_COMPONENTS = 300

SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)

# The 33 SMAL joints, labelled as in SMALify's joint catalogue (spine, the four legs from hip
# to paw, neck, tail, jaw). The 35-joint SMALify model adds the two ear bases.
SMAL_JOINT_NAMES = (
    tuple(f"body_{i}" for i in range(7))
    + tuple(f"upper_right_{i}" for i in range(4))
    + tuple(f"upper_left_{i}" for i in range(4))
    + ("neck_lower", "neck_upper")
    + tuple(f"lower_right_{i}" for i in range(4))
    + tuple(f"lower_left_{i}" for i in range(4))
    + tuple(f"tail_{i}" for i in range(7))
    + ("jaw",)
)
SMAL_EAR_JOINT_NAMES = ("left_ear", "right_ear")

# FLAME's pose vector is [global, neck, jaw, left eye, right eye], one joint each.
FLAME_JOINT_NAMES = ("root", "neck", "jaw", "left_eye", "right_eye")

_REQUIRED_KEYS = ("v_template", "f", "weights", "kintree_table", "J_regressor", "shapedirs",
                  "posedirs")

# Chumpy expressions deep enough to exceed this are not model files.
_MAX_CH_DEPTH = 64
# SMPL's largest dense array (300-component shapedirs) has 6.2e6 elements.
_MAX_DENSE_ELEMENTS = 10 ** 8
# Arrays computed while reading one file (chumpy expressions, densified sparse matrices,
# dtype conversions) may take at most 2 x the file size plus this: what the file stores,
# converted to float64, with room to spare; a broadcast that blows up 256 KB into gigabytes
# is refused before it is computed.
_COMPUTE_SLACK = 64 * 2 ** 20
# Skinning weights of a vertex must sum to one within this (as md_classic.models.lbs).
_WEIGHT_SUM_TOL = 1e-2


@dataclass(eq=False)
class BodyModelData:
    """A parsed SMPL / SMAL / FLAME model (N vertices, J joints).

    v_template: [N, 3] float64 mean-shape template.
    faces: [F, 3] int64 triangle vertex indices.
    weights: [N, J] float64 skinning weights.
    parents: [J] int64 parent joint of each joint, -1 for the root; ``parents[j] < j``.
    J_regressor: [J, N] float64, an ndarray, or a ``scipy.sparse.csr_array`` when the file
                 stores it sparse (use ``J_regressor @ v`` or :func:`regress_joints`).
    shapedirs: [N, 3, S] float64 identity shape basis (FLAME: the first 300 components).
    exprdirs: [N, 3, E] float64 expression basis (FLAME only, else None).
    posedirs: [N, 3, 9 * (J - 1)] float64 pose-corrective basis (features: R_j - I, j >= 1).
    kind: "smpl", "smal" or "flame".
    joint_names: J labels.
    sym_verts: optional array from the file's ``sym_verts`` key (SMAL), else None.
    path: the file read.
    """

    v_template: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    J_regressor: Any
    shapedirs: np.ndarray
    exprdirs: np.ndarray | None
    posedirs: np.ndarray
    kind: str
    joint_names: tuple[str, ...]
    sym_verts: np.ndarray | None = None
    path: str | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.parents.shape[0])

    @property
    def n_shape(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def n_expression(self) -> int:
        return 0 if self.exprdirs is None else int(self.exprdirs.shape[2])


# ---------------------------------------------------------------------------------------------
# inert stand-ins for the foreign classes


class _Captured:
    """An object of a foreign class rebuilt as inert data: which class, and its pickled state.

    Subclasses (one per allowed global) set ``module``, ``name`` and ``family`` ("chumpy" or
    "sparse"). Nothing of the real class runs; ``__setstate__`` only stores the state.
    """

    module = ""
    name = ""
    family = ""

    def __new__(cls, *args, **kwargs):
        # NEWOBJ calls cls.__new__(cls, *args); REDUCE would call cls(*args).
        obj = object.__new__(cls)
        obj.args = args
        obj.state = None
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.state = state

    @property
    def qualname(self) -> str:
        return f"{self.module}.{self.name}"

    def __repr__(self) -> str:
        return f"<pickled {self.qualname}>"


def _captured_class(module: str, name: str, family: str) -> type:
    return type(f"Captured_{name}", (_Captured,),
                {"module": module, "name": name, "family": family})


# Chumpy classes we can evaluate with numpy, and the operation each performs.
_CHUMPY_OPS = {
    ("chumpy.ch", "Ch"): "value",
    ("chumpy.reordering", "Select"): "select",
    ("chumpy.reordering", "Reshape"): "reshape",
    ("chumpy.reordering", "transpose"): "transpose",
    ("chumpy.ch_ops", "add"): "add",
    ("chumpy.ch_ops", "subtract"): "subtract",
    ("chumpy.ch_ops", "multiply"): "multiply",
    ("chumpy.ch_ops", "divide"): "divide",
    ("chumpy.ch_ops", "negative"): "negative",
}

# scipy moved the sparse classes to private modules in 1.8 (the old ones remain as shims);
# files written by either carry the module that was current at the time.
_SPARSE_GLOBALS = [(f"scipy.sparse.{prefix}{fmt}", f"{fmt}_{kind}")
                   for prefix in ("", "_") for fmt in ("csc", "csr", "coo")
                   for kind in ("matrix", "array")]

_CAPTURED_CLASSES: dict[tuple[str, str], type] = {}
for _key in _CHUMPY_OPS:
    _CAPTURED_CLASSES[_key] = _captured_class(*_key, "chumpy")
for _key in _SPARSE_GLOBALS:
    _CAPTURED_CLASSES[_key] = _captured_class(*_key, "sparse")
del _key


class _ObjectBase:
    """What ``builtins.object`` resolves to: only usable as the base in ``_reconstructor``."""

    # No instance dict: a crafted BUILD cannot attach state to this shared object.
    __slots__ = ()

    def __repr__(self) -> str:
        return "<object stand-in>"


_OBJECT = _ObjectBase()


class _Reconstructor:
    """``copyreg._reconstructor`` limited to creating a stand-in (protocol 0/1 object records).

    The real function calls ``base.__new__(cls, state)`` for any class pair; here ``cls`` must
    be a stand-in and ``base`` the ``object`` stand-in, as pickle writes for plain objects.
    A slotted instance rather than a function, so a crafted BUILD cannot set attributes
    (``__defaults__`` ...) on the shared callable.
    """

    __slots__ = ()

    def __call__(self, cls, base, state):
        if not (isinstance(cls, type) and issubclass(cls, _Captured)) or base is not _OBJECT \
                or state is not None:
            raise pickle.UnpicklingError("unexpected copyreg._reconstructor record")
        return cls.__new__(cls)


_reconstructor = _Reconstructor()


class _EmptyBytes:
    """``bytes`` limited to ``bytes()``: how Python 3 writes an empty bytes object (e.g. the
    data of an empty array) at protocol 2. ``bytes(n)`` would allocate n bytes."""

    __slots__ = ()

    def __call__(self, *args):
        if args:
            raise pickle.UnpicklingError("unexpected bytes(...) record")
        return b""


_empty_bytes = _EmptyBytes()


def body_model_globals() -> dict[tuple[str, str], Any]:
    """The allowlist for body-model pickles.

    numpy array/scalar/dtype reconstruction (:func:`numpy_globals`), inert stand-ins for the
    chumpy classes in ``_CHUMPY_OPS`` and the scipy csc/csr/coo matrix and array classes (old
    and new module paths), ``copyreg._reconstructor`` (stand-ins only) with ``object``,
    ``bytes`` (``bytes()`` only), and the containers ``set``, ``frozenset`` (chumpy's
    ``_dirty_vars``) and ``collections.OrderedDict``.
    Python 2 names (``copy_reg``, ``__builtin__``) resolve to these through the unpickler's
    compatibility mapping.
    """
    allowed = numpy_globals()
    allowed.update(_CAPTURED_CLASSES)
    allowed[("copyreg", "_reconstructor")] = _reconstructor
    allowed[("builtins", "object")] = _OBJECT
    allowed[("builtins", "bytes")] = _empty_bytes
    allowed[("builtins", "set")] = set
    allowed[("builtins", "frozenset")] = frozenset
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    return allowed


# ---------------------------------------------------------------------------------------------
# converting stand-ins to arrays


class _Evaluation:
    """Bookkeeping while one file's stand-ins become arrays: a memory budget and a cache.

    The cache (by object identity: the loaded objects stay alive meanwhile) evaluates a
    chumpy sub-expression shared by many others once, so a pickled DAG cannot take
    exponential time.
    """

    def __init__(self, path: str, file_size: int):
        self.path = path
        self.file_size = file_size
        self.limit = 2 * file_size + _COMPUTE_SLACK
        self.spent = 0
        self.cache: dict[int, np.ndarray] = {}

    def spend(self, key: str, shape: tuple[int, ...], itemsize: int, what: str) -> None:
        """Account for an array about to be computed; refuse it beyond the budget."""
        n = math.prod(shape) * itemsize
        if self.spent + n > self.limit:
            raise InputError(self.path, f"'{key}': {what} would build a {list(shape)} array "
                                        f"({n} bytes), more than a {self.file_size}-byte "
                                        f"model file can describe")
        self.spent += n


_EVALUATION: contextvars.ContextVar[_Evaluation | None] = contextvars.ContextVar(
    "body_model_evaluation", default=None)


def _evaluation(path: str) -> _Evaluation:
    ev = _EVALUATION.get()
    if ev is None or ev.path != path:
        # Direct use outside load_body_model: a budget of its own.
        ev = _Evaluation(path, os.path.getsize(path) if path and os.path.isfile(path) else 0)
    return ev


def _numeric(value: Any, path: str, what: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise InputError(path, f"{what} is not numeric (dtype {arr.dtype})")
    return arr


def _eval_chumpy(obj: _Captured, path: str, key: str, active: set[int]) -> np.ndarray:
    """Value of a pickled chumpy object, computed with numpy (no chumpy code runs).

    Every result's shape is worked out from its operands' shapes and charged to the file's
    budget (:class:`_Evaluation`) before numpy computes it.
    """
    ev = _evaluation(path)
    if id(obj) in ev.cache:
        return ev.cache[id(obj)]
    if id(obj) in active:
        raise InputError(path, f"'{key}': chumpy expression refers to itself")
    if len(active) >= _MAX_CH_DEPTH:
        raise InputError(path, f"'{key}': chumpy expression nested too deeply")
    state = obj.state
    if not isinstance(state, dict):
        raise InputError(path, f"'{key}': {obj.qualname} record has no state dict")
    active.add(id(obj))
    try:
        def term(name: str) -> np.ndarray:
            if name not in state:
                raise InputError(path, f"'{key}': {obj.qualname} record lacks its '{name}' term")
            v = state[name]
            if isinstance(v, _Captured):
                if v.family != "chumpy":
                    raise InputError(path, f"'{key}': unexpected {v.qualname} inside chumpy "
                                           f"expression")
                return _eval_chumpy(v, path, key, active)
            return _numeric(v, path, f"'{key}' (term '{name}' of {obj.qualname})")

        def copy_cost(a: np.ndarray) -> None:
            if not a.flags.c_contiguous:  # ravel / reshape copy a non-contiguous array
                ev.spend(key, a.shape, a.itemsize, obj.qualname)

        def binary(x: str, y: str, op) -> np.ndarray:
            a, b = term(x), term(y)
            shape = np.broadcast_shapes(a.shape, b.shape)
            ev.spend(key, shape, np.result_type(a, b).itemsize, f"{obj.qualname} (broadcasting "
                                                                 f"{list(a.shape)} with "
                                                                 f"{list(b.shape)})")
            return op(a, b)

        op = _CHUMPY_OPS[(obj.module, obj.name)]
        try:
            if op == "value":
                out = term("x")
            elif op == "select":
                a, idxs = term("a"), term("idxs")
                ev.spend(key, idxs.shape, 8 + a.itemsize, obj.qualname)
                copy_cost(a)
                out = a.ravel()[idxs.astype(np.int64, copy=False)]
                shape = state.get("preferred_shape")
                out = out if shape is None else out.reshape(tuple(shape))
            elif op == "reshape":
                a = term("a")
                copy_cost(a)
                out = a.reshape(state["newshape"])
            elif op == "transpose":
                axes = state.get("axes")
                out = np.transpose(term("a"), None if axes is None else tuple(axes))
            elif op == "add":
                out = binary("a", "b", np.add)
            elif op == "subtract":
                out = binary("a", "b", np.subtract)
            elif op == "multiply":
                out = binary("a", "b", np.multiply)
            elif op == "divide":
                out = binary("x1", "x2", np.true_divide)
            elif op == "negative":
                a = term("x")
                ev.spend(key, a.shape, a.itemsize, obj.qualname)
                out = -a
            else:
                raise AssertionError(op)  # every op in _CHUMPY_OPS is handled above
        except InputError:
            raise
        except (ValueError, TypeError, IndexError, KeyError, OverflowError, MemoryError) as e:
            raise InputError(path, f"'{key}': cannot evaluate {obj.qualname}: "
                                   f"{type(e).__name__}: {str(e)[:200]}") from None
        ev.cache[id(obj)] = out
        return out
    finally:
        active.discard(id(obj))


def _int_vector(value: Any, path: str, what: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1 or arr.dtype.kind not in "iu":
        raise InputError(path, f"{what} must be a 1-D integer array, got {arr.dtype} "
                               f"{list(arr.shape)}")
    return arr.astype(np.int64)


def _sparse_from_state(obj: _Captured, path: str, key: str):
    """A pickled scipy sparse matrix -> validated ``scipy.sparse.csr_array`` (float64)."""
    state = obj.state
    if not isinstance(state, dict):
        raise InputError(path, f"'{key}': {obj.qualname} record has no state dict")
    shape = state.get("_shape", state.get("shape"))
    try:
        shape = tuple(int(s) for s in shape)
    except (TypeError, ValueError):
        shape = None
    if shape is None or len(shape) != 2 or min(shape) < 0:
        raise InputError(path, f"'{key}': sparse matrix has no valid 2-D shape")
    if "data" not in state:
        raise InputError(path, f"'{key}': sparse matrix record lacks 'data'")
    data = _numeric(state["data"], path, f"'{key}' data").astype(np.float64).ravel()
    fmt = obj.name[:3]
    # Only after every index is checked is scipy asked to build the matrix (it trusts them).
    import scipy.sparse as sp
    if fmt in ("csc", "csr"):
        for name in ("indices", "indptr"):
            if name not in state:
                raise InputError(path, f"'{key}': sparse matrix record lacks '{name}'")
        indices = _int_vector(state["indices"], path, f"'{key}' indices")
        indptr = _int_vector(state["indptr"], path, f"'{key}' indptr")
        n_major, n_minor = (shape[1], shape[0]) if fmt == "csc" else shape
        if indptr.shape[0] != n_major + 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0) \
                or indptr[-1] != indices.shape[0] or indices.shape[0] != data.shape[0]:
            raise InputError(path, f"'{key}': inconsistent {fmt} index arrays for shape "
                                   f"{list(shape)}")
        if indices.size and (indices.min() < 0 or indices.max() >= n_minor):
            raise InputError(path, f"'{key}': sparse index out of range for shape {list(shape)}")
        cls = sp.csc_array if fmt == "csc" else sp.csr_array
        mat = cls((data, indices, indptr), shape=shape)
    else:  # coo: (row, col) in old scipy, a 'coords' tuple in new
        if "coords" in state:
            coords = state["coords"]
            if not isinstance(coords, (tuple, list)) or len(coords) != 2:
                raise InputError(path, f"'{key}': malformed coo coords")
            row, col = coords
        elif "row" in state and "col" in state:
            row, col = state["row"], state["col"]
        else:
            raise InputError(path, f"'{key}': coo matrix record lacks its coordinates")
        row = _int_vector(row, path, f"'{key}' row")
        col = _int_vector(col, path, f"'{key}' col")
        if not (row.shape == col.shape == data.shape):
            raise InputError(path, f"'{key}': coo arrays differ in length")
        if row.size and (min(row.min(), col.min()) < 0 or row.max() >= shape[0]
                         or col.max() >= shape[1]):
            raise InputError(path, f"'{key}': sparse index out of range for shape {list(shape)}")
        mat = sp.coo_array((data, (row, col)), shape=shape)
    if not np.all(np.isfinite(data)):
        raise InputError(path, f"'{key}' has non-finite values")
    return sp.csr_array(mat)


def _is_sparse(value: Any) -> bool:
    return hasattr(value, "tocsr") and hasattr(value, "nnz")


def _materialize(value: Any, path: str, key: str):
    """A loaded value -> ndarray, or csr_array for a sparse matrix. Stand-ins are evaluated."""
    if isinstance(value, _Captured):
        if value.family == "chumpy":
            return _eval_chumpy(value, path, key, set())
        return _sparse_from_state(value, path, key)
    if isinstance(value, np.ndarray) and value.dtype.hasobject and value.ndim == 0:
        return _materialize(value.item(), path, key)  # npz: an object stored as a 0-d array
    return value


def _dense(value: Any, path: str, key: str, ndim: int) -> np.ndarray:
    v = _materialize(value, path, key)
    ev = _evaluation(path)
    if _is_sparse(v):
        # The declared shape is not bounded by the file size; refuse absurd densifications.
        if v.shape[0] * v.shape[1] > _MAX_DENSE_ELEMENTS:
            raise InputError(path, f"'{key}': sparse matrix of shape {list(v.shape)} is too "
                                   f"large to use as a dense array")
        ev.spend(key, tuple(v.shape), 8, "densifying the sparse matrix")
        v = v.toarray()
    try:
        v = np.asarray(v)
        if v.dtype != np.float64 and v.dtype.kind in "biuf":
            ev.spend(key, v.shape, 8, "conversion to float64")
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"'{key}' is not a numeric array") from None
    if arr.ndim != ndim:
        raise InputError(path, f"'{key}' must be {ndim}-D, got shape {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(path, f"'{key}' has non-finite values")
    return arr


def _text(value: Any) -> str | None:
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    if isinstance(value, bytes):
        value = value.decode("latin-1")
    return value if isinstance(value, str) else None


# ---------------------------------------------------------------------------------------------
# file reading


def _read_pickle(path: str) -> Any:
    size = require_regular_file(path)
    with reading(path), open(path, "rb") as fh:
        data = fh.read(size)  # no more than the file's size, whatever it grows to meanwhile
    # latin1: the official files are Python 2 pickles whose array bytes are str objects.
    return restricted_load(io.BytesIO(data), body_model_globals(), path, encoding="latin1")


def _read_npz(path: str) -> dict[str, Any]:
    """Every ``.npy`` member of a model ``.npz``; object members through the restricted unpickler.

    Each member's header is checked against its (declared, bounded) size before its data is
    read, so a header claiming petabytes or a decompression bomb is refused up front.
    """
    out: dict[str, Any] = {}
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise InputError(path, f"cannot read npz archive: {e}") from None
    with zf, reading(path):
        bz = BoundedZip(path, zf)
        try:
            # One entry per name (the last, as zipfile's getinfo and np.load pick): repeated
            # central-directory entries are not read again.
            for info in {i.filename: i for i in zf.infolist()}.values():
                if not info.filename.endswith(".npy"):
                    continue
                key = info.filename[:-4]
                got = read_npz_member(bz, info, f"npz member '{key}'")
                if isinstance(got, np.ndarray):
                    out[key] = got
                    continue
                shape, pickled = got  # an object array: a pickle follows the header
                arr = restricted_load(io.BytesIO(pickled), body_model_globals(), path,
                                      encoding="latin1")
                if isinstance(arr, np.ndarray) and arr.shape != shape:
                    raise InputError(path, f"npz member '{key}' does not match its header shape")
                out[key] = arr
        finally:
            bz.close()
    return out


def read_model_dict(path: str | os.PathLike) -> dict[str, Any]:
    """The raw key -> value dict of a model ``.pkl`` / ``.npz`` (restricted loading).

    Values are as stored: ndarrays, strings, and for chumpy / sparse objects inert stand-ins
    (turned into arrays by :func:`load_body_model`).
    """
    path, ext = require_file(path, "body model", (".pkl", ".pickle", ".npz"))
    require_regular_file(path)
    obj = _read_npz(path) if ext == ".npz" else _read_pickle(path)
    if not isinstance(obj, dict):
        raise InputError(path, f"expected a dict of model arrays, found {type(obj).__name__}")
    return obj


def _parents_from_kintree(kintree: Any, path: str) -> np.ndarray:
    """kintree_table [2, J] (row 0: parent id, row 1: joint id) -> parents [J], root -1."""
    kt = np.asarray(_materialize(kintree, path, "kintree_table"))
    if kt.ndim != 2 or kt.shape[0] != 2 or kt.shape[1] < 1 or kt.dtype.kind not in "iuf":
        raise InputError(path, f"'kintree_table' must be [2, J], got {kt.dtype} "
                               f"{list(kt.shape)}")
    kt = kt.astype(np.int64)  # the root's parent is stored as 2**32 - 1 (or -1)
    ids = kt[1]
    if len(set(ids.tolist())) != ids.shape[0]:
        raise InputError(path, "'kintree_table' lists a joint id twice")
    column = {int(j): c for c, j in enumerate(ids)}
    parents = np.array([column.get(int(p), -1) for p in kt[0]], dtype=np.int64)
    roots = np.flatnonzero(parents < 0)
    if roots.tolist() != [0]:
        raise InputError(path, f"'kintree_table' must have exactly one root, joint 0 "
                               f"(roots: {roots.tolist()})")
    # LBS evaluates joints in order, so each parent must come before its children.
    bad = np.flatnonzero(parents[1:] >= np.arange(1, parents.shape[0])) + 1
    if bad.size:
        raise InputError(path, f"'kintree_table' is not in parent-before-child order "
                               f"(joint {int(bad[0])} has parent {int(parents[bad[0]])})")
    return parents


def _guess_kind(n_joints: int, path: str) -> str:
    if n_joints == 24:
        return "smpl"
    if n_joints in (33, 35):
        return "smal"
    if n_joints == 5:
        return "flame"
    raise InputError(path, f"cannot tell the model type from {n_joints} joints (SMPL has 24, "
                           f"SMAL 33 or 35, FLAME 5); give the kind explicitly")


def _joint_names(kind: str, n_joints: int) -> tuple[str, ...]:
    if kind == "smpl" and n_joints == len(SMPL_JOINT_NAMES):
        return SMPL_JOINT_NAMES
    if kind == "smal" and n_joints == len(SMAL_JOINT_NAMES):
        return SMAL_JOINT_NAMES
    if kind == "smal" and n_joints == len(SMAL_JOINT_NAMES) + 2:
        return SMAL_JOINT_NAMES + SMAL_EAR_JOINT_NAMES
    if kind == "flame" and n_joints == len(FLAME_JOINT_NAMES):
        return FLAME_JOINT_NAMES
    return tuple(f"joint_{j}" for j in range(n_joints))


def load_body_model(path: str | os.PathLike, kind: str | None = None, *,
                    flame_shape_components: int = FLAME_SHAPE_COMPONENTS) -> BodyModelData:
    """Read an SMPL / SMAL (SMALify format) / FLAME model ``.pkl`` or ``.npz``.

    kind: "smpl", "smal" or "flame"; None guesses it from the joint count (24 / 33 or 35 / 5).
          An explicit kind accepts any joint and vertex count (e.g. small test models).
    flame_shape_components: FLAME only: shapedirs components before the expression basis
          (the official 400 = 300 shape + 100 expression).
    Raises InputError naming the file for a refused pickle global, a missing key, or
    inconsistent shapes.
    """
    if kind is not None and kind not in KINDS:
        raise InputError(None, f"unknown body model kind {kind!r} (expected one of "
                               f"{', '.join(KINDS)})")
    d = read_model_dict(path)
    path = os.fspath(path)
    token = _EVALUATION.set(_Evaluation(path, os.path.getsize(path)))
    try:
        with reading(path):
            return _model_from_dict(d, path, kind, flame_shape_components)
    finally:
        _EVALUATION.reset(token)


def _model_from_dict(d: dict[str, Any], path: str, kind: str | None,
                     flame_shape_components: int) -> BodyModelData:
    for key in _REQUIRED_KEYS:
        if key not in d:
            raise InputError(path, f"body model file is missing key '{key}'")
    for key, expected in (("bs_style", "lbs"), ("bs_type", "lrotmin")):
        # Other blend styles (dual-quaternion skinning, other pose features) would need a
        # different model; refuse rather than animate them wrongly.
        if key in d:
            value = _text(d[key])
            if value is not None and value != expected:
                raise InputError(path, f"unsupported {key} {value!r} (only {expected!r})")

    parents = _parents_from_kintree(d["kintree_table"], path)
    J = parents.shape[0]
    kind = kind or _guess_kind(J, path)

    v_template = _dense(d["v_template"], path, "v_template", 2)
    N = v_template.shape[0]
    if v_template.shape[1] != 3 or N == 0:
        raise InputError(path, f"'v_template' must be [N, 3], got {list(v_template.shape)}")

    faces = np.asarray(_materialize(d["f"], path, "f"))
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iuf":
        raise InputError(path, f"'f' must be [F, 3] integers, got {faces.dtype} "
                               f"{list(faces.shape)}")
    if faces.dtype.kind == "f":
        if not np.all(faces == np.round(faces)):
            raise InputError(path, "'f' holds non-integer vertex indices")
    faces = faces.astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= N):
        raise InputError(path, f"'f' indexes vertex {int(faces.max())} (or a negative one) of "
                               f"{N}")

    weights = _dense(d["weights"], path, "weights", 2)
    if weights.shape != (N, J):
        raise InputError(path, f"'weights' has shape {list(weights.shape)}, expected [{N}, {J}] "
                               f"(vertices x joints)")
    if np.any(weights < 0):
        n = int(np.flatnonzero((weights < 0).any(axis=1))[0])
        raise InputError(path, f"'weights' (skinning weights) must be >= 0 (vertex {n} has "
                               f"{float(weights[n].min()):.6g})")
    off = np.abs(weights.sum(axis=1) - 1) > _WEIGHT_SUM_TOL
    if off.any():
        n = int(np.flatnonzero(off)[0])
        raise InputError(path, f"'weights' (skinning weights) do not sum to one for "
                               f"{int(off.sum())} of {N} vertices (e.g. vertex {n}: "
                               f"{float(weights[n].sum()):.6g})")

    reg = _materialize(d["J_regressor"], path, "J_regressor")
    if not _is_sparse(reg):
        reg = _dense(reg, path, "J_regressor", 2)
    if tuple(reg.shape) != (J, N):
        raise InputError(path, f"'J_regressor' has shape {list(reg.shape)}, expected "
                               f"[{J}, {N}] (joints x vertices)")

    shapedirs = _dense(d["shapedirs"], path, "shapedirs", 3)
    if shapedirs.shape[:2] != (N, 3):
        raise InputError(path, f"'shapedirs' has shape {list(shapedirs.shape)}, expected "
                               f"[{N}, 3, S]")
    exprdirs = None
    if kind == "flame" and shapedirs.shape[2] > flame_shape_components:
        exprdirs = shapedirs[:, :, flame_shape_components:]
        shapedirs = shapedirs[:, :, :flame_shape_components]

    posedirs = _dense(d["posedirs"], path, "posedirs", 3)
    if posedirs.shape != (N, 3, 9 * (J - 1)):
        raise InputError(path, f"'posedirs' has shape {list(posedirs.shape)}, expected "
                               f"[{N}, 3, {9 * (J - 1)}] (9 per non-root joint)")

    sym_verts = None
    if "sym_verts" in d:
        sym_verts = np.asarray(_materialize(d["sym_verts"], path, "sym_verts"))
        if sym_verts.dtype.kind not in "biuf":
            raise InputError(path, f"'sym_verts' is not numeric (dtype {sym_verts.dtype})")

    return BodyModelData(v_template=v_template, faces=faces, weights=weights, parents=parents,
                         J_regressor=reg, shapedirs=shapedirs, exprdirs=exprdirs,
                         posedirs=posedirs, kind=kind, joint_names=_joint_names(kind, J),
                         sym_verts=sym_verts, path=path)


def load_smal_shape_families(path: str | os.PathLike) -> np.ndarray:
    """SMALify's model "data" file (e.g. ``my_smpl_data_00781_4_all.pkl``) -> cluster_means.

    Returns [K, S] float64: the mean shape coefficients of each animal family (SMALify:
    0 cat, 1 canine, 2 equine, 3 bovine, 4 hippo). The file is optional; without it the shape
    coefficients default to zeros.
    """
    d = read_model_dict(path)
    path = os.fspath(path)
    token = _EVALUATION.set(_Evaluation(path, os.path.getsize(path)))
    try:
        with reading(path):
            return _cluster_means(d, path)
    finally:
        _EVALUATION.reset(token)


def _cluster_means(d: dict[str, Any], path: str) -> np.ndarray:
    if "cluster_means" not in d:
        raise InputError(path, "SMAL data file is missing key 'cluster_means'")
    means = d["cluster_means"]
    if isinstance(means, (list, tuple)):
        means = [np.asarray(_materialize(m, path, "cluster_means")) for m in means]
        if len({m.shape for m in means}) > 1:
            raise InputError(path, "'cluster_means' rows differ in length")
        means = np.stack(means) if means else np.zeros((0, 0))
    return _dense(means, path, "cluster_means", 2)


def smal_family_betas(path: str | os.PathLike, family: int,
                      n_betas: int | None = None) -> np.ndarray:
    """Shape coefficients [S] of SMAL family ``family`` (a row of cluster_means).

    n_betas: keep the first n_betas (SMALify truncates to the model's shape-basis size).
    """
    means = load_smal_shape_families(path)
    if not 0 <= family < means.shape[0]:
        raise InputError(path, f"shape family {family} out of range (the file has "
                               f"{means.shape[0]})")
    betas = means[family]
    return betas if n_betas is None else betas[:n_betas].copy()


# ---------------------------------------------------------------------------------------------
# the rest shape


def regress_joints(J_regressor: Any, vertices: np.ndarray) -> np.ndarray:
    """Joint positions from vertices: J_regressor [J, N] (dense or sparse), vertices [..., N, 3]
    -> joints [..., J, 3]."""
    v = np.asarray(vertices, dtype=np.float64)
    lead = v.shape[:-2]
    N = v.shape[-2]
    # One product over all frames: vertices as [N, (...) * 3] columns.
    flat = np.moveaxis(v.reshape(-1, N, 3), 1, 0).reshape(N, -1)
    joints = np.asarray(J_regressor @ flat)
    J = joints.shape[0]
    return np.moveaxis(joints.reshape(J, -1, 3), 1, 0).reshape(*lead, J, 3)


def _coefficients(values: Any, size: int, what: str) -> np.ndarray:
    c = np.zeros(size)
    if values is None:
        return c
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.shape[0] > size:
        raise InputError(None, f"{v.shape[0]} {what} given but the model has {size}")
    if not np.all(np.isfinite(v)):
        raise InputError(None, f"{what} must be finite")
    c[:v.shape[0]] = v  # unspecified trailing coefficients are zero
    return c


def shaped_rest(data: BodyModelData, betas: Any = None,
                expression: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """The rest-pose mesh of a shape -> (vertices [N, 3], joints [J, 3]).

    betas: [S'] shape coefficients, S' <= S, zero-padded (None: the mean shape).
    expression: [E'] FLAME expression coefficients, used as given (no scaling), zero-padded.
    vertices = v_template + shapedirs @ betas (+ exprdirs @ expression); joints =
    J_regressor @ vertices.
    """
    b = _coefficients(betas, data.n_shape, "shape coefficients")
    v = data.v_template + data.shapedirs @ b
    if expression is not None:
        e = _coefficients(expression, data.n_expression, "expression coefficients")
        if data.exprdirs is not None:
            v = v + data.exprdirs @ e
    return v, regress_joints(data.J_regressor, v)
