"""Procedural rigged characters, motions with a known answer, and their feature videos.

The rigged counterpart of :mod:`md_classic.datasets.synthetic`: instead of a free-form bend, a skinned
character is posed by a joint-angle motion, so an LBS fit can be scored against the true joint
angles, joints and vertices.

* :func:`make_humanoid` / :func:`make_quadruped` - a character (:class:`RigSpec`, metres, +Y up,
  facing +Z) whose surface is ONE closed, outward-oriented triangle mesh: the zero level set of a
  smooth union of tapered capsules around the bones, extracted by marching tetrahedra on a fine
  grid and decimated to ~3500 vertices; skinning weights fall off with the distance to each
  bone's capsule axis relative to its radius (4 influences per vertex at most).
* :func:`make_smpl_sized_humanoid` - the humanoid at SMPL's size (24 joints in SMPL's tree and
  order, exactly 6890 vertices and 13776 faces, or any other vertex count) for benchmarks.
* :func:`humanoid_motion` ("walk", "jump", "wave") and :func:`quadruped_motion` ("walk") -
  per-frame axis-angle offsets relative to the rest pose and a root translation in metres;
  frame 0 is the rest pose exactly.
* :func:`write_rig_glb` - the rig (optionally with a clip) as a skinned glTF 2.0 binary.
* :func:`make_rig_case` / :func:`save_rig_case` - ground truth + camera + feature video.

Joint rest frames are bone-aligned like Blender / Mixamo exports (local +Y along the bone), so
the rest local rotations ``R_init`` are not identities. Motions are authored as rotations about
world-aligned axes at the joint (x: left, y: up, z: forward) and converted to the local offsets
the LBS model uses.
"""
from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..core.camera import Camera, project
from ..io.lbs_glb import write_lbs_glb
from ..models.lbs import TRANSLATION_SCALE, LBSModel, forward_kinematics, unit_frame
from .synthetic import (VIDEO_TO_FEATURE, apply_turn, background_field, feature_field, limb_labels,
                        realistic_video, render_feature_video)

_DEG = np.pi / 180.0


# ----------------------------------------------------------------------------- rig container

