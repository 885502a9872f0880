"""The correspondence objective: robust reprojection of matched vertices plus the reference
regularisers, smooth in the parameters (no ray casting)."""
from __future__ import annotations

import numpy as np

from ..core import losses
from ..core.camera import Camera
from ..core.losses import LossWeights, reprojection_term
from ..models.base import AnimationModel
from .regularizers import _frame_major, reference_depth_delta, regularizers


class PairIndex:
    """Unique (frame, vertex) pairs ``(li [m], vi [m])`` of [L, N, 3] arrays, read and written as
    flat elements of the array's memory.

    Both layouts the fit produces are served: C-contiguous [L, N, 3] and the LBS output's
    [N, L, 3] memory seen as [L, N, 3]. The element indices ``3 * row + (0, 1, 2)`` are built
    once per layout and shape: 1-D element indexing ran ~4x faster than row indexing of an
    [M, 3] view (55k SMPL pairs: scatter 0.5 ms against 2.5 ms), and building the indices costs
    more than one scatter. Other layouts fall back to ``V[li, vi]``.
    """

    def __init__(self, li: np.ndarray, vi: np.ndarray):
        self.li, self.vi = np.asarray(li), np.asarray(vi)
        self._elements_cache = {}

    def _elements(self, V: np.ndarray):
        """(V's memory as a 1-D array, the element indices [3m] of the pairs), or (None, None)."""
        L, N = V.shape[:2]
        if V.flags.c_contiguous:  # memory [L, N, 3]
            key, flat = ("LN", L, N), V.reshape(-1)
        else:  # memory [N, L, 3] seen as [L, N, 3] (regularizers._frame_major), or another layout
            Vt = _frame_major(V)
            if Vt is None:
                return None, None
            key, flat = ("NL", L, N), Vt.reshape(-1)
        idx = self._elements_cache.get(key)
        if idx is None:
            rows = self.li * N + self.vi if key[0] == "LN" else self.vi * L + self.li
            idx = (3 * rows.astype(np.intp)[:, None] + np.arange(3)).ravel()
            self._elements_cache[key] = idx
        return flat, idx

    def gather(self, V: np.ndarray) -> np.ndarray:
        """V[li, vi] -> [m, 3] (V's dtype)."""
        flat, idx = self._elements(V)
        return V[self.li, self.vi] if flat is None else np.take(flat, idx).reshape(-1, 3)

    def scatter_add(self, G: np.ndarray, g: np.ndarray) -> None:
        """G[li, vi] += g [m, 3], in place."""
        flat, idx = self._elements(G)
        if flat is None:
            G[self.li, self.vi] += g
        else:
            x = flat[idx]
            x += np.ravel(g)
            flat[idx] = x


def gather_pairs(V: np.ndarray, li: np.ndarray, vi: np.ndarray) -> np.ndarray:
    """V[li, vi] for V [L, N, 3] (:class:`PairIndex`; build one to read the same pairs often)."""
    return PairIndex(li, vi).gather(V)


def scatter_add_pairs(G: np.ndarray, li: np.ndarray, vi: np.ndarray, g: np.ndarray) -> None:
    """G[li, vi] += g in place for unique (frame, vertex) pairs (:class:`PairIndex`)."""
    PairIndex(li, vi).scatter_add(G, g)


