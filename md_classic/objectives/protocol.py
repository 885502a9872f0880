"""The one protocol every objective implements (:class:`Objective`, and :class:`CastingObjective`
for those with a hard rasteriser); the drivers in :mod:`md_classic.optim.optimize` use nothing else."""
from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from ..models.base import AnimationModel

if TYPE_CHECKING:
    from .reference import CastSet


@runtime_checkable
class Objective(Protocol):
    """What every objective offers the optimisers (all arguments after ``params`` keyword-only).

    ``value_and_grad(params, *, frames=None, casts=None, robust=None, grad=True)``
    -> ``(value, G, terms)``: params [L, P] per-frame parameters; ``frames`` the contiguous
    window evaluated (default all frames); ``G`` [L, P] the gradient (zero outside the window;
    None when ``grad`` is False); ``terms`` {name: float}, whose sum is ``value``.

    * ``casts``: frozen face ids from :meth:`CastingObjective.cast` (objectives that ray-cast;
      None casts at ``params``, the exact objective). Smooth objectives accept only None.
    * ``robust``: the robust penalty of the match term for this evaluation (a key of
      :data:`md_classic.core.losses.ROBUST`; None: the penalty the objective was built with).
      Objectives without a match term accept only None. Drivers pass it per call (the
      correspondence fit's Huber-then-Geman-McClure schedule) instead of setting an attribute.

    ``value(params, *, frames=None, robust=None)`` -> ``(value, terms)``: the exact objective.

    Attributes: ``model`` (the :class:`~md_classic.models.base.AnimationModel`), ``n_frames``,
    ``n_evaluations`` (value_and_grad calls so far).
    """

    model: AnimationModel
    n_frames: int
    n_evaluations: int

    def value_and_grad(self, params: np.ndarray, *, frames=None, casts=None, robust: str | None = None,
                       grad: bool = True) -> tuple[float, np.ndarray | None, dict]: ...

    def value(self, params: np.ndarray, *, frames=None, robust: str | None = None) -> tuple[float, dict]: ...


@runtime_checkable
class CastingObjective(Objective, Protocol):
    """An :class:`Objective` with a hard rasteriser: ``cast(params, frames=None)`` fixes the face
    ids of each frame of the window (a :class:`CastSet`) for ``value_and_grad(..., casts=)``;
    ``n_casts`` counts the frames cast, ``reference_frame`` is the pinned frame (the curriculum
    grows from it)."""

    reference_frame: int
    n_casts: int

    def cast(self, params: np.ndarray, frames=None) -> "CastSet": ...


def _no_robust(robust, who: str) -> None:
    if robust is not None:
        raise ValueError(f"{who} has no robust match term (robust={robust!r} given)")
