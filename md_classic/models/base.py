"""The animation-model interface the objective and optimiser see.

An animation model maps per-frame parameter vectors to posed vertices and back-propagates
vertex gradients to those parameters. Parameters are a flat float vector per frame, divided
into named groups (the torch code's parameter list), so that the smoothness and fidelity terms
mean the same thing for every model.
"""
from __future__ import annotations

import numpy as np

from ..core.losses import ParamGroup  # noqa: F401 (defined in the core; models name their groups)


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
    # dtype of the model's dense posing products where it has them (LBS skinning, handle-NJF
    # fields; float64 by default, the fit sets float32: pipeline.fit.FIT_POSING_DTYPE); models
    # without such a product ignore it
    posing_dtype: np.dtype = np.dtype(np.float64)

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

    def vertex_subset(self, rows: np.ndarray) -> "AnimationModel":
        """The same parameters posing only the vertices ``rows`` [n] (in that order).

        The generic version poses the whole mesh and slices; models whose posing is per vertex
        (LBS) override it to pose only the rows.
        """
        return VertexSubsetModel(self, rows)


def _subset_faces(faces: np.ndarray, rows: np.ndarray, n_vertices: int) -> np.ndarray:
    """The faces [m, 3] with all three corners in ``rows``, renumbered to positions in rows."""
    pos = np.full(n_vertices, -1, dtype=np.int64)
    pos[rows] = np.arange(len(rows))
    f = pos[np.asarray(faces)]
    return f[(f >= 0).all(axis=1)].astype(np.int32)


class VertexSubsetModel(AnimationModel):
    """``model`` restricted to the vertices ``rows`` [n]: vertices(p) = model.vertices(p)[:, rows].

    Same parameters, groups and p_init; faces are those with all corners among the rows.
    """

    def __init__(self, model: AnimationModel, rows: np.ndarray):
        self.base = model
        self.rows = np.asarray(rows, dtype=np.int64)
        self.name = model.name
        self.jacobian_group = model.jacobian_group
        self.groups, self.p_init = model.groups, model.p_init
        self.rest_vertices = np.asarray(model.rest_vertices)[self.rows]
        self.faces = _subset_faces(model.faces, self.rows, len(model.rest_vertices))

    def vertices(self, params):
        return self.base.vertices(params)[:, self.rows]

    def vertices_vjp(self, params, g_vertices):
        g = np.zeros((len(params),) + np.shape(self.base.rest_vertices))
        g[:, self.rows] = g_vertices  # rows are distinct
        return self.base.vertices_vjp(params, g)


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
            # Forget the old key first and store the new one last: a Ctrl-C or SIGTERM landing
            # between the two stores used to pair the new value with the old key, so that the
            # final evaluation at the best point got another point's vertices (a 2-frame
            # window's against 8 frames' rotations: a crash instead of the saved result).
            self._key = None
            value = self.fn(x)
            key = np.array(x, dtype=np.float64)
            self._value = value
            self._key = key
        return self._value
