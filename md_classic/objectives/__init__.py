"""The fitting objectives, each a value and its analytic gradient over per-frame parameters.

* :mod:`.protocol` - :class:`Objective` (what every objective offers the optimisers) and
  :class:`CastingObjective` (with a hard rasteriser's frozen face ids);
* :mod:`.regularizers` - the depth, smoothness, fidelity and NJF Jacobian terms they share;
* :mod:`.reference` - :class:`ReferenceObjective`, the published (torch) objective: rendered
  per-vertex features against the video's, by cosine;
* :mod:`.correspondence` - :class:`CorrespondenceObjective`, robust reprojection of matched
  vertices (the default fit; smooth, no ray casting);
* :mod:`.refinement` - :class:`RefinementObjective`, the reference objective plus the match term.
"""
from .correspondence import CorrespondenceObjective, PairIndex, gather_pairs, scatter_add_pairs
from .protocol import CastingObjective, Objective
from .reference import CastSet, FrameCast, ReferenceObjective, unit_features
from .refinement import RefinementObjective
from .regularizers import depth_gradient_vertices, reference_depth_delta, regularizers, view_depth

__all__ = ["CastSet", "CastingObjective", "CorrespondenceObjective", "FrameCast", "Objective",
           "PairIndex", "RefinementObjective", "ReferenceObjective", "depth_gradient_vertices", "gather_pairs",
           "reference_depth_delta", "regularizers", "scatter_add_pairs", "unit_features", "view_depth"]
