"""A fit-quality signal that needs no ground truth, per frame and per fit.

Pipelines fitting thousands of assets need to reject bad videos automatically (the paper's
proposed filter). Three signals, all available after any fit:

* match inlier share: the fraction of reference-visible vertices whose feature match passes the
  forward-backward check (a frame whose features do not show this object has few);
* fitted residual: the median distance, in feature pixels, between the fitted vertices'
  projections and their inlier matches (a frame the smooth motion cannot explain, e.g. a
  shuffled or swapped frame, has large residuals);
* final cosine: mean cos between rendered and video features on the rendered foreground.

A frame is flagged when its inlier share or its final cosine falls far below the fit's median,
or its residual exceeds ``max_residual`` pixels. The reference frame is never flagged.

Per fit, ``score`` summarises the matches and ``risk`` (:func:`plausibility`) ranks fits by how
wrong they are likely to be: the render error relative to the unmoved mesh's plus the mesh's
self-intersection.
"""
from __future__ import annotations

import numpy as np

from ..core.camera import Camera, project

# The flags' thresholds: the defaults of frame_quality() and plausibility(), and the numbers
# FLAG_HELP states, so that the two cannot drift apart.
MIN_INLIER_RATIO = 0.5  # a frame's kept-match share against the clip's median
MAX_RESIDUAL = 2.0  # median reprojection residual of the kept matches, feature pixels
MAX_COS_DROP = 0.15  # rendered cosine below the clip's median
MIN_COSINE_RATIO = 0.8  # mean fitted cosine against the clip's median
MAX_TURN_DEG = 30.0  # whole-body rotation from the previous frame
MAX_VANISHED_RISE = 0.03  # vanished_share above the clip's median
MAX_PENETRATION = 0.02  # share of surface points inside the mesh above the reference frame's

# The reasons a frame is flagged (``quality.frames[i].flags``), each with what a user reads about
# it: (when it fires, its usual cause, what to do). One table for the code, report.html and
# docs/report.md (tests/test_quality.py checks the page lists every reason).
FEW_MATCHES = "few feature matches"
UNEXPLAINED = "motion does not explain the matches"
RENDER_DISAGREES = "rendered features disagree with the video"
FITTED_DISAGREES = "features at the fitted vertices disagree with the video"
TURN = "the body turns abruptly"
VANISHED = "part of the object does not match the video"
PENETRATES = "the fitted mesh penetrates itself"
FLAG_HELP = {
    FEW_MATCHES: (f"the share of matches that pass the forward-backward check is below {MIN_INLIER_RATIO:g} of the "
                  "clip's median",
                  "the frame's features changed (a cut, a corrupted or shuffled frame, the object left the image)",
                  "look at the frame in preview.gif; drop or regenerate the video"),
    UNEXPLAINED: (f"the median distance between the fitted projections and the kept matches exceeds {MAX_RESIDUAL:g} "
                  "feature pixels",
                  "matches on the wrong part (left and right swapped), or motion the rig cannot make",
                  "look at the limbs in preview.gif; a second view (--view) resolves left and right"),
    RENDER_DISAGREES: (f"the rendered cosine is more than {MAX_COS_DROP:g} below the clip's median",
                       "the fitted pose is wrong in this frame, or the video is",
                       "look at the frame in preview.gif"),
    FITTED_DISAGREES: (f"the mean cosine of the video's features at the fitted vertices is below "
                       f"{MIN_COSINE_RATIO:g} of the clip's median",
                       "a turned body (the video shows its back), a frame from elsewhere",
                       "check the video for an abrupt turn; fit the clip up to it"),
    TURN: (f"the whole body rotates by more than {MAX_TURN_DEG:g} degrees from the previous frame",
           "the video model flipped the object (MotionDreamer's failure case)",
           "fit the frames before the turn, or regenerate the video"),
    VANISHED: ("the share of vertices that match the rest of the clip and stop matching here (vanished_share) "
               f"rises {MAX_VANISHED_RISE:g} above the clip's median",
               "a part vanished from the video's features for a few frames, or a limb is fitted off in these frames",
               "look at the frames in preview.gif: where the part is gone from the video, the fit there is a guess"),
    PENETRATES: (f"the share of surface points inside the mesh exceeds the reference frame's by {MAX_PENETRATION:g}",
                 "limbs fitted into each other (crossed legs with left and right confused), or a vanished part",
                 "look at the limbs in preview.gif; a second view (--view) helps"),
}


