"""Ambiguous correspondences: features that two parts of the object share (issue 14).

Real video-model (and DINO) features confuse mirror-symmetric parts: a left and a right leg
look alike, so the cosine argmax of a lateral vertex's feature picks one of two equally good
places, and the forward-backward check cannot tell. Measured on CesiumMan's walk with mirror
features shared and 30% drift (docs/issue14_realistic_features.md): 17% of the kept matches
were more than 3 feature pixels off; where such a wrong match had a second candidate almost as
good (cosine within 0.05), that candidate was the right place 89% of the time; 69% of the
matches the check rejected were right.

What this module provides (opt-in: ``fit(..., ambiguity=...)``; none of these beat the plain
first matches on CesiumMan, see below; the default fit's own handling of look-alike parts,
tracked candidates and an occlusion probe, is md_classic.matching.lookalike):

* :func:`candidate_pairs` - per (frame, vertex) the first match and, where a second peak of the
  score map (at least ``ALT_RADIUS`` pixels away, :func:`~md_classic.matching.correspond.match_vertices`
  with ``alternatives``) scores within ``ALT_MARGIN`` of it, that second place; ambiguous
  matches the check rejected are re-admitted;
* :class:`CandidateCorrespondenceObjective` - the correspondence objective whose residual is the
  distance to the NEARER candidate at the current pose (hard EM assignment at every evaluation);
* :func:`minimize_candidates` ("candidates") - EM: the first matches alone, then the candidates;
  :func:`minimize_tracked` ("tracked") - windows growing from the reference frame, each new
  frame assigned from the extrapolated fitted projections; :func:`minimize_part_flips`
  ("parts") - hypotheses that swap a rig part pair's assignments, judged per frame by the exact
  (render) objective.

Measured (MPJPE / static, noise 0.02, 16 frames): CesiumMan realistic: first matches 0.740,
candidates 0.753, tracked 0.784-0.788, parts 0.767, ambiguous matches dropped 0.770, oracle
choice of the candidate 0.62; procedural humanoid walk (88x160): 0.310 -> 0.329 (candidates);
(44x80): 0.346 -> 0.310. Why it is hard: on CesiumMan the fit with both legs swapped in the
middle frames has a LOWER correspondence objective than the fit to the right candidates
(0.1179 against 0.1197): no choice rule driven by the match term can prefer the right one.
The exact reference objective does (0.1102 against 0.1090), but by a margin the per-frame
part-flip test did not resolve reliably.
"""
from __future__ import annotations

import numpy as np

from ..core.camera import project
from ..matching.correspond import Matches, reprojection_term
from ..matching.lookalike import CANDIDATE_MARGIN, CANDIDATE_RADIUS
from ..objectives.correspondence import CorrespondenceObjective

# a second candidate at least ALT_RADIUS feature pixels from the first; ambiguous within ALT_MARGIN
# (cosine): the default fit's own values (md_classic.matching.lookalike)
ALT_RADIUS = CANDIDATE_RADIUS
ALT_MARGIN = CANDIDATE_MARGIN
HYP_FULL = True  # part-flip hypotheses fitted from the reference pose with the full schedule


def candidate_pairs(matches: Matches, margin: float = ALT_MARGIN, rescue: bool = True):
    """Candidate targets of every (frame, vertex) from matches with alternatives.

    Returns (weight [L, n], alt_uv [L, n, 2], has_alt [L, n] bool): the weight of each pair
    (the first match's cos^4; where ``rescue``, also pairs the forward-backward check rejected
    but that have an alternative), the alternative target and where it exists (its cosine
    within ``margin`` of the first's). The reference frame keeps weight 0.
    """
    has_alt = matches.ambiguous(margin)
    weight = matches.weight.copy()
    if rescue:
        # cos^4 as a passed match; frames where the first match was rejected for another reason
        # than sharing (no alternative close in score) stay rejected
        # never in a frame without any passed match: the pinned reference frame (weight 0 by
        # construction) or a frame whose features do not show the object
        live = (matches.weight > 0).any(axis=1)[:, None]
        rescued = (weight == 0) & has_alt & np.isfinite(matches.cos) & live
        weight[rescued] = np.clip(matches.cos[rescued], 0.0, 1.0) ** 4
    has_alt &= weight > 0  # (the pinned reference frame has no alternatives and keeps weight 0)
    return weight, matches.alt_uv, has_alt


