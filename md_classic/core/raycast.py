"""Ray-cast face buffers (the hard rasteriser) and the barycentrics' analytic derivative.

One ray per pixel centre (:func:`md_classic.core.camera.pixel_rays`) is cast with Embree, through
open3d's ``RaycastingScene`` (default: it builds a scene from numpy in one call, ~3x faster
than embreex's per-element build here; see ``benchmarks/raycast.py``) or embreex. Embree only
tells us *which* face a ray hits. The barycentrics are then recomputed from the fixed ray and
the triangle's vertices by triple products, which is both exact and differentiable: for a ray
``o + s d`` and triangle (a, b, c), with p_i = v_i - o,

    w_a = d . (p_b x p_c),  w_b = d . (p_c x p_a),  w_c = d . (p_a x p_b),  lambda = w / sum(w).

Holding the hit face fixed and moving the vertices, these are the barycentric coordinates of
the point where the same ray meets the moved triangle's plane, as a hard rasteriser with
``blur_radius = 0`` differentiates them (gradients through barycentrics only).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, pixel_rays

BACKENDS = ("open3d", "embreex")


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of [F, 3] arrays (np.cross's axis handling costs more here)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _triple_weights(d: np.ndarray, pa: np.ndarray, pb: np.ndarray, pc: np.ndarray) -> np.ndarray:
    """[F, 3] unnormalised barycentrics d . (p_b x p_c), d . (p_c x p_a), d . (p_a x p_b)."""
    return np.stack([np.einsum("fi,fi->f", d, _cross(pb, pc)),
                     np.einsum("fi,fi->f", d, _cross(pc, pa)),
                     np.einsum("fi,fi->f", d, _cross(pa, pb))], axis=1)


@dataclass
class FaceBuffer:
    """Per-pixel result of a ray cast (PyTorch3D's ``Fragments`` with one face per pixel).

    face_id: [H, W] int32 index into the ``faces`` array that was cast, -1 where no face is hit.
    bary: [H, W, 3] float32 barycentric weights of the hit face's three vertices (0 on misses).
    depth: [H, W] float32 view-space depth of the hit (inf on misses).
    """

    face_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """[H, W] bool, True on pixels covered by the mesh."""
        return self.face_id >= 0

    @property
    def pixels(self) -> np.ndarray:
        """[F] int64 flat (row-major) indices of the covered pixels."""
        return np.flatnonzero(self.face_id.ravel() >= 0)


def _cast_open3d(tris_v: np.ndarray, faces: np.ndarray, origin: np.ndarray, dirs: np.ndarray):
    from .._open3d import o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(tris_v, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = dirs
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    ids = hit["primitive_ids"].numpy().astype(np.int64)
    ids[ids == np.iinfo(np.uint32).max] = -1
    ids[~np.isfinite(hit["t_hit"].numpy())] = -1
    return ids


def _embree_scene(vertices: np.ndarray, faces: np.ndarray):
    """An embreex scene of the triangles vertices[faces] (float32, as Embree stores them)."""
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(np.asarray(vertices)[faces], dtype=np.float32))
    return scene


def _cast_embreex(tris_v: np.ndarray, faces: np.ndarray, origin: np.ndarray, dirs: np.ndarray):
    scene = _embree_scene(tris_v, faces)
    origins = np.ascontiguousarray(np.broadcast_to(origin, dirs.shape), dtype=np.float32)
    ids = scene.run(origins, np.ascontiguousarray(dirs, dtype=np.float32))
    return np.asarray(ids, dtype=np.int64)


# directions of the inside test: the second is only cast where the two ways along the first
# disagree (a ray grazing an edge or leaving through a hole); fixed, so the test is deterministic
_INSIDE_DIRECTIONS = np.array([[0.4395064455, 0.617598629942, 0.652231566745],
                               [-0.5773502692, 0.7071067812, -0.4082482905]])


def _crossings(scene, points: np.ndarray, direction: np.ndarray, step: float, max_hits: int = 64) -> np.ndarray:
    """[n] how many triangles the rays from points [n, 3] along ``direction`` [3] cross (an
    Embree scene; each hit re-cast from just past it; a ray reporting the triangle it just
    left steps further instead of counting it again)."""
    n = len(points)
    count = np.zeros(n, np.int64)
    origin = np.array(points, np.float64)
    offset = np.full(n, step)
    last = np.full(n, -1, np.int64)
    live = np.arange(n)
    d32 = np.ascontiguousarray(np.broadcast_to(direction.astype(np.float32), (n, 3)))
    for _ in range(max_hits):
        if not len(live):
            break
        res = scene.run(np.ascontiguousarray(origin[live], dtype=np.float32), d32[:len(live)], output=1)
        hit = res["geomID"] >= 0
        live, prim, t = live[hit], res["primID"][hit].astype(np.int64), res["tfar"][hit].astype(np.float64)
        again = last[live] == prim
        count[live[~again]] += 1
        last[live] = prim
        offset[live] = np.where(again, 2 * offset[live], step)
        origin[live] += direction * (t + offset[live])[:, None]
    return count


def points_inside(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[n] bool: which points [n, 3] lie inside the closed mesh (vertices [N, 3], faces [M, 3]).

    Parity of the crossings of a ray both ways along a fixed direction: inside where both are
    odd; where they disagree, outside if one way crosses nothing (the point is in the open),
    else the parity along a second fixed direction decides. Embree (embreex), which the
    correspondence fit has loaded already: no other library is imported for it. The answer
    of trimesh's ``contains_points`` on a closed mesh, deterministic where that retries in a
    random direction."""
    V = np.asarray(vertices, np.float64)
    P = np.asarray(points, np.float64)
    scene = _embree_scene(V, np.asarray(faces, np.int64))
    # past a hit by a millionth of the mesh's size: above float32 rounding of the coordinates
    step = max(1e-8, 1e-6 * float(np.linalg.norm(np.ptp(V, axis=0))))
    d = _INSIDE_DIRECTIONS / np.linalg.norm(_INSIDE_DIRECTIONS, axis=1, keepdims=True)
    ahead, behind = _crossings(scene, P, d[0], step), _crossings(scene, P, -d[0], step)
    inside = (ahead % 2 == 1) & (behind % 2 == 1)
    broken = ((ahead % 2) != (behind % 2)) & (ahead > 0) & (behind > 0)
    if broken.any():
        inside[broken] = _crossings(scene, P[broken], d[1], step) % 2 == 1
    return inside


def cast_face_ids(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                  backend: str = "open3d", rays=None) -> np.ndarray:
    """Index of the nearest face hit by each pixel's ray: [H, W] int32, -1 on misses.

    vertices: [N, 3] world positions; faces: [M, 3] vertex indices (the faces that may be hit);
    rays: ``pixel_rays(camera)`` if the caller already has them. No back-face culling.
    """
    H, W = camera.image_size
    if len(faces) == 0:
        return np.full((H, W), -1, dtype=np.int32)
    origin, dirs = pixel_rays(camera) if rays is None else rays
    if backend == "open3d":
        ids = _cast_open3d(vertices, faces, origin, dirs)
    elif backend == "embreex":
        ids = _cast_embreex(vertices, faces, origin, dirs)
    else:
        raise ValueError(f"unknown ray-cast backend {backend!r}; choose from {BACKENDS}")
    return ids.reshape(H, W).astype(np.int32)


def visibility_from_face_ids(face_ids: np.ndarray, faces: np.ndarray, n_vertices: int):
    """(faces [M] bool: hit first by some pixel's ray, vertices [N] bool: corners of those faces)
    from a cast's face ids (any shape, -1 on misses; :func:`cast_face_ids`)."""
    seen_faces = np.zeros(len(faces), dtype=bool)
    seen_faces[np.unique(face_ids[face_ids >= 0])] = True
    seen_vertices = np.zeros(int(n_vertices), dtype=bool)
    seen_vertices[np.asarray(faces)[seen_faces].ravel()] = True
    return seen_faces, seen_vertices


def seen_vertices(vertices: np.ndarray, faces: np.ndarray, camera: Camera, backend: str = "open3d") -> np.ndarray:
    """Which vertices the camera sees in each posed frame: [L, N] bool.

    vertices: [L, N, 3] posed meshes; faces: [M, 3]; camera: the camera whose pixel rays are
    cast (one per pixel centre of its image size). A vertex is seen in a frame when one of its
    faces is the first hit of some pixel's ray (:func:`visibility_from_face_ids`): at a coarse
    resolution a vertex that owns no pixel (hidden, or on a sliver seen edge-on) is not seen.
    """
    V = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    rays = pixel_rays(camera)  # once for every frame: the camera does not move
    return np.stack([visibility_from_face_ids(cast_face_ids(v, faces, camera, backend, rays=rays), faces,
                                              V.shape[1])[1] for v in V])


def ray_barycentrics(origin: np.ndarray, dirs: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentrics of ray/plane intersections.

    origin: [3]; dirs: [F, 3] ray directions; tri: [F, 3, 3] triangle vertices (a, b, c) per ray.
    Returns [F, 3], summing to 1; inside the triangle all are >= 0.
    """
    p = tri - origin
    w = _triple_weights(dirs, p[:, 0], p[:, 1], p[:, 2])
    return w / w.sum(axis=1, keepdims=True)


def ray_barycentrics_vjp(origin: np.ndarray, dirs: np.ndarray, tri: np.ndarray,
                         g_bary: np.ndarray) -> np.ndarray:
    """VJP of :func:`ray_barycentrics` w.r.t. ``tri``: g_bary [F, 3] -> g_tri [F, 3, 3]."""
    p = tri - origin
    pa, pb, pc = p[:, 0], p[:, 1], p[:, 2]
    d = dirs
    w = _triple_weights(d, pa, pb, pc)
    S = w.sum(axis=1, keepdims=True)
    lam = w / S
    # lambda = w / S  =>  dL/dw_j = (g_j - g . lambda) / S
    gw = (g_bary - np.sum(g_bary * lam, axis=1, keepdims=True)) / S
    ga, gb, gc = gw[:, 0:1], gw[:, 1:2], gw[:, 2:3]
    # d/dp of d . (p x q) is q x d for p and d x p for q
    g_tri = np.empty_like(p)
    g_tri[:, 0] = gb * _cross(d, pc) + gc * _cross(pb, d)
    g_tri[:, 1] = ga * _cross(pc, d) + gc * _cross(d, pa)
    g_tri[:, 2] = ga * _cross(d, pb) + gb * _cross(pa, d)
    return g_tri


def cast_face_buffer(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                     backend: str = "open3d") -> FaceBuffer:
    """Ray-cast ``faces`` of the mesh at ``camera.image_size``: face ids, barycentrics, depth.

    vertices: [N, 3]; faces: [M, 3]. ``face_id`` indexes ``faces``.
    """
    origin, dirs = pixel_rays(camera)
    face_id = cast_face_ids(vertices, faces, camera, backend, rays=(origin, dirs))
    H, W = camera.image_size
    bary = np.zeros((H * W, 3), dtype=np.float32)
    depth = np.full(H * W, np.inf, dtype=np.float32)
    pix = np.flatnonzero(face_id.ravel() >= 0)
    if len(pix):
        tri = np.asarray(vertices, dtype=np.float64)[faces[face_id.ravel()[pix]]]
        lam = ray_barycentrics(origin, dirs[pix], tri)
        bary[pix] = lam
        # The hit point is sum(lambda_i v_i); its view depth is linear in the vertices' depths.
        z = tri @ camera.R[2] + camera.t[2]
        depth[pix] = np.sum(lam * z, axis=1)
    return FaceBuffer(face_id, bary.reshape(H, W, 3), depth.reshape(H, W))