def frame_quality(matches, fit_vertices: np.ndarray, camera: Camera, fit_error: np.ndarray,
                  reference_frame: int, *, max_residual: float = MAX_RESIDUAL,
                  min_inlier_ratio: float = MIN_INLIER_RATIO, max_cos_drop: float = MAX_COS_DROP) -> dict:
    """Per-frame quality records and flags.

    matches: :class:`~md_classic.matching.correspond.Matches`; fit_vertices: [L, N, 3] fitted vertices
    (fitting frame); camera: the feature-resolution camera; fit_error: [L] mean 1 - cos.
    Returns {"frames": [per-frame dict], "flagged": [frame indices], "ok": bool, "score": float}.
    """
    L = fit_vertices.shape[0]
    uv, _ = project(fit_vertices[:, matches.vertices], camera)
    res = np.linalg.norm(uv - matches.uv, axis=-1)  # [L, n]
    inl = matches.weight > 0
    share = inl.mean(axis=1) if inl.size else np.zeros(L)
    med_res = np.array([np.median(res[l][inl[l]]) if inl[l].any() else np.inf for l in range(L)])
    cos = 1.0 - np.asarray(fit_error, dtype=np.float64)
    others = [l for l in range(L) if l != reference_frame]
    share_ref = float(np.median(share[others])) if others else 1.0
    cos_ref = float(np.nanmedian(cos[others])) if others else 1.0
    frames, flagged = [], []
    for l in range(L):
        reasons = []
        if l != reference_frame:
            if share[l] < min_inlier_ratio * share_ref:
                reasons.append(FEW_MATCHES)
            if med_res[l] > max_residual:
                reasons.append(UNEXPLAINED)
            if not np.isfinite(cos[l]) or cos[l] < cos_ref - max_cos_drop:
                reasons.append(RENDER_DISAGREES)
        if reasons:
            flagged.append(l)
        frames.append({"frame": l, "inlier_share": float(share[l]),
                       "median_residual_px": float(med_res[l]) if np.isfinite(med_res[l]) else None,
                       "cosine": float(cos[l]) if np.isfinite(cos[l]) else None,
                       "flags": reasons})
    score = float(np.mean([share[l] * np.exp(-max(med_res[l], 0) / max_residual) for l in others])) if others else 1.0
    return {"frames": frames, "flagged": flagged, "ok": not flagged, "score": score}


# ------------------------------------------------------------------ plausibility (issue 14)
#
# Features shared by mirror-symmetric parts let a fit put a left limb where the right one is,
# and a video model can turn a body round within a few frames; neither shows in the match
# residuals (the wrong place matches as well as the right one). What does show:
# * the fitted mesh penetrating itself (a limb swapped across the body passes through it);
# * the features at the fitted positions: a body turned round shows its unseen back where the
#   fit keeps the reference-visible front, so the video's features there disagree;
# * the body's own rotation between frames (a turn of 60 degrees in one frame is no motion a
#   fit should follow quietly).

