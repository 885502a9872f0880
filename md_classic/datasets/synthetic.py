"""Built-in synthetic example: a procedural creature, a known bend motion, a "perfect" feature video.

The real pipeline fits a static mesh to the U-Net feature video of a video diffusion model. Those
features are smooth, semantic (a body part looks alike from frame to frame) and live at 1/8 of
the video resolution. This module manufactures the same kind of data with a known answer:

* :func:`make_creature_mesh` - a closed, watertight tube with a head bulge and a nose, ~1 unit tall;
* :func:`bend_motion` - a smooth non-rigid sway (bend that grows with height, plus a small twist);
* :func:`feature_field` - smooth per-vertex features attached to the rest surface;
* :func:`render_feature_video` - super-sampled ray casting of those features, box-pooled to the
  feature resolution, like a downsampling encoder would see them.

Everything is deterministic given a seed. :func:`make_case` bundles it all into a
:class:`SyntheticCase`; :func:`save_case` writes the files the CLI reads.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..core.camera import Camera, camera_from_pytorch3d, pixel_rays

# Independent random streams per purpose, so the same user seed gives unrelated object features,
# background features and noise.
_STREAM_OBJECT, _STREAM_BACKGROUND, _STREAM_NOISE = 11, 12, 13

# Rays cast per open3d call / per accumulation step; bounds the transient memory to tens of MB.
_RAYS_PER_CHUNK = 1 << 18


# ----------------------------------------------------------------------------- mesh

def _smooth_bump(t: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-((t - centre) / width) ** 2)


def _radius_profile(t: np.ndarray) -> np.ndarray:
    """Mean radius at spine parameter t in [0, 1]: belly, neck, head bulge (~0.15-0.25), round ends."""
    base = (0.19 + 0.035 * np.sin(2.0 * np.pi * t + 0.4)
            - 0.045 * _smooth_bump(t, 0.66, 0.07)
            + 0.05 * _smooth_bump(t, 0.82, 0.09))
    # (1 - |2t-1|^6)^(1/2) behaves like a hemisphere of radius ~base near t = 0 and t = 1.
    return base * np.sqrt(np.clip(1.0 - np.abs(2.0 * t - 1.0) ** 6, 0.0, None))


def make_creature_mesh(n_around: int = 32, n_along: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A closed worm-like creature along +Y: tapered body, neck, head bulge and a nose.

    ``n_along`` horizontal rings of ``n_around`` vertices plus one cap vertex at each end (fan
    caps), so N = n_around * n_along + 2 and M = 2 * n_around * n_along. Every ring lies in a
    plane y = const and is star-shaped around its centre, with y strictly increasing from ring to
    ring, so the surface cannot self-intersect. Faces are oriented outwards.

    Returns vertices [N, 3] float64 (bounding box centred at the origin, height 1) and
    faces [M, 3] int64.
    """
    if n_around < 3 or n_along < 2:
        raise ValueError("need n_around >= 3 and n_along >= 2")
    # Ring parameters t in (0, 1), evenly spaced in arc length of the (y, radius) profile so the
    # rounded ends get as fine rings as the body and the cap fans have short edges.
    t_fine = np.linspace(0.0, 1.0, 4097)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(t_fine), np.diff(_radius_profile(t_fine))))])
    t = np.interp(np.arange(1, n_along + 1) / (n_along + 1) * arc[-1], arc, t_fine)
    radius = _radius_profile(t)

    theta = 2.0 * np.pi * np.arange(n_around) / n_around
    # Non-axisymmetric cross-section (so the twist is observable): slightly elliptic, a nose on
    # the head pointing forward-right, and a dorsal ridge on the lower back.
    nose_dir, ridge_dir = 0.35 * np.pi, 1.4 * np.pi
    nose = np.clip(np.cos(theta - nose_dir), 0.0, None) ** 4     # one-sided lobes, [n_around]
    ridge = np.clip(np.cos(theta - ridge_dir), 0.0, None) ** 6
    scale = (1.0
             + 0.10 * np.cos(2.0 * theta)[None, :]
             + 0.35 * _smooth_bump(t, 0.84, 0.06)[:, None] * nose[None, :]
             + 0.12 * _smooth_bump(t, 0.35, 0.12)[:, None] * ridge[None, :])
    r = radius[:, None] * scale  # [n_along, n_around]

    # A gently curved spine so the creature does not look like a lathe part.
    cx = 0.05 * np.sin(np.pi * t) - 0.02 * np.sin(3.0 * np.pi * t)
    cz = 0.03 * np.sin(2.0 * np.pi * t)
    y = t - 0.5
    ring = np.stack([cx[:, None] + r * np.cos(theta)[None, :],
                     np.broadcast_to(y[:, None], r.shape),
                     cz[:, None] + r * np.sin(theta)[None, :]], axis=-1).reshape(-1, 3)
    # Cap vertices on the spine at t = 0 and t = 1 (cx, cz vanish there).
    bottom = np.array([[0.0, -0.5, 0.0]])
    top = np.array([[0.0, 0.5, 0.0]])
    vertices = np.concatenate([ring, bottom, top], axis=0)
    # Centre the bounding box so "unit size at the origin" holds exactly.
    vertices -= 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))

    # Side quads (k, j) -> (k+1, j) -> (k, j+1): with x = r cos(theta), z = r sin(theta) the
    # ring tangent is d/dtheta and (d/dt) x (d/dtheta) points outwards.
    k, j = np.meshgrid(np.arange(n_along - 1), np.arange(n_around), indexing="ij")
    a = k * n_around + j
    b = (k + 1) * n_around + j
    c = k * n_around + (j + 1) % n_around
    d = (k + 1) * n_around + (j + 1) % n_around
    sides = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([c, b, d], -1).reshape(-1, 3)], axis=0)
    jj = np.arange(n_around)
    i_bot, i_top = n_along * n_around, n_along * n_around + 1
    first, last = jj, (n_along - 1) * n_around + jj
    first_next, last_next = (jj + 1) % n_around, (n_along - 1) * n_around + (jj + 1) % n_around
    cap_bottom = np.stack([np.full(n_around, i_bot), first, first_next], axis=-1)
    cap_top = np.stack([np.full(n_around, i_top), last_next, last], axis=-1)
    faces = np.concatenate([sides, cap_bottom, cap_top], axis=0).astype(np.int64)
    return vertices.astype(np.float64), faces


