"""One finite-difference checker for every vector-Jacobian product in md_classic.

Each stage of the pipeline is a pure function ``fun(*args) -> y`` with a VJP
``vjp(*args, g) -> (dL/d args[i] for i in wrt)``. :func:`check_vjp` compares
``<g, J v>`` from central differences in float64 with ``<vjp(g), v>`` for random cotangents
``g`` and random directions ``v``; the two agree to ~1e-9 for a correct VJP of a smooth
function.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


def _as_tuple(x):
    return tuple(x) if isinstance(x, (tuple, list)) else (x,)


def check_vjp(fun: Callable, vjp: Callable, args: Sequence[np.ndarray],
              wrt: Sequence[int] | None = None, *, seed: int = 0, n_dirs: int = 3,
              eps: float = 1e-6) -> float:
    """Largest relative error between the VJP and central finite differences.

    fun: ``fun(*args)`` returns an array (or a tuple of arrays).
    vjp: ``vjp(*args, g)`` returns the gradients w.r.t. ``args[i]`` for ``i in wrt`` (a tuple,
         or one array when ``wrt`` has one entry); ``g`` has the structure of ``fun``'s output.
    args: float64 arrays (non-differentiable ones are passed through unchanged).
    wrt: indices of the differentiable arguments (default: all float arrays).
    """
    args = [np.asarray(a) if isinstance(a, np.ndarray) else a for a in args]
    if wrt is None:
        wrt = [i for i, a in enumerate(args) if isinstance(a, np.ndarray) and a.dtype.kind == "f"]
    rng = np.random.default_rng(seed)
    y = _as_tuple(fun(*args))
    worst = 0.0
    for _ in range(n_dirs):
        g = tuple(rng.standard_normal(np.shape(yi)) for yi in y)
        grads = _as_tuple(vjp(*args, g if len(g) > 1 else g[0]))
        if len(grads) != len(wrt):
            raise AssertionError(f"vjp returned {len(grads)} gradients for {len(wrt)} inputs")
        dirs = [rng.standard_normal(np.shape(args[i])) for i in wrt]
        analytic = sum(float(np.sum(gr * v)) for gr, v in zip(grads, dirs))

        def shifted(s):
            a2 = list(args)
            for i, v in zip(wrt, dirs):
                a2[i] = args[i] + s * v
            return _as_tuple(fun(*a2))

        yp, ym = shifted(eps), shifted(-eps)
        numeric = sum(float(np.sum(gi * (p - m))) for gi, p, m in zip(g, yp, ym)) / (2 * eps)
        scale = max(abs(analytic), abs(numeric), 1e-12)
        worst = max(worst, abs(analytic - numeric) / scale)
    return worst
