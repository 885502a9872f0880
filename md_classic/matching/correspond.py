"""Semantic correspondences: every reference-visible vertex matched into every frame by feature.

Video-diffusion features are semantic: a point of the object keeps (roughly) its feature as it
moves. So instead of descending the render loss, md_classic's default fit first *matches* each
vertex into each frame and then fits the pose to those 2-D matches
(:class:`~md_classic.objectives.correspondence.CorrespondenceObjective`). Matching (per frame l):

1. score of vertex n at target pixel p = cos(a_n, t_p) over the whole feature map; because a_n
   is a bilinear mix of reference pixels, scores are computed once per reference footprint pixel
   (``C = F_ref[footprint] @ T_l``) and mixed, which is exact;
2. the integer argmax is refined to sub-pixel: the position within one pixel of it whose
   bilinearly interpolated target feature has the highest cosine (searched on a 1/8-pixel
   grid; the reference vertex features are bilinear samples as well), or a 3x3 soft-argmax;
3. forward-backward check: the matched target feature, matched back into the reference frame's
   footprint, must land within ``fb_threshold`` feature pixels of the vertex's own projection;
4. confidence weight ``cos^4`` of the match.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from ..core.camera import Camera, project
from ..core.render import EPS
from ..core.reproject import bilinear_weights


@dataclass
class Matches:
    """Correspondences of the reference-visible vertices in every frame.

    vertices: [n] indices of the matched (reference-visible) vertices;
    uv: [L, n, 2] matched positions in feature-pixel coordinates (u right, v down, centres +0.5);
    weight: [L, n] confidence (cos^4), zero for rejected matches (failed check);
    cos: [L, n] cosine of the vertex feature and the target at the match (NaN: supplied tracks);
    fb_error: [L, n] forward-backward distance in feature pixels (NaN: supplied tracks);
    reference_uv: [n, 2] the vertices' projections in the reference frame.
    """

    vertices: np.ndarray
    uv: np.ndarray
    weight: np.ndarray
    cos: np.ndarray
    fb_error: np.ndarray
    reference_uv: np.ndarray
    # second candidates (match_vertices(alternatives=R)): the best-scoring position at least R
    # feature pixels from the first, [L, n, 2], and its cosine [L, n]; None when not searched
    alt_uv: np.ndarray | None = None
    alt_cos: np.ndarray | None = None
    # two-scale matching (match_two_scales): {"disagreement": share of the (frame, vertex) pairs
    # both scales matched where they lie more than DISAGREE_PX apart, "noisy": whether the fine
    # matches that disagree were dropped}; None for one scale or supplied tracks
    scales: dict | None = None

    def subset(self, rows: np.ndarray) -> "Matches":
        """The matches of the vertices among ``rows`` [n'] (mesh indices), renumbered to their
        positions in rows (for an objective over a :meth:`vertex_subset` of the model)."""
        rows = np.asarray(rows, dtype=np.int64)
        pos = np.full(max(int(rows.max(initial=-1)), int(self.vertices.max(initial=-1))) + 1, -1, np.int64)
        pos[rows] = np.arange(len(rows))
        keep = np.flatnonzero(pos[self.vertices] >= 0)
        return Matches(pos[self.vertices[keep]], self.uv[:, keep], self.weight[:, keep], self.cos[:, keep],
                       self.fb_error[:, keep], self.reference_uv[keep],
                       None if self.alt_uv is None else self.alt_uv[:, keep],
                       None if self.alt_cos is None else self.alt_cos[:, keep], self.scales)

    def ambiguous(self, margin: float) -> np.ndarray:
        """[L, n] bool: where the second candidate (``alt_cos``, needs alternatives) scores within
        ``margin`` (cosine) of the first match: two places look alike."""
        if self.alt_uv is None or self.alt_cos is None:
            raise ValueError("ambiguity needs matches with alternatives (match_vertices(alternatives=...))")
        return np.isfinite(self.alt_cos) & (self.alt_cos >= self.cos - float(margin))

    def seen_only(self, seen: np.ndarray) -> "Matches":
        """These matches with the weight of every (frame, vertex) the pose does not show set to 0.

        seen: [L, N] bool over the mesh's vertices (indexed like ``vertices``), e.g. the
        visibility of a fitted pose (:func:`md_classic.core.raycast.seen_vertices`). A vertex
        hidden in frame l has no true place in that frame's features: its argmax lands on
        whatever looks alike in front of it (the mirror limb, when mirror parts share features).
        """
        seen = np.asarray(seen, dtype=bool)
        if seen.ndim != 2 or seen.shape[0] != self.uv.shape[0]:
            raise ValueError(f"seen must be [L={self.uv.shape[0]}, N] bool, got shape {seen.shape}")
        return replace(self, weight=np.where(seen[:, self.vertices], self.weight, 0.0))

    def stats(self) -> list[dict]:
        """Per-frame match statistics: share of vertices kept, median cosine and fb error."""
        out = []
        for l in range(self.uv.shape[0]):
            keep = self.weight[l] > 0
            cos, fb = self.cos[l][keep], self.fb_error[l][keep]
            measured = keep.any() and np.isfinite(cos).all()  # supplied tracks carry neither (NaN)
            out.append({"frame": l, "inlier_share": float(keep.mean()) if keep.size else 0.0,
                        "median_cos": float(np.median(cos)) if measured else None,
                        "median_fb_px": float(np.median(fb)) if measured else None})
        return out


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def match_vertices(vertices: np.ndarray, visible: np.ndarray, camera: Camera,
                   unit_frames, reference_frame: int, *, fb_threshold: float = 1.5,
                   temperature: float = 0.02, chunk: int = 2048,
                   channels: int | None = None, scores: str = "auto",
                   search: str = "candidates", margin: float = 0.2,
                   search_channels: int = 32, refine: str = "bilinear",
                   alternatives: float | None = None) -> Matches:
    """Match the reference-visible vertices into every frame.

    vertices: [N, 3] mesh in the reference pose; visible: [N] bool (reference visibility);
    camera: the camera at feature resolution (h, w); unit_frames: callable ``l -> [h*w, A]``
    unit-length target features of frame l; reference_frame: index of the reference frame.
    channels: optional channel compression: match in the span of the reference footprint's
    top ``channels`` principal directions (features projected and re-normalised there). The
    score map costs ``channels / A`` of the exact search; off (None) by default, its effect on
    fit errors is measured in ``benchmarks/pose_fitting.py --match-channels``.
    scores: how the exact score maps are computed: ``"pixels"`` (through the pixel-to-pixel
    map), ``"direct"`` (vertex features times targets) or ``"auto"`` (the cheaper one).
    search: ``"exact"`` scores every vertex against every target pixel at full channels;
    ``"candidates"`` (default) first scores the target pixels against each reference footprint
    pixel approximately (the features projected on the footprint's top ``search_channels``
    principal directions, or exactly when there are few channels), keeps every target pixel
    within ``margin`` (cosine units) of some footprint pixel's best, plus their 8-neighbours, and
    takes the exact full-channel argmax, soft-argmax and backward match over that set. A vertex's
    score map is a convex mix of at most four footprint pixels' maps, so its exact maximum lies
    in the set unless the approximation errs by more than the margin; the matches equal the
    exact search's for all but a few vertices in ten thousand (tests/test_correspond.py,
    benchmarks/speed.py), and a frame with no clear maximum falls back towards the full search.
    refine: sub-pixel refinement of the integer maximum: ``"bilinear"`` (default: the best
    bilinearly interpolated position within one pixel, :func:`_bilinear_refine`; median match
    error 0.58 against 0.76 px for the soft-argmax on the humanoid jump, and lower fit errors on
    13 of the 16 pose-fitting cases, README) or ``"softargmax"`` (a 3x3 soft-argmax at
    ``temperature``).
    alternatives: also find each vertex's second candidate, the best-scoring position at least
    this many feature pixels from the first (same refinement; ``Matches.alt_uv`` / ``alt_cos``):
    where a feature is shared by two parts (mirror-symmetric limbs), both places score alike
    and the argmax alone picks one at random (md_classic.optim.ambiguity).
    """
    h, w = camera.image_size
    idx = np.flatnonzero(visible)
    uv_ref, _ = project(np.asarray(vertices, np.float64)[idx], camera)
    xy = uv_ref - 0.5  # pixel-index coordinates
    Wv = bilinear_weights(xy, (h, w))  # [n, h*w]
    # Reference pixels that vertices sample from, plus a margin for the backward match.
    used = np.zeros(h * w, dtype=bool)
    used[Wv.indices] = True
    support = np.flatnonzero(_dilate(used.reshape(h, w), 2).ravel())
    # float32 throughout: a float64 sparse factor would upcast (copy) the [q, h*w] score map
    # of every frame and run the product in float64, ~10x slower (benchmarks/speed.py).
    Wv = Wv[:, support].tocsr().astype(np.float32)  # [n, q]
    frame_of = _frame_reader(unit_frames)
    ref = np.ascontiguousarray(frame_of(reference_frame).rows(support), dtype=np.float32)  # [q, A]
    project_channels = None
    if channels is not None and 0 < channels < ref.shape[1]:
        basis = principal_directions(ref, channels)  # of the reference support's features

        def project_channels(x):
            y = x @ basis
            return y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), EPS)

        ref = project_channels(ref)
    a = np.asarray(Wv @ ref)  # [n, A] the vertex features (before normalisation)
    a_norm = np.maximum(np.linalg.norm(a, axis=1), EPS)
    sup_xy = np.stack([support % w, support // w], axis=1).astype(np.float64)
    L = _n_frames(unit_frames)
    n = len(idx)
    uv = np.zeros((L, n, 2))
    cos = np.zeros((L, n))
    fb = np.zeros((L, n))
    alt = alternatives is not None and alternatives > 0
    if alt:
        alt_uv, alt_cos = uv.copy(), np.full((L, n), -np.inf)
        r_alt = float(alternatives)
        ri = int(np.floor(r_alt))
        dgy, dgx = np.mgrid[-ri:ri + 1, -ri:ri + 1]
        near = dgx ** 2 + dgy ** 2 <= r_alt ** 2  # the disc's pixel offsets (not "at least r away")
        disc = np.stack([dgx[near], dgy[near]], axis=1)  # [|disc|, 2]
    gy, gx = np.mgrid[-1:2, -1:2]
    offsets = np.stack([gx.ravel(), gy.ravel()], 1)  # [9, 2]
    # Two exact ways to the vertex scores S = Wv (ref T^T): through the pixel-to-pixel map
    # C = ref T^T [q, h*w] (q A h w multiply-adds, then a sparse product with ~4 taps per row),
    # or directly as a T^T with a = Wv ref (n A h w). The first wins when the footprint has
    # fewer pixels than vertices at high channel counts; the second at few channels, where the
    # sparse product dominates (about 8 multiply-add equivalents per tap, measured).
    A_eff = ref.shape[1]
    if scores not in ("auto", "pixels", "direct"):
        raise ValueError(f"scores must be 'auto', 'pixels' or 'direct', got {scores!r}")
    if search not in ("exact", "candidates"):
        raise ValueError(f"search must be 'exact' or 'candidates', got {search!r}")
    if refine not in ("bilinear", "softargmax"):
        raise ValueError(f"refine must be 'bilinear' or 'softargmax', got {refine!r}")
    direct = (n - len(support)) * A_eff < 32 * n if scores == "auto" else scores == "direct"
    if search == "candidates":
        fp = np.flatnonzero(used[support])  # the support pixels the vertices actually sample
        cand = _CandidateSearch(ref, fp, Wv[:, fp].tocsr(), a, (h, w), margin, search_channels)
    for l in range(L):
        if l == reference_frame:
            uv[l], cos[l], fb[l] = uv_ref, 1.0, 0.0
            if alt:
                alt_uv[l] = uv_ref
            continue
        fr = frame_of(l)
        if project_channels is not None:
            fr = GivenUnitFrame(project_channels(fr.unit()))
        if search == "candidates":
            scores_of, pixels_of, column_of = cand.frame(fr)
            C = None
        else:
            T = fr.unit()  # [h*w, A]
            C = None if direct else ref @ T.T  # [q, h*w] pixel-to-pixel cosines
        for s in range(0, n, chunk):
            e = min(s + chunk, n)
            rows = np.arange(e - s)
            if search == "candidates":
                S = scores_of(s, e)  # [c, |U|] exact scores over the candidate pixels
                arg = np.argmax(S, axis=1)
                best, smax = pixels_of[arg], S[rows, arg]
            else:
                # [c, h*w] unnormalised vertex scores
                S = a[s:e] @ T.T if direct else np.asarray(Wv[s:e] @ C)
                best = np.argmax(S, axis=1)
                smax = S[rows, best]
            bx, by = best % w, best // w
            # sub-pixel refinement around the integer maximum from its 3x3 neighbours' scores
            nx = np.clip(bx[:, None] + offsets[None, :, 0], 0, w - 1)
            ny = np.clip(by[:, None] + offsets[None, :, 1], 0, h - 1)
            if search == "candidates":  # the neighbours are in the candidate set by construction
                nb = S[rows[:, None], column_of[ny * w + nx]] / a_norm[s:e, None]
            else:
                nb = S[rows[:, None], ny * w + nx] / a_norm[s:e, None]
            if refine == "bilinear":
                uv[l, s:e] = _bilinear_refine(fr, best, bx, by, ny * w + nx, nb)
            else:
                wts = np.exp((nb - nb.max(axis=1, keepdims=True)) / temperature)
                wts /= wts.sum(axis=1, keepdims=True)
                uv[l, s:e, 0] = np.sum(wts * nx, axis=1) + 0.5
                uv[l, s:e, 1] = np.sum(wts * ny, axis=1) + 0.5
            cos[l, s:e] = smax / a_norm[s:e]
            if alt:  # the best position outside a disc of radius `alternatives` around the first
                px = pixels_of if search == "candidates" else np.arange(h * w)
                # S with the disc's pixels set to -inf: the disc's few offsets are scattered
                # into a copy (not a distance test over every candidate pixel of every row)
                S2 = np.array(S)
                dx, dy = disc[:, 0], disc[:, 1]
                qx, qy = bx[:, None] + dx[None, :], by[:, None] + dy[None, :]  # [c, |disc|]
                inside = (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
                flat = np.where(inside, qy * w + qx, 0)
                cols_in = column_of[flat] if search == "candidates" else flat
                hit = inside & (cols_in >= 0)
                S2[np.broadcast_to(rows[:, None], hit.shape)[hit], cols_in[hit]] = -np.inf
                arg2 = np.argmax(S2, axis=1)
                best2 = px[arg2]
                b2x, b2y = best2 % w, best2 // w
                n2x = np.clip(b2x[:, None] + offsets[None, :, 0], 0, w - 1)
                n2y = np.clip(b2y[:, None] + offsets[None, :, 1], 0, h - 1)
                cols = column_of[n2y * w + n2x] if search == "candidates" else n2y * w + n2x
                # a candidate-set edge pixel may lack neighbours: they count as poor positions
                nb2 = np.where(cols >= 0, S[rows[:, None], np.maximum(cols, 0)] / a_norm[s:e, None], -1.0)
                alt_uv[l, s:e] = _bilinear_refine(fr, best2, b2x, b2y, n2y * w + n2x, nb2)
                # only a second peak (a local maximum) is another place; the best pixel on the
                # disc's rim is usually the first peak's flank
                peak = nb2[:, 4] >= nb2.max(axis=1) - 1e-6
                alt_cos[l, s:e] = np.where(peak, S2[rows, arg2] / a_norm[s:e], -np.inf)
            # backward match of each matched target pixel: its best reference support pixel
            if C is not None:
                q = np.argmax(C[:, best], axis=0)
            else:  # exact, once per distinct matched pixel
                ub, inv = np.unique(best, return_inverse=True)
                q = np.argmax(ref @ fr.rows(ub).T, axis=0)[inv]
            fb[l, s:e] = np.linalg.norm(sup_xy[q] - xy[s:e], axis=1)
    weight = np.where(fb <= fb_threshold, np.clip(cos, 0.0, 1.0) ** 4, 0.0)
    weight[reference_frame] = 0.0  # the reference frame is pinned; its matches carry no information
    if alt:
        return Matches(idx, uv, weight, cos, fb, uv_ref, alt_uv, alt_cos)
    return Matches(idx, uv, weight, cos, fb, uv_ref)


def matches_from_tracks(tracks, fitted_index: np.ndarray, video_size: tuple[int, int], camera: Camera,
                        rest_vertices: np.ndarray, reference_frame: int) -> Matches:
    """User-supplied 2-D tracks (:class:`~md_classic.io.tracks.Tracks`, video pixels, input-mesh
    vertex indices) as :class:`Matches` of the fitted model.

    fitted_index: [N_in] the fitted vertex of each input vertex, -1 where preprocessing dropped
    it (its tracks are dropped); video_size: (H, W) of the tracks' pixels; camera: the camera at
    feature resolution (fitting frame); rest_vertices: [N, 3] the fitted mesh in the reference
    pose. Positions are rescaled to feature pixels (the image corner stays at 0, so pixel
    centres map to pixel centres); cos and fb_error are NaN (not measured); the reference frame
    gets weight 0 as matched frames do (it is pinned).
    """
    H, W = video_size
    h, w = camera.image_size
    rows = np.asarray(fitted_index, np.int64)[tracks.vertices]
    keep = np.flatnonzero(rows >= 0)
    uv = tracks.uv[:, keep] * np.array([w / W, h / H])
    weight = tracks.weight[:, keep].copy()
    weight[reference_frame] = 0.0
    L, n = weight.shape
    uv_ref, _ = project(np.asarray(rest_vertices, np.float64)[rows[keep]], camera)
    return Matches(rows[keep], uv, weight, np.full((L, n), np.nan), np.full((L, n), np.nan), uv_ref)


REFINE_STEPS = 8  # sub-pixel positions per pixel searched by the bilinear refinement


@functools.lru_cache(maxsize=4)
def _bilinear_grid(steps: int = REFINE_STEPS):
    """Sub-pixel offsets (dx, dy) [g] over +-1 pixel, the bilinear (tent) weights [g, 9] of the
    3x3 neighbours at each, and their outer products [g, 81] (float32)."""
    off = np.arange(-steps, steps + 1) / steps
    dy, dx = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))
    gy, gx = (a.ravel() for a in np.mgrid[-1:2, -1:2])
    Wt = (np.maximum(0.0, 1 - np.abs(gx[None] - dx[:, None])) * np.maximum(0.0, 1 - np.abs(gy[None] - dy[:, None])))
    WW = np.einsum("gi,gj->gij", Wt, Wt).reshape(len(dx), 81)
    return dx, dy, Wt.astype(np.float32), WW.astype(np.float32)


def _bilinear_refine(fr, best, bx, by, patch, nb):
    """Sub-pixel match: the position within +-1 pixel of the integer maximum whose bilinearly
    interpolated target feature has the highest cosine with the vertex feature (the reference
    vertex features are bilinear samples too). patch [c, 9] the 3x3 neighbour pixels, nb [c, 9]
    their cosines. Returns uv [c, 2] (pixel centres at +0.5)."""
    dx, dy, Wt, WW = _bilinear_grid()
    ub, first, inv = np.unique(best, return_index=True, return_inverse=True)
    P = patch[first]  # [u, 9] one patch per distinct matched pixel
    up, pinv = np.unique(P, return_inverse=True)
    Tu = np.ascontiguousarray(fr.rows(up))[pinv.reshape(P.shape)]  # [u, 9, A] float32
    # float32 throughout (batched BLAS for the neighbour dots): the values only rank grid points
    G = np.matmul(Tu, Tu.transpose(0, 2, 1)).reshape(len(ub), 81)[inv]  # [c, 81]
    num = np.asarray(nb, np.float32) @ Wt.T  # [c, g] numerators: bilinear mixes of the cosines
    den = np.sqrt(np.maximum(G @ WW.T, np.float32(1e-12)))  # norms of the mixed target features
    f = num / den
    k = np.argmax(f, axis=1)
    return np.stack([bx + 0.5 + dx[k], by + 0.5 + dy[k]], axis=1)


def principal_directions(x: np.ndarray, k: int) -> np.ndarray:
    """[A, k] float32: the top-k principal directions (uncentred) of the rows of x [q, A]."""
    x64 = np.asarray(x, np.float64)
    _, vecs = np.linalg.eigh(x64.T @ x64)  # ascending eigenvalues
    return np.ascontiguousarray(vecs[:, ::-1][:, :k]).astype(np.float32)


_APPROX_ROWS = 256  # footprint pixels per block of the candidate search's approximate scores


class _CandidateSearch:
    """Candidate target pixels of one frame, then exact vertex scores over them.

    ref: [q, A] unit features of the reference support; fp: [f] indices (into the support) of
    the footprint pixels the vertices sample; Wv_fp: [n, f] the vertices' bilinear weights on
    them; a: [n, A] the vertex features; size: (h, w) of the feature map; margin: keep target
    pixels scoring within this of a footprint pixel's best; search_channels: dimension of the
    approximate scores (the footprint's principal directions; exact when A <= 2 * it).
    """

    def __init__(self, ref, fp, Wv_fp, a, size, margin, search_channels):
        self.ref_fp = np.ascontiguousarray(ref[fp])  # [f, A]
        self.Wv_fp, self.a, self.size, self.margin = Wv_fp, a, size, float(margin)
        A = ref.shape[1]
        self.basis = None
        if A > 2 * search_channels:
            self.basis = principal_directions(self.ref_fp, search_channels)
            self.ref_k = self.ref_fp @ self.basis  # [f, k]
        # pixel route (footprint scores mixed by the sparse weights) or direct (n A per pixel)
        n, f = Wv_fp.shape
        self.direct = n * A <= f * A + 8 * Wv_fp.nnz

    def frame(self, fr):
        """fr: the target frame (:class:`FrameFeatures`) -> (scores(s, e) -> [e - s, |U|] exact
        scores of vertices s:e at the candidate pixels, U [|U|] the candidate pixel indices,
        column [h*w] the column of each pixel in U (-1 outside))."""
        h, w = self.size
        if self.basis is None:
            R, Tt = self.ref_fp, fr.unit().T  # approximate scores R @ Tt: [f, h*w]
        else:
            R, Tt = self.ref_k, fr.project(self.basis).T
        Tt = np.ascontiguousarray(Tt)
        # in blocks of footprint rows: the full [f, h*w] score map (~100 MB for an SMPL-sized
        # footprint at 88x160) would be written and read back twice
        keep = np.zeros(h * w, dtype=bool)
        for s in range(0, len(R), _APPROX_ROWS):
            approx = R[s:s + _APPROX_ROWS] @ Tt
            approx -= approx.max(axis=1, keepdims=True) - self.margin
            keep |= (approx >= 0).any(axis=0)
        # with the 8-neighbours, so the refinement window of any maximum is in the set
        U = np.flatnonzero(_dilate(keep.reshape(h, w), 1).ravel())
        column = np.full(h * w, -1, dtype=np.int64)
        column[U] = np.arange(len(U))
        TU = fr.rows(U)  # [|U|, A] unit features of the candidates only
        if self.direct:
            return (lambda s, e: self.a[s:e] @ TU.T), U, column
        C = self.ref_fp @ TU.T  # [f, |U|] exact footprint scores
        return (lambda s, e: np.asarray(self.Wv_fp[s:e] @ C)), U, column


def _n_frames(unit_frames) -> int:
    n = getattr(unit_frames, "n_frames", None)
    if n is None:
        raise TypeError("unit_frames must expose n_frames")
    return int(n)


class FrameFeatures:
    """One frame's features, normalised to unit length only where asked for.

    X: [A, h*w] float32 raw features (the file's layout); norms: [h*w] float32 pixel norms. The
    candidate search reads a few thousand of a frame's pixels at full channels, so normalising
    the whole frame (a write of the [h*w, A] map) is skipped; :meth:`unit` and :meth:`rows` give
    :func:`~md_classic.objectives.reference.unit_features`' numbers bit for bit, :meth:`project` its product
    with a basis up to rounding.
    """

    def __init__(self, X: np.ndarray, norms: np.ndarray):
        self.X = X
        self.norms = np.maximum(norms, np.float32(EPS))

    def unit(self) -> np.ndarray:
        """[h*w, A] unit features of every pixel (a transposed view)."""
        return (self.X / self.norms).T

    def rows(self, pixels: np.ndarray) -> np.ndarray:
        """[len(pixels), A] unit features of the given pixels (a transposed view)."""
        out = np.take(self.X, pixels, axis=1)  # ~1.7x faster than fancy indexing plus a divide
        out /= self.norms[pixels]
        return out.T

    def project(self, basis: np.ndarray) -> np.ndarray:
        """[h*w, k] unit features times basis [A, k], without normalising the [h*w, A] map."""
        return (basis.T @ self.X / self.norms).T


class GivenUnitFrame:
    """:class:`FrameFeatures`' interface over a frame's unit features T [h*w, A] already made."""

    def __init__(self, T: np.ndarray):
        self.T = np.asarray(T, dtype=np.float32)

    def unit(self) -> np.ndarray:
        return self.T

    def rows(self, pixels: np.ndarray) -> np.ndarray:
        return self.T[pixels]

    def project(self, basis: np.ndarray) -> np.ndarray:
        return self.T @ basis


class UnitFrames:
    """Unit-length features of a [L, A, h, w] (maybe memory-mapped) video, frame by frame.

    ``unit_frames(l)`` -> [h*w, A] unit features of frame l; ``unit_frames.frame(l)`` -> its
    :class:`FrameFeatures` (normalised on demand). norms: optional [L, h*w] pixel norms already
    computed by another pass over the video (the reference objective's background term
    computes them, :attr:`~md_classic.objectives.reference.ReferenceObjective.pixel_norms`).
    """

    def __init__(self, features: np.ndarray, norms: np.ndarray | None = None):
        self.features = features
        self.n_frames = features.shape[0]
        self.norms = norms

    def frame(self, l: int) -> FrameFeatures:
        A = self.features.shape[1]
        X = np.asarray(self.features[l], dtype=np.float32).reshape(A, -1)
        if self.norms is not None:
            n = self.norms[l]
        else:  # as unit_features: float64 accumulation
            n = np.sqrt(np.einsum("ap,ap->p", X, X, dtype=np.float64)).astype(np.float32)
        return FrameFeatures(X, n)

    def __call__(self, l: int) -> np.ndarray:
        return self.frame(l).unit()


def _frame_reader(unit_frames):
    """``l -> FrameFeatures``-like for a :class:`UnitFrames` or any callable ``l -> [h*w, A]``."""
    if hasattr(unit_frames, "frame"):
        return unit_frames.frame
    return lambda l: GivenUnitFrame(unit_frames(l))


# ------------------------------------------------------------------ two-scale matching

COARSE_SIGMA = 0.7  # feature pixels: the coarse scale's Gaussian (benchmarks/pose_fitting.py, README)
COARSE_WEIGHT = 0.5  # confidence factor of a coarse match used where the fine one failed
# Noisy features: a fine and a coarse match of the same vertex and frame "disagree" when more
# than DISAGREE_PX feature pixels apart. Where they disagree on more than NOISY_SHARE of the
# pairs both scales matched (outside the reference frame), the fine scale is taken as
# noise-dominated and its disagreeing matches are dropped. Measured (benchmark cases,
# docs/issue14_realistic_features.md): the share is at most 0.26 at noise 0.02 (104 set-ups:
# every case, feature variant and drift seed, so none of them changes), 0.07-0.48 with unique
# and 0.25-0.61 with realistic features at noise 0.1 (seed 0); on the procedural tube at noise
# 0.1 with mirror-shared features 66% of the accepted fine matches lie over 2 pixels from the
# truth against 27% of the coarse ones.
DISAGREE_PX = 2.0
NOISY_SHARE = 0.3
COARSE_CHANNELS = 32  # above this many channels the coarse scale works in the top principal directions


def smooth_unit_features(T: np.ndarray, size: tuple[int, int], sigma: float) -> np.ndarray:
    """[h*w, k] unit features T (any memory layout) blurred over the image by a Gaussian of
    ``sigma`` pixels (edges repeated, 3 sigma support) and renormalised to unit length."""
    import scipy.ndimage as ndi

    h, w = size
    X = np.ascontiguousarray(np.asarray(T, np.float32).T).reshape(-1, h, w)  # [k, h, w] planes
    X = ndi.gaussian_filter1d(X, sigma, axis=1, mode="nearest", truncate=3.0)
    X = ndi.gaussian_filter1d(X, sigma, axis=2, mode="nearest", truncate=3.0)
    X = X.reshape(len(X), -1)
    return (X / np.maximum(np.linalg.norm(X, axis=0), np.float32(EPS))).T


class SmoothedFrames:
    """Frame reader (as :class:`UnitFrames`) of spatially smoothed unit features: each frame's
    unit features, projected on ``basis`` [A, k] if given (cheap at high channel counts), blurred
    by :func:`smooth_unit_features`."""

    def __init__(self, unit_frames, size: tuple[int, int], sigma: float, basis: np.ndarray | None = None):
        self._frame = _frame_reader(unit_frames)
        self.n_frames = _n_frames(unit_frames)
        self.size, self.sigma, self.basis = size, float(sigma), basis

    def frame(self, l: int) -> GivenUnitFrame:
        fr = self._frame(l)
        T = fr.unit() if self.basis is None else fr.project(self.basis)
        return GivenUnitFrame(smooth_unit_features(T, self.size, self.sigma))


def scale_disagreement(fine: Matches, coarse: Matches, reference_frame: int,
                       disagree_px: float = DISAGREE_PX) -> tuple[float, np.ndarray]:
    """(share, disagree [L, n] bool): where both scales' matches passed their checks and lie more
    than ``disagree_px`` feature pixels apart, and that share of the pairs both matched outside
    the reference frame (0 when there are none)."""
    both = (fine.weight > 0) & (coarse.weight > 0)
    disagree = both & (np.linalg.norm(fine.uv - coarse.uv, axis=-1) > float(disagree_px))
    others = np.arange(both.shape[0]) != int(reference_frame)
    n = int(both[others].sum())
    return (float(disagree[others].sum()) / n if n else 0.0), disagree


def fuse_matches(fine: Matches, coarse: Matches, coarse_weight: float = COARSE_WEIGHT,
                 drop: np.ndarray | None = None) -> Matches:
    """One match per vertex and frame from two scales of the same vertices: the fine match where
    it passed its check, else the coarse match, its weight scaled by ``coarse_weight``, where that
    passed; else none. ``drop`` [L, n] bool: pairs that get no match at all (the disagreeing pairs
    of noisy features, :func:`match_two_scales`). (Replacing fine matches that disagree with the
    coarse one as well helped at 88x160 features but hurt at 44x80, where the coarse scale blurs
    thin parts away; README.)"""
    if not np.array_equal(fine.vertices, coarse.vertices):
        raise ValueError("fuse_matches needs matches of the same vertices")
    use_fine = fine.weight > 0
    use_coarse = ~use_fine & (coarse.weight > 0)
    uv = np.where(use_fine[..., None], fine.uv, coarse.uv)
    weight = np.where(use_fine, fine.weight, np.where(use_coarse, coarse_weight * coarse.weight, 0.0))
    if drop is not None:
        weight = np.where(np.asarray(drop, bool), 0.0, weight)
    pick = lambda a, b: np.where(use_fine, a, b)  # noqa: E731
    alt_uv = alt_cos = None
    if fine.alt_uv is not None and coarse.alt_uv is not None:  # the second candidate of the same scale
        use_c = use_coarse
        alt_uv = np.where(use_c[..., None], coarse.alt_uv, fine.alt_uv)
        alt_cos = np.where(use_c, coarse.alt_cos, fine.alt_cos)
    return Matches(fine.vertices, uv, weight, pick(fine.cos, coarse.cos), pick(fine.fb_error, coarse.fb_error),
                   fine.reference_uv, alt_uv, alt_cos)


def match_two_scales(vertices: np.ndarray, visible: np.ndarray, camera: Camera, unit_frames,
                     reference_frame: int, *, sigma: float = COARSE_SIGMA,
                     coarse_weight: float = COARSE_WEIGHT, noisy_share: float = NOISY_SHARE,
                     **match_kw) -> Matches:
    """:func:`match_vertices` on the features as given (fine) and on the features smoothed over
    the image by a Gaussian of ``sigma`` feature pixels (coarse), fused by :func:`fuse_matches`.

    Smoothing averages away per-pixel noise in the features, so many matches that fail the
    check at the fine scale pass at the coarse one (README: humanoid wave, noise 0.1), but it
    blurs thin parts and edges, so coarse matches only fill in where the fine ones failed.
    Above ``COARSE_CHANNELS`` channels the coarse scale matches in the reference frame's top
    ``COARSE_CHANNELS`` principal directions. ``sigma`` <= 0 gives the fine matches alone.

    Noisy features: where the two scales disagree (:func:`scale_disagreement`) on more than
    ``noisy_share`` of the pairs both matched, the disagreeing pairs are dropped (1 = never):
    with noise the fine scale's confident peaks land far off while the smoothed features still
    find the place. At noise 0.1 over the benchmark's cases and drift seeds the fits without the
    rule are 2.6% worse (geometric mean of 32; 14 worse, 5 better; the procedural tube with
    mirror-shared features 0.580 -> 0.338 of the static error on one seed, still 0.7-0.8 on the
    others; docs/results/compare_noisy_share_off_noise01.md). The result's ``scales`` records
    the share and whether the rule applied.
    """
    fine = match_vertices(vertices, visible, camera, unit_frames, reference_frame, **match_kw)
    if sigma is None or sigma <= 0:
        return fine
    h, w = camera.image_size
    uv, _ = project(np.asarray(vertices, np.float64)[np.flatnonzero(visible)], camera)
    px = np.clip(np.floor(uv).astype(np.int64), 0, [w - 1, h - 1])
    footprint = _frame_reader(unit_frames)(reference_frame).rows(np.unique(px[:, 1] * w + px[:, 0]))
    basis = principal_directions(footprint, COARSE_CHANNELS) if footprint.shape[1] > COARSE_CHANNELS else None
    coarse_kw = {k: v for k, v in match_kw.items() if k != "channels"}
    coarse = match_vertices(vertices, visible, camera, SmoothedFrames(unit_frames, (h, w), sigma, basis),
                            reference_frame, **coarse_kw)
    share, disagree = scale_disagreement(fine, coarse, reference_frame)
    noisy = share > float(noisy_share)
    fused = fuse_matches(fine, coarse, coarse_weight, drop=disagree if noisy else None)
    return replace(fused, scales={"disagreement": share, "noisy": bool(noisy)})


# The robust reprojection loss moved to md_classic.core.losses (a pure core loss, not matching);
# re-exported here for existing imports.
from ..core.losses import (ROBUST, geman_mcclure, huber, l2, reprojection_loss,  # noqa: E402,F401
                           reprojection_loss_vjp, reprojection_term)