# ----------------------------------------------------------------------------- motion

_BEND_DIR = np.array([1.0, 0.0, 0.35]) / np.linalg.norm([1.0, 0.0, 0.35])  # sideways, a bit to +z
_MAX_BEND = 0.8   # total bend angle (rad) of the whole body at the extreme pose, amplitude 1
_MAX_TWIST = 0.3  # twist (rad) of the top relative to the base, amplitude 1


def bend_schedule(n_frames: int, amplitude: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (total bend angle [L], top twist angle [L]) in radians.

    The bend sways to one side, back through the rest pose and over to the other side, ending at
    a clearly visible pose; the twist rises and falls once. Both are 0 at frame 0 and smooth.
    """
    tau = np.arange(n_frames) / max(n_frames - 1, 1)
    bend = amplitude * _MAX_BEND * np.sin(1.5 * np.pi * tau)
    twist = amplitude * _MAX_TWIST * np.sin(np.pi * tau)
    return bend, twist


def bend_motion(vertices: np.ndarray, n_frames: int = 16, amplitude: float = 1.0) -> np.ndarray:
    """A smooth non-rigid sway of ``vertices`` [N, 3] -> frames [L, N, 3] (frame 0 = rest, exactly).

    Each frame twists the body about the Y axis by an angle growing linearly with height, then
    applies Barr's bend in the plane spanned by +Y and a sideways direction tilted towards the
    camera (+z): the spine becomes a circular arc of the same length whose tangent rotates by an
    angle proportional to the height above the base, so cross-sections stay rigid and the
    volume is (to first order in the thickness) preserved.
    """
    v = np.asarray(vertices, dtype=np.float64)
    y0, height = v[:, 1].min(), np.ptp(v[:, 1])
    s = v[:, 1] - y0                      # arc length along the spine from the base, [N]
    h = s / height                        # normalised height in [0, 1]
    bends, twists = bend_schedule(n_frames, amplitude)
    frames = np.empty((n_frames,) + v.shape)
    for l, (bend, twist) in enumerate(zip(bends, twists)):
        # Twist about Y (written as exact identity at angle 0 so frame 0 is bit-identical).
        psi = twist * h
        cs, sn = np.cos(psi), np.sin(psi)
        p = v.copy()
        p[:, 0] = v[:, 0] * cs - v[:, 2] * sn
        p[:, 2] = v[:, 0] * sn + v[:, 2] * cs
        # Barr bend: theta = k s with k = bend / height. A point at lateral offset w (along the
        # bend direction) maps to w' = w cos(theta) + s (1 - cos theta) / theta and
        # s' = s sin(theta) / theta - w sin(theta); written with sinc to stay finite at theta = 0.
        theta = bend * h
        w = p @ _BEND_DIR
        one_minus_cos = 2.0 * np.sin(0.5 * theta) ** 2
        half_sinc = np.sinc(theta / (2.0 * np.pi))       # sin(theta/2) / (theta/2)
        d_w = -w * one_minus_cos + s * 0.5 * theta * half_sinc ** 2
        d_s = s * (np.sinc(theta / np.pi) - 1.0) - w * np.sin(theta)
        p += d_w[:, None] * _BEND_DIR[None, :]
        p[:, 1] += d_s
        frames[l] = p
    return frames


# ----------------------------------------------------------------------------- features

def _fourier_field(x: np.ndarray, n_channels: int, rng: np.random.Generator,
                   freq_range: tuple[float, float], n_waves: int = 96) -> np.ndarray:
    """Smooth random field: unit-normalised random mix of sin(2 pi f . x + b), [n, n_channels]."""
    dim = x.shape[1]
    directions = rng.standard_normal((n_waves, dim))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    freqs = rng.uniform(freq_range[0], freq_range[1], size=n_waves)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=n_waves)
    # 1/f weights: coarse structure dominates, like the part-level semantics of U-Net features.
    mix = rng.standard_normal((n_waves, n_channels)) / freqs[:, None]
    waves = np.sin(x @ (2.0 * np.pi * freqs[:, None] * directions).T + phases)
    f = waves @ mix
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    return f


def feature_field(vertices: np.ndarray, n_channels: int = 64, seed: int = 0) -> np.ndarray:
    """Smooth per-vertex features over the rest vertices [N, 3] -> [N, A] float32, unit rows.

    Random Fourier features with 1-4 cycles per unit length, mixed linearly into ``n_channels``:
    neighbouring surface points are nearly parallel, points ~0.5 apart nearly unrelated.
    """
    rng = np.random.default_rng([seed, _STREAM_OBJECT])
    v = np.asarray(vertices, dtype=np.float64)
    return _fourier_field(v, n_channels, rng, (1.0, 4.0)).astype(np.float32)


def background_field(size: tuple[int, int], n_channels: int, seed: int = 0) -> np.ndarray:
    """Smooth image-space background features [h, w, A] float32, unit length per pixel.

    Frequencies of 0.5-2.5 cycles per image height, from a random stream unrelated to
    :func:`feature_field` for the same seed.
    """
    h, w = int(size[0]), int(size[1])
    rng = np.random.default_rng([seed, _STREAM_BACKGROUND])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    coords = np.stack([xx.ravel() / h, yy.ravel() / h], axis=1)  # isotropic, in image heights
    return _fourier_field(coords, n_channels, rng, (0.5, 2.5)).reshape(h, w, n_channels).astype(np.float32)


# ----------------------------------------------------------------------------- realistic features
#
# Real diffusion / DINO features are not the unique per-point codes of feature_field: mirror-
# symmetric parts look alike, features drift over a generated clip, parts fade out and bodies
# flip (REFERENCE.md, issue 14). These helpers build such variants from any asset; the fit must
# never see them (it gets only the rendered video).

def _reflect(x: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Mirror points x [n, 3] across the plane {p : normal . p = offset} (normal unit)."""
    return x - 2.0 * (x @ normal - offset)[:, None] * normal[None, :]


def symmetry_plane(vertices: np.ndarray, iterations: int = 30, max_points: int = 2500,
                   seed: int = 0) -> tuple[np.ndarray, float, float]:
    """The mirror-symmetry plane of a point set / rest mesh, with no assumption about its axes.

    vertices: [N, 3]. Candidates: the planes through the centroid normal to each principal
    axis (a bilaterally symmetric body has its symmetry normal along one of them), plus those
    normal to the diagonals of each pair of axes (robust to near-equal variances). Each is
    refined ICP-style: reflect the points, pair each with its nearest neighbour ``y`` in the
    unreflected set, and re-fit the plane that maps x to y (normal = top eigenvector of the
    pairs' differences' scatter, offset = mean of normal . midpoint), dropping the worst
    quarter of pairs; the candidate whose reflection lies closest to the points wins.

    Returns (normal [3] unit, offset, score): the plane ``normal . x = offset`` and the mean
    nearest-neighbour distance of the reflected points divided by the bounding-box diagonal
    (~0 for an exactly symmetric sampling).
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    if len(v) > max_points:  # a subsample is plenty to place a plane; bounded cost
        v = v[np.random.default_rng(seed).choice(len(v), max_points, replace=False)]
    diag = float(np.linalg.norm(np.ptp(v, axis=0))) or 1.0
    centre = v.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((v - centre).T))
    axes = vecs.T
    cands = list(axes)
    for i in range(3):
        for j in range(i + 1, 3):
            cands += [(axes[i] + axes[j]) / np.sqrt(2.0), (axes[i] - axes[j]) / np.sqrt(2.0)]
    tree = cKDTree(v)
    best = None
    for n in cands:
        n = n / np.linalg.norm(n)
        off = float(n @ centre)
        for _ in range(iterations):
            _, nn = tree.query(_reflect(v, n, off))
            y = v[nn]
            d = v - y
            r = np.linalg.norm(_reflect(v, n, off) - y, axis=1)
            keep = r <= np.quantile(r, 0.75)
            # pairs on the plane (x == y) carry no direction; the scatter ignores them
            dk = d[keep]
            _, ev = np.linalg.eigh(dk.T @ dk)
            n_new = ev[:, -1] * (1.0 if ev[:, -1] @ n >= 0 else -1.0)
            off_new = float(np.mean(0.5 * (v[keep] + y[keep]) @ n_new))
            converged = np.linalg.norm(n_new - n) < 1e-7 and abs(off_new - off) < 1e-7 * diag
            n, off = n_new, off_new
            if converged:
                break
        score = float(np.mean(tree.query(_reflect(v, n, off))[0]) / diag)
        if best is None or score < best[2]:
            best = (n, off, score)
    n, off, score = best
    # a canonical sign (largest component positive) so the result does not depend on eigh's
    n_sign = 1.0 if n[np.argmax(np.abs(n))] > 0 else -1.0
    return n * n_sign, off * n_sign, score


def mirror_map(vertices: np.ndarray, normal: np.ndarray | None = None, offset: float | None = None) -> np.ndarray:
    """Each vertex's mirror vertex: [N] int64, the nearest vertex to its reflection across the
    plane (:func:`symmetry_plane` of ``vertices`` [N, 3] unless given)."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    if normal is None or offset is None:
        normal, offset, _ = symmetry_plane(v)
    return cKDTree(v).query(_reflect(v, np.asarray(normal, float), float(offset)))[1].astype(np.int64)


@dataclass
class Realism:
    """How unlike ``feature_field``'s unique codes a synthetic feature video is.

    share: mirror sharing in [0, 1]: each vertex's feature becomes (1 - share / 2) of its own
        plus share / 2 of its mirror vertex's (1: mirror vertices identical, in every frame);
    drift: temporal drift: each vertex's feature moves smoothly and linearly in time by a
        smooth random field of ``drift`` times the feature's length at the last frame (frame 0
        unchanged);
    dropout: one limb's features fade into the background for a few frames mid-clip;
    turn: the whole body turns 180 degrees about the vertical axis over 3 frames mid-clip and
        stays turned (the motion changes, so the ground truth does too);
    video_to_feature: video size / feature size (8; 16 for the coarse variant).
    """

    share: float = 0.0
    drift: float = 0.0
    dropout: bool = False
    turn: bool = False
    video_to_feature: int = 8
    seed: int = 0

    @property
    def unique(self) -> bool:
        return not (self.share or self.drift or self.dropout or self.turn)


_STREAM_DRIFT = 14


def realistic_vertex_features(base: np.ndarray, rest_vertices: np.ndarray, n_frames: int,
                              share: float = 0.0, drift: float = 0.0, mirror: np.ndarray | None = None,
                              seed: int = 0) -> np.ndarray:
    """Per-frame vertex features [L, N, A] float32 from unique ones ``base`` [N, A].

    rest_vertices: [N, 3] the positions the drift field is a smooth function of (the same
    frame as ``base``'s); mirror: [N] each vertex's mirror vertex (:func:`mirror_map`; needed
    when share > 0). Frame l's feature is ``f_l = base + drift * (l / (L - 1)) * |base| * D``
    with D a smooth unit-row field (frame 0 = base exactly), then mirror-blended
    ``(1 - share) f_l[n] + share * mean(f_l[g(n)])`` over the vertex's mirror group g(n) (the
    connected component of n in the graph of edges n - mirror[n]: the pair {n, mirror[n]} on an
    exactly symmetric mesh, where this is ``(1 - share / 2) f_l[n] + (share / 2) f_l[mirror[n]]``;
    a few neighbouring vertices where the nearest-reflection map is not an involution). So at
    share = 1 a vertex and its mirror carry the same feature in every frame, drift included.
    """
    base = np.asarray(base, dtype=np.float64)
    L = int(n_frames)
    tau = np.arange(L) / max(L - 1, 1)
    out = np.repeat(base[None], L, axis=0)
    if drift:
        rng = np.random.default_rng([seed, _STREAM_DRIFT])
        D = _fourier_field(np.asarray(rest_vertices, np.float64), base.shape[1], rng, (1.0, 4.0))
        out += (drift * tau)[:, None, None] * np.linalg.norm(base, axis=1)[None, :, None] * D[None]
    if share:
        if mirror is None:
            raise ValueError("mirror sharing needs the mirror map")
        from scipy.sparse.csgraph import connected_components

        N = len(base)
        mirror = np.asarray(mirror, np.int64)
        graph = sp.coo_matrix((np.ones(N), (np.arange(N), mirror)), shape=(N, N))
        n_groups, group = connected_components(graph, directed=False)
        size = np.bincount(group, minlength=n_groups).astype(np.float64)
        G = sp.csr_matrix((1.0 / size[group], (group, np.arange(N))), shape=(n_groups, N))
        mean = np.stack([(G @ f)[group] for f in out])  # each frame's group means, [L, N, A]
        out = (1.0 - share) * out + share * mean
    return out.astype(np.float32)


def dropout_fade(n_frames: int, part: np.ndarray, n_vertices: int) -> np.ndarray:
    """[L, N] fade of ``part`` (vertex indices or a bool mask) over a few frames mid-clip: a
    third of the way into the clip it fades in over one frame, stays gone for two (three for
    L >= 12) frames and comes back over one; 0 elsewhere, frame 0 always 0."""
    L = int(n_frames)
    k0 = max(1, L // 3)
    hold = 3 if L >= 12 else 2
    prof = np.zeros(L)
    for i, a in enumerate([0.5] + [1.0] * hold + [0.5]):
        if k0 + i < L:
            prof[k0 + i] = a
    mask = np.zeros(n_vertices, dtype=bool)
    mask[np.asarray(part)] = True
    return prof[:, None] * mask[None, :].astype(np.float64)


def turn_frames(n_frames: int) -> np.ndarray:
    """[L] the turn's angle per frame (radians): 0, then pi/3, 2pi/3, pi from frame L // 2 on."""
    L = int(n_frames)
    k = L // 2
    return np.pi * np.clip((np.arange(L) - k + 1) / 3.0, 0.0, 1.0)


def apply_turn(frames: np.ndarray, joints: np.ndarray | None = None, up=(0.0, 1.0, 0.0)):
    """The abrupt turn: frame l rotated by :func:`turn_frames` about the ``up`` axis through its
    own vertex centroid. frames [L, N, 3], joints [L, J, 3] or None -> (frames', joints')."""
    frames = np.asarray(frames, np.float64)
    ang = turn_frames(len(frames))
    up = np.asarray(up, float) / np.linalg.norm(up)
    K = np.array([[0, -up[2], up[1]], [up[2], 0, -up[0]], [-up[1], up[0], 0]])
    out_v, out_j = frames.copy(), None if joints is None else np.asarray(joints, np.float64).copy()
    for l, a in enumerate(ang):
        if a == 0.0:
            continue
        R = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
        c = frames[l].mean(axis=0)
        out_v[l] = (frames[l] - c) @ R.T + c
        if out_j is not None:
            out_j[l] = (out_j[l] - c) @ R.T + c
    return out_v, out_j


def lateral_part(vertices: np.ndarray, normal: np.ndarray, offset: float, fraction: float = 0.08,
                 labels: np.ndarray | None = None, visible: np.ndarray | None = None) -> np.ndarray:
    """Vertex indices of one limb-like part on one side of the symmetry plane (for dropout).

    With ``labels`` [N] (e.g. each vertex's dominant skin joint's limb), the label group of
    3-25% of the vertices lying furthest from the plane on average; else the ``fraction`` of
    vertices nearest to the vertex furthest from the plane. ``visible`` [N] bool (the vertices
    the camera sees in the first frame): a label group counts only when at least 10% of it is
    seen, and the part is centred on the furthest seen vertex (on the other side of the plane if
    none is seen on this one): a part the camera does not see changes no feature when it fades
    (the procedural tube's furthest part faces away from the camera).
    """
    v = np.asarray(vertices, np.float64)
    side = v @ normal - offset
    seen = np.ones(len(v), bool) if visible is None else np.asarray(visible, bool)
    if labels is not None:
        best, best_d = None, -1.0
        for g in np.unique(labels):
            idx = np.flatnonzero(labels == g)
            if 0.03 * len(v) <= len(idx) <= 0.25 * len(v) and seen[idx].mean() >= 0.1:
                d = float(np.mean(side[idx]))
                if d > best_d:
                    best, best_d = idx, d
        if best is not None:
            return best
    cand = np.flatnonzero(seen & (side > 0))
    if len(cand) == 0:
        cand = np.flatnonzero(seen) if seen.any() else np.arange(len(v))
        far = int(cand[np.argmax(np.abs(side[cand]))])
    else:
        far = int(cand[np.argmax(side[cand])])
    dist = np.linalg.norm(v - v[far], axis=1)
    return np.argsort(dist)[:max(1, int(fraction * len(v)))]


def first_frame_visible(frames: np.ndarray, faces: np.ndarray, camera: Camera, feature_size: tuple[int, int]) -> np.ndarray:
    """[N] bool: the vertices of ``frames[0]`` [N, 3] (of [L, N, 3]) that own a pixel of the feature
    map (``camera`` rescaled to ``feature_size``; :func:`~md_classic.core.raycast.seen_vertices`)."""
    from ..core.raycast import seen_vertices

    return seen_vertices(np.asarray(frames)[:1], faces, camera.scaled(tuple(int(x) for x in feature_size)),
                         "open3d")[0]


def limb_labels(parents: np.ndarray, skin_joints: np.ndarray, skin_weights: np.ndarray) -> np.ndarray:
    """[N] a limb label per vertex from a rig: the child of a branching joint (a joint with
    two or more children) that is the vertex's dominant joint or its nearest such ancestor,
    i.e. which arm, leg, tail, head or trunk chain it belongs to; the root's vertices get -1."""
    parents = np.asarray(parents)
    J = len(parents)
    children = [[] for _ in range(J)]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    limb = np.full(J, -1)
    for j in range(J):  # walk up to the first ancestor whose parent branches
        a = j
        while parents[a] >= 0 and len(children[parents[a]]) < 2:
            a = parents[a]
        limb[j] = a if parents[a] >= 0 else -1
    dom = np.asarray(skin_joints)[np.arange(len(skin_joints)), np.argmax(skin_weights, axis=1)]
    return limb[dom]


def realistic_video(frames: np.ndarray, faces: np.ndarray, base_features: np.ndarray,
                    rest_vertices: np.ndarray, camera: Camera, feature_size: tuple[int, int],
                    realism: Realism, background: np.ndarray, *, noise: float = 0.0,
                    supersample: int = 8, seed: int = 0, labels: np.ndarray | None = None,
                    symmetry_vertices: np.ndarray | None = None,
                    dropout_visible: np.ndarray | None = None) -> np.ndarray:
    """The feature video [L, A, h, w] of posed ``frames`` [L, N, 3] with ``realism``'s sharing,
    drift and dropout (the turn is part of the motion: :func:`apply_turn` the frames first).

    base_features [N, A]: unique features (:func:`feature_field`); rest_vertices [N, 3]: the
    asset's rest mesh, whose :func:`symmetry_plane` defines the mirror vertices and the dropped
    part (``symmetry_vertices`` [N, 3] instead where given: an asset's own rest pose when the
    features were laid out on another); labels: optional [N] limb labels (:func:`limb_labels`) to
    choose the dropped-out limb from; dropout_visible: optional [N] bool, the vertices the dropped
    part is chosen among (default: those this camera sees in the first frame; a further view of
    the same clip passes the first view's, so that every view loses the same part).
    """
    L, N = frames.shape[:2]
    sym = rest_vertices if symmetry_vertices is None else symmetry_vertices
    normal, offset, _ = symmetry_plane(sym)
    mirror = mirror_map(sym, normal, offset) if realism.share else None
    feats = realistic_vertex_features(base_features, rest_vertices, L, realism.share, realism.drift,
                                      mirror, seed=realism.seed)
    fade = None
    if realism.dropout:  # a part the camera sees in the first frame
        seen = (first_frame_visible(frames, faces, camera, feature_size) if dropout_visible is None
                else np.asarray(dropout_visible, bool))
        fade = dropout_fade(L, lateral_part(sym, normal, offset, labels=labels, visible=seen), N)
    return render_feature_video(frames, faces, feats, camera, feature_size, supersample=supersample,
                                noise=noise, background=background, seed=seed, fade=fade)


# ----------------------------------------------------------------------------- rendering

def _raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    from .._open3d import o3d  # imported when a scene is built: the rest of the module is numpy

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    return scene


def cast_rays(scene, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cast rays from ``origin`` [3] along ``directions`` [n, 3].

    Returns primitive ids [n] int64 (-1 on a miss) and open3d's barycentrics [n, 2]: (u, v) are
    the weights of the triangle's vertices 1 and 2, vertex 0 gets 1 - u - v.
    """
    from .._open3d import o3d

    rays = np.empty((directions.shape[0], 6), dtype=np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = directions
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy()
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    prim[~np.isfinite(t_hit)] = -1
    return prim, ans["primitive_uvs"].numpy()


def render_feature_video(frames: np.ndarray, faces: np.ndarray, vertex_features: np.ndarray,
                         camera: Camera, feature_size: tuple[int, int], supersample: int = 8,
                         noise: float = 0.0, background: np.ndarray | None = None,
                         seed: int = 0, normalize: bool = True,
                         fade: np.ndarray | None = None) -> np.ndarray:
    """Render per-vertex features of each posed frame into a feature video [L, A, h, w] float32.

    frames: [L, N, 3] posed vertices; faces: [M, 3]; vertex_features: [N, A], or [L, N, A]
    (a feature per vertex and frame: :func:`realistic_vertex_features`);
    camera: any resolution (rescaled); feature_size: (h, w); background: [h, w, A] or None
    (then misses contribute zero and all-miss pixels stay zero vectors); fade: optional
    [L, N] in [0, 1], how far each vertex's feature has faded into the background behind it
    (interpolated over faces like the features; 1 = the surface shows the background's
    feature, as a part the video model lost).

    Each output pixel is the mean over its ``supersample`` x ``supersample`` sub-pixel rays of
    the barycentrically interpolated features (the background pixel where a ray misses), plus
    Gaussian noise of std ``noise`` per element, normalised to unit length. Rays are processed in
    blocks of output rows, and the pooling is a sparse [pixels, N] weight matrix times the vertex
    features, so no [rays, A] array is ever built.
    """
    frames = np.asarray(frames)
    faces = np.asarray(faces, dtype=np.int64)
    feats = np.asarray(vertex_features, dtype=np.float32)
    h, w = int(feature_size[0]), int(feature_size[1])
    s = int(supersample)
    n_frames, n_verts, n_channels = frames.shape[0], frames.shape[1], feats.shape[-1]
    if feats.ndim == 3 and feats.shape[:2] != (n_frames, n_verts):
        raise ValueError(f"vertex_features has shape {feats.shape}, expected [{n_frames}, {n_verts}, A]")
    if fade is not None:
        fade = np.clip(np.asarray(fade, dtype=np.float32), 0.0, 1.0)
        if fade.shape != (n_frames, n_verts):
            raise ValueError(f"fade has shape {fade.shape}, expected {(n_frames, n_verts)}")
        if background is None:
            raise ValueError("fade needs a background to fade into")
    if background is not None:
        background = np.asarray(background, dtype=np.float32)
        if background.shape != (h, w, n_channels):
            raise ValueError(f"background has shape {background.shape}, expected {(h, w, n_channels)}")
        bg_flat = background.reshape(h * w, n_channels)

    # The camera is static: one set of rays (float32, row-major over the super-sampled image)
    # and the output pixel each ray pools into.
    origin, dirs = pixel_rays(camera.scaled((h * s, w * s)))
    dirs = dirs.astype(np.float32)
    rows_per_chunk = max(1, _RAYS_PER_CHUNK // (s * s * w))
    ii, jj = np.mgrid[0:s * rows_per_chunk, 0:w * s]
    local_pixel = ((ii // s) * w + jj // s).ravel()  # pixel index within a chunk, [rays]
    inv_area = 1.0 / (s * s)

    rng = np.random.default_rng([seed, _STREAM_NOISE])
    video = np.empty((n_frames, n_channels, h, w), dtype=np.float32)
    for l in range(n_frames):
        scene = _raycasting_scene(frames[l], faces)
        feats_l = feats[l] if feats.ndim == 3 else feats
        keep_l = None if fade is None or not fade[l].any() else 1.0 - fade[l]  # [N] surface share
        pooled = np.empty((h * w, n_channels), dtype=np.float32)
        for r0 in range(0, h, rows_per_chunk):
            r1 = min(h, r0 + rows_per_chunk)
            n_pix = (r1 - r0) * w
            ray_lo, ray_hi = r0 * s * w * s, r1 * s * w * s
            prim, uv = cast_rays(scene, origin, dirs[ray_lo:ray_hi])
            pix = local_pixel[:ray_hi - ray_lo]
            hit = prim >= 0
            tri = faces[prim[hit]]                                   # [n_hit, 3]
            bary = np.empty(tri.shape, dtype=np.float32)
            bary[:, 1:] = uv[hit]
            bary[:, 0] = 1.0 - uv[hit].sum(axis=1)
            bg_frac = None
            if keep_l is not None:  # a faded surface point shows keep * its feature + (1 - keep) * bg
                kept = bary * keep_l[tri]
                bg_frac = np.bincount(pix[hit], weights=(bary - kept).sum(axis=1), minlength=n_pix) * inv_area
                bary = kept
            weights = sp.csr_matrix((bary.ravel() * inv_area,
                                     (np.repeat(pix[hit], 3), tri.ravel())),
                                    shape=(n_pix, n_verts))
            block = weights @ feats_l
            if background is not None:
                miss_frac = np.bincount(pix[~hit], minlength=n_pix) * inv_area
                if bg_frac is not None:
                    miss_frac = miss_frac + bg_frac
                block += miss_frac[:, None].astype(np.float32) * bg_flat[r0 * w:r1 * w]
            pooled[r0 * w:r1 * w] = block
        if noise > 0:
            pooled += noise * rng.standard_normal(pooled.shape, dtype=np.float32)
        if normalize:  # features: unit length per pixel; RGB videos (normalize=False) stay raw
            norm = np.linalg.norm(pooled, axis=1, keepdims=True)
            pooled /= np.where(norm > 1e-12, norm, 1.0)
        video[l] = pooled.reshape(h, w, n_channels).transpose(2, 0, 1)
    return video


# ----------------------------------------------------------------------------- cases

@dataclass
class SyntheticCase:
    """A complete synthetic fitting problem with ground truth.

    vertices: [N, 3] rest mesh; faces: [M, 3]; gt_frames: [L, N, 3] true motion;
    camera: :class:`Camera` at video resolution; features: [L, A, h, w] float32 feature video;
    feature_size: (h, w); vertex_features: [N, A] features on the rest surface;
    camera_json: the camera as an opencv-convention dict (what ``camera.json`` holds).
    """

    vertices: np.ndarray
    faces: np.ndarray
    gt_frames: np.ndarray
    camera: Camera
    features: np.ndarray
    feature_size: tuple[int, int]
    vertex_features: np.ndarray
    camera_json: dict


VIDEO_TO_FEATURE = 8  # the diffusion U-Net's latent/feature maps are 1/8 of the video size


def make_case(n_frames: int = 16, feature_size: tuple[int, int] = (44, 80), n_channels: int = 64,
              supersample: int = 8, noise: float = 0.02, amplitude: float = 1.0, seed: int = 0,
              mesh_resolution: tuple[int, int] = (32, 48), realism: Realism | None = None) -> SyntheticCase:
    """Build the creature, its sway, and its feature video seen from the front.

    The camera is the torch code's kind (PyTorch3D look-at, fov 60) at distance 2.3, 10 degrees
    above, at video resolution 8 x ``feature_size``; the unit-tall creature fills about 38%
    of the image height and stays inside the frame for amplitudes up to ~1.5.
    realism: a :class:`Realism` (mirror sharing, drift, dropout, turn, coarse features;
    :func:`realistic_video`), None = unique features.
    """
    h, w = int(feature_size[0]), int(feature_size[1])
    vertices, faces = make_creature_mesh(*mesh_resolution)
    gt_frames = bend_motion(vertices, n_frames, amplitude)
    if realism is not None and realism.turn:
        gt_frames, _ = apply_turn(gt_frames)
    vertex_features = feature_field(vertices, n_channels, seed)
    v2f = VIDEO_TO_FEATURE if realism is None else int(realism.video_to_feature)
    camera = camera_from_pytorch3d(2.3, 10.0, 0.0, 0.0, (h * v2f, w * v2f))
    background = background_field((h, w), n_channels, seed)
    if realism is None or realism.unique or not (realism.share or realism.drift or realism.dropout):
        features = render_feature_video(gt_frames, faces, vertex_features, camera, (h, w),
                                        supersample=supersample, noise=noise, background=background,
                                        seed=seed)
    else:
        features = realistic_video(gt_frames, faces, vertex_features, vertices, camera, (h, w), realism,
                                   background, noise=noise, supersample=supersample, seed=seed)
    return SyntheticCase(vertices=vertices, faces=faces, gt_frames=gt_frames, camera=camera,
                         features=features, feature_size=(h, w), vertex_features=vertex_features,
                         camera_json=camera.to_dict())


def save_case(case: SyntheticCase, directory: str | os.PathLike) -> dict[str, str]:
    """Write ``mesh.obj``, ``camera.json``, ``features.npy``, ``gt_vertices.npy`` into ``directory``.

    The OBJ keeps the vertex order (``v`` then 1-based ``f`` lines, full float precision) so that
    ``gt_vertices.npy`` [L, N, 3] indexes the same vertices. Returns {name: path}.
    """
    os.makedirs(directory, exist_ok=True)
    paths = {name: os.path.join(os.fspath(directory), name)
             for name in ("mesh.obj", "camera.json", "features.npy", "gt_vertices.npy")}
    with open(paths["mesh.obj"], "w", encoding="utf-8") as fh:
        fh.write("# md_classic synthetic creature\n")
        fh.writelines(f"v {x!r} {y!r} {z!r}\n" for x, y, z in case.vertices.tolist())
        fh.writelines(f"f {a} {b} {c}\n" for a, b, c in (np.asarray(case.faces) + 1).tolist())
    with open(paths["camera.json"], "w", encoding="utf-8") as fh:
        json.dump(case.camera_json, fh, indent=2)
    np.save(paths["features.npy"], np.asarray(case.features, dtype=np.float32))
    np.save(paths["gt_vertices.npy"], np.asarray(case.gt_frames))
    return {"mesh": paths["mesh.obj"], "camera": paths["camera.json"],
            "features": paths["features.npy"], "gt_vertices": paths["gt_vertices.npy"]}