@dataclass
class RigSpec:
    """A skinned character in its bind pose (= rest pose), asset units = metres.

    vertices [N, 3] float64; faces [M, 3] int64 (outward winding); parents [J] int64 (-1 for
    the root, which is joint 0; parents precede children); joint_names [J];
    rest_local [J, 4, 4]: each joint's transform relative to its parent (root: to the world);
    inverse_bind [J, 4, 4]: inverse of each joint's rest world transform;
    skin_joints [N, k] int64 and skin_weights [N, k] float64 (rows sum to one);
    kind: "humanoid" or "quadruped".
    """

    vertices: np.ndarray
    faces: np.ndarray
    parents: np.ndarray
    joint_names: list[str]
    rest_local: np.ndarray
    inverse_bind: np.ndarray
    skin_joints: np.ndarray
    skin_weights: np.ndarray
    kind: str = "rig"

    @property
    def n_joints(self) -> int:
        return int(len(self.parents))

    def joint(self, name: str) -> int:
        """Index of the joint called ``name``."""
        return self.joint_names.index(name)

    def rest_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Rest world rotations [J, 3, 3] and joint positions [J, 3]."""
        Rw, tw = forward_kinematics(self.rest_local[None, :, :3, :3], self.rest_local[None, :, :3, 3],
                                    self.parents)
        return Rw[0], tw[0]

    def to_model(self, scale: float | None = None, offset=None) -> LBSModel:
        """The LBS model of this rig; the fitting frame defaults to :func:`unit_frame` of the mesh."""
        if scale is None or offset is None:
            s0, o0 = unit_frame(self.vertices)
            scale = s0 if scale is None else scale
            offset = o0 if offset is None else offset
        return LBSModel(self.vertices, self.faces, self.parents, self.rest_local, self.inverse_bind,
                        self.skin_joints, self.skin_weights, scale=scale, offset=offset,
                        joint_names=self.joint_names)


# ----------------------------------------------------------------------------- implicit surface

class _Capsule(NamedTuple):
    """A tapered capsule owned by one joint: segment p0-p1 [3], radii r0 -> r1 along it.

    scale [3]: stretch of the cross-section per world axis (e.g. (1.4, 1, 1) makes a vertical
    capsule an elliptic one 1.4 times wider in x than deep), for oval torsos.
    """

    joint: str
    p0: np.ndarray
    p1: np.ndarray
    r0: float
    r1: float
    scale: np.ndarray = np.ones(3)


def _capsule(joint, p0, p1, r0, r1, scale=(1.0, 1.0, 1.0)) -> _Capsule:
    return _Capsule(joint, np.asarray(p0, float), np.asarray(p1, float), float(r0), float(r1),
                    np.asarray(scale, float))


def _capsule_distance(x: np.ndarray, c: _Capsule) -> tuple[np.ndarray, np.ndarray]:
    """(distance of points x [n, 3] to the capsule's axis, its radius at the closest point),
    both [n] and measured in the capsule's unstretched space (world / scale per axis).

    The radius is interpolated linearly along the segment: ``distance - radius = 0`` is a close,
    smooth stand-in for the exact round cone, and ``distance / radius`` is ~1 on the surface.
    """
    p0, p1 = c.p0 / c.scale, c.p1 / c.scale
    xs = x / c.scale
    d = p1 - p0
    t = np.clip((xs - p0) @ d / max(float(d @ d), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(xs - (p0 + t[:, None] * d), axis=1)
    return dist, c.r0 + (c.r1 - c.r0) * t


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum: min(a, b) rounded over a band of width k (fillets at joints)."""
    h = np.clip(k - np.abs(a - b), 0.0, None) / k
    return np.minimum(a, b) - h * h * (0.25 * k)


# Kuhn split of a grid cube into 6 tetrahedra around the diagonal 0-7 (corner c sits at offset
# (c & 1, c >> 1 & 1, c >> 2 & 1)). Every cube is split the same way, so neighbouring cubes'
# shared faces get the same diagonal and the extracted surface is closed.
_CUBE_TETS = np.array([(0, 1, 3, 7), (0, 3, 2, 7), (0, 2, 6, 7), (0, 6, 4, 7), (0, 4, 5, 7), (0, 5, 1, 7)])


def _marching_tetrahedra(values: np.ndarray, origin: np.ndarray, h: float):
    """Zero level set of grid samples values [nx, ny, nz] (negative inside) -> (V [n, 3], F [m, 3]).

    Grid point (i, j, k) sits at origin + h (i, j, k). Each tetrahedron with mixed signs yields
    one triangle (1 or 3 inside) or a quad split in two (2 inside), with vertices on the sign-
    changing grid edges (shared between tetrahedra through the edge's key). The isosurface of
    the linear interpolant separates a tet's inside corners from its outside ones, so each
    triangle is oriented outwards by testing its normal against (outside - inside) corners.
    """
    nx, ny, nz = values.shape
    f = values.ravel()
    inside = f < 0
    corner = np.array([(c & 1) * ny * nz + ((c >> 1) & 1) * nz + ((c >> 2) & 1) for c in range(8)])
    i, j, k = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1), indexing="ij")
    cubes = ((i * ny + j) * nz + k).ravel()[:, None] + corner[None, :]
    cin = inside[cubes]
    cubes = cubes[cin.any(axis=1) & ~cin.all(axis=1)]  # only cubes the surface passes through
    tets = cubes[:, _CUBE_TETS].reshape(-1, 4)
    tin = inside[tets]
    n_in = tin.sum(axis=1)
    mixed = (n_in > 0) & (n_in < 4)
    tets, tin, n_in = tets[mixed], tin[mixed], n_in[mixed]
    tets = np.take_along_axis(tets, np.argsort(~tin, axis=1, kind="stable"), axis=1)  # inside first
    # Each triangle as three (inside corner, outside corner) edges, by the tet's inside count.
    cases = [(1, [((0, 1), (0, 2), (0, 3))]),
             (3, [((0, 3), (1, 3), (2, 3))]),
             (2, [((0, 2), (0, 3), (1, 3)), ((0, 2), (1, 3), (1, 2))])]
    tri_edges = []
    for count, triangles in cases:
        t = tets[n_in == count]
        for tri in triangles:
            tri_edges.append(np.stack([t[:, list(e)] for e in tri], axis=1))  # [n, 3, 2]
    edges = np.concatenate(tri_edges)
    n_grid = f.size
    keys, vertex_of = np.unique(edges[..., 0] * n_grid + edges[..., 1], return_inverse=True)
    g_in, g_out = keys // n_grid, keys % n_grid

    def position(g):
        return origin + h * np.stack([g // (ny * nz), (g // nz) % ny, g % nz], axis=-1)

    frac = f[g_in] / (f[g_in] - f[g_out])
    V = position(g_in) + frac[:, None] * (position(g_out) - position(g_in))
    Fc = vertex_of.reshape(-1, 3)
    normal = np.cross(V[Fc[:, 1]] - V[Fc[:, 0]], V[Fc[:, 2]] - V[Fc[:, 0]])
    outward = position(edges[..., 1]).mean(axis=1) - position(edges[..., 0]).mean(axis=1)
    flip = np.sum(normal * outward, axis=1) < 0
    Fc[flip] = Fc[flip][:, ::-1]
    return V, Fc


def _capsule_surface(capsules: list[_Capsule], spacing: float, blend: float, n_faces: int | None,
                     n_vertices: int | None = None):
    """Closed mesh (V [N, 3], F [M, 3]) of the smooth union of capsules.

    The signed distance (``distance - radius``, times the smallest stretch so it stays a lower
    bound in world units) is sampled on a grid of ``spacing`` and merged with a smooth minimum
    of band ``blend``, which rounds the creases where limbs meet. Each capsule only updates the
    grid box around it: elsewhere it is further away than the band and can change neither the
    sign nor the shape. The marching-tetrahedra mesh is then decimated to ``n_faces`` triangles
    with quadric error metrics, which keeps the shape while making the triangles far more
    regular.

    With ``n_vertices`` (instead of ``n_faces``) the result has exactly that many vertices and
    ``2 n_vertices - 4`` faces: decimation stops a little short and :func:`_split_longest_edges`
    adds the rest; the mesh is checked to be a closed, consistently oriented genus-0 surface.
    """
    def extent(c):
        return max(c.r0, c.r1) * float(c.scale.max())

    lo = np.min([np.minimum(c.p0, c.p1) - extent(c) for c in capsules], axis=0) - 3 * spacing
    hi = np.max([np.maximum(c.p0, c.p1) + extent(c) for c in capsules], axis=0) + 3 * spacing
    # A small irrational shift keeps grid points off exact zeros of the distance (those would
    # put surface vertices on grid points and produce degenerate triangles).
    origin = lo + spacing * np.array([0.0123 * np.pi, 0.0117 * np.e, 0.0131 * np.sqrt(2.0)])
    shape = tuple(int(n) for n in np.ceil((hi - origin) / spacing) + 1)
    axes = [origin[a] + spacing * np.arange(shape[a]) for a in range(3)]
    far = 4.0 * (blend + spacing)
    values = np.full(shape, far)
    for c in capsules:
        a = np.minimum(c.p0, c.p1) - extent(c) - far
        b = np.maximum(c.p0, c.p1) + extent(c) + far
        sl = tuple(slice(np.searchsorted(axes[d], a[d]), np.searchsorted(axes[d], b[d])) for d in range(3))
        pts = np.stack(np.meshgrid(axes[0][sl[0]], axes[1][sl[1]], axes[2][sl[2]], indexing="ij"), -1)
        dist, rad = _capsule_distance(pts.reshape(-1, 3), c)
        sub = values[sl]
        values[sl] = _smooth_min(sub, ((dist - rad) * c.scale.min()).reshape(sub.shape), blend)
    V, F = _marching_tetrahedra(values, origin, spacing)
    from .._open3d import o3d  # imported only here: the rest of the module is numpy

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    if n_vertices is not None:
        # a closed genus-0 surface has F = 2 V - 4; stop ~0.5% short and split edges up to V
        n_faces = 2 * (int(n_vertices) - max(2, int(n_vertices) // 200)) - 4
    mesh = mesh.simplify_quadric_decimation(int(n_faces))
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    V, F = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)
    if n_vertices is not None:
        _check_closed_genus0(F, len(V))
        if len(V) > n_vertices:
            raise RuntimeError(f"decimation left {len(V)} vertices, more than {n_vertices}")
        V, F = _split_longest_edges(V, F, int(n_vertices) - len(V))
        _check_closed_genus0(F, len(V))
    return V, F


def _directed_edges(F: np.ndarray) -> np.ndarray:
    """The 3 M directed edges (a, b) of faces F [M, 3]; edge e belongs to face e % M."""
    return np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])


def _check_closed_genus0(F: np.ndarray, n_vertices: int) -> None:
    """Raise unless F is a closed, consistently oriented, edge-manifold genus-0 surface
    (every directed edge once, its reverse once, Euler characteristic 2, no unused vertex)."""
    E = _directed_edges(F)
    keys = E[:, 0] * n_vertices + E[:, 1]
    rev = E[:, 1] * n_vertices + E[:, 0]
    uniq = np.unique(keys)
    ok = (len(uniq) == len(keys) and np.all(np.isin(rev, uniq))
          and n_vertices - len(keys) // 2 + len(F) == 2
          and len(np.unique(F)) == n_vertices)
    if not ok:
        raise RuntimeError("the capsule surface is not a closed genus-0 mesh")


def _split_longest_edges(V: np.ndarray, F: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Add ``n`` vertices to a closed oriented mesh by splitting its longest edges at their
    midpoints (each split: one vertex, two faces; orientation and genus are kept).

    Edge (a, b) of faces (a, b, c) and (b, a, d) becomes the vertex m and the faces (a, m, c),
    (m, b, c), (b, m, d), (m, a, d). Each round splits the longest edges no two of which share
    a face, so the result does not depend on the order of the splits within a round.
    """
    V, F = V.copy(), F.copy()
    while n > 0:
        M = len(F)
        E = _directed_edges(F)
        face = np.arange(3 * M) % M
        fwd = np.flatnonzero(E[:, 0] < E[:, 1])  # each undirected edge once
        key = E[:, 0] * len(V) + E[:, 1]
        order = np.argsort(key)
        twin_of = order[np.searchsorted(key[order], E[fwd, 1] * len(V) + E[fwd, 0])]  # the (b, a) edge
        length = np.linalg.norm(V[E[fwd, 0]] - V[E[fwd, 1]], axis=1)
        used = np.zeros(M, bool)
        chosen = []
        for i in np.argsort(-length, kind="stable"):
            f1, f2 = face[fwd[i]], face[twin_of[i]]
            if used[f1] or used[f2]:
                continue
            used[f1] = used[f2] = True
            chosen.append(i)
            if len(chosen) == n:
                break
        new_V, new_F, drop = [], [], []
        for k, i in enumerate(chosen):
            e1, e2 = fwd[i], twin_of[i]
            (a, b), f1, f2 = E[e1], face[e1], face[e2]
            c = int(np.setdiff1d(F[f1], (a, b))[0])
            d = int(np.setdiff1d(F[f2], (a, b))[0])
            m = len(V) + k
            new_V.append(0.5 * (V[a] + V[b]))
            new_F += [(a, m, c), (m, b, c), (b, m, d), (m, a, d)]
            drop += [f1, f2]
        keep = np.ones(M, bool)
        keep[drop] = False
        V = np.concatenate([V, np.array(new_V)])
        F = np.concatenate([F[keep], np.array(new_F, dtype=np.int64)])
        n -= len(chosen)
    return V, F


# ----------------------------------------------------------------------------- rig building

def _bone_frame(direction: np.ndarray) -> np.ndarray:
    """Rest world rotation [3, 3] whose +Y column points along ``direction`` (Blender-style).

    Local +Z is the world forward axis (or, for bones along it, world up) made orthogonal to
    the bone, and X = Y x Z completes a right-handed frame.
    """
    y = direction / np.linalg.norm(direction)
    for ref in (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])):
        z = ref - (ref @ y) * y
        if np.linalg.norm(z) > 0.3:
            break
    z /= np.linalg.norm(z)
    return np.stack([np.cross(y, z), y, z], axis=1)


def _skin_weights(vertices, capsules: list[_Capsule], index: dict[str, int], n_joints: int,
                  k: int = 4, power: float = 6.0, prune: float = 0.02):
    """Distance-to-bone skinning: w_j ~ (d_j / r_j)^-power, top k, tiny weights pruned.

    d_j / r_j is a vertex's distance to the nearest capsule axis of joint j relative to that
    capsule's radius there, i.e. about 1 on the joint's own surface and growing fast away from
    it; near a joint two bones' capsules give similar values and the weights blend over roughly
    one limb radius. Returns (skin_joints [N, k] int64, skin_weights [N, k] float64).
    """
    rel = np.full((len(vertices), n_joints), np.inf)
    for c in capsules:
        dist, rad = _capsule_distance(vertices, c)
        j = index[c.joint]
        rel[:, j] = np.minimum(rel[:, j], np.maximum(dist / rad, 0.05))
    w = rel ** -power
    top = np.argsort(-w, axis=1, kind="stable")[:, :k]
    wk = np.take_along_axis(w, top, axis=1)
    wk /= wk.sum(axis=1, keepdims=True)
    wk = np.where(wk < prune, 0.0, wk)
    wk /= wk.sum(axis=1, keepdims=True)
    return np.where(wk > 0, top, 0).astype(np.int64), wk


def _build_rig(kind, joints, capsules: list[_Capsule], spacing, blend, n_faces,
               n_vertices: int | None = None) -> RigSpec:
    """joints: [(name, parent name or None, position, bone end)] with parents listed before
    their children. Bone end: the point the joint's bone points at (its first child's position
    unless given), which fixes the bone-aligned rest frame. n_faces / n_vertices: see
    :func:`_capsule_surface`."""
    names = [j[0] for j in joints]
    index = {n: i for i, n in enumerate(names)}
    parents = np.array([-1 if p is None else index[p] for _, p, _, _ in joints], dtype=np.int64)
    pos = np.array([j[2] for j in joints], dtype=np.float64)
    J = len(joints)
    Rw = np.empty((J, 3, 3))
    for i, (name, _, p, end) in enumerate(joints):
        if end is None:
            end = pos[next(c for c in range(J) if parents[c] == i)]
        Rw[i] = _bone_frame(np.asarray(end, float) - p)
    world = np.tile(np.eye(4), (J, 1, 1))
    world[:, :3, :3], world[:, :3, 3] = Rw, pos
    rest_local = world.copy()
    for i in range(J):
        if parents[i] >= 0:
            rest_local[i] = np.linalg.inv(world[parents[i]]) @ world[i]
    V, F = _capsule_surface(capsules, spacing, blend, n_faces, n_vertices)
    sj, sw = _skin_weights(V, capsules, index, J)
    return RigSpec(vertices=V, faces=F, parents=parents, joint_names=names, rest_local=rest_local,
                   inverse_bind=np.linalg.inv(world), skin_joints=sj, skin_weights=sw, kind=kind)


def _copy(rig: RigSpec) -> RigSpec:
    return RigSpec(rig.vertices.copy(), rig.faces.copy(), rig.parents.copy(), list(rig.joint_names),
                   rig.rest_local.copy(), rig.inverse_bind.copy(), rig.skin_joints.copy(),
                   rig.skin_weights.copy(), rig.kind)


def _mirror(make):
    """Left (+X) and right (-X) copies: make(prefix, sign) for 'l_' / +1 and 'r_' / -1."""
    return [item for prefix, s in (("l_", 1.0), ("r_", -1.0)) for item in make(prefix, s)]


# SMPL's 24 joints in SMPL's order under this module's names: the 19 joints of make_humanoid
# (thigh = SMPL hip, shin = knee, foot = ankle, shoulder = collar, upper_arm = shoulder,
# forearm = elbow, hand = wrist, spine = spine1, chest = spine2) plus upper_chest (spine3),
# l_/r_toes (SMPL's foot joints, at the ball of the foot) and l_/r_fingers (SMPL's hand joints,
# at the knuckles). Index i corresponds to md_classic.io.body_models.SMPL_JOINT_NAMES[i].
SMPL_SIZED_JOINT_NAMES = (
    "pelvis", "l_thigh", "r_thigh", "spine", "l_shin", "r_shin", "chest", "l_foot", "r_foot",
    "upper_chest", "l_toes", "r_toes", "neck", "l_shoulder", "r_shoulder", "head", "l_upper_arm",
    "r_upper_arm", "l_forearm", "r_forearm", "l_hand", "r_hand", "l_fingers", "r_fingers",
)
SMPL_VERTICES = 6890  # SMPL's vertex count; its closed-surface face count is 2 * 6890 - 4 = 13776


def _humanoid_parts(smpl: bool):
    """Joints and capsules of the humanoid: make_humanoid's 19 joints, or (``smpl``) the 24
    joints of :data:`SMPL_SIZED_JOINT_NAMES` in that order, where the chest, hand and foot
    capsules are split so the extra joints own the upper chest, fingers and toes."""
    a = 40.0 * _DEG  # A-pose: arms 40 degrees out from hanging straight down
    arm = np.array([np.sin(a), -np.cos(a), 0.0])
    shoulder = np.array([0.19, 1.40, -0.02])
    elbow = shoulder + 0.29 * arm + [0, 0, -0.01]
    wrist = elbow + 0.26 * arm + [0, 0, 0.01]
    hand_end = wrist + 0.17 * arm + [0, 0, 0.01]
    knuckle = wrist + 0.08 * arm + [0, 0, 0.005]
    hip, knee, ankle, toe = (np.array(p) for p in ([0.10, 0.91, 0.0], [0.10, 0.50, 0.015],
                                                    [0.10, 0.085, -0.02], [0.10, 0.03, 0.15]))
    ball, toe_end = np.array([0.10, 0.043, 0.08]), np.array([0.10, 0.03, 0.17])
    X = np.array([-1.0, 1.0, 1.0])  # mirror to the right side
    # the SMPL-sized rig hangs the neck and shoulders from the upper chest
    top = "upper_chest" if smpl else "chest"

    def side(prefix, s):
        m = X if s < 0 else np.ones(3)
        out = [(prefix + "shoulder", top, [s * 0.03, 1.40, -0.01], shoulder * m),
               (prefix + "upper_arm", prefix + "shoulder", shoulder * m, elbow * m),
               (prefix + "forearm", prefix + "upper_arm", elbow * m, wrist * m),
               (prefix + "hand", prefix + "forearm", wrist * m, hand_end * m)]
        if smpl:
            out.append((prefix + "fingers", prefix + "hand", knuckle * m, hand_end * m))
        return out

    def leg(prefix, s):
        m = X if s < 0 else np.ones(3)
        out = [(prefix + "thigh", "pelvis", hip * m, knee * m),
               (prefix + "shin", prefix + "thigh", knee * m, ankle * m),
               (prefix + "foot", prefix + "shin", ankle * m, toe * m)]
        if smpl:
            out.append((prefix + "toes", prefix + "foot", ball * m, toe_end * m))
        return out

    neck = [0.0, 1.45, -0.01]
    spine = [("pelvis", None, [0.0, 0.95, 0.0], [0.0, 1.08, -0.01]),
             ("spine", "pelvis", [0.0, 1.08, -0.01], [0.0, 1.24, -0.015])]
    if smpl:
        spine += [("chest", "spine", [0.0, 1.24, -0.015], [0.0, 1.33, -0.015]),
                  ("upper_chest", "chest", [0.0, 1.33, -0.015], neck)]
    else:
        spine += [("chest", "spine", [0.0, 1.24, -0.015], [0.0, 1.45, -0.01])]
    head = [("neck", top, neck, [0.0, 1.56, 0.0]),
            ("head", "neck", [0.0, 1.56, 0.0], [0.0, 1.72, 0.01])]
    joints = spine + head + _mirror(side) + _mirror(leg)
    if smpl:
        by_name = {j[0]: j for j in joints}
        joints = [by_name[n] for n in SMPL_SIZED_JOINT_NAMES]

    torso = (1.45, 1.0, 1.0)  # oval cross-section, wider (x) than deep (z)

    def side_caps(prefix, s):
        m = X if s < 0 else np.ones(3)
        caps = [_capsule(prefix + "shoulder", np.array([0.02, 1.40, -0.015]) * m, shoulder * m, 0.06, 0.055),
                _capsule(prefix + "upper_arm", shoulder * m, elbow * m, 0.055, 0.045),
                _capsule(prefix + "forearm", elbow * m, wrist * m, 0.045, 0.035)]
        if smpl:
            caps += [_capsule(prefix + "hand", wrist * m, knuckle * m, 0.038, 0.034),
                     _capsule(prefix + "fingers", knuckle * m, hand_end * m, 0.034, 0.03)]
        else:
            caps += [_capsule(prefix + "hand", wrist * m, hand_end * m, 0.038, 0.03)]
        caps += [_capsule(prefix + "thigh", hip * m, knee * m, 0.08, 0.055),
                 _capsule(prefix + "shin", knee * m, ankle * m, 0.055, 0.04)]
        heel, tip = np.array([0.10, 0.05, -0.05]), np.array([0.10, 0.04, 0.15])
        if smpl:
            mid = np.array([0.10, 0.0435, 0.08])
            caps += [_capsule(prefix + "foot", heel * m, mid * m, 0.045, 0.04175),
                     _capsule(prefix + "toes", mid * m, tip * m, 0.04175, 0.04)]
        else:
            caps += [_capsule(prefix + "foot", heel * m, tip * m, 0.045, 0.04)]
        return caps

    # the torso is one chain with a continuous radius profile, so no creases between pieces
    chest = ([_capsule("chest", [0.0, 1.15, -0.01], [0.0, 1.25, -0.0128], 0.115, 0.1178, torso),
              _capsule("upper_chest", [0.0, 1.25, -0.0128], [0.0, 1.33, -0.015], 0.1178, 0.12, torso)]
             if smpl else [_capsule("chest", [0.0, 1.15, -0.01], [0.0, 1.33, -0.015], 0.115, 0.12, torso)])
    capsules = ([_capsule("pelvis", [0.0, 0.83, 0.0], [0.0, 0.99, -0.005], 0.12, 0.11, torso),
                 _capsule("spine", [0.0, 0.99, -0.005], [0.0, 1.15, -0.01], 0.11, 0.115, torso)]
                + chest
                + [_capsule("neck", [0.0, 1.40, -0.01], [0.0, 1.55, 0.0], 0.05, 0.05),
                   _capsule("head", [0.0, 1.60, 0.01], [0.0, 1.63, 0.01], 0.09, 0.09),
                   _capsule("head", [0.0, 1.60, 0.08], [0.0, 1.585, 0.105], 0.022, 0.02)]  # nose
                + _mirror(side_caps))
    return joints, capsules


@functools.lru_cache(maxsize=None)
def _humanoid() -> RigSpec:
    joints, capsules = _humanoid_parts(smpl=False)
    return _build_rig("humanoid", joints, capsules, spacing=0.0125, blend=0.03, n_faces=7000)


@functools.lru_cache(maxsize=None)
def _smpl_sized_humanoid(n_vertices: int) -> RigSpec:
    joints, capsules = _humanoid_parts(smpl=True)
    # marching tetrahedra at 0.0125 m give ~51k vertices; keep at least ~3x the target
    spacing = min(0.0125, 0.0125 * float(np.sqrt(17000.0 / n_vertices)))
    return _build_rig("humanoid", joints, capsules, spacing=spacing, blend=0.03, n_faces=None,
                      n_vertices=n_vertices)


@functools.lru_cache(maxsize=None)
def _quadruped() -> RigSpec:
    X = np.array([-1.0, 1.0, 1.0])

    def legs(prefix, s):
        m = X if s < 0 else np.ones(3)
        f = [np.array(p) * m for p in ([0.11, 0.55, 0.26], [0.11, 0.33, 0.22], [0.11, 0.10, 0.25],
                                       [0.11, 0.025, 0.31])]
        h = [np.array(p) * m for p in ([0.11, 0.55, -0.42], [0.11, 0.33, -0.33], [0.11, 0.13, -0.45],
                                       [0.11, 0.025, -0.39])]
        return [(prefix + "front_upper", "chest", f[0], None),
                (prefix + "front_lower", prefix + "front_upper", f[1], None),
                (prefix + "front_foot", prefix + "front_lower", f[2], f[3]),
                (prefix + "hind_upper", "pelvis", h[0], None),
                (prefix + "hind_lower", prefix + "hind_upper", h[1], None),
                (prefix + "hind_foot", prefix + "hind_lower", h[2], h[3]),
                (prefix + "ear", "head", np.array([0.05, 0.94, 0.48]) * m, np.array([0.08, 1.02, 0.45]) * m)]

    def leg_caps(prefix, s):
        m = X if s < 0 else np.ones(3)
        f = [np.array(p) * m for p in ([0.11, 0.57, 0.27], [0.11, 0.33, 0.22], [0.11, 0.10, 0.25],
                                       [0.11, 0.03, 0.31])]
        h = [np.array(p) * m for p in ([0.11, 0.57, -0.42], [0.11, 0.33, -0.33], [0.11, 0.13, -0.45],
                                       [0.11, 0.03, -0.39])]
        return [_capsule(prefix + "front_upper", f[0], f[1], 0.065, 0.05),
                _capsule(prefix + "front_lower", f[1], f[2], 0.045, 0.035),
                _capsule(prefix + "front_foot", f[2], f[3], 0.038, 0.035),
                _capsule(prefix + "hind_upper", h[0], h[1], 0.075, 0.055),
                _capsule(prefix + "hind_lower", h[1], h[2], 0.05, 0.04),
                _capsule(prefix + "hind_foot", h[2], h[3], 0.04, 0.035),
                _capsule(prefix + "ear", np.array([0.05, 0.93, 0.49]) * m,
                         np.array([0.08, 1.02, 0.46]) * m, 0.03, 0.015)]

    joints = ([("pelvis", None, [0.0, 0.60, -0.40], None),
               ("spine1", "pelvis", [0.0, 0.62, -0.20], None),
               ("spine2", "spine1", [0.0, 0.63, 0.0], None),
               ("chest", "spine2", [0.0, 0.62, 0.20], None),
               ("neck1", "chest", [0.0, 0.68, 0.34], None),
               ("neck2", "neck1", [0.0, 0.78, 0.44], None),
               ("head", "neck2", [0.0, 0.86, 0.50], [0.0, 0.80, 0.72])]
              + [("tail1", "pelvis", [0.0, 0.64, -0.50], None),
                 ("tail2", "tail1", [0.0, 0.70, -0.64], None),
                 ("tail3", "tail2", [0.0, 0.72, -0.78], [0.0, 0.70, -0.92])]
              + _mirror(legs))
    # A bone points at the joint's first child listed: pelvis -> spine1, chest -> neck1.

    torso = (1.0, 1.25, 1.0)  # oval cross-section, deeper (y) than wide (x)
    capsules = ([_capsule("pelvis", [0.0, 0.60, -0.47], [0.0, 0.62, -0.22], 0.10, 0.11, torso),
                 _capsule("spine1", [0.0, 0.62, -0.22], [0.0, 0.625, 0.0], 0.11, 0.115, torso),
                 _capsule("spine2", [0.0, 0.625, 0.0], [0.0, 0.61, 0.20], 0.115, 0.12, torso),
                 _capsule("chest", [0.0, 0.61, 0.20], [0.0, 0.62, 0.31], 0.12, 0.115, torso),
                 _capsule("neck1", [0.0, 0.66, 0.30], [0.0, 0.78, 0.44], 0.08, 0.07),
                 _capsule("neck2", [0.0, 0.78, 0.44], [0.0, 0.86, 0.50], 0.07, 0.07),
                 _capsule("head", [0.0, 0.88, 0.49], [0.0, 0.87, 0.55], 0.09, 0.085),
                 _capsule("head", [0.0, 0.85, 0.58], [0.0, 0.80, 0.72], 0.055, 0.035),  # snout
                 _capsule("tail1", [0.0, 0.64, -0.50], [0.0, 0.70, -0.64], 0.04, 0.035),
                 _capsule("tail2", [0.0, 0.70, -0.64], [0.0, 0.72, -0.78], 0.035, 0.025),
                 _capsule("tail3", [0.0, 0.72, -0.78], [0.0, 0.70, -0.92], 0.025, 0.012)]
                + _mirror(leg_caps))
    return _build_rig("quadruped", joints, capsules, spacing=0.0125, blend=0.03, n_faces=7000)


def make_humanoid() -> RigSpec:
    """A 1.72 m humanoid in an A-pose, feet on y = 0, facing +Z, left hand on +X.

    19 joints: pelvis (root), spine, chest, neck, head, and per side shoulder, upper_arm,
    forearm, hand, thigh, shin, foot (``l_`` / ``r_`` prefixes). One closed mesh of ~3500
    vertices (deterministic; built once per process, ~2 s, then copied).
    """
    return _copy(_humanoid())


def make_smpl_sized_humanoid(n_vertices: int = SMPL_VERTICES) -> RigSpec:
    """:func:`make_humanoid`'s character at SMPL's size: 24 joints, 6890 vertices, 13776 faces.

    Joints: :data:`SMPL_SIZED_JOINT_NAMES` (SMPL's kinematic tree and joint order; the 19 names
    of :func:`make_humanoid` plus upper_chest, l_/r_toes and l_/r_fingers, which own the upper
    chest, toes and fingers and which the motions leave at rest), so :func:`humanoid_motion`
    works unchanged. The surface is the same smooth union of capsules (the chest, hand and foot
    capsules split in two) with exactly ``n_vertices`` vertices and ``2 n_vertices - 4`` faces
    (closed, genus 0); other sizes serve vertex-count scaling. Deterministic; built once per
    process and size (~2 s at 6890 vertices, ~9 s at 32k), then copied.
    """
    if int(n_vertices) < 100:
        raise ValueError(f"n_vertices must be at least 100, got {n_vertices}")
    return _copy(_smpl_sized_humanoid(int(n_vertices)))


def make_quadruped() -> RigSpec:
    """A dog-like quadruped ~1.05 m tall (ear tips) and ~1.7 m long (snout to tail), facing +Z.

    24 joints: pelvis (root), spine1, spine2, chest, neck1, neck2, head, tail1-3, and per side
    an ear and front / hind legs of three segments (upper, lower, foot). One closed mesh.
    """
    return _copy(_quadruped())


# ----------------------------------------------------------------------------- motions

def _world_to_offsets(rig: RigSpec, world_rotvecs: dict[str, np.ndarray], n_frames: int) -> np.ndarray:
    """Rotations about world-aligned axes at each joint {name: [L, 3]} -> offsets [L, J, 3].

    For joint j with rest world rotation Rw_j the offset o_j = Rw_j^T w turns the joint by w
    about axes that are world-aligned at rest and carried along by the parents' motion:
    W_p R_init exp(o) = (W_p Rw_p^T) exp(w) Rw_j.
    """
    Rw, _ = rig.rest_world()
    out = np.zeros((n_frames, rig.n_joints, 3))
    for name, w in world_rotvecs.items():
        j = rig.joint(name)
        out[:, j] = np.asarray(w, float) @ Rw[j]  # row-vector form of Rw_j^T w
    return out


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _keyframes(tau: np.ndarray, key_times, key_values) -> np.ndarray:
    """Smoothstep interpolation between keys (zero velocity at every key) -> [L, ...]."""
    key_values = np.asarray(key_values, dtype=np.float64)
    i = np.clip(np.searchsorted(key_times, tau, side="right") - 1, 0, len(key_times) - 2)
    t0, t1 = np.asarray(key_times)[i], np.asarray(key_times)[i + 1]
    u = _smoothstep((tau - t0) / (t1 - t0)).reshape((-1,) + (1,) * (key_values.ndim - 1))
    return (1 - u) * key_values[i] + u * key_values[i + 1]


def _ankles_on_ground(rig: RigSpec, offsets: np.ndarray, feet=("l_foot", "r_foot")) -> np.ndarray:
    """Root translation [L, 3] (y and z only) that keeps the mean ankle where it is at rest."""
    model = rig.to_model(1.0, np.zeros(3))
    L = len(offsets)
    j = model.joints(model.pack(offsets, np.zeros((L, 3))))
    idx = [rig.joint(f) for f in feet]
    _, rest = rig.rest_world()
    d = rest[idx].mean(axis=0) - j[:, idx].mean(axis=1)
    d[:, 0] = 0.0
    d[np.all(offsets == 0.0, axis=(1, 2))] = 0.0  # the rest pose exactly, not to round-off
    return d


def humanoid_motion(rig: RigSpec, kind: str = "walk", n_frames: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A motion of :func:`make_humanoid`'s rig -> (offsets [L, J, 3] axis-angle relative to the
    rest pose, root translation [L, 3] in metres). Frame 0 is the rest pose exactly.

    walk: one gait cycle, hips +-35 deg, knees bend up to 35 deg on the trailing leg, arms swing
        +-30 deg against the legs, pelvis / chest counter-twist, 0.4 m forward, a small bob.
    jump: crouch (hips 60, knees 100 deg, torso leaning, arms back), a jump 0.3 m up with the
        arms raised overhead (105 deg), a softer landing crouch, back to rest; feet stay put on the ground.
    wave: the right arm rises sideways (upper arm 20 deg above horizontal, forearm up) and the
        forearm waves +-25 deg twice; the torso leans 20 deg away, the left elbow bends forward.
    """
    if kind not in ("walk", "jump", "wave"):
        raise ValueError(f"unknown humanoid motion {kind!r} (walk, jump, wave)")
    L = int(n_frames)
    tau = np.arange(L) / max(L - 1, 1)
    z3 = np.zeros(L)

    def rv(x=z3, y=z3, z=z3):
        return np.stack(np.broadcast_arrays(x, y, z), axis=-1).astype(np.float64)

    if kind == "walk":
        s = np.sin(2.0 * np.pi * tau)
        lift_l, lift_r = np.maximum(-s, 0.0) ** 2, np.maximum(s, 0.0) ** 2  # trailing leg bends
        w = {"l_thigh": rv(x=-35 * _DEG * s), "r_thigh": rv(x=35 * _DEG * s),
             "l_shin": rv(x=35 * _DEG * lift_l), "r_shin": rv(x=35 * _DEG * lift_r),
             "l_foot": rv(x=-10 * _DEG * s), "r_foot": rv(x=10 * _DEG * s),
             "l_upper_arm": rv(x=30 * _DEG * s), "r_upper_arm": rv(x=-30 * _DEG * s),
             "l_forearm": rv(x=-30 * _DEG * lift_l), "r_forearm": rv(x=-30 * _DEG * lift_r),
             "pelvis": rv(y=6 * _DEG * s), "chest": rv(y=-10 * _DEG * s)}
        translation = np.stack([z3, -0.03 * s ** 2, 0.4 * tau], axis=1)
        return _world_to_offsets(rig, w, L), translation

    if kind == "jump":
        keys = [0.0, 0.28, 0.58, 0.82, 1.0]
        # per key: hip, knee, ankle flexion, torso lean, arm swing (x) and arm raise (z), neck
        crouch = dict(hip=-60, knee=100, foot=-40, lean=15, arm_x=35, arm_z=0, neck=-20)
        air = dict(hip=-10, knee=15, foot=30, lean=-5, arm_x=-10, arm_z=105, neck=-10)
        land = dict(hip=-35, knee=60, foot=-25, lean=10, arm_x=10, arm_z=30, neck=-10)
        rest = {k: 0.0 for k in crouch}
        poses = [rest, crouch, air, land, rest]
        c = {k: _keyframes(tau, keys, [p[k] * _DEG for p in poses]) for k in rest}
        w = {}
        for side, sgn in (("l_", 1.0), ("r_", -1.0)):
            w[side + "thigh"] = rv(x=c["hip"])
            w[side + "shin"] = rv(x=c["knee"])
            w[side + "foot"] = rv(x=c["foot"])
            w[side + "upper_arm"] = rv(x=c["arm_x"], z=sgn * c["arm_z"])
            w[side + "forearm"] = rv(x=-0.3 * c["arm_x"])
        w["spine"] = rv(x=c["lean"])
        w["chest"] = rv(x=c["lean"])
        w["neck"] = rv(x=c["neck"])
        offsets = _world_to_offsets(rig, w, L)
        translation = _ankles_on_ground(rig, offsets)
        translation[:, 1] += _keyframes(tau, keys, [0.0, 0.0, 0.3, 0.0, 0.0])
        return offsets, translation

    # wave
    raise_ = _smoothstep(tau / 0.3)
    osc = np.sin(2.0 * np.pi * 2.0 * np.clip((tau - 0.3) / 0.7, 0.0, 1.0)) * _smoothstep((tau - 0.2) / 0.15)
    w = {"r_upper_arm": rv(z=-70 * _DEG * raise_),
         "r_forearm": rv(z=-75 * _DEG * raise_ + 25 * _DEG * osc),
         "r_hand": rv(z=15 * _DEG * osc),
         "l_upper_arm": rv(x=20 * _DEG * raise_, z=-25 * _DEG * raise_),
         "l_forearm": rv(x=-90 * _DEG * raise_),
         "spine": rv(z=10 * _DEG * raise_), "chest": rv(z=10 * _DEG * raise_),
         "neck": rv(z=-12 * _DEG * raise_, y=-15 * _DEG * raise_)}
    return _world_to_offsets(rig, w, L), np.zeros((L, 3))


def quadruped_motion(rig: RigSpec, kind: str = "walk", n_frames: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A motion of :func:`make_quadruped`'s rig -> (offsets [L, J, 3], translation [L, 3] m).

    walk: one cycle of a diagonal gait (left-front with right-hind), upper legs +-30 deg, the
    lifted legs' lower segments fold by 45 deg, the tail wags +-25 deg twice, the head nods,
    0.35 m forward. Frame 0 is the rest pose exactly.
    """
    if kind != "walk":
        raise ValueError(f"unknown quadruped motion {kind!r} (walk)")
    L = int(n_frames)
    tau = np.arange(L) / max(L - 1, 1)
    s = np.sin(2.0 * np.pi * tau)
    wag = np.sin(4.0 * np.pi * tau)
    z3 = np.zeros(L)

    def rx(a):
        return np.stack([a, z3, z3], axis=-1)

    def ry(a):
        return np.stack([z3, a, z3], axis=-1)

    w = {}
    for leg, phase in (("l_front", 1.0), ("r_hind", 1.0), ("r_front", -1.0), ("l_hind", -1.0)):
        swing = phase * s
        lift = np.maximum(-swing, 0.0) ** 2  # the leg moving back is lifted and folds
        fold = 1.0 if "front" in leg else -1.0  # front lower legs fold backwards, hocks forwards
        w[leg + "_upper"] = rx(-30 * _DEG * swing)
        w[leg + "_lower"] = rx(fold * 45 * _DEG * lift)
        w[leg + "_foot"] = rx(-fold * 20 * _DEG * lift)
    w["tail1"] = ry(25 * _DEG * wag)
    w["tail2"] = ry(25 * _DEG * wag)
    w["neck1"] = rx(8 * _DEG * np.sin(4.0 * np.pi * tau))
    w["head"] = ry(10 * _DEG * s)
    w["spine1"] = ry(4 * _DEG * s)
    w["chest"] = ry(-4 * _DEG * s)
    translation = np.stack([z3, -0.02 * np.sin(2.0 * np.pi * tau) ** 2, 0.35 * tau], axis=1)
    return _world_to_offsets(rig, w, L), translation


def rig_motion(rig: RigSpec, kind: str = "walk", n_frames: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """:func:`humanoid_motion` or :func:`quadruped_motion` by ``rig.kind``."""
    if rig.kind == "quadruped":
        return quadruped_motion(rig, kind, n_frames)
    return humanoid_motion(rig, kind, n_frames)


def motion_params(model: LBSModel, offsets: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(offsets [L, J, 3], root translation [L, 3] in asset units) -> model params [L, P].

    The translation parameter is in fitting-frame units times 1 / 0.1: 0.1 tr = scale * d.
    """
    return model.pack(offsets, np.asarray(translation, float) * model.scale / TRANSLATION_SCALE)


# ----------------------------------------------------------------------------- export

def write_rig_glb(path: str | os.PathLike, rig: RigSpec, offsets: np.ndarray | None = None,
                  translation: np.ndarray | None = None, fps: float = 16.0) -> None:
    """Write ``rig`` as a skinned glTF 2.0 binary (bind pose = rest pose = the node transforms).

    With ``offsets`` [L, J, 3] (and optionally ``translation`` [L, 3], metres) the file also
    holds that motion as its animation 0 (keys at l / fps), which
    :func:`md_classic.models.gltf_skin.sample_animation` turns back into model parameters.
    """
    model = rig.to_model()
    params = None
    if offsets is not None:
        offsets = np.asarray(offsets, float)
        tr = np.zeros((len(offsets), 3)) if translation is None else translation
        params = motion_params(model, offsets, tr)
    write_lbs_glb(path, model, rig.faces, params, fps=fps, name=f"{rig.kind}_motion")


# ----------------------------------------------------------------------------- camera

def look_at_camera(eye: np.ndarray, target: np.ndarray, image_size: tuple[int, int],
                   fov_deg: float = 40.0) -> Camera:
    """OpenCV camera at ``eye`` looking at ``target`` with world +Y up; vertical fov in degrees."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])  # image right
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image down
    R = np.stack([x, y, z])
    H, W = int(image_size[0]), int(image_size[1])
    f = 0.5 * H / np.tan(0.5 * fov_deg * _DEG)
    K = np.array([[f, 0.0, 0.5 * W], [0.0, f, 0.5 * H], [0.0, 0.0, 1.0]])
    return Camera(K, R, -R @ eye, (H, W))


def _frame_camera(frames: np.ndarray, rest: np.ndarray, image_size, azimuth_deg: float,
                  elevation_deg: float, fill: float = 0.6, margin: float = 0.04) -> Camera:
    """Camera aimed at the centre of the motion's bounding box from (azimuth, elevation), at the
    distance where the rest pose spans ``fill`` of the image height, pulled back further if any
    frame would come closer than ``margin`` (fraction of the height) to the image border."""
    pts = frames.reshape(-1, 3)
    target = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    e, a = elevation_deg * _DEG, azimuth_deg * _DEG
    direction = np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
    H, W = image_size
    dist = 3.0 * np.ptp(rest[:, 1])
    for _ in range(8):  # the projected height is ~ 1 / distance: a few fixed-point steps
        cam = look_at_camera(target + dist * direction, target, image_size)
        uv, _ = project(rest, cam)
        dist *= np.ptp(uv[:, 1]) / (fill * H)
    for _ in range(100):
        cam = look_at_camera(target + dist * direction, target, image_size)
        uv, z = project(pts, cam)
        m = margin * H
        if z.min() > 0 and uv[:, 0].min() > m and uv[:, 0].max() < W - m and \
                uv[:, 1].min() > m and uv[:, 1].max() < H - m:
            return cam
        dist *= 1.05
    raise RuntimeError("could not frame the motion")  # unreachable for sane motions


# ----------------------------------------------------------------------------- cases

@dataclass
class RigCase:
    """A rigged fitting problem with ground truth.

    rig: :class:`RigSpec`; model: its :class:`LBSModel` (fitting frame = unit frame of the
    rest mesh); gt_params [L, P] (model parameters; frame 0 = p_init = 0);
    gt_vertices [L, N, 3] and gt_joints [L, J, 3] in asset units (metres);
    camera: OpenCV :class:`Camera` in asset units at video size (8 x feature_size);
    camera_json: its opencv dict; features [L, A, h, w] float32, unit vectors per pixel;
    feature_size (h, w); vertex_features [N, A] (the field on the rest surface);
    motion: the motion's name.
    """

    rig: RigSpec
    model: LBSModel
    gt_params: np.ndarray
    gt_vertices: np.ndarray
    gt_joints: np.ndarray
    camera: Camera
    camera_json: dict
    features: np.ndarray
    feature_size: tuple[int, int]
    vertex_features: np.ndarray
    motion: str = "walk"


def make_rig_case(kind: str = "humanoid", motion: str = "walk", n_frames: int = 16,
                  feature_size: tuple[int, int] = (88, 160), n_channels: int = 64,
                  noise: float = 0.02, supersample: int = 8, seed: int = 0,
                  azimuth_deg: float | None = None, elevation_deg: float = 10.0,
                  rig: RigSpec | None = None, realism=None,
                  dropout_visible: np.ndarray | None = None) -> RigCase:
    """Build a rig, pose it with a motion, and render its feature video.

    kind: "humanoid", "smpl_sized" (:func:`make_smpl_sized_humanoid`) or "quadruped"; rig: a
    prebuilt rig to use instead (e.g. ``make_smpl_sized_humanoid(n)``; its ``kind`` picks the
    motion); motion: see :func:`humanoid_motion` / :func:`quadruped_motion`. The camera looks
    from the front-side (azimuth from +Z towards +X: 30 deg for the humanoid, 55 deg for the
    longer quadruped unless given; 10 deg above), fov 40 deg, with the rest pose filling ~60%
    of the image height and every frame inside the image. Features:
    :func:`md_classic.datasets.synthetic.feature_field` over the model's rest vertices (fitting frame,
    unit-sized like the creature's), a smooth random background, ``noise``.
    realism: a :class:`md_classic.datasets.synthetic.Realism` (mirror sharing across the rest mesh's
    symmetry plane, drift, a limb's dropout, an abrupt turn, coarse features;
    :func:`~md_classic.datasets.synthetic.realistic_video`); None = unique features.
    dropout_visible: optional [N] bool, the vertices to choose the dropped part among (a second
    view of the same clip passes the first view's, so that both lose the same limb).
    """
    if rig is not None:
        kind = rig.kind
    elif kind == "humanoid":
        rig = make_humanoid()
    elif kind == "smpl_sized":
        rig, kind = make_smpl_sized_humanoid(), "humanoid"
    elif kind == "quadruped":
        rig = make_quadruped()
    else:
        raise ValueError(f"unknown rig kind {kind!r} (humanoid, smpl_sized, quadruped)")
    model = rig.to_model()
    offsets, translation = rig_motion(rig, motion, n_frames)
    params = motion_params(model, offsets, translation)
    gt_vertices = model.to_asset_units(model.vertices(params))
    gt_joints = model.joints(params)
    if realism is not None and realism.turn:
        gt_vertices, gt_joints = apply_turn(gt_vertices, gt_joints)
    h, w = int(feature_size[0]), int(feature_size[1])
    v2f = VIDEO_TO_FEATURE if realism is None else int(realism.video_to_feature)
    video_size = (h * v2f, w * v2f)
    if azimuth_deg is None:
        azimuth_deg = 55.0 if kind == "quadruped" else 30.0
    camera = _frame_camera(gt_vertices, rig.vertices, video_size, azimuth_deg, elevation_deg)
    vertex_features = feature_field(model.rest_vertices, n_channels, seed)
    background = background_field((h, w), n_channels, seed)
    if realism is None or not (realism.share or realism.drift or realism.dropout):
        features = render_feature_video(gt_vertices, rig.faces, vertex_features, camera, (h, w),
                                        supersample=supersample, noise=noise, background=background,
                                        seed=seed)
    else:
        labels = limb_labels(rig.parents, rig.skin_joints, rig.skin_weights)
        features = realistic_video(gt_vertices, rig.faces, vertex_features, model.rest_vertices, camera,
                                   (h, w), realism, background, noise=noise, supersample=supersample,
                                   seed=seed, labels=labels, dropout_visible=dropout_visible)
    return RigCase(rig=rig, model=model, gt_params=params, gt_vertices=gt_vertices,
                   gt_joints=gt_joints, camera=camera, camera_json=camera.to_dict(),
                   features=features, feature_size=(h, w), vertex_features=vertex_features,
                   motion=motion)


def save_rig_case(case: RigCase, directory: str | os.PathLike) -> dict[str, str]:
    """Write ``character.glb`` (the rig, no animation), ``camera.json``, ``features.npy``,
    ``gt_vertices.npy`` [L, N, 3] and ``gt_joints.npy`` [L, J, 3] (asset units, same vertex and
    joint order as the glb) into ``directory``. Returns {name: path}."""
    os.makedirs(directory, exist_ok=True)
    d = os.fspath(directory)
    paths = {"character": os.path.join(d, "character.glb"), "camera": os.path.join(d, "camera.json"),
             "features": os.path.join(d, "features.npy"),
             "gt_vertices": os.path.join(d, "gt_vertices.npy"),
             "gt_joints": os.path.join(d, "gt_joints.npy")}
    write_rig_glb(paths["character"], case.rig)
    with open(paths["camera"], "w", encoding="utf-8") as fh:
        json.dump(case.camera_json, fh, indent=2)
    np.save(paths["features"], np.asarray(case.features, dtype=np.float32))
    np.save(paths["gt_vertices"], np.asarray(case.gt_vertices))
    np.save(paths["gt_joints"], np.asarray(case.gt_joints))
    return paths
