"""The previews of a fit: preview.gif (and preview.mp4), and the shaded renders they use.

Each frame is ray cast with Embree, through open3d's ``RaycastingScene`` or embreex (whichever
the process already loaded: a fit that chose embreex does not pay open3d's import for its
preview), one ray per pixel centre (the same rays as the fitter uses via :func:`pixel_rays`),
and shaded with a headlight: a light grey material lit from the eye,
``ambient + diffuse * |n . d|``. The absolute value makes the shading two-sided, so open or
inconsistently oriented meshes still read well. Normals are interpolated vertex normals, which
hides the faceting of coarse meshes.

:func:`preview_frames` lays out, per frame: the input feature video in PCA colours
(:func:`feature_pca_colours`) with the fitted mesh's outline drawn over it, the fitted mesh
shaded from the fitting camera, and the mesh from the side (90 degrees about the up axis through
the mesh centroid), each cropped to the object over the whole clip with a margin, under a
header with the frame number and the frame's quality flag (:mod:`md_classic.matching.quality`). The
outline over the features shows whether the fit matches the video; the side view shows depth
errors that the fitting view cannot.
"""
from __future__ import annotations

import math
import os
import io
import sys

import numpy as np

from ..io.atomic import atomic_write_bytes

from ..core.camera import Camera, pixel_rays

BACKENDS = ("auto", "open3d", "embreex")

MATERIAL_GREY = 0.78  # albedo; below the background so the silhouette always reads
AMBIENT = 0.15
DIFFUSE = 0.85
_BG_TOP = np.array([255.0, 255.0, 255.0])
_BG_BOTTOM = np.array([226.0, 230.0, 236.0])


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Right-handed rotation [3, 3] by ``angle`` radians about unit ``axis`` (Rodrigues)."""
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * Kx + (1.0 - math.cos(angle)) * (Kx @ Kx)


def second_view(camera: Camera, vertices: np.ndarray, azimuth_deg: float = 60.0) -> Camera:
    """The camera swung by ``azimuth_deg`` about the image's vertical through the mesh centroid.

    vertices: [N, 3]. "Vertical" is the camera's up direction ``-R[1]`` (OpenCV y points down).
    The new camera keeps its distance to the centroid, its intrinsics and image size, and looks
    straight at the centroid with the same up direction.
    """
    c = np.asarray(vertices, dtype=np.float64).reshape(-1, 3).mean(axis=0)
    up = -np.asarray(camera.R[1], dtype=np.float64)
    rot = _rotation_about(up, math.radians(azimuth_deg))
    eye = c + rot @ (camera.center - c)
    z = c - eye
    dist = np.linalg.norm(z)
    R_rigid = camera.R @ rot.T  # the whole camera rig rotated: fallback for degenerate look-ats
    if dist < 1e-12:
        R = R_rigid
    else:
        z /= dist
        y = -(up - (up @ z) * z)  # image "down" = minus up, made orthogonal to the view direction
        ny = np.linalg.norm(y)
        if ny < 1e-6:  # centroid straight above/below the eye: keep the rotated orientation
            R = R_rigid
        else:
            y /= ny
            x = np.cross(y, z)  # OpenCV right-handed: x = y cross z
            R = np.stack([x, y, z])
    return Camera(np.array(camera.K, dtype=np.float64), R, -R @ eye, camera.image_size)


def _background(h: int, w: int) -> np.ndarray:
    """Light vertical gradient [h, w, 3] float."""
    s = (np.arange(h, dtype=np.float64) + 0.5) / h
    col = _BG_TOP * (1.0 - s[:, None]) + _BG_BOTTOM * s[:, None]
    return np.broadcast_to(col[:, None, :], (h, w, 3))


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted (unnormalised) vertex normals [N, 3]; shading normalises after interpolation."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    idx = f.ravel()
    w = np.repeat(fn, 3, axis=0)
    return np.stack([np.bincount(idx, weights=w[:, k], minlength=len(v)) for k in range(3)], axis=1)


def resolve_backend(backend: str = "auto") -> str:
    """``"auto"``: open3d if the process has imported it already, else embreex (same rays, both
    Embree; importing open3d costs 0.5-1.3 s)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown preview backend {backend!r}; choose from {BACKENDS}")
    if backend == "auto":
        return "open3d" if "open3d" in sys.modules else "embreex"
    return backend


