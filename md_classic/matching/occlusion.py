"""Look-alike parts and vertices a frame's features do not show (issue 14).

Video-model features confuse distant parts that look alike (a left and a right leg). Where
they do, a vertex that frame l's feature map does not show on its own (hidden behind the other
leg, or sharing its feature pixel with a larger surface in front) has no place of its own in
that frame, yet its feature has a confident peak: on the look-alike surface that dominates.
Neither the score margin nor the forward-backward check can tell; a fitted pose can.

Measured on CesiumMan's walk with mirror features shared and 30% drift (MPJPE / static,
docs/issue14_realistic_features.md): the fit from all matches 0.740; without the matches of the
vertices the TRUE pose hides (pixel cast at half the video resolution) 0.604; without those of
the vertices a first fitted pose shows in no feature pixel 0.664 (0.645-0.671 over three drift
seeds, against 0.732-0.757); judged at the video resolution instead (occlusion alone) 0.741: it
is visibility at the features' own scale that matters, and it drops many matches (about 60% on
CesiumMan, most of them vertices that share a feature pixel with a larger face).

* :func:`lookalike_share` - how much of the reference frame has a distant look-alike (the
  test that switches the probe of the correspondence fit on: ``occlusion="auto"``);
* :func:`drop_hidden` - the matches without those of vertices a posed mesh does not show.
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
# The probe runs when at least this share of the reference vertices has a look-alike: in the
# wide gap between the two groups above. Without look-alikes an unseen vertex's match is weak or
# rejected already, and the probe mostly thins the matches: measured with unique features it
# helps some cases and costs others (humanoid walk 0.163 -> 0.123, quadruped 0.132 -> 0.156,
# jump 0.321 -> 0.347 of static), so it stays off there.
LOOKALIKE_SHARE = 0.1
MAX_LOOKALIKE_VERTICES = 1000  # vertices whose look-alikes are searched (each against every visible one)


def lookalike_share(vertex_features: np.ndarray, visible: np.ndarray, rest_vertices: np.ndarray,
                    distance: float = LOOKALIKE_DISTANCE, margin: float = LOOKALIKE_MARGIN,
                    max_vertices: int = MAX_LOOKALIKE_VERTICES) -> float:
    """Share of the reference-visible vertices whose feature a distant visible vertex shares.

    vertex_features: [N, A] reference features per vertex (zero where not visible); visible: [N]
    bool; rest_vertices: [N, 3] the mesh in the reference pose. A vertex counts when some
    visible vertex farther than ``distance`` x the mesh's bounding-box diagonal has a feature
    within ``margin`` of cosine 1 to its own. The share is estimated over at most
    ``max_vertices`` evenly spread visible vertices, each compared with every visible vertex
    (a sampled partner set would miss the exact mirror partners). Returns a share in [0, 1]
    (0 for fewer than two visible vertices).
    """
    idx = np.flatnonzero(np.asarray(visible, bool))
    if len(idx) < 2:
        return 0.0
    query = idx
    if len(idx) > max_vertices:
        query = idx[np.linspace(0, len(idx) - 1, max_vertices).round().astype(np.int64)]
    f = np.asarray(vertex_features, np.float32)[idx]
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    fq = np.asarray(vertex_features, np.float32)[query]
    fq /= np.maximum(np.linalg.norm(fq, axis=1, keepdims=True), 1e-12)
    X = np.asarray(rest_vertices, np.float64)
    radius = float(distance) * float(np.linalg.norm(X.max(0) - X.min(0)))
    Xq, X = X[query], X[idx]
    best = np.full(len(query), -np.inf)
    for s in range(0, len(query), 256):  # [256, n] blocks: bounded memory on any mesh
        e = min(s + 256, len(query))
        cos = fq[s:e] @ f.T
        far = np.sum((Xq[s:e, None, :] - X[None, :, :]) ** 2, axis=-1) > radius ** 2
        best[s:e] = np.where(far, cos, -np.inf).max(axis=1)
    return float(np.mean(best >= 1.0 - float(margin)))


def drop_hidden(matches: Matches, vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                backend: str = "open3d", rows: np.ndarray | None = None) -> tuple[Matches, float]:
    """The matches without those of vertices the posed mesh does not show.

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
