"""Render refinement: the reference objective plus the correspondence match term."""
from __future__ import annotations
from .correspondence import CorrespondenceObjective
from .reference import ReferenceObjective


class RefinementObjective:
    """Render refinement: the reference objective plus the correspondence term (lagged face ids).

    Presents the :class:`ReferenceObjective` interface to the frozen-face-id driver; the match
    term keeps the refinement anchored to the semantic correspondences (REFERENCE.md measured
    that refining without it drifts). robust: the match term's penalty when a call passes none
    (default: the correspondence objective's own).
    """

    def __init__(self, reference: ReferenceObjective, correspondence: CorrespondenceObjective,
                 match_weight: float = 1.0, robust: str | None = None):
        self.reference = reference
        self.correspondence = correspondence
        self.match_weight = float(match_weight)
        self.robust = correspondence.robust if robust is None else robust
        self.model = reference.model
        self.n_frames = reference.n_frames
        self.reference_frame = reference.reference_frame

    @property
    def n_evaluations(self):
        return self.reference.n_evaluations

    @property
    def n_casts(self):
        return self.reference.n_casts

    def cast(self, params, frames=None):
        return self.reference.cast(params, frames)

    def value_and_grad(self, params, *, frames=None, casts=None, robust: str | None = None, grad: bool = True):
        """:class:`Objective`: the reference objective (frozen ``casts``) plus the match term
        (penalty ``robust``, default :attr:`robust`)."""
        v, g, terms = self.reference.value_and_grad(params, frames=frames, casts=casts, grad=grad)
        # only the match term: the regularisers are already in the reference objective
        m, gm = self.correspondence.match_value_and_grad(params, frames=frames, grad=grad,
                                                         robust=self.robust if robust is None else robust)
        m *= self.match_weight
        terms = dict(terms, matches=m)
        if grad:
            g = g + self.match_weight * gm
        return v + m, g, terms

    def value(self, params, *, frames=None, robust: str | None = None):
        v, _, terms = self.value_and_grad(params, frames=frames, robust=robust, grad=False)
        return v, terms