class CandidateCorrespondenceObjective(CorrespondenceObjective):
    """:class:`~md_classic.objectives.correspondence.CorrespondenceObjective` with up to two targets per
    (vertex, frame): the match term's residual is the distance to the nearer target at the
    current pose (a hard assignment re-made at every evaluation; the term is continuous, and
    smooth except where the two are equidistant).

    matches: :class:`~md_classic.matching.correspond.Matches` with alternatives; margin, rescue: see
    :func:`candidate_pairs`. Other arguments as the parent's. Only the first view has
    alternatives; further views' matches are used as they are.
    """

    def __init__(self, model, camera, matches: Matches, *args, margin: float = ALT_MARGIN,
                 rescue: bool = True, **kw):
        weight, alt_uv, has_alt = candidate_pairs(matches, margin, rescue)
        fitted = Matches(matches.vertices, matches.uv, weight, matches.cos, matches.fb_error,
                         matches.reference_uv, matches.alt_uv, matches.alt_cos)
        super().__init__(model, camera, fitted, *args, **kw)
        self._alt_uv, self._has_alt = alt_uv, has_alt
        self._alt_pairs = (None, None)

    def _window_alternatives(self, frames):
        """(alternative target [m, 2], has one [m]) of the window's weight > 0 pairs, in the order
        of :meth:`_window_matches`."""
        key = tuple(np.asarray(frames).tolist())
        if self._alt_pairs[0] != key:
            w = self.views[0][1].weight[frames]
            li, ni = np.nonzero(w > 0)
            self._alt_pairs = (key, (self._alt_uv[frames][li, ni], self._has_alt[frames][li, ni]))
        return self._alt_pairs[1]

    def _match_term(self, V, frames, grad, robust, gV=None, view: int = 0):
        if view != 0:
            return super()._match_term(V, frames, grad, robust, gV, view)
        pairs, tgt, wgt = self._window_matches(frames, view)
        alt, has = self._window_alternatives(frames)
        pts = pairs.gather(V)
        cam = self.views[0][0]
        if has.any():
            uv, _ = project(pts, cam)
            nearer = has & (np.sum((uv - alt) ** 2, axis=1) < np.sum((uv - tgt) ** 2, axis=1))
            tgt = np.where(nearer[:, None], alt, tgt)
        value, g = reprojection_term(pts, cam, tgt, wgt, robust, self.scale, grad)
        value *= self.match_weight
        if not grad:
            return value, None
        if gV is None:
            gV = np.zeros_like(V, dtype=np.float64)
        g *= self.match_weight
        pairs.scatter_add(gV, g)
        return value, gV

    def distances(self, params: np.ndarray):
        """([L, n], [L, n]) pixel distances of the fitted projections at ``params`` [L, P] to the
        first and the alternative targets."""
        V = self.model.vertices(params)
        m = self.views[0][1]
        uv, _ = project(V[:, m.vertices].reshape(-1, 3), self.views[0][0])
        uv = uv.reshape(m.uv.shape)
        return np.linalg.norm(uv - m.uv, axis=-1), np.linalg.norm(uv - self._alt_uv, axis=-1)

    def assignment(self, params: np.ndarray) -> np.ndarray:
        """[L, n] bool: where the alternative is the nearer target at ``params`` [L, P]."""
        V = self.model.vertices(params)
        m = self.views[0][1]
        uv, _ = project(V[:, m.vertices].reshape(-1, 3), self.views[0][0])
        uv = uv.reshape(m.uv.shape)
        return self._has_alt & (np.sum((uv - self._alt_uv) ** 2, -1) < np.sum((uv - m.uv) ** 2, -1))


class _Window:
    """The objective restricted to a window of frames, as :func:`~md_classic.optim.optimize.minimize_smooth`
    sees an objective (``model``, ``robust``, ``n_evaluations``, ``value_and_grad(params)``)."""

    def __init__(self, objective, frames):
        self.objective, self.frames = objective, np.asarray(frames)
        self.model = objective.model

    @property
    def robust(self):
        return self.objective.robust

    @property
    def n_evaluations(self):
        return self.objective.n_evaluations

    def value_and_grad(self, params, *, frames=None, casts=None, robust=None, grad: bool = True):
        if frames is not None or casts is not None:
            raise ValueError("a frame window fixes its frames and casts nothing")
        return self.objective.value_and_grad(params, frames=self.frames, robust=robust, grad=grad)


