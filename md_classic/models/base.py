"""The animation-model interface the objective and optimiser see.

An animation model maps per-frame parameter vectors to posed vertices and back-propagates
vertex gradients to those parameters. Parameters are a flat float vector per frame, divided
into named groups (the torch code's parameter list), so that the smoothness and fidelity terms
mean the same thing for every model.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ParamGroup:
    """A named slice of the per-frame parameter vector.

    fidelity: whether the fidelity term (mean |p|) covers this group (NJF: not the Jacobians).
    """

    name: str
    start: int
    stop: int
    fidelity: bool = True

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)

    @property
    def size(self) -> int:
        return self.stop - self.start


class AnimationModel:
    """Base class. Subclasses set the attributes below and implement the two methods.

    rest_vertices: [N, 3] float64, the mesh actually fitted (in the fitting frame).
    faces: [M, 3] int32.
    p_init: [P] float64, the parameters of the rest pose (the reference frame).
    groups: list of :class:`ParamGroup` covering ``0..P`` in order.
    """

    name: str = "model"
    rest_vertices: np.ndarray
    faces: np.ndarray
    p_init: np.ndarray
    groups: list[ParamGroup]
    jacobian_group: str | None = None  # group regularised towards identity (NJF)

    @property
    def n_params(self) -> int:
        return int(self.p_init.shape[0])

    def group(self, name: str) -> ParamGroup:
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(name)

    def vertices(self, params: np.ndarray) -> np.ndarray:
        """params [L, P] -> posed vertices [L, N, 3]."""
        raise NotImplementedError

    def vertices_vjp(self, params: np.ndarray, g_vertices: np.ndarray) -> np.ndarray:
        """(params [L, P], dLoss/dvertices [L, N, 3]) -> dLoss/dparams [L, P]."""
        raise NotImplementedError


class LastCall:
    """``fn(x)`` remembered for the last ``x`` (an array; compared by value).

    The optimisers evaluate ``vertices(p)`` and then ``vertices_vjp(p, g)`` at the same ``p``;
    models wrap their expensive forward stage in one of these so the VJP reuses it.
    """

    def __init__(self, fn):
        self.fn = fn
        self._key = None
        self._value = None

    def __call__(self, x: np.ndarray):
        if self._key is None or self._key.shape != np.shape(x) or not np.array_equal(self._key, x):
            self._value = self.fn(x)
            self._key = np.array(x, dtype=np.float64)
        return self._value
