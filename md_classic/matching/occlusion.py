"""Look-alike parts and hidden vertices: why a confident match can be wrong (issue 14).

Video-model features confuse distant parts that look alike (a left and a right leg). Where
they do, a vertex that the pose hides in frame l (the far leg behind the near one) has no true
place in that frame's features, yet its feature has a confident single peak: on the look-alike
part in front of it. Neither the score margin nor the forward-backward check can tell; only the
geometry of a fitted pose can. Measured on CesiumMan's walk with mirror features shared and 30%
drift (docs/issue14_realistic_features.md): dropping the matches of vertices hidden in the true
pose takes the fit from 0.740 to 0.604 of static; hidden in a first fitted pose, to 0.66.

* :func:`lookalike_share` - how much of the reference frame has a distant look-alike (the
  test that switches the occlusion pass of the correspondence fit on);
* :func:`drop_hidden` - the matches without those of vertices a posed mesh hides.
"""
from __future__ import annotations

import numpy as np

from ..core.camera import Camera
from ..core.raycast import seen_vertices
from .correspond import Matches

# A reference vertex has a look-alike when some visible vertex farther than LOOKALIKE_DISTANCE x
# the rest mesh's bounding-box diagonal has a feature within LOOKALIKE_MARGIN (cosine) of its
# own. Measured share of such vertices (16-frame benchmark cases, 88x160, noise 0.02): unique
# features 0.00-0.04; mirror-shared features 0.26-0.51 on CesiumMan, the procedural humanoid and
# quadruped and the tube (the creature's mirror parts are not both in view: 0.00).
LOOKALIKE_DISTANCE = 0.1
LOOKALIKE_MARGIN = 0.05
# The occlusion pass runs when at least this share of the reference vertices has a look-alike:
# in the wide gap between the two groups above. Without look-alikes a hidden vertex's match is
# weak or rejected already, and dropping it only loses the matches a slightly wrong first pose
# hides (procedural quadruped with unique features: 0.132 -> 0.156 of static).
LOOKALIKE_SHARE = 0.1
MAX_LOOKALIKE_VERTICES = 1500  # vertices sampled for the test (its cost is quadratic)


def lookalike_share(vertex_features: np.ndarray, visible: np.ndarray, rest_vertices: np.ndarray,
                    distance: float = LOOKALIKE_DISTANCE, margin: float = LOOKALIKE_MARGIN,
                    max_vertices: int = MAX_LOOKALIKE_VERTICES) -> float:
    """Share of the reference-visible vertices whose feature a distant visible vertex shares.

    vertex_features: [N, A] reference features per vertex (zero where not visible); visible: [N]
    bool; rest_vertices: [N, 3] the mesh in the reference pose. A vertex counts when some
    visible vertex farther than ``distance`` x the mesh's bounding-box diagonal has a feature
    within ``margin`` of cosine 1 to its own. At most ``max_vertices`` evenly spread visible
    vertices are compared (every one with every one). Returns a share in [0, 1] (0 for fewer
    than two visible vertices).
    """
    idx = np.flatnonzero(np.asarray(visible, bool))
    if len(idx) < 2:
        return 0.0
    if len(idx) > max_vertices:
        idx = idx[np.linspace(0, len(idx) - 1, max_vertices).round().astype(np.int64)]
    f = np.asarray(vertex_features, np.float64)[idx]
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    X = np.asarray(rest_vertices, np.float64)
    radius = float(distance) * float(np.linalg.norm(X.max(0) - X.min(0)))
    X = X[idx]
    best = np.full(len(idx), -np.inf)
    for s in range(0, len(idx), 512):
        e = min(s + 512, len(idx))
        cos = f[s:e] @ f.T
        far = np.sum((X[s:e, None, :] - X[None, :, :]) ** 2, axis=-1) > radius ** 2
        best[s:e] = np.where(far, cos, -np.inf).max(axis=1)
    return float(np.mean(best >= 1.0 - float(margin)))


def drop_hidden(matches: Matches, vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                backend: str = "open3d", rows: np.ndarray | None = None) -> tuple[Matches, float]:
    """The matches without those of vertices the posed mesh hides.

    vertices: [L, N, 3] a pose of every frame (a first fit), in the matches' coordinates;
    faces: [M, 3]; camera: the camera of the matches (feature resolution: a vertex counts as
    seen when one of its faces owns a feature pixel, :func:`~md_classic.core.raycast.seen_vertices`).
    Returns (matches with those weights set to 0, share of the weighted matches dropped).
    """
    seen = seen_vertices(vertices, faces, camera, backend)
    if rows is not None:
        seen = seen[:, np.asarray(rows, np.int64)]
    kept = matches.seen_only(seen)
    before = int((matches.weight > 0).sum())
    dropped = before - int((kept.weight > 0).sum())
    return kept, dropped / max(before, 1)
