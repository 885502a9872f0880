"""Distant parts that look alike: what the correspondence fit does about them (issue 14).

Video-model features confuse distant parts that look alike (a left and a right leg). The
cosine argmax of a lateral vertex then picks one of two equally good places, and a vertex that
frame l's feature map does not show on its own (hidden behind the other leg, or sharing its
feature pixel with a larger surface in front) has no place of its own, yet a confident peak on
the look-alike surface that dominates. Neither the score margin nor the forward-backward check
can tell. Two things can: the motion so far, and a fitted pose.

* :func:`lookalike_share` - how much of the reference frame has a distant look-alike (the test
  that switches the rest on: ``lookalike="auto"``);
* :func:`track_candidates` - outwards from the reference frame, each ambiguous match (a second
  peak almost as good, :func:`~md_classic.matching.correspond.match_vertices` ``alternatives``)
  takes the candidate that continues the vertex's motion;
* :func:`drop_hidden` - the matches without those of vertices a posed mesh shows in no pixel
  (the correspondence fit's occlusion probe, md_classic.pipeline.fit).

Measured on CesiumMan's walk with mirror features shared and 30% drift (MPJPE / static, drift
seeds 0-3; docs/issue14_realistic_features.md): all first matches 0.740 (seed 0); with the
occlusion probe 0.664, 0.661, 0.645, 0.671; with the tracked candidates too 0.625, 0.620,
0.594, 0.676. Dropping the matches of the vertices the TRUE pose hides would give 0.604, the
ground truth's choice of candidate as well 0.565. The probe judged at the video resolution
instead of the features' (occlusion alone) gives 0.741: it is visibility at the features' own
scale that matters, and it drops many matches (about 60% on CesiumMan).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..core.camera import Camera
from ..core.raycast import seen_vertices
from .correspond import Matches

# A reference vertex has a look-alike when some visible vertex farther than LOOKALIKE_DISTANCE x
# the rest mesh's bounding-box diagonal has a feature within LOOKALIKE_MARGIN (cosine) of its
# own. Measured share of such vertices (the 8 benchmark cases, 88x160, noise 0.02): unique
# features 0.00-0.05, except the bunny's 0.10 (its smooth field spans few cycles over the small
# normalised bunny); mirror-shared features 0.26-0.63, 0.17-0.62 at 1/16 of the video
# resolution (the creature's mirror parts are not both in view: 0.00 in every variant).
LOOKALIKE_DISTANCE = 0.1
LOOKALIKE_MARGIN = 0.05
# Second candidates (match_vertices(alternatives=CANDIDATE_RADIUS)): at least this many feature
# pixels from the first; a match is ambiguous when its second scores within CANDIDATE_MARGIN.
CANDIDATE_RADIUS = 3.0
CANDIDATE_MARGIN = 0.05
# A second candidate replaces the first only when it lies nearer than this fraction of the
# first's distance to the predicted position (CesiumMan realistic: 0.5 -> 0.625, 0.8 -> 0.637).
SWITCH_RATIO = 0.5
# The look-alike handling runs when at least this share of the reference vertices has a
# look-alike: between the two groups above (largest unique 0.10, smallest shared 0.17).
# Without look-alikes an unseen vertex's match is weak or rejected already, and the probe
# mostly thins the matches: measured with unique features it helps some cases and costs others
# (humanoid walk 0.163 -> 0.123, quadruped 0.132 -> 0.156, jump 0.321 -> 0.347 of static), so
# it stays off there.
LOOKALIKE_SHARE = 0.14
MAX_LOOKALIKE_VERTICES = 500  # vertices whose look-alikes are searched, each against every visible one
# (the share's sampling error is below 0.03 at 2 sigma)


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
    q = np.arange(len(idx))  # the queried vertices, as positions in idx
    if len(idx) > max_vertices:
        q = np.linspace(0, len(idx) - 1, max_vertices).round().astype(np.int64)
    f = np.asarray(vertex_features, np.float32)[idx]
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    X = np.asarray(rest_vertices, np.float64)
    radius = float(distance) * float(np.linalg.norm(X.max(0) - X.min(0)))
    X = X[idx]
    fq, Xq = f[q], X[q]
    best = np.full(len(q), -np.inf)
    sq, sq_q = np.sum(X * X, axis=1), np.sum(Xq * Xq, axis=1)
    block = max(1, min(256, 4_000_000 // len(idx)))  # [block, n] temporaries: ~32 MB on any mesh
    for s in range(0, len(q), block):
        e = min(s + block, len(q))
        cos = fq[s:e] @ f.T
        far = sq_q[s:e, None] + sq[None, :] - 2.0 * (Xq[s:e] @ X.T) > radius ** 2
        best[s:e] = np.where(far, cos, -np.inf).max(axis=1)
    return float(np.mean(best >= 1.0 - float(margin)))


def track_candidates(matches: Matches, reference_frame: int, margin: float = CANDIDATE_MARGIN,
                     ratio: float = SWITCH_RATIO) -> tuple[Matches, float]:
    """Each ambiguous match replaced by its second candidate where that one continues the motion.

    matches: with alternatives (``alt_uv`` [L, n, 2], ``alt_cos`` [L, n]); reference_frame: the
    frame the vertices' positions are known in (``reference_uv``). Frame by frame outwards from
    it (both ways), each vertex's position is predicted at constant velocity from its two
    previous positions (at rest for the first step); where the match is ambiguous (its second
    candidate's cosine within ``margin`` of the first's, and it has weight) and the second
    candidate lies nearer than ``ratio`` x the first's distance to the prediction, the match
    moves there. A vertex's position in a frame is its (possibly moved) match where that has
    weight, else the prediction. Weights are not changed: a match is re-placed, never dropped
    (dropping on a fixed pixel gate lost fast parts: the tube bend went from 0.23 to 0.97 of
    static). Returns (matches without alternatives, share of the weighted matches moved).

    Why velocity: where two legs cross in the image, both candidates lie near the last
    position; the one on the vertex's side of the crossing is the one the motion continues to
    (without the velocity term, CesiumMan realistic: 0.81 of static, worse than no choice).
    """
    live = matches.weight > 0
    ambiguous = live & matches.ambiguous(margin)
    L = matches.uv.shape[0]
    ref = int(reference_frame)
    uv = matches.uv.copy()
    moved = np.zeros(live.shape, dtype=bool)
    for frames in (range(ref + 1, L), range(ref - 1, -1, -1)):
        before = prev = np.asarray(matches.reference_uv, np.float64)  # positions two steps and one step back
        for l in frames:
            pred = prev + (prev - before)
            d1 = np.linalg.norm(matches.uv[l] - pred, axis=1)
            d2 = np.linalg.norm(matches.alt_uv[l] - pred, axis=1)
            moved[l] = ambiguous[l] & (d2 < float(ratio) * d1)
            uv[l] = np.where(moved[l][:, None], matches.alt_uv[l], matches.uv[l])
            before, prev = prev, np.where(live[l][:, None], uv[l], pred)
    share = float(moved.sum() / max(int(live.sum()), 1))
    return replace(matches, uv=uv, alt_uv=None, alt_cos=None), share


# Below this late_kept_ratio the clip's far frames show a side of the object the reference
# frame does not (it turned): the look-alike re-fit is not run there (md_classic.pipeline.fit).
# Measured over the benchmark's look-alike fits, drift seeds 0-1 (8 cases x realistic / coarse /
# dropout / turn): 0.24-0.74 on every abrupt turn, 0.89 or more on every other fit.
TURNED_KEPT_RATIO = 0.8


def late_kept_ratio(weight: np.ndarray, reference_frame: int) -> float:
    """Median share of the vertices with a kept match over the quarter of the frames furthest in
    time from the reference frame, over the same median for the quarter nearest to it.

    weight: [L, n] match weights (0: no match); the reference frame itself is left out. About
    0.9 where the object stays as much in view as in the reference frame (features drifting by
    30% included); well below where it turned and the camera sees surface the reference frame
    did not (an abrupt 180-degree turn: 0.24-0.74 on the benchmark). 1.0 with fewer than two
    frames per quarter or no kept match near the reference.
    """
    w = np.asarray(weight)
    L = w.shape[0]
    q = L // 4
    order = [int(l) for l in np.argsort(np.abs(np.arange(L) - reference_frame), kind="stable")
             if l != reference_frame]
    if q < 2 or len(order) < 2 * q:
        return 1.0
    kept = (w > 0).mean(axis=1)
    near, far = float(np.median(kept[order[:q]])), float(np.median(kept[order[-q:]]))
    return far / near if near > 0 else 1.0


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