class CorrespondenceObjective:
    """Robust reprojection of matched vertices plus the reference regularisers (smooth in p).

    ``L = w_c * mean_w rho(|pi(V^l_n) - m^l_n| / sigma) + L_depth + L_smooth + L_fidelity
    (+ L_jacobian)``, the mean weighted by the match confidences over the window's frames.
    matches: :class:`~md_classic.matching.correspond.Matches` in feature pixels of ``camera``.
    views: further ``(camera, matches)`` pairs of the same motion seen from other cameras; each
    adds its own match term (``matches_view2``, ...), the regularisers (the depth term along the
    first camera's axis) count once.
    robust: the match term's penalty when a call passes none (:class:`Objective`: drivers pass
    ``robust=`` per evaluation; this attribute is not switched by them).
    """

    def __init__(self, model: AnimationModel, camera: Camera, matches, weights: LossWeights | None = None,
                 match_weight: float = 1.0, robust: str = "huber", scale: float = 1.0,
                 isometry_weight: float = 0.0, acceleration_weight: float = 0.0,
                 acceleration_groups=None, views=()):
        self.model = model
        self.isometry_weight = float(isometry_weight)
        # optional temporal prior (losses.acceleration_loss) on the named groups (None: all)
        self.acceleration_weight = float(acceleration_weight)
        self._acceleration_groups = [g for g in model.groups
                                     if acceleration_groups is None or g.name in acceleration_groups]
        self._normals = None
        if self.isometry_weight and model.jacobian_group is not None:
            v, f = model.rest_vertices, model.faces
            n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
            self._normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self.camera = camera  # the first view's (regularisers' depth axis)
        self.weights = weights or LossWeights()
        self.match_weight = float(match_weight)
        self.robust = robust
        self.scale = float(scale)
        self.n_frames = matches.uv.shape[0]
        self.reference_delta = reference_depth_delta(model, camera)
        self.n_evaluations = 0
        self.views = [(camera, matches)] + [(c, m) for c, m in views]
        for c, m in self.views[1:]:
            if m.uv.shape[0] != self.n_frames:
                raise ValueError(f"every view needs matches for {self.n_frames} frames, got {m.uv.shape[0]}")
        self._pairs = [(None, None)] * len(self.views)  # per view: (window frames, its weight > 0 matches)

    @property
    def matches(self):
        """The first view's :class:`~md_classic.matching.correspond.Matches`."""
        return self.views[0][1]

    def _window_matches(self, frames, view: int = 0):
        """(the pairs' :class:`PairIndex` (frame index within the window [m], vertex [m]), target
        uv [m, 2], weight [m]) of a view's matches with weight > 0 (rejected ones and the pinned
        frame carry nothing); built once per window."""
        key = tuple(np.asarray(frames).tolist())
        if self._pairs[view][0] != key:
            matches = self.views[view][1]
            w = matches.weight[frames]
            li, ni = np.nonzero(w > 0)
            self._pairs[view] = (key, (PairIndex(li, matches.vertices[ni]), matches.uv[frames][li, ni],
                                       w[li, ni]))
        return self._pairs[view][1]

    def _match_term(self, V, frames, grad, robust, gV=None, view: int = 0):
        """(match term value of a view, dL/dV [Lw, N, 3] or None) for the window's posed vertices
        V under the penalty ``robust``; the gradient is added into ``gV`` when given (saves a
        full-size temporary)."""
        pairs, tgt, wgt = self._window_matches(frames, view)
        value, g = reprojection_term(pairs.gather(V), self.views[view][0], tgt, wgt, robust,
                                     self.scale, grad)
        value *= self.match_weight
        if not grad:
            return value, None
        if gV is None:
            gV = np.zeros_like(V, dtype=np.float64)  # in V's memory layout
        g *= self.match_weight
        pairs.scatter_add(gV, g)  # (frame, vertex) pairs are unique
        return value, gV

    def _regularizer_terms(self, P, V, grad):
        """The reference regularisers plus the optional NJF isometry prior: (terms, gV, gP)."""
        terms, gV, gP = regularizers(self.model, P, V, self.camera, self.reference_delta,
                                     self.weights, grad)
        if self.acceleration_weight:
            groups, w = self._acceleration_groups, self.acceleration_weight
            terms["acceleration"] = losses.acceleration_loss(P, groups, w)
            if grad:
                gP = gP + losses.acceleration_loss_vjp(P, groups, w)
        if self._normals is not None:
            jgrp = self.model.group(self.model.jacobian_group)
            terms["isometry"] = losses.isometry_loss(P, jgrp, self._normals, self.isometry_weight)
            if grad:
                gP = gP + losses.isometry_loss_vjp(P, jgrp, self._normals, self.isometry_weight)
        return terms, gV, gP

    def _match_terms(self, V, frames, grad, robust, gV=None):
        """({"matches": first view's, "matches_view2": ..., ...}, summed dL/dV or None)."""
        terms = {}
        for k in range(len(self.views)):
            v, gV = self._match_term(V, frames, grad, robust, gV, view=k)
            terms["matches" if k == 0 else f"matches_view{k + 1}"] = v
        return terms, gV

    def match_value_and_grad(self, params: np.ndarray, *, frames=None, robust: str | None = None,
                             grad: bool = True):
        """The match terms alone (all views) over ``frames``: (value, gradient [L, P] or None)."""
        frames = np.arange(self.n_frames) if frames is None else np.asarray(frames)
        P = params[frames]
        V = self.model.vertices(P)
        terms, gV = self._match_terms(V, frames, grad, self.robust if robust is None else robust)
        value = float(sum(terms.values()))
        if not grad:
            return value, None
        G = np.zeros_like(params, dtype=np.float64)
        G[frames] = self.model.vertices_vjp(P, gV)
        return value, G

    def value_and_grad(self, params: np.ndarray, *, frames=None, casts=None, robust: str | None = None,
                       grad: bool = True):
        """Objective over ``frames`` (default all) at params [L, P] -> (value, grad [L, P], terms)
        (:class:`Objective`; smooth, so ``casts`` must be None)."""
        if casts is not None:
            raise ValueError("the correspondence objective casts no rays (casts must be None)")
        frames = np.arange(self.n_frames) if frames is None else np.asarray(frames)
        P = params[frames]
        V = self.model.vertices(P)
        terms, gV, gP_reg = self._regularizer_terms(P, V, grad)
        match, gV = self._match_terms(V, frames, grad, self.robust if robust is None else robust,
                                      gV)  # adds into the regularisers' dL/dV
        terms = {**match, **terms}
        value = float(sum(terms.values()))
        self.n_evaluations += 1
        if not grad:
            return value, None, terms
        G = np.zeros_like(params, dtype=np.float64)
        G[frames] = self.model.vertices_vjp(P, gV) + gP_reg
        return value, G, terms

    def value(self, params: np.ndarray, *, frames=None, robust: str | None = None) -> tuple[float, dict]:
        """The objective over ``frames`` (it is exact: no face ids to freeze): (value, terms)."""
        v, _, terms = self.value_and_grad(params, frames=frames, robust=robust, grad=False)
        return v, terms