class _Rays:
    """Per-camera rays and unit directions, reused across all frames of an animation."""

    def __init__(self, camera: Camera, backend: str):
        origin, dirs = pixel_rays(camera)
        self.size = camera.image_size
        self.backend = backend
        self.length = np.linalg.norm(dirs, axis=1)
        self.unit = dirs / self.length[:, None]
        if backend == "open3d":
            from .._open3d import o3d  # imported only when used

            rays = np.empty((len(dirs), 6), dtype=np.float32)
            rays[:, :3] = origin
            rays[:, 3:] = dirs
            self.tensor = o3d.core.Tensor(rays)
        else:
            self.origins = np.ascontiguousarray(np.broadcast_to(origin, dirs.shape), dtype=np.float32)
            self.dirs = np.ascontiguousarray(dirs, dtype=np.float32)


class _Mesh:
    """One frame's ray-casting scene and vertex normals, shared by all views of that frame."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: str):
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.asarray(faces, dtype=np.int64)
        if backend == "open3d":
            from .._open3d import o3d

            self.scene = o3d.t.geometry.RaycastingScene()
            self.scene.add_triangles(o3d.core.Tensor(v),
                                     o3d.core.Tensor(np.ascontiguousarray(self.faces, dtype=np.uint32)))
        elif len(self.faces):
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self.scene = rtcore_scene.EmbreeScene()
            TriangleMesh(self.scene, np.ascontiguousarray(v[self.faces]))
        self.normals = _vertex_normals(v.astype(np.float64), self.faces)


def _cast(mesh: _Mesh, rays: _Rays):
    """(hit [H*W] bool, face ids [n], Embree's (u, v) [n, 2] (weights of vertices 1 and 2),
    geometric face normals [n, 3], ray parameters t [n]) of the rays that hit."""
    if rays.backend == "open3d":
        ans = mesh.scene.cast_rays(rays.tensor)
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        return (hit, ans["primitive_ids"].numpy()[hit].astype(np.int64), ans["primitive_uvs"].numpy()[hit],
                ans["primitive_normals"].numpy()[hit], t[hit])
    ans = mesh.scene.run(rays.origins, rays.dirs, output=1)
    hit = ans["primID"] >= 0
    return (hit, ans["primID"][hit].astype(np.int64), np.stack([ans["u"][hit], ans["v"][hit]], axis=1),
            ans["Ng"][hit], ans["tfar"][hit])


def _render_view(mesh: _Mesh, rays: _Rays):
    """(image [h, w, 3] float in 0..255, hit mask [h, w] bool, distance along the ray [h, w]
    (inf on misses)) of one frame's mesh seen through ``rays``."""
    h, w = rays.size
    img = np.array(_background(h, w)).reshape(-1, 3)
    depth = np.full(h * w, np.inf)
    if len(mesh.faces) == 0:
        return img.reshape(h, w, 3), np.zeros((h, w), dtype=bool), depth.reshape(h, w)
    hit, ids, uv, face_normals, t = _cast(mesh, rays)
    if hit.any():
        bary = uv.astype(np.float64)  # weights of vertices 1 and 2
        vn, fv = mesh.normals, mesh.faces[ids]
        n = ((1.0 - bary[:, 0] - bary[:, 1])[:, None] * vn[fv[:, 0]]
             + bary[:, 0:1] * vn[fv[:, 1]] + bary[:, 1:2] * vn[fv[:, 2]])
        length = np.linalg.norm(n, axis=1)
        bad = length < 1e-20
        if bad.any():  # smooth normal cancelled out (e.g. a fold): use the face normal
            n[bad] = face_normals[bad]
            length[bad] = np.linalg.norm(n[bad], axis=1)
        cos = np.abs(np.sum(n * rays.unit[hit], axis=1)) / np.maximum(length, 1e-30)
        shade = MATERIAL_GREY * (AMBIENT + DIFFUSE * np.clip(cos, 0.0, 1.0))
        img[hit] = 255.0 * shade[:, None]
        depth[hit] = t * rays.length[hit]  # rays are not unit: t times the ray's length
    return img.reshape(h, w, 3), hit.reshape(h, w), depth.reshape(h, w)


def _render(mesh: _Mesh, rays: _Rays) -> np.ndarray:
    img, _, _ = _render_view(mesh, rays)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape [N, 3], got {list(v.shape)}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape [M, 3], got {list(f.shape)}")
    f = f.astype(np.int64)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices outside [0, {len(v)})")
    return v, f


