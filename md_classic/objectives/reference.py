"""The reference (torch) objective with its analytic gradient.

``L = L_render + L_depth + L_smooth + L_fidelity (+ L_jacobian for NJF)`` over a window of
frames, exactly as ``../shared/docs/REFERENCE.md`` states. Evaluation is split in two so the
optimiser can handle the hard rasteriser:

* :meth:`ReferenceObjective.cast` ray-casts the posed meshes and fixes, per frame, which face
  each pixel sees (a :class:`FrameCast`), plus everything that depends on the face ids only;
* :meth:`ReferenceObjective.value_and_grad` evaluates the objective for given face ids: the
  barycentrics are recomputed from the fixed rays and the moved vertices (the gradient a hard
  rasteriser gives). Called without casts it casts at ``params`` first, which is the exact
  objective.

It implements the one keyword-only protocol (:class:`~md_classic.objectives.protocol.Objective`),
as does its torch twin (:class:`~md_classic.reference.torch_objective.TorchObjective`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.camera import Camera, pixel_rays
from ..core.losses import LossWeights
from ..core.raycast import cast_face_ids, ray_barycentrics, ray_barycentrics_vjp
from ..core.render import EPS, LazyFaceGram, foreground_cosine, foreground_cosine_vjp, pixel_target_dots
from ..core.reproject import ReferenceFeatures
from ..models.base import AnimationModel
from .protocol import _no_robust
from .regularizers import reference_depth_delta, regularizers


@dataclass
class FrameCast:
    """Face ids of one frame's ray cast and the per-pixel constants that depend on them only.

    pixels: [F] flat indices of foreground pixels; faces: [F] global face index hit;
    tri: [F, 3] vertex indices of the hit faces; s: [F, 3] vertex-feature . target dots;
    gram: [F, 3, 3] Gram matrices of the hit faces; background_sum: sum of (1 - cos) over the
    frame's background pixels (constant for these face ids).
    """

    pixels: np.ndarray
    faces: np.ndarray
    tri: np.ndarray
    s: np.ndarray
    gram: np.ndarray
    background_sum: float
    target_sq: np.ndarray | None = None  # [F] |t_p|^2, for the "mse" (RGB) render loss


class CastSet(dict):
    """``{frame: FrameCast}`` for a window, with the frames' pixels stacked for batched evaluation.

    ``stacked(frames, n_vertices, dirs)`` returns (tri, dirs, s, gram, target_sq,
    background_sum): the foreground pixels of all frames in one array, ``tri`` indexing the
    [L_w * N, 3] stack of the window's posed vertices (``target_sq`` is None for the cosine
    loss). Cached, since the face ids are frozen between re-casts.
    """

    def stacked(self, frames, n_vertices: int, dirs: np.ndarray):
        key = (tuple(int(f) for f in frames), n_vertices)
        cache = self.__dict__.setdefault("_stacked", {})
        if key not in cache:
            cs = [self[int(l)] for l in frames]
            tri = np.concatenate([c.tri + i * n_vertices for i, c in enumerate(cs)]) if cs else np.zeros((0, 3), np.int64)
            cache[key] = (
                tri,
                np.concatenate([dirs[c.pixels] for c in cs]),
                np.concatenate([c.s for c in cs]),
                np.concatenate([c.gram for c in cs]),
                None if not cs or cs[0].target_sq is None else np.concatenate([c.target_sq for c in cs]),
                float(sum(c.background_sum for c in cs)),
            )
        return cache[key]


def unit_features(frame: np.ndarray, dtype=np.float32) -> np.ndarray:
    """[A, h, w] feature frame -> [h*w, A] unit-length pixel vectors (zeros stay zero)."""
    A = frame.shape[0]
    x = np.asarray(frame, dtype=dtype).reshape(A, -1)
    # Norms over the contiguous [A, h*w] layout (a norm along the strided axis of the
    # transposed view was ~4x slower); the result is returned as a transposed view.
    n = np.sqrt(np.einsum("ap,ap->p", x, x, dtype=np.float64)).astype(dtype)
    return (x / np.maximum(n, EPS)).T


class ReferenceObjective:
    """The torch implementation's objective for one mesh, camera and feature video.

    model: the animation model (fitting frame); camera: the camera at the *feature* resolution
    (h, w); features: [L, A, h, w] raw feature video (float16/32, may be memory-mapped);
    reference: the :class:`ReferenceFeatures` from the reference frame; weights: loss weights.
    """

    def __init__(self, model: AnimationModel, camera: Camera, features: np.ndarray,
                 reference: ReferenceFeatures, reference_frame: int = 0,
                 weights: LossWeights | None = None, backend: str = "open3d",
                 render_loss: str = "cosine"):
        self.model = model
        self.camera = camera
        self.features = features
        self.reference = reference
        self.reference_frame = int(reference_frame)
        self.weights = weights or LossWeights()
        self.backend = backend
        if render_loss not in ("cosine", "mse"):
            raise ValueError(f"render_loss must be 'cosine' or 'mse', got {render_loss!r}")
        # "mse": the paper's RGB baseline, mean squared error of raw (unnormalised) colours
        self.render_loss = render_loss
        self.n_frames, self.n_channels, self.h, self.w = features.shape
        self.faces = np.asarray(model.faces, dtype=np.int64)
        self.render_faces = reference.render_faces
        self.origin, self.dirs = pixel_rays(camera)
        self.gram = LazyFaceGram(reference.vertex_features, self.faces[self.render_faces])
        bg = np.asarray(reference.background, np.float32).reshape(-1, self.n_channels)
        if render_loss == "cosine":
            # unit background [A, h*w] in the features' own layout, float32 (the dot products
            # below still accumulate in float64; 2e-8 from a float64 copy, and no [h*w, A]
            # float64 temporaries, which cost ~0.3 s at 640 channels)
            bn = np.sqrt(np.einsum("pa,pa->p", bg, bg, dtype=np.float64))
            bg_unit_t = np.ascontiguousarray((bg / np.maximum(bn, EPS)[:, None].astype(np.float32)).T)
        else:
            bg = bg.astype(np.float64)
        # Per-pixel background distance (1 - cos, or the squared error for "mse") per frame,
        # one pass over the features.
        self.background_distance = np.empty((self.n_frames, self.h * self.w), dtype=np.float64)
        self.target_sq = None
        # [L, h*w] float32 pixel norms (cosine loss), as unit_features computes them: the
        # matching's frames reuse them (correspond.UnitFrames) instead of a second pass
        self.pixel_norms = None if render_loss == "mse" else np.empty((self.n_frames, self.h * self.w), np.float32)
        if render_loss == "mse":
            self.target_sq = np.empty((self.n_frames, self.h * self.w), dtype=np.float64)
        for l in range(self.n_frames):
            # float64 accumulation: these constants sum over every pixel; float32 rounding
            # shows at 1e-6. einsum casts in blocks, so no float64 copy of the frame is made.
            if render_loss == "cosine":
                x = np.asarray(features[l]).reshape(self.n_channels, -1)
                dots = np.einsum("ap,ap->p", x, bg_unit_t, dtype=np.float64)
                norms = np.sqrt(np.einsum("ap,ap->p", x, x, dtype=np.float64))
                self.background_distance[l] = 1.0 - dots / np.maximum(norms, EPS)
                self.pixel_norms[l] = norms
            else:
                t = np.asarray(features[l], np.float64).reshape(self.n_channels, -1).T
                self.target_sq[l] = np.einsum("pa,pa->p", t, t)
                self.background_distance[l] = np.sum((bg - t) ** 2, axis=1) / self.n_channels
        self.reference_delta = reference_depth_delta(model, camera)
        self.n_evaluations = 0
        self.n_casts = 0

    # ------------------------------------------------------------------ face ids

    def cast_frame(self, vertices: np.ndarray, frame: int) -> FrameCast:
        """Ray-cast the rendered faces of one posed mesh [N, 3] and fix the face ids."""
        return self._frame_cast(self._face_ids(vertices), frame)

    def _face_ids(self, vertices: np.ndarray) -> np.ndarray:
        """[h*w] rendered-face index (into ``render_faces``) of each pixel's first hit on the
        posed mesh [N, 3], -1 on background; counted in ``n_casts``."""
        self.n_casts += 1
        return cast_face_ids(vertices, self.faces[self.render_faces], self.camera, self.backend,
                             rays=(self.origin, self.dirs)).ravel()

    def _frame_cast(self, ids: np.ndarray, frame: int) -> FrameCast:
        """The FrameCast of frame ``frame`` for the per-pixel rendered-face ids [h*w] (-1:
        background) of a cast: the face-id constants against that frame's features."""
        pixels = np.flatnonzero(ids >= 0)
        local = ids[pixels]
        faces = self.render_faces[local]
        tri = self.faces[faces]
        frame_feats = np.asarray(self.features[frame]).reshape(self.n_channels, -1)
        t = frame_feats[:, pixels].T.astype(np.float64)
        if self.render_loss == "cosine":
            t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), EPS)
        s = pixel_target_dots(self.reference.vertex_features, tri, t)
        bd = self.background_distance[frame]
        c = FrameCast(pixels, faces, tri, s, self.gram[local], float(bd.sum() - bd[pixels].sum()))
        if self.render_loss == "mse":
            c.target_sq = self.target_sq[frame][pixels]
        return c

    def cast(self, params: np.ndarray, frames=None) -> CastSet:
        """Face ids for each frame in ``frames`` (default all) at per-frame params [L, P]."""
        frames = np.arange(self.n_frames) if frames is None else np.asarray(frames)
        V = self.model.vertices(params[frames])
        return CastSet({int(l): self.cast_frame(V[i], int(l)) for i, l in enumerate(frames)})

    # ------------------------------------------------------------------ objective

    def _distance(self, lam, s, gram, target_sq):
        """Per-pixel render distance [F]: 1 - cos, or (mse) |I - t|^2 / A with
        |I - t|^2 = b^T G b - 2 b . s + |t|^2."""
        if self.render_loss == "cosine":
            return 1.0 - foreground_cosine(lam, s, gram)
        q = np.einsum("fi,fij,fj->f", lam, gram, lam) - 2 * np.sum(lam * s, axis=1) + target_sq
        return q / self.n_channels

    def _distance_vjp(self, lam, s, gram, g):
        """VJP of :meth:`_distance` w.r.t. the barycentrics: g [F] -> [F, 3]."""
        if self.render_loss == "cosine":
            return foreground_cosine_vjp(lam, s, gram, -g)
        return g[:, None] * (2 * np.einsum("fij,fj->fi", gram, lam) - 2 * s) / self.n_channels

    def value_and_grad(self, params: np.ndarray, *, frames=None, casts: dict[int, FrameCast] | None = None,
                       robust: str | None = None, grad: bool = True):
        """Objective over the window ``frames`` (contiguous, default all) at params [L, P]
        (:class:`Objective`; no robust term, so ``robust`` must be None).

        casts: frozen face ids per frame (``None``: cast at ``params``, the exact objective).
        Returns (value, gradient [L, P] (zero outside the window) or None, terms dict).
        """
        _no_robust(robust, "the reference objective")
        frames = np.arange(self.n_frames) if frames is None else np.asarray(frames)
        P = params[frames]
        Lw = len(frames)
        V = self.model.vertices(P)  # [Lw, N, 3]
        if casts is None:
            casts = CastSet({int(l): self.cast_frame(V[i], int(l)) for i, l in enumerate(frames)})
        elif not isinstance(casts, CastSet):
            casts = CastSet(casts)
        wt = self.weights
        N = V.shape[1]
        norm = wt.render / (Lw * self.h * self.w)
        tri, dirs, s, gram, tsq, bg_sum = casts.stacked(frames, N, self.dirs)
        Vflat = V.reshape(-1, 3)
        render_sum = bg_sum
        gV = np.zeros_like(Vflat) if grad else None
        if len(tri):
            tv = Vflat[tri]
            lam = ray_barycentrics(self.origin, dirs, tv)
            render_sum += float(np.sum(self._distance(lam, s, gram, tsq)))
            if grad:
                g_lam = self._distance_vjp(lam, s, gram, np.full(len(tri), norm))
                g_tri = ray_barycentrics_vjp(self.origin, dirs, tv, g_lam)
                flat = tri.ravel()
                for k in range(3):
                    gV[:, k] = np.bincount(flat, weights=g_tri[:, :, k].ravel(), minlength=len(Vflat))
        if grad:
            gV = gV.reshape(V.shape)
        terms = {"render": norm * render_sum}
        reg, gV_reg, gP_reg = regularizers(self.model, P, V, self.camera, self.reference_delta, wt, grad)
        terms.update(reg)
        value = float(sum(terms.values()))
        self.n_evaluations += 1
        if not grad:
            return value, None, terms
        gP = self.model.vertices_vjp(P, gV + gV_reg) + gP_reg
        G = np.zeros_like(params, dtype=np.float64)
        G[frames] = gP
        return value, G, terms

    def value(self, params: np.ndarray, *, frames=None, robust: str | None = None) -> tuple[float, dict]:
        """The exact objective (casts at ``params``) over ``frames``: (value, terms)."""
        v, _, terms = self.value_and_grad(params, frames=frames, robust=robust, grad=False)
        return v, terms

    def static_error(self, params: np.ndarray) -> np.ndarray:
        """[L] :meth:`fit_error` of one pose held still in every frame (params [P], e.g. the
        model's ``p_init``: the mesh left unmoved), from one ray cast: the face ids are the same
        in every frame, only the features differ."""
        held = np.repeat(np.asarray(params, np.float64)[None], self.n_frames, axis=0)
        ids = self._face_ids(self.model.vertices(held[:1])[0])
        return self.fit_error(held, CastSet({l: self._frame_cast(ids, l) for l in range(self.n_frames)}))

    def fit_error(self, params: np.ndarray, casts: CastSet | None = None) -> np.ndarray:
        """[L] mean ``1 - cos`` (``"mse"``: squared error / A) over each frame's rendered
        foreground at params [L, P]; ``casts``: the face ids at ``params`` if already cast."""
        V = self.model.vertices(params)
        out = np.full(self.n_frames, np.nan)
        for l in range(self.n_frames):
            c = casts[l] if casts is not None else self.cast_frame(V[l], l)
            if len(c.pixels):
                lam = ray_barycentrics(self.origin, self.dirs[c.pixels], V[l][c.tri])
                out[l] = float(np.mean(self._distance(lam, c.s, c.gram, c.target_sq)))
        return out