def tracking_windows(n_frames: int, reference_frame: int, n_stages: int) -> list[np.ndarray]:
    """Frame windows growing outwards from the reference frame: stage k of n covers the frames
    within k / n of the clip's longer side of it; the last stage covers every frame."""
    L = int(n_frames)
    reach = max(reference_frame, L - 1 - reference_frame)
    out = []
    for k in range(1, n_stages + 1):
        r = int(np.ceil(reach * k / n_stages))
        out.append(np.arange(max(0, reference_frame - r), min(L, reference_frame + r + 1)))
    return out


def minimize_candidates(objective: CandidateCorrespondenceObjective, basis, options=None,
                        refine_schedule=(("geman_mcclure", 150),), progress: bool = False):
    """EM over candidate matches: fit the first matches alone (the options' whole schedule), then
    re-fit from there with every ambiguous (vertex, frame) pulled to the nearer of its two
    candidates at the current pose (``refine_schedule``).

    Why this order (measured, README / docs/realistic_features.md): started from the reference
    pose, the nearer candidate of a limb that has moved far is often the mirror limb's place
    (procedural humanoid walk at 44x80: 0.42 of static against 0.35 for the first matches
    alone), also when the windows grow outwards from the reference frame (0.42); from the
    first-matches fit, whose limbs already follow the majority of right matches, 0.31 (0.30 when
    an oracle picks the right candidate).
    """
    from dataclasses import replace

    from .optimize import SmoothOptions, minimize_smooth

    opt = options or SmoothOptions()
    has = objective._has_alt
    objective._has_alt = np.zeros_like(has)
    objective._alt_pairs = (None, None)
    try:
        first = minimize_smooth(objective, basis, opt, progress=progress)
    finally:
        objective._has_alt = has
        objective._alt_pairs = (None, None)
    if first.interrupted or not has.any():
        return first
    res = minimize_smooth(objective, basis, replace(opt, schedule=tuple(refine_schedule)), progress=progress,
                          start=first.coeffs)
    res.stages = [dict(s, candidates=False) for s in first.stages] + [dict(s, candidates=True) for s in res.stages]
    res.history = first.history + res.history
    res.n_evaluations = objective.n_evaluations
    return res


def _set_targets(objective, uv, weight):
    m = objective.views[0][1]
    m.uv, m.weight = uv, weight
    objective._pairs = [(None, None)] * len(objective.views)
    objective._alt_pairs = (None, None)


