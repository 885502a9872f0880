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
"""
from __future__ import annotations

import numpy as np

from .camera import Camera, project


def frame_quality(matches, fit_vertices: np.ndarray, camera: Camera, fit_error: np.ndarray,
                  reference_frame: int, *, max_residual: float = 2.0, min_inlier_ratio: float = 0.5,
                  max_cos_drop: float = 0.15) -> dict:
    """Per-frame quality records and flags.

    matches: :class:`~md_classic.correspond.Matches`; fit_vertices: [L, N, 3] fitted vertices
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
                reasons.append("few feature matches")
            if med_res[l] > max_residual:
                reasons.append("motion does not explain the matches")
            if not np.isfinite(cos[l]) or cos[l] < cos_ref - max_cos_drop:
                reasons.append("rendered features disagree with the video")
        if reasons:
            flagged.append(l)
        frames.append({"frame": l, "inlier_share": float(share[l]),
                       "median_residual_px": float(med_res[l]) if np.isfinite(med_res[l]) else None,
                       "cosine": float(cos[l]) if np.isfinite(cos[l]) else None,
                       "flags": reasons})
    score = float(np.mean([share[l] * np.exp(-max(med_res[l], 0) / max_residual) for l in others])) if others else 1.0
    return {"frames": frames, "flagged": flagged, "ok": not flagged, "score": score}
