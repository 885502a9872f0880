"""Temporal acceleration prior on per-frame parameters (a pure function plus its VJP).

``w * sum_groups mean_{l, i} (p^{l+1}_i - 2 p^l_i + p^{l-1}_i)^2 / n_groups`` over the frames
of the window: a quadratic penalty on the second difference, which damps the frame-to-frame
jitter that noisy matches put into the high temporal modes while costing little on smooth
motion (its cost grows as the fourth power of a cosine mode's frequency).
"""
from __future__ import annotations

import numpy as np

from .models.base import ParamGroup


def acceleration_loss(params: np.ndarray, groups: list[ParamGroup], weight: float) -> float:
    """params [L, P] -> the weighted mean squared second difference (0 for fewer than 3 frames)."""
    if params.shape[0] < 3 or not groups:
        return 0.0
    a = params[2:] - 2.0 * params[1:-1] + params[:-2]
    return float(weight * sum(np.mean(a[:, g.slice] ** 2) for g in groups) / len(groups))


def acceleration_loss_vjp(params: np.ndarray, groups: list[ParamGroup], weight: float,
                          g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`acceleration_loss` w.r.t. ``params``: [L, P]."""
    out = np.zeros_like(params, dtype=np.float64)
    if params.shape[0] < 3 or not groups:
        return out
    a = params[2:] - 2.0 * params[1:-1] + params[:-2]
    for grp in groups:
        ga = np.zeros_like(a)
        ga[:, grp.slice] = g * weight * 2.0 * a[:, grp.slice] / (a.shape[0] * grp.size * len(groups))
        out[2:] += ga
        out[1:-1] -= 2.0 * ga
        out[:-2] += ga
    return out