def render_shaded(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                  backend: str = "auto") -> np.ndarray:
    """Headlight-shaded render of one mesh (vertices [N, 3], faces [M, 3]) -> uint8 [H, W, 3].

    H, W = ``camera.image_size``; pixels that see no surface show the background gradient.
    backend: ray caster (:func:`resolve_backend`).
    """
    v, f = _check_mesh(vertices, faces)
    backend = resolve_backend(backend)
    return _render(_Mesh(v, f, backend), _Rays(camera, backend))


def preview_size(image_size: tuple[int, int], max_size: int) -> tuple[int, int]:
    """(h, w) with the aspect of ``image_size`` (H, W) and longer side ``max_size``."""
    H, W = image_size
    s = max_size / max(H, W)
    return max(1, int(round(H * s))), max(1, int(round(W * s)))


# --- the run preview: fitting view over the feature video, the fitted mesh, a side view -------

PANEL_HEIGHT = 240  # pixels of each view in preview.gif / preview.mp4
LABEL_HEIGHT = 20  # header strip with the frame number and the quality flag
CROP_MARGIN = 0.12  # of the object's projected extent, on each side
MAX_ASPECT = 1.6  # a panel is at most this much wider than tall (or taller than wide)
SIDE_AZIMUTH = 90.0  # degrees about the up axis: the side view
PANEL_GAP = 2
_GAP_COLOUR = 255
_HEADER_BG = (245, 246, 248)
_TEXT = (20, 20, 20)
_OK_COLOUR = (20, 120, 40)
_FLAG_COLOUR = (200, 25, 25)
_NO_FEATURE = 128.0  # grey where the crop extends past the feature video


def footprint_on_grid(footprint: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[h, w] bool: ``footprint`` [H, W] sampled at the centres of an h x w grid over the same
    image (the reference frame's foreground at feature resolution)."""
    fp = np.asarray(footprint, dtype=bool)
    H, W = fp.shape
    h, w = int(size[0]), int(size[1])
    rows = np.minimum(((np.arange(h) + 0.5) * H / h).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * W / w).astype(np.int64), W - 1)
    return fp[np.ix_(rows, cols)]


def feature_pca_colours(features: np.ndarray, foreground: np.ndarray | None,
                        reference_frame: int, max_samples: int = 512) -> np.ndarray:
    """The feature video as colours: [L, h, w, 3] uint8 from features [L, A, h, w].

    Each pixel's feature is normalised to unit length (the fit compares cosines), then
    projected on the top 3 principal directions of the reference frame's foreground pixels
    (``foreground`` [h, w] bool; all pixels when it has fewer than 4). Directions, centre and
    colour range (2nd-98th percentile of the reference foreground) are fixed over the clip, so a
    colour means the same feature in every frame. Each direction's sign is chosen so its largest
    loading is positive (the colours do not flip between runs). The directions are found from
    at most ``max_samples`` evenly spaced foreground pixels (the SVD then costs
    max_samples^2 * A, not pixels * A^2, with A up to 1280 channels); the colour range from all.
    """
    feats = np.asarray(features) if not hasattr(features, "shape") else features
    if feats.ndim != 4:
        raise ValueError(f"features must have shape [L, A, h, w], got {list(feats.shape)}")
    L, A, h, w = feats.shape

    def raw(l: int) -> np.ndarray:  # [A, h*w] float32, one frame at a time (bounded memory)
        return np.asarray(feats[l], dtype=np.float32).reshape(A, -1)

    def unit(l: int) -> np.ndarray:  # [h*w, A] unit rows
        x = raw(l).T
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    ref = unit(reference_frame)
    fg = None if foreground is None else np.asarray(foreground, dtype=bool).reshape(-1)
    sample = ref[fg] if fg is not None and fg.sum() >= 4 else ref
    mu = sample.mean(axis=0)
    rows = np.linspace(0, len(sample) - 1, min(len(sample), max(int(max_samples), 4))).astype(np.int64)
    _, _, vt = np.linalg.svd((sample[rows] - mu).astype(np.float64), full_matrices=False)
    V = np.zeros((3, A))
    k = min(3, vt.shape[0])
    V[:k] = vt[:k]
    for i in range(k):
        j = np.argmax(np.abs(V[i]))
        if V[i, j] < 0:
            V[i] = -V[i]
    proj = (sample - mu) @ V.T
    lo, hi = np.percentile(proj, [2.0, 98.0], axis=0)
    span = hi - lo
    flat = span < 1e-9  # fewer than 3 informative directions: that channel is mid grey
    scale = np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, span)).astype(np.float32)
    offset = np.where(flat, 0.5, 0.0).astype(np.float32)
    Vt, lo32 = V.T.astype(np.float32), lo.astype(np.float32)
    shift = (mu @ V.T).astype(np.float32) + lo32  # (unit - mu) @ V^T - lo = unit @ V^T - shift
    out = np.empty((L, h, w, 3), dtype=np.uint8)
    for l in range(L):
        # raw features projected first, then divided by the pixel norms: the [h*w, A] unit map
        # is never written (3 of 640 channels kept; ~3x faster than normalising the frame)
        x = raw(l)
        norms = np.sqrt(np.einsum("ap,ap->p", x, x))  # float32: colour levels, not cosines
        proj = (Vt.T @ x).T / np.maximum(norms, np.float32(1e-12))[:, None]
        c = (proj - shift) * scale + offset
        out[l] = np.clip(np.rint(255.0 * c), 0, 255).astype(np.uint8).reshape(h, w, 3)
    return out


