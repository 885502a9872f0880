"""Limit the BLAS thread pools for a block of code (no extra dependency).

The optimisation loops evaluate many small products (e.g. the skinning product, [N, 4J + 1]
x [4J + 1, 3L]) between element-wise numpy work. numpy and scipy each load their own OpenBLAS
(``numpy.libs/libscipy_openblas64_*``, ``scipy.libs/libscipy_openblas*``), and on this 2-core
machine their worker threads cost more than they bring: the SMPL-sized correspondence fit
spent 39 ms per evaluation with the default pools and 23.5 ms with one thread
(benchmarks/speed.py). Large products (the matching's score maps) keep the full pools.

The libraries are found among the shared objects mapped into the process (Linux
``/proc/self/maps``) by their exported ``*openblas_set_num_threads*`` symbols; elsewhere, or
for other BLAS builds, :func:`limit_blas_threads` does nothing.
"""
from __future__ import annotations

import contextlib
import ctypes
import os

# (setter, getter) symbol pairs, most specific first
_SYMBOLS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
            ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
            ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
            ("openblas_set_num_threads", "openblas_get_num_threads"))

_found = None


def _openblas_pools() -> list:
    """[(set, get)] ctypes functions of every OpenBLAS loaded in this process (cached)."""
    global _found
    if _found is not None:
        return _found
    paths = []
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                fields = line.split()
                p = fields[-1] if len(fields) >= 6 else ""
                name = os.path.basename(p).lower()
                if "openblas" in name and ".so" in name and p not in paths:
                    paths.append(p)
    except OSError:
        paths = []
    pools = []
    for p in paths:
        try:
            lib = ctypes.CDLL(p)  # already loaded: the same handle
        except OSError:
            continue
        for set_name, get_name in _SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                setter.argtypes, setter.restype = [ctypes.c_int], None
                getter.argtypes, getter.restype = [], ctypes.c_int
                pools.append((setter, getter))
                break
    _found = pools
    return pools


@contextlib.contextmanager
def limit_blas_threads(n: int = 1):
    """Run the block with at most ``n`` threads in each OpenBLAS pool, then restore them."""
    pools = _openblas_pools()
    old = [get() for _, get in pools]
    try:
        for (setter, _), k in zip(pools, old):
            setter(max(1, min(int(n), k)))
        yield
    finally:
        for (setter, _), k in zip(pools, old):
            setter(k)


def blas_thread_counts() -> list[int]:
    """Current thread count of each OpenBLAS pool found (for tests and reports)."""
    return [get() for _, get in _openblas_pools()]