def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    out = np.zeros_like(V)
    for k in range(3):
        np.add.at(out, F[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def interpenetration(frames: np.ndarray, faces: np.ndarray, n_points: int = 1500, offset: float = 0.004,
                     seed: int = 0) -> np.ndarray:
    """[L] share of surface points (every vertex or a fixed random ``n_points`` of them, moved
    ``offset`` x the rest mesh's bounding-box diagonal outwards along their normals) that lie
    inside the posed mesh of each frame, i.e. inside another part of the body. frames [L, N, 3]
    (a closed mesh gives ~0 at rest), faces [M, 3]."""
    # ray parity through Embree (core.raycast.points_inside): the same answer as open3d's
    # occupancy and trimesh's contains_points (checked on overlapping spheres and CesiumMan's
    # walk), without importing either into a default fit (open3d 1.1 s, trimesh 0.9 s)
    from ..core.raycast import points_inside

    frames = np.asarray(frames, np.float64)
    F = np.asarray(faces, np.int64)
    N = frames.shape[1]
    rows = np.arange(N) if N <= n_points else np.sort(np.random.default_rng(seed).choice(N, n_points, replace=False))
    eps = offset * float(np.linalg.norm(np.ptp(frames[0], axis=0)))
    out = np.zeros(len(frames))
    for l, V in enumerate(frames):
        pts = V[rows] + eps * _vertex_normals(V, F)[rows]
        inside = points_inside(V, F, pts)
        out[l] = float(np.mean(inside))
    return out


def fitted_cosines(fit_vertices: np.ndarray, rows: np.ndarray, vertex_features: np.ndarray, features,
                   camera: Camera) -> np.ndarray:
    """[L, n] cosine between the reference features of the vertices ``rows`` [n]
    (``vertex_features`` [N, A]) and the video's features bilinearly sampled at their fitted
    projections (``fit_vertices`` [L, N, 3], ``camera`` at feature resolution, ``features``
    [L, A, h, w], normalised per pixel here); a projection outside the image counts 0."""
    from ..core.reproject import bilinear_weights

    L, A, h, w = features.shape
    a = np.asarray(vertex_features, np.float32)[rows]
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    out = np.zeros((L, len(rows)))
    for l in range(L):
        uv, _ = project(fit_vertices[l, rows], camera)
        Wb = bilinear_weights(uv - 0.5, (h, w)).tocsc()
        cols = np.flatnonzero(np.diff(Wb.indptr))
        X = np.asarray(features[l], np.float32).reshape(A, -1)[:, cols].T
        X /= np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)
        t = np.asarray(Wb[:, cols] @ X)
        c = np.sum(t * a, axis=1) / np.maximum(np.linalg.norm(t, axis=1), 1e-12)
        out[l] = np.where(np.linalg.norm(t, axis=1) > 0, c, 0.0)
    return out


def fitted_cosine(fit_vertices: np.ndarray, rows: np.ndarray, vertex_features: np.ndarray, features,
                  camera: Camera) -> np.ndarray:
    """[L] the mean over the vertices of :func:`fitted_cosines`."""
    return fitted_cosines(fit_vertices, rows, vertex_features, features, camera).mean(axis=1)


def vanished_shares(fitted: np.ndarray, reference_frame: int, lost_cosine: float = 0.5,
                    drop: float = 0.3) -> np.ndarray:
    """[L] per frame, the share of vertices whose fitted cosine ``fitted`` [L, n] (as
    :func:`fitted_cosines`) is below ``lost_cosine`` and at least ``drop`` below the vertex's
    own median over the frames other than ``reference_frame``: vertices that usually match the
    video and stop matching in that frame. 0 everywhere when n = 0 or there is one frame."""
    fitted = np.asarray(fitted, np.float64)
    L, n = fitted.shape
    others = [l for l in range(L) if l != reference_frame]
    if n == 0 or not others:
        return np.zeros(L)
    own = np.median(fitted[others], axis=0)  # [n] each vertex's usual fitted cosine
    return ((fitted < lost_cosine) & (fitted < own[None, :] - drop)).mean(axis=1)


def rise_over_clip(values: np.ndarray, reference_frame: int) -> np.ndarray:
    """[L] each frame's ``values`` [L] minus their median over the frames other than
    ``reference_frame`` (zeros when there is no other frame): how far a frame stands out of its
    own clip, what the per-frame flags compare with their thresholds."""
    x = np.asarray(values, np.float64)
    others = [l for l in range(len(x)) if l != reference_frame]
    return x - float(np.median(x[others])) if others else np.zeros(len(x))


def body_rotation_steps(fit_vertices: np.ndarray) -> np.ndarray:
    """[L] rotation angle (radians) of the best rigid fit (Kabsch) of each frame's vertices onto
    the previous frame's; 0 for frame 0."""
    V = np.asarray(fit_vertices, np.float64)
    out = np.zeros(len(V))
    for l in range(1, len(V)):
        a, b = V[l - 1] - V[l - 1].mean(0), V[l] - V[l].mean(0)
        U, _, Wt = np.linalg.svd(b.T @ a)
        d = np.sign(np.linalg.det(U @ Wt))
        R = U @ np.diag([1.0, 1.0, d]) @ Wt
        out[l] = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return out


def relative_render_error(fit_error: np.ndarray, static_error: np.ndarray, reference_frame: int) -> float:
    """The fit's render error over that of the unmoved mesh: ``sum fit_error[l] / sum
    static_error[l]`` over the frames other than the reference frame where both are finite
    (fit_error, static_error: [L] mean ``1 - cos`` of the fit and of the reference pose held
    still). 0: the rendering matches the video; 1: no better than not moving; above 1: worse.
    NaN when no frame has both; +inf when the unmoved mesh renders the video exactly and the
    fit does not.

    Why relative: how well a fit can match a video's features depends on the asset and the
    video (thin limbs, noise, resolution), and so does its absolute render error; the error
    the unmoved mesh leaves measures how much there was to explain. Over the issue-14 benchmark
    fits this ratio ranks them by their true error (MPJPE or PVE over the static pose's) with
    Spearman 0.76-0.78 against 0.46-0.49 for the match-only risk (docs/issue14_realistic_features.md).
    """
    fe, fe0 = np.asarray(fit_error, np.float64), np.asarray(static_error, np.float64)
    keep = np.isfinite(fe) & np.isfinite(fe0)
    keep[reference_frame] = False
    if not keep.any():
        return float("nan")
    num, den = float(fe[keep].sum()), float(fe0[keep].sum())
    if den <= 0.0:
        return 0.0 if num <= 0.0 else float("inf")
    return num / den


def plausibility(quality: dict, fit_vertices: np.ndarray, faces: np.ndarray, matches, vertex_features,
                 features, camera: Camera, reference_frame: int, *, fit_error: np.ndarray,
                 static_error: np.ndarray, max_penetration: float = MAX_PENETRATION,
                 min_cosine_ratio: float = MIN_COSINE_RATIO, max_turn_deg: float = MAX_TURN_DEG,
                 lost_cosine: float = 0.5, vanish_drop: float = 0.3,
                 max_vanished_rise: float = MAX_VANISHED_RISE) -> dict:
    """Add the plausibility signals to a :func:`frame_quality` record (in place, returned).

    Per frame: ``interpenetration`` (:func:`interpenetration`, above the reference frame's),
    ``fitted_cosine`` (:func:`fitted_cosine` over the matched vertices) and ``turn_deg``
    (:func:`body_rotation_steps`). A frame is flagged when its interpenetration exceeds the
    reference's by ``max_penetration`` ("the fitted mesh penetrates itself"), its fitted
    cosine falls below ``min_cosine_ratio`` of the reference frame's neighbours' median
    ("features at the fitted vertices disagree", e.g. a turned body), or the body turns more
    than ``max_turn_deg`` within one frame, or the ``vanished_share`` rises more than
    ``max_vanished_rise`` above its median over the clip ("part of the object does not match
    the video": a part that vanished from the features, as in the issue-14 dropout variant).
    ``vanished_share``: the share of matched vertices whose fitted cosine in that frame is below
    ``lost_cosine`` and at least ``vanish_drop`` below their own median over the clip; ``lost_share``
    (reported, not flagged): the share below ``lost_cosine``.

    Why a vertex's own median: a vertex that matches poorly all clip long (noise, drift, a thin
    part) says nothing about one frame; one that matched and stops matching does. Over the
    issue-14 benchmark's dropout fits (8 cases, noise 0.02 and 0.1, drift seeds 0-1) the
    vanished share flags the faded frames in 32 of 32 fits, the plain lost share (rise above
    0.06) in 25, with fewer flags on well-fitted frames (37 against 40) and fewer good fits
    flagged (7 against 9 of 46; thresholds chosen on seed 0, seed 1 held out: benchmarks/quality_flags.py,
    docs/results/quality_flags.md). ``risk`` (higher = worse, no ground truth): the
    :func:`relative_render_error` of ``fit_error`` [L] (the one :func:`frame_quality` was given)
    and ``static_error`` [L] (the per-frame fit error of the reference pose held still,
    :meth:`ReferenceObjective.static_error`) plus the mean excess
    interpenetration (x10): the render error alone ranks fits of the exact render objective
    poorly (Spearman 0.45 over 40 benchmark fits: they match the rendering also where the pose is
    wrong), with the interpenetration 0.72. Per frame, ``static_cosine`` is the unmoved mesh's
    cosine.
    """
    pen = interpenetration(fit_vertices, faces)
    pen = np.maximum(pen - pen[reference_frame], 0.0)
    fcv = fitted_cosines(fit_vertices, matches.vertices, vertex_features, features, camera)
    fc = fcv.mean(axis=1)
    others = [l for l in range(len(fc)) if l != reference_frame]
    lost = (fcv < lost_cosine).mean(axis=1) if fcv.shape[1] else np.zeros(len(fc))
    vanished = vanished_shares(fcv, reference_frame, lost_cosine, vanish_drop)
    fc_ref = float(np.median(fc[others])) if others else 1.0
    fc_top = float(np.quantile(fc[others], 0.9)) if others else 1.0
    turn = np.degrees(body_rotation_steps(fit_vertices))
    vanished_rise = rise_over_clip(vanished, reference_frame)
    static = np.asarray(static_error, np.float64)
    for l, rec in enumerate(quality["frames"]):
        rec["static_cosine"] = float(1.0 - static[l]) if np.isfinite(static[l]) else None
        rec["interpenetration"] = float(pen[l])
        rec["fitted_cosine"] = float(fc[l])
        rec["turn_deg"] = float(turn[l])
        rec["lost_share"] = float(lost[l])
        rec["vanished_share"] = float(vanished[l])
        if l == reference_frame:
            continue
        if pen[l] > max_penetration:
            rec["flags"].append(PENETRATES)
        if fc[l] < min_cosine_ratio * fc_ref:
            rec["flags"].append(FITTED_DISAGREES)
        if turn[l] > max_turn_deg:
            rec["flags"].append(TURN)
        if vanished_rise[l] > max_vanished_rise:
            rec["flags"].append(VANISHED)
        if rec["flags"] and l not in quality["flagged"]:
            quality["flagged"].append(l)
    quality["flagged"].sort()
    quality["ok"] = not quality["flagged"]
    cos_loss = float(np.mean(np.maximum(fc_top - fc[others], 0.0))) if others else 0.0
    implausible = 10.0 * float(np.mean(pen[others])) if others else 0.0
    relative = relative_render_error(fit_error, static, reference_frame)
    quality["relative_render_error"] = relative
    quality["risk"] = float(relative + implausible)
    quality["plausibility"] = {"mean_interpenetration": float(np.mean(pen[others])) if others else 0.0,
                               "fitted_cosine_median": fc_ref, "fitted_cosine_loss": cos_loss,
                               "max_turn_deg": float(turn.max())}
    return quality