def _crop_box(frames: np.ndarray, camera: Camera) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) in ``camera`` pixels framing every frame's projected vertices
    (frames [L, N, 3]) with a margin, widened to an aspect within [1/MAX_ASPECT, MAX_ASPECT];
    the whole image when no vertex is in front of the camera."""
    H, W = camera.image_size
    pts = frames.reshape(-1, 3)
    cam = pts @ camera.R.T + camera.t
    front = cam[:, 2] > 1e-9
    if not front.any():
        return 0.0, 0.0, float(W), float(H)
    uvw = cam[front] @ camera.K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    # a vertex very close to the eye projects far away: never frame more than 3x the image
    lo = np.maximum(lo, [-W, -H])
    hi = np.minimum(hi, [2 * W, 2 * H])
    size = np.maximum(hi - lo, 1e-6)
    pad = CROP_MARGIN * size.max()
    lo, hi = lo - pad, hi + pad
    size = hi - lo
    centre = 0.5 * (lo + hi)
    bw, bh = size
    if bw > MAX_ASPECT * bh:
        bh = bw / MAX_ASPECT
    elif bh > MAX_ASPECT * bw:
        bw = bh / MAX_ASPECT
    return (centre[0] - bw / 2, centre[1] - bh / 2, centre[0] + bw / 2, centre[1] + bh / 2)


def crop_camera(camera: Camera, box, height: int) -> Camera:
    """The camera whose ``height``-pixel-high image is the ``box`` (x0, y0, x1, y1) of ``camera``'s
    image (square pixels kept: the width follows the box's aspect)."""
    x0, y0, x1, y1 = (float(b) for b in box)
    s = height / (y1 - y0)
    width = max(1, int(round((x1 - x0) * s)))
    S = np.array([[s, 0.0, -s * x0], [0.0, s, -s * y0], [0.0, 0.0, 1.0]])
    return Camera(S @ np.asarray(camera.K, np.float64), np.asarray(camera.R, np.float64),
                  np.asarray(camera.t, np.float64), (int(height), width))


def _sample_features(colours: np.ndarray, camera: Camera, crop: Camera) -> np.ndarray:
    """The feature frame ``colours`` [h, w, 3] (covering ``camera``'s image) seen through
    ``crop`` (a :func:`crop_camera` of ``camera``), nearest feature pixel: [H', W', 3] float;
    grey outside the video."""
    hf, wf = colours.shape[:2]
    H, W = camera.image_size
    hc, wc = crop.image_size
    A = np.asarray(camera.K, np.float64) @ np.linalg.inv(np.asarray(crop.K, np.float64))  # crop -> camera pixels
    u = A[0, 0] * (np.arange(wc) + 0.5) + A[0, 2]
    v = A[1, 1] * (np.arange(hc) + 0.5) + A[1, 2]
    cu = np.floor(u * wf / W).astype(np.int64)
    rv = np.floor(v * hf / H).astype(np.int64)
    inside = (rv[:, None] >= 0) & (rv[:, None] < hf) & (cu[None] >= 0) & (cu[None] < wf)
    out = colours[np.clip(rv, 0, hf - 1)][:, np.clip(cu, 0, wf - 1)].astype(np.float64)
    out[~inside] = _NO_FEATURE
    return out


def _edges(mask: np.ndarray, depth: np.ndarray, rel_jump: float = 0.02) -> np.ndarray:
    """[h, w] bool: the silhouette (both sides of a mask boundary) and occluding contours
    inside it (neighbouring hits whose depths differ by more than ``rel_jump``)."""
    e = np.zeros_like(mask)
    d = np.where(mask, depth, np.inf)
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        a, b = tuple(a), tuple(b)
        ma, mb = mask[a], mask[b]
        with np.errstate(invalid="ignore"):
            jump = ma & mb & (np.abs(d[a] - d[b]) > rel_jump * np.minimum(d[a], d[b]))
        edge = (ma != mb) | jump
        e[a] |= edge
        e[b] |= edge
    return e


def _dilate(mask: np.ndarray) -> np.ndarray:
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _panel_over_features(feature_img: np.ndarray, mask: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """The feature frame with the fitted mesh's outline: a white line in a dark halo."""
    img = feature_img.copy()
    e = _edges(mask, depth)
    img[_dilate(e)] = 0.0
    img[e] = 255.0
    return img


def _font():
    from PIL import ImageFont

    return ImageFont.load_default()  # Pillow's own font: no system fonts needed


def _frame_label(l: int, L: int, reference_frame, quality) -> tuple[str, str, tuple]:
    """(left text, right text, right colour) of frame l's header."""
    left = f"frame {l}/{L - 1}" + ("  (reference)" if l == reference_frame else "")
    recs = (quality or {}).get("frames") or []
    rec = recs[l] if l < len(recs) and isinstance(recs[l], dict) else None
    if rec is None:
        return left, "", _TEXT
    flags = rec.get("flags") or []
    if flags:
        return left, "FLAGGED: " + "; ".join(str(f) for f in flags), _FLAG_COLOUR
    return left, "ok", _OK_COLOUR


def preview_frames(frames: np.ndarray, faces: np.ndarray, camera: Camera, *,
                   feature_colours: np.ndarray | None = None, quality: dict | None = None,
                   reference_frame: int | None = None, panel_height: int = PANEL_HEIGHT,
                   side_azimuth: float = SIDE_AZIMUTH, backend: str = "auto"):
    """The preview's frames, cropped to the object, and their layout.

    frames: [L, N, 3] vertices in the fitting frame, seen by ``camera``; faces: [M, 3];
    feature_colours: [L, h, w, 3] uint8 (:func:`feature_pca_colours`) covering ``camera``'s
    image, or None; quality: :func:`md_classic.matching.quality.frame_quality`'s record (per-frame flags).
    Panels, left to right: the feature video with the fitted mesh's outline (when
    feature_colours is given), the fitted mesh shaded from the fitting camera, and the mesh from
    the side (``side_azimuth`` degrees about the up axis through frame 0's centroid). The
    fitting-view panels share one crop (every frame's object plus a margin), the side view its
    own; a header strip of LABEL_HEIGHT pixels carries the frame number and quality flag.
    Returns (images: list of L uint8 [LABEL_HEIGHT + panel_height, W_total, 3],
    layout: {"label_height", "panels": [{"name", "x0", "x1"}]}).
    """
    from PIL import Image, ImageDraw

    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[2] != 3 or len(frames) < 1:
        raise ValueError(f"frames must have shape [L, N, 3] with L >= 1, got {list(frames.shape)}")
    _, f = _check_mesh(frames[0], faces)
    L = len(frames)
    if feature_colours is not None:
        feature_colours = np.asarray(feature_colours)
        if feature_colours.ndim != 4 or feature_colours.shape[0] != L or feature_colours.shape[3] != 3:
            raise ValueError(f"feature_colours must have shape [{L}, h, w, 3], got {list(feature_colours.shape)}")
    backend = resolve_backend(backend)
    side = second_view(camera, frames[0], side_azimuth)
    fit_crop = crop_camera(camera, _crop_box(frames, camera), panel_height)
    side_crop = crop_camera(side, _crop_box(frames, side), panel_height)
    fit_rays, side_rays = _Rays(fit_crop, backend), _Rays(side_crop, backend)

    names = (["features + fit outline"] if feature_colours is not None else []) + \
        ["fit (camera view)", f"side ({side_azimuth:g} deg)"]
    widths = ([fit_crop.image_size[1]] if feature_colours is not None else []) + \
        [fit_crop.image_size[1], side_crop.image_size[1]]
    panels, x = [], 0
    for name, wd in zip(names, widths):
        panels.append({"name": name, "x0": x, "x1": x + wd})
        x += wd + PANEL_GAP
    total_w = x - PANEL_GAP
    font = _font()
    images = []
    for l, verts in enumerate(frames):
        mesh = _Mesh(verts, f, backend)
        shaded, mask, depth = _render_view(mesh, fit_rays)
        side_img, _, _ = _render_view(mesh, side_rays)
        tiles = [shaded, side_img]
        if feature_colours is not None:
            feat = _sample_features(feature_colours[l], camera, fit_crop)
            tiles.insert(0, _panel_over_features(feat, mask, depth))
        canvas = np.full((LABEL_HEIGHT + panel_height, total_w, 3), _GAP_COLOUR, dtype=np.uint8)
        canvas[:LABEL_HEIGHT] = _HEADER_BG
        for p, tile in zip(panels, tiles):
            canvas[LABEL_HEIGHT:, p["x0"]:p["x1"]] = np.clip(np.rint(tile), 0, 255).astype(np.uint8)
        im = Image.fromarray(canvas)
        draw = ImageDraw.Draw(im)
        left, right, colour = _frame_label(l, L, reference_frame, quality)
        draw.text((4, 4), left, fill=_TEXT, font=font)
        if right:
            x_right = max(4 + int(draw.textlength(left, font=font)) + 16,
                          total_w - 4 - int(draw.textlength(right, font=font)))
            draw.text((x_right, 4), right, fill=colour, font=font)
        for p in panels:  # captions on a dark box in each panel's corner
            tw = int(draw.textlength(p["name"], font=font))
            draw.rectangle((p["x0"], LABEL_HEIGHT, p["x0"] + tw + 6, LABEL_HEIGHT + 14), fill=(40, 40, 40))
            draw.text((p["x0"] + 3, LABEL_HEIGHT + 2), p["name"], fill=(255, 255, 255), font=font)
        images.append(np.asarray(im))
    return images, {"label_height": LABEL_HEIGHT, "panels": panels}


def write_preview_gif(path: str | os.PathLike, frames: np.ndarray, faces: np.ndarray,
                      camera: Camera, *, fps: float = 8.0, images=None, **options) -> list:
    """Write the animated GIF preview (loops forever at ``fps``) and return its frames.

    frames [L, N, 3], faces [M, 3], camera and ``options`` (feature_colours, quality,
    reference_frame, panel_height, side_azimuth, backend): :func:`preview_frames`; ``images``:
    frames already rendered by it (then frames/faces/camera are not used). Every frame carries
    its own number, so the GIF has exactly L frames.
    """
    from PIL import Image

    if not (fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if images is None:
        images, _ = preview_frames(frames, faces, camera, **options)
    pil = [Image.fromarray(im) for im in images]
    buf = io.BytesIO()
    pil[0].save(buf, format="GIF", save_all=True, append_images=pil[1:],
                duration=int(round(1000.0 / fps)), loop=0)
    atomic_write_bytes(path, buf.getvalue())
    return images


def mp4_encoder() -> str | None:
    """Why no MP4 can be written (None: ``imageio-ffmpeg`` and its bundled ffmpeg are there)."""
    try:
        import imageio_ffmpeg
    except ImportError:
        return "imageio-ffmpeg is not installed (pip install 'md_classic[mp4]')"
    try:
        imageio_ffmpeg.get_ffmpeg_exe()
    except Exception as e:  # the package without a usable binary
        return f"imageio-ffmpeg has no ffmpeg binary: {e}"
    return None


def write_preview_mp4(path: str | os.PathLike, images: list, fps: float = 8.0) -> None:
    """Encode :func:`preview_frames` images (uint8 [h, w, 3] each) as H.264 MP4 (yuv420p, the
    format every player reads) with the ffmpeg binary of ``imageio-ffmpeg``. Frames are padded
    to even sizes with white (yuv420p needs them). Raises ImportError without imageio-ffmpeg."""
    import imageio_ffmpeg

    h, w = images[0].shape[:2]
    H2, W2 = h + h % 2, w + w % 2
    gen = imageio_ffmpeg.write_frames(os.fspath(path), (W2, H2), fps=float(fps), codec="libx264",
                                      pix_fmt_in="rgb24", pix_fmt_out="yuv420p", macro_block_size=1,
                                      quality=None, output_params=["-crf", "20"])
    gen.send(None)
    try:
        for im in images:
            frame = np.full((H2, W2, 3), 255, dtype=np.uint8)
            frame[:h, :w] = im
            gen.send(np.ascontiguousarray(frame))
    finally:
        gen.close()