def minimize_tracked(objective: CandidateCorrespondenceObjective, basis, reference_frame: int, options=None,
                     n_stages: int = 4, gate: float = 0.7, progress: bool = False):
    """Tracking outwards from the reference frame over candidate matches.

    Windows grow from the reference frame (:func:`tracking_windows`). Before each stage, every
    ambiguous (vertex, frame) of the window gets ONE target: the candidate nearer to a predicted
    projection: for frames already fitted, the fitted projection (EM re-assignment); for the
    frames the window adds, the fitted projection of the nearest fitted frame extrapolated at
    that frame's fitted 2-D velocity. A choice is dropped (weight 0) when the nearer candidate is
    not clearly nearer (distance ratio above ``gate``). The window is then fitted with these
    fixed targets (a smooth objective), starting from the previous stage; the last stage is the
    whole clip with the options' full schedule, preceded by one more re-assignment.
    """
    from dataclasses import replace

    from .optimize import SmoothOptions, minimize_smooth

    opt = options or SmoothOptions()
    m = objective.views[0][1]
    uv0, w0, alt, has = m.uv.copy(), m.weight.copy(), objective._alt_uv, objective._has_alt.copy()
    objective._has_alt = np.zeros_like(has)
    L = uv0.shape[0]
    windows = tracking_windows(L, reference_frame, n_stages)
    cam = objective.views[0][0]
    p_init = objective.model.p_init.astype(np.float64)
    K, P = basis.shape[1], p_init.shape[0]
    coeffs = np.zeros((K, P))
    fitted = np.zeros(L, bool)
    fitted[reference_frame] = True
    stages = []
    short = replace(opt, schedule=tuple((r, max(10, it // 3)) for r, it in opt.schedule))
    res = None
    try:
        for k, frames in enumerate(windows + [windows[-1]]):
            params = p_init[None] + basis @ coeffs
            V = objective.model.vertices(params)
            uv_fit = project(V[:, m.vertices].reshape(-1, 3), cam)[0].reshape(uv0.shape)
            pred = uv_fit.copy()
            done = np.flatnonzero(fitted)
            for l in frames:
                if fitted[l]:
                    continue
                f = done[np.argmin(np.abs(done - l))]  # nearest fitted frame, and the one before it
                g = f - np.sign(l - f) if 0 <= f - np.sign(l - f) < L and fitted[f - np.sign(l - f)] else f
                pred[l] = uv_fit[f] + abs(l - f) * (uv_fit[f] - uv_fit[g])
            d1 = np.linalg.norm(pred - uv0, axis=-1)
            d2 = np.linalg.norm(pred - alt, axis=-1)
            use_alt = has & (d2 < d1)
            unsure = has & (np.minimum(d1, d2) > gate * np.maximum(d1, d2))
            _set_targets(objective, np.where(use_alt[..., None], alt, uv0), np.where(unsure, 0.0, w0))
            last = k >= len(windows) - 1
            target = objective if last else _Window(objective, frames)
            res = minimize_smooth(target, basis, opt if k == len(windows) else short, progress=progress,
                                  start=coeffs)
            coeffs = res.coeffs
            fitted[frames] = True
            stages += [dict(s, window=[int(frames[0]), int(frames[-1])]) for s in res.stages]
            if res.interrupted:
                break
    finally:
        objective._has_alt = has
        _set_targets(objective, uv0, w0)
    res.stages = stages
    res.n_evaluations = objective.n_evaluations
    return res



def minimize(objective, basis, reference_frame: int, options=None, progress: bool = False, reference=None,
             to_reference=None, method: str = "candidates"):
    """The fit over candidate matches by ``method``: "candidates" (:func:`minimize_candidates`,
    EM from the first-matches fit), "tracked" (:func:`minimize_tracked`) or "parts"
    (:func:`minimize_part_flips`, needs the exact ``reference`` objective)."""
    if method == "parts" and reference is not None:
        return minimize_part_flips(objective, basis, reference, options, to_reference, progress=progress)
    if method == "tracked":
        return minimize_tracked(objective, basis, reference_frame, options, progress=progress, gate=TRACK_GATE,
                                n_stages=TRACK_STAGES)
    return minimize_candidates(objective, basis, options, progress=progress)


AMBIGUITY_MODES = ("off", "candidates", "tracked", "parts")

TRACK_GATE = 0.7
TRACK_STAGES = 4


def _fit_fixed(objective, basis, use_alt, uv0, w0, options, start=None, progress=False):
    """Fit with each ambiguous pair's target fixed (the alternative where ``use_alt``)."""
    from .optimize import minimize_smooth

    has = objective._has_alt
    objective._has_alt = np.zeros_like(has)
    _set_targets(objective, np.where(use_alt[..., None], objective._alt_uv, uv0), w0)
    try:
        return minimize_smooth(objective, basis, options, progress=progress, start=start)
    finally:
        objective._has_alt = has
        _set_targets(objective, uv0, w0)


def vertex_groups(model) -> np.ndarray | None:
    """[N] a part label per vertex from a rig's structure (the dominant skin joint's chain below
    the nearest branching joint: an arm, a leg, a tail, the head), or None for models without
    skin weights."""
    sj, sw, parents = (getattr(model, k, None) for k in ("skin_joints", "skin_weights", "parents"))
    if sj is None or sw is None or parents is None:
        return None
    parents = np.asarray(parents)
    J = len(parents)
    n_children = np.bincount(parents[parents >= 0], minlength=J)
    chain = np.arange(J)
    for j in range(J):  # walk up while the parent does not branch
        a = j
        while parents[a] >= 0 and n_children[parents[a]] < 2:
            a = parents[a]
        chain[j] = a
    dom = np.asarray(sj)[np.arange(len(sj)), np.argmax(np.asarray(sw), axis=1)]
    return chain[dom]


def minimize_part_flips(objective: CandidateCorrespondenceObjective, basis, reference, options=None,
                        to_reference=None, progress: bool = False, min_share: float = 0.02):
    """Candidate selection by the exact (render) objective, part by part.

    The correspondence objective cannot tell a fit with a pair of mirror limbs swapped from the
    right one (measured on CesiumMan's walk with shared mirror features: the swapped fit's
    correspondence objective was LOWER, 0.1179 against 0.1197), while the exact reference
    objective - occlusion-aware, rendering the whole frame - was lower for the right one
    (0.1090 against 0.1102). So: H0 = the EM fit (:func:`minimize_candidates`). The rig's
    parts (:func:`vertex_groups`) are paired with the part their vertices' alternatives land on
    in H0 (a left leg with the right leg). For each pair holding at least ``min_share`` of the
    ambiguous matches, hypothesis H_k flips that pair's ambiguous matches to the candidate H0
    did not choose, in every frame, and is fitted from H0 with a short schedule; each frame
    where H_k's exact loss of that frame is lower than H0's takes H_k's flip. The combination
    is fitted and kept if its exact reference objective is lower than H0's.
    """
    from dataclasses import replace

    from .optimize import SmoothOptions

    to_ref = to_reference or (lambda p: p)
    opt = options or SmoothOptions()
    h0 = minimize_candidates(objective, basis, opt, progress=progress)
    has = objective._has_alt
    groups_all = vertex_groups(objective.model)
    if not has.any() or h0.interrupted or groups_all is None:
        return h0
    m = objective.views[0][1]
    uv0, w0 = m.uv.copy(), m.weight.copy()
    g = groups_all[m.vertices]  # [n] part of each matched vertex
    alt0 = objective.assignment(h0.params)
    L = basis.shape[0]
    # partner part: where the vertices' alternatives land among H0's fitted projections
    V = objective.model.vertices(h0.params)
    uv_fit = project(V[:, m.vertices].reshape(-1, 3), objective.views[0][0])[0].reshape(uv0.shape)
    from scipy.spatial import cKDTree

    partner_votes = {}
    for l in range(L):
        rows = np.flatnonzero(has[l])
        if not len(rows):
            continue
        other = np.where(alt0[l, rows, None], uv0[l, rows], objective._alt_uv[l, rows])  # the unchosen candidate
        nn = cKDTree(uv_fit[l]).query(other)[1]
        for a, b in zip(g[rows], g[nn]):
            partner_votes.setdefault(int(a), {}).setdefault(int(b), 0)
            partner_votes[int(a)][int(b)] += 1
    total = has.sum()
    pairs = set()
    for a, votes in partner_votes.items():
        if sum(votes.values()) < min_share * total:
            continue
        b = max(votes, key=votes.get)
        pairs.add(tuple(sorted((a, b))))

    def per_frame(res):
        P = to_ref(res.params)
        casts = reference.cast(P)
        return (np.array([reference.value_and_grad(P, casts=casts, frames=[l], grad=False)[0] for l in range(L)]),
                reference.value_and_grad(P, casts=casts, grad=False)[0])

    f0, t0 = per_frame(h0)
    short = replace(opt, schedule=tuple((r, max(10, it // 3)) for r, it in opt.schedule))
    flip = np.zeros_like(has)
    tried = []
    for pair in sorted(pairs):
        in_pair = np.isin(g, pair)[None, :] & has
        hk = _fit_fixed(objective, basis, np.where(in_pair, ~alt0, alt0) & has, uv0, w0,
                        opt if HYP_FULL else short, start=None if HYP_FULL else h0.coeffs, progress=progress)
        fk, tk = per_frame(hk)
        better = fk < f0
        flip |= in_pair & better[:, None]
        tried.append({"parts": [int(x) for x in pair], "frames": [int(l) for l in np.flatnonzero(better)],
                      "reference_value": float(tk)})
    info = {"stage": "part flips", "reference_value_h0": float(t0), "hypotheses": tried}
    if not flip.any():
        h0.stages = list(h0.stages) + [info]
        return h0
    h2 = _fit_fixed(objective, basis, np.where(flip, ~alt0, alt0) & has, uv0, w0, opt,
                    start=None if HYP_FULL else h0.coeffs, progress=progress)
    _, t2 = per_frame(h2)
    info["reference_value_combined"] = float(t2)
    res = h2 if t2 < t0 else h0
    info["chosen"] = "combined" if t2 < t0 else "h0"
    res.n_evaluations = objective.n_evaluations
    res.stages = list(res.stages) + [info]
    return res
