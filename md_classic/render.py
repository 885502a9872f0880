"""Feature rendering and the per-pixel cosine, with VJPs w.r.t. the barycentrics.

Two paths that give the same numbers (``tests/test_render.py`` checks it):

* the simple path renders the feature image ``I[p] = sum_i bary[p, i] * a[v_i]`` with the
  background composited (:func:`render_features`) and compares it with the target by cosine
  (:func:`cosine_distance`), as the torch code does;
* the fast path never builds the [h, w, A] image. With unit-length targets t_p,

      cos_p = (bary_p . s_p) / sqrt(bary_p^T G_f bary_p),   s_p[i] = a[v_i] . t_p,
      G_f[i, j] = a[v_i] . a[v_j]   (the hit face's 3x3 feature Gram matrix),

  so after one pass over the foreground pixels' A channels per ray cast (``s``), an evaluation
  with frozen face ids costs O(foreground pixels), whatever the channel count.
"""
from __future__ import annotations

import numpy as np

EPS = 1e-8  # torch.nn.functional.cosine_similarity's eps on each vector's norm


def render_features(vertex_features: np.ndarray, faces: np.ndarray, face_id: np.ndarray,
                    bary: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Render per-vertex features through a face buffer.

    vertex_features: [N, A]; faces: [M, 3]; face_id: [h, w] index into faces (-1: background);
    bary: [h, w, 3]; background: [h, w, A]. Returns the feature image [h, w, A].
    """
    image = np.array(background, dtype=np.result_type(vertex_features, bary), copy=True)
    mask = face_id >= 0
    tri = faces[face_id[mask]]  # [F, 3]
    image[mask] = np.einsum("fi,fia->fa", bary[mask], vertex_features[tri])
    return image


def render_features_vjp(vertex_features: np.ndarray, faces: np.ndarray, face_id: np.ndarray,
                        bary: np.ndarray, background: np.ndarray, g_image: np.ndarray) -> np.ndarray:
    """VJP of :func:`render_features` w.r.t. ``bary``: g_image [h, w, A] -> g_bary [h, w, 3]."""
    g_bary = np.zeros(bary.shape, dtype=np.result_type(g_image, vertex_features))
    mask = face_id >= 0
    tri = faces[face_id[mask]]
    g_bary[mask] = np.einsum("fa,fia->fi", g_image[mask], vertex_features[tri])
    return g_bary


def cosine_distance(image: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-pixel ``1 - cos(image[p], target[p])``: [h, w, A] x [h, w, A] -> [h, w]."""
    ni = np.maximum(np.linalg.norm(image, axis=-1), EPS)
    nt = np.maximum(np.linalg.norm(target, axis=-1), EPS)
    return 1.0 - np.sum(image * target, axis=-1) / (ni * nt)


def cosine_distance_vjp(image: np.ndarray, target: np.ndarray, g: np.ndarray) -> np.ndarray:
    """VJP of :func:`cosine_distance` w.r.t. ``image``: g [h, w] -> [h, w, A]."""
    ni_raw = np.linalg.norm(image, axis=-1)
    ni = np.maximum(ni_raw, EPS)
    nt = np.maximum(np.linalg.norm(target, axis=-1), EPS)
    dot = np.sum(image * target, axis=-1)
    # d cos / d x = t / (|x||t|) - (x.t) x / (|x|^3 |t|) while |x| > eps
    radial = np.where(ni_raw > EPS, dot / (ni ** 3 * nt), 0.0)
    return -g[..., None] * (target / (ni * nt)[..., None] - radial[..., None] * image)


# ------------------------------------------------------------------------------ fast path

def face_gram(vertex_features: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[M, 3, 3] Gram matrices ``a[v_i] . a[v_j]`` of each face's vertex features (float64)."""
    f = vertex_features[faces].astype(np.float64)  # [M, 3, A]
    return np.einsum("mia,mja->mij", f, f)


def pixel_target_dots(vertex_features: np.ndarray, tri: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``s[p, i] = a[v_i] . t_p`` for the hit triangles.

    vertex_features: [N, A]; tri: [F, 3] vertex indices of each pixel's hit face;
    target: [F, A] unit-length target features of those pixels. Returns [F, 3] float64.
    """
    return np.einsum("fia,fa->fi", vertex_features[tri], target, dtype=np.float64)


def foreground_cosine(bary: np.ndarray, s: np.ndarray, gram: np.ndarray) -> np.ndarray:
    """cos between rendered and target features on foreground pixels.

    bary: [F, 3]; s: [F, 3] (:func:`pixel_target_dots`); gram: [F, 3, 3] (the hit face's
    :func:`face_gram`). Returns [F].
    """
    q = np.einsum("fi,fij,fj->f", bary, gram, bary)
    n = np.maximum(np.sqrt(np.maximum(q, 0.0)), EPS)
    return np.sum(bary * s, axis=1) / n


def foreground_cosine_vjp(bary: np.ndarray, s: np.ndarray, gram: np.ndarray,
                          g_cos: np.ndarray) -> np.ndarray:
    """VJP of :func:`foreground_cosine` w.r.t. ``bary``: g_cos [F] -> g_bary [F, 3]."""
    Gb = np.einsum("fij,fj->fi", gram, bary)
    q = np.sum(bary * Gb, axis=1)
    n_raw = np.sqrt(np.maximum(q, 0.0))
    n = np.maximum(n_raw, EPS)
    dot = np.sum(bary * s, axis=1)
    radial = np.where(n_raw > EPS, dot / n ** 3, 0.0)
    return g_cos[:, None] * (s / n[:, None] - radial[:, None] * Gb)
