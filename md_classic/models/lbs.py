"""Linear blend skinning over a joint tree, with hand-written vector-Jacobian products.

Shared by every rigged model (glTF skins, SMPL, SMAL, FLAME). The pipeline for one frame:

    local linear part   M_j = R_init_j exp([o_j]) S_init_j        (rotation offset o_j, axis-angle)
    forward kinematics  W_j = W_parent(j) [M_j | t_init_j]          (root: W_root = A [M | t])
    skinning transforms G_j = W_j B_j                               (B_j = inverse bind matrix)
    pose blend shapes   v_n = v_bind_n + sum_f posedirs[n, :, f] feat_f(R_local)   (optional)
    skinning            x_n = sum_j w_nj G_j [v_n; 1]
    fitting frame       u_n = scale x_n + offset + 0.1 tr

Convention for the rotation offset (documented once, used everywhere): the offset is
post-multiplied onto the rest rotation, ``R_local = R_init @ exp(o)``, i.e. ``o`` rotates the
joint about its own rest-pose axes (Blender's pose-mode convention; glTF's TRS order then
reads ``T R_init exp(o) S``, so the node's scale stays where it was). SMPL-style rigs have
``R_init = I``, where the two conventions coincide.

Units: forward kinematics and skinning run in the asset's units (its world frame). Only the
final vertices are mapped to the fitting frame ``scale * x + offset`` (the torch code fits
unit-size meshes; see :func:`unit_frame`), and the root translation ``0.1 * tr`` is added
there, in fitting-frame units, exactly as SMPL's ``transl`` is added to the output vertices.

The pure functions take every frame at once (leading axis L) and loop only over the depth of
the tree, so all joints on one level are handled in one batched matmul.
"""
from __future__ import annotations

import copy
import functools
from typing import Callable

import numpy as np
import scipy.sparse as sp

from md_classic.errors import InputError
from md_classic.models.base import AnimationModel, LastCall, ParamGroup, _subset_faces
from md_classic.core.rotation import axis_angle_to_matrix, axis_angle_to_matrix_vjp

# The torch code multiplies the learnt translation by 0.1 (a step-size rescaling).
TRANSLATION_SCALE = 0.1

# Per-vertex weight sums further than this from one are rejected rather than renormalised.
WEIGHT_SUM_TOL = 1e-2


# Quaternion and matrix conversions live in md_classic.core.rotation (the core; file formats use
# them too); re-exported here for existing imports.
from md_classic.core.rotation import (matrix_to_axis_angle, matrix_to_quaternion,  # noqa: E402,F401
                                      polar_decomposition, quaternion_to_axis_angle, quaternion_to_matrix)


# ----------------------------------------------------------------------------- tree

def tree_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Joints grouped by depth: parents [J] (-1 = root) -> [roots, their children, ...].

    Raises ValueError for out-of-range parents or a cycle. Joints need not be sorted.
    (Memoised on the parents: FK and its VJP ask for the same tree every evaluation.)
    """
    parents = np.asarray(parents, dtype=np.int64)
    if parents.ndim == 1:
        return [lv.copy() for lv in _tree_levels_cached(tuple(parents.tolist()))]
    return _tree_levels(parents)


@functools.lru_cache(maxsize=64)
def _tree_levels_cached(parents: tuple) -> tuple:
    return tuple(_tree_levels(np.asarray(parents, dtype=np.int64)))


def _tree_levels(parents: np.ndarray) -> list[np.ndarray]:
    J = parents.shape[0]
    if parents.ndim != 1 or np.any((parents < -1) | (parents >= J)):
        raise ValueError(f"parents must be [J] indices in [-1, {J}), got {parents}")
    levels = reachable_levels(parents)
    reached = np.zeros(J, dtype=bool)
    for lv in levels:
        reached[lv] = True
    if not reached.all():
        raise ValueError(f"joint tree has a cycle through joints {np.flatnonzero(~reached).tolist()}")
    return levels


def reachable_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Nodes grouped by depth below the roots (parent -1), each level sorted: parents [n] ->
    [roots, their children, ...]. Nodes on or below a cycle are reached by no level.

    A breadth-first walk over a children index, so time is linear in n whatever the depth
    (a 10 000-joint chain has 10 000 levels; sweeping all nodes per level was quadratic).
    """
    parents = np.asarray(parents, dtype=np.int64)
    n = parents.shape[0]
    # children of node p are order[start[p + 1]:start[p + 2]] (slot 0 holds the roots)
    order = np.argsort(parents, kind="stable")
    start = np.zeros(n + 2, dtype=np.int64)
    np.cumsum(np.bincount(parents + 1, minlength=n + 1), out=start[1:])
    levels = []
    level = order[:start[1]]
    while level.size:
        levels.append(level)
        lo, hi = start[level + 1], start[level + 2]
        size = hi - lo
        total = int(size.sum())
        if not total:
            break
        # concatenated ranges lo[k]:hi[k] without a Python loop
        idx = np.repeat(lo - (np.cumsum(size) - size), size) + np.arange(total)
        level = np.sort(order[idx])
    return levels


def _affine(root_parent):
    """root_parent [4, 4] or None -> (linear [3, 3], translation [3])."""
    if root_parent is None:
        return np.eye(3), np.zeros(3)
    A = np.asarray(root_parent, dtype=np.float64)
    return A[:3, :3], A[:3, 3]


# ----------------------------------------------------------------------------- kinematics

def forward_kinematics(local_rotations: np.ndarray, local_translations: np.ndarray,
                       parents: np.ndarray, root_parent: np.ndarray | None = None):
    """World transforms of a joint tree.

    local_rotations [L, J, 3, 3]: each joint's linear part relative to its parent (any 3x3,
    rotations or not); local_translations [L, J, 3]; parents [J] (-1 for roots, any order);
    root_parent [4, 4]: the fixed world transform above the roots (default identity).
    Returns (R_world [L, J, 3, 3], t_world [L, J, 3]): W_j = W_parent [R_j | t_j].
    """
    Rl = np.asarray(local_rotations, dtype=np.float64)
    tl = np.asarray(local_translations, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    A, a = _affine(root_parent)
    Rw = np.empty_like(Rl)
    tw = np.empty_like(tl)
    levels = tree_levels(parents)
    for d, idx in enumerate(levels):
        if d == 0:
            Rw[:, idx] = A @ Rl[:, idx]
            tw[:, idx] = tl[:, idx] @ A.T + a
        else:
            p = parents[idx]
            Rw[:, idx] = Rw[:, p] @ Rl[:, idx]
            tw[:, idx] = (Rw[:, p] @ tl[:, idx, :, None])[..., 0] + tw[:, p]
    return Rw, tw


def forward_kinematics_vjp(local_rotations: np.ndarray, local_translations: np.ndarray,
                           parents: np.ndarray, g_R: np.ndarray, g_t: np.ndarray,
                           root_parent: np.ndarray | None = None, R_world: np.ndarray | None = None):
    """VJP of :func:`forward_kinematics`.

    (local_rotations [L, J, 3, 3], local_translations [L, J, 3], parents [J],
    dLoss/dR_world [L, J, 3, 3], dLoss/dt_world [L, J, 3]) -> (g_local_R, g_local_t).
    R_world: the forward pass's world rotations, if already computed (else recomputed).
    """
    Rl = np.asarray(local_rotations, dtype=np.float64)
    tl = np.asarray(local_translations, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    Rw = forward_kinematics(Rl, tl, parents, root_parent)[0] if R_world is None else R_world
    # Cotangents of the world transforms accumulate the children's contributions, so walk
    # the levels bottom-up: a joint's total is complete before it is pushed to its parent.
    gRw = np.array(g_R, dtype=np.float64)
    gtw = np.array(g_t, dtype=np.float64)
    gRl = np.empty_like(Rl)
    gtl = np.empty_like(tl)
    A, _ = _affine(root_parent)
    levels = tree_levels(parents)
    for d in range(len(levels) - 1, -1, -1):
        idx = levels[d]
        if d == 0:
            gRl[:, idx] = A.T @ gRw[:, idx]
            gtl[:, idx] = gtw[:, idx] @ A
            continue
        p = parents[idx]
        RpT = np.swapaxes(Rw[:, p], -1, -2)
        gRl[:, idx] = RpT @ gRw[:, idx]
        gtl[:, idx] = (RpT @ gtw[:, idx, :, None])[..., 0]
        # R_w = R_p R_l and t_w = R_p t_l + t_p: dR_p gets g_R R_l^T + g_t t_l^T, dt_p gets g_t.
        to_parent = gRw[:, idx] @ np.swapaxes(Rl[:, idx], -1, -2) \
            + gtw[:, idx, :, None] * tl[:, idx, None, :]
        np.add.at(gRw, (slice(None), p), to_parent)  # siblings share a parent: accumulate
        np.add.at(gtw, (slice(None), p), gtw[:, idx])
    return gRl, gtl


def skinning_transforms(R_world: np.ndarray, t_world: np.ndarray,
                        inverse_bind: np.ndarray) -> np.ndarray:
    """G_j = W_j B_j: R_world [L, J, 3, 3], t_world [L, J, 3], inverse_bind [J, 4, 4] -> [L, J, 3, 4]."""
    B = np.asarray(inverse_bind, dtype=np.float64)
    lin = R_world @ B[:, :3, :3]
    t = (R_world @ B[:, :3, 3, None])[..., 0] + t_world
    return np.concatenate([lin, t[..., None]], axis=-1)


def skinning_transforms_vjp(R_world: np.ndarray, t_world: np.ndarray, inverse_bind: np.ndarray,
                            g: np.ndarray):
    """VJP of :func:`skinning_transforms`: g [L, J, 3, 4] -> (g_R_world, g_t_world)."""
    B = np.asarray(inverse_bind, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    g_lin, g_t = g[..., :3], g[..., 3]
    g_R = g_lin @ np.swapaxes(B[:, :3, :3], -1, -2) + g_t[..., :, None] * B[:, None, :3, 3]
    return g_R, g_t.copy()


# ----------------------------------------------------------------------------- skinning

def skin_weight_matrix(skin_joints: np.ndarray, skin_weights: np.ndarray,
                       n_joints: int) -> sp.csr_matrix:
    """Top-k influences (skin_joints [N, k] ints, skin_weights [N, k]) -> sparse W [N, J].

    Repeated joints in one row are summed (glTF allows them in JOINTS_0/JOINTS_1).
    """
    j = np.asarray(skin_joints, dtype=np.int64)
    w = np.asarray(skin_weights, dtype=np.float64)
    N, k = j.shape
    rows = np.repeat(np.arange(N), k)
    W = sp.coo_matrix((w.ravel(), (rows, j.ravel())), shape=(N, n_joints)).tocsr()
    W.sum_duplicates()
    return W


def _weights(weights) -> sp.csr_matrix:
    return weights.tocsr() if sp.issparse(weights) else sp.csr_matrix(np.asarray(weights, np.float64))


def _blend(W: sp.csr_matrix, transforms: np.ndarray) -> np.ndarray:
    """Per-vertex blended affine maps sum_j w_nj G_j: W [N, J], G [L, J, 3, 4] -> [L, N, 3, 4]."""
    L, J = transforms.shape[:2]
    flat = np.ascontiguousarray(transforms.transpose(1, 0, 2, 3)).reshape(J, L * 12)
    return np.asarray(W @ flat).reshape(-1, L, 3, 4).transpose(1, 0, 2, 3)


def linear_blend_skinning(vertices: np.ndarray, weights, transforms: np.ndarray) -> np.ndarray:
    """x_n = sum_j w_nj G_j [v_n; 1] for every frame.

    vertices [N, 3] (shared by all frames) or [L, N, 3] (per frame, e.g. after pose blend
    shapes); weights [N, J] (scipy sparse, e.g. :func:`skin_weight_matrix`, or dense);
    transforms [L, J, 3, 4] -> [L, N, 3].
    """
    G = np.asarray(transforms, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    M = _blend(_weights(weights), G)
    # einsum beats a batched 3x3 @ 3x1 matmul by a wide margin at this size
    sub = "lnij,lnj->lni" if v.ndim == 3 else "lnij,nj->lni"
    return np.einsum(sub, M[..., :3], v) + M[..., 3]


def linear_blend_skinning_vjp(vertices: np.ndarray, weights, transforms: np.ndarray,
                              g: np.ndarray, vertices_grad: bool = True):
    """VJP of :func:`linear_blend_skinning` (the weights are constants).

    g [L, N, 3] -> (g_vertices, shaped like ``vertices`` (None if not ``vertices_grad``);
    g_transforms [L, J, 3, 4]).
    """
    G = np.asarray(transforms, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    W = _weights(weights)
    L, J = G.shape[:2]
    g_v = None
    if vertices_grad:
        M = _blend(W, G)
        g_v = np.einsum("lnji,lnj->lni", M[..., :3], g)
        if v.ndim == 2:
            g_v = g_v.sum(axis=0)
    # dLoss/dM_n = g_n [v_n; 1]^T, then the transpose of the blend: W^T over vertices.
    vh = np.broadcast_to(v, g.shape)
    g_M = np.concatenate([g[..., :, None] * vh[..., None, :], g[..., :, None]], axis=-1)
    flat = np.ascontiguousarray(g_M.transpose(1, 0, 2, 3)).reshape(-1, L * 12)
    g_G = np.asarray(W.T @ flat).reshape(J, L, 3, 4).transpose(1, 0, 2, 3)
    return g_v, g_G


DENSE_SKIN_ENTRIES = 4_000_000  # 32 MB of float64: e.g. 32k vertices x 30 joints

def skinning_matrix(vertices: np.ndarray, weights) -> sp.csr_matrix:
    """The skinning of fixed bind vertices as one sparse matrix [N, 4J].

    Entry (n, 4j + b) = w_nj [v_n; 1]_b, so x[l, n, a] = sum_{j, b} S[n, 4j + b] G[l, j, a, b]:
    :func:`skin_with_matrix` is then a single sparse product per evaluation, with no
    [L, N, 3, 4] blended-transform intermediate (used when the bind vertices do not depend on
    the parameters, i.e. without blend shapes). vertices [N, 3]; weights [N, J].
    """
    W = _weights(weights).tocoo()
    vh = np.concatenate([np.asarray(vertices, np.float64), np.ones((len(vertices), 1))], axis=1)
    rows = np.repeat(W.row, 4)
    cols = (4 * W.col[:, None] + np.arange(4)[None, :]).ravel()
    vals = (W.data[:, None] * vh[W.row]).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(W.shape[0], 4 * W.shape[1]))


def skin_with_matrix(S, transforms: np.ndarray) -> np.ndarray:
    """:func:`linear_blend_skinning` through :func:`skinning_matrix`: S [N, 4J] (sparse or dense),
    transforms [L, J, 3, 4] -> [L, N, 3]."""
    G = np.asarray(transforms, dtype=np.float64)
    L, J = G.shape[:2]
    flat = np.ascontiguousarray(G.transpose(1, 3, 0, 2)).reshape(4 * J, 3 * L)
    return np.asarray(S @ flat).reshape(-1, L, 3).transpose(1, 0, 2)


def skin_with_matrix_vjp(S_T, g: np.ndarray) -> np.ndarray:
    """VJP of :func:`skin_with_matrix` w.r.t. the transforms: S_T = S^T [4J, N] (CSR or dense),
    g [L, N, 3] -> [L, J, 3, 4]."""
    g = np.asarray(g, dtype=np.float64)
    L, N = g.shape[:2]
    out = np.asarray(S_T @ np.ascontiguousarray(g.transpose(1, 0, 2)).reshape(N, 3 * L))
    return out.reshape(-1, 4, L, 3).transpose(2, 0, 3, 1)


# ----------------------------------------------------------------------------- blend shapes

def smpl_pose_features(local_rotations: np.ndarray, root: int = 0) -> np.ndarray:
    """SMPL's pose-blend features: (R_j - I) of every non-root joint, row-major, in joint order.

    local_rotations [L, J, 3, 3] -> [L, 9 (J - 1)] (207 for SMPL's 24 joints).
    """
    R = np.asarray(local_rotations, dtype=np.float64)
    keep = np.delete(np.arange(R.shape[1]), root)
    return (R[:, keep] - np.eye(3)).reshape(R.shape[0], -1)


def smpl_pose_features_vjp(local_rotations: np.ndarray, g: np.ndarray, root: int = 0) -> np.ndarray:
    """VJP of :func:`smpl_pose_features`: g [L, 9 (J - 1)] -> [L, J, 3, 3]."""
    R = np.asarray(local_rotations, dtype=np.float64)
    out = np.zeros_like(R)
    keep = np.delete(np.arange(R.shape[1]), root)
    out[:, keep] = np.asarray(g, dtype=np.float64).reshape(R.shape[0], len(keep), 3, 3)
    return out


def pose_blend(vertices: np.ndarray, posedirs: np.ndarray, features: np.ndarray) -> np.ndarray:
    """v + posedirs . features: vertices [N, 3], posedirs [N, 3, F], features [L, F] -> [L, N, 3]."""
    return np.asarray(vertices, np.float64) + np.einsum("ncf,lf->lnc", posedirs, features)


def pose_blend_vjp(posedirs: np.ndarray, g: np.ndarray) -> np.ndarray:
    """dLoss/dfeatures [L, F] of :func:`pose_blend` for g [L, N, 3] (the map is affine)."""
    return np.einsum("ncf,lnc->lf", posedirs, g)


# ----------------------------------------------------------------------------- fitting frame

def unit_frame(rest_vertices: np.ndarray) -> tuple[float, np.ndarray]:
    """(scale, offset) of the torch code's OBJ normalisation for vertices [N, 3].

    ``scale * x + offset`` first scales by one factor so that the GLOBAL min/max over all
    axes maps to [0, 1], then centres each axis' bounding box on 0. So the mesh is centred
    and its longest axis spans at most 1 (exactly 1 when the global min and max lie on the
    same axis, as for a mesh with one corner at the origin). This is the frame the torch
    code's cameras (params.json) and its 0.1 translation step and depth weight assume.
    """
    from md_classic.io.mesh import normalize_like_reference  # pure numpy; same formula as OBJs

    _, scale, offset = normalize_like_reference(rest_vertices)
    return scale, np.asarray(offset, dtype=np.float64)


# ----------------------------------------------------------------------------- the model

PoseBlendFn = tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray, np.ndarray], np.ndarray]]


class LBSModel(AnimationModel):
    """Linear blend skinning of a fixed mesh over a joint tree (one root).

    rest_vertices [N, 3]: bind-space vertices (glTF POSITION, SMPL v_template + shape), the
        space the inverse bind matrices map from. float32 input is accepted.
    faces [M, 3]; parents [J] (-1 for exactly one root; joints in any order).
    joint_rest_local [J, 4, 4]: each joint's local transform at p_init (relative to its
        parent; the root's relative to ``root_parent``). The linear part is split as
        R_init S_init (polar decomposition; must have det > 0, i.e. no mirroring).
    inverse_bind [J, 4, 4]; skin_joints [N, k] ints and skin_weights [N, k] (k <= 8 is
        typical; weights >= 0, summing to 1 per vertex within 1e-2; not renormalised here).
    posedirs [N, 3, F] (optional): pose blend shapes added in bind space before skinning,
        v += posedirs . feat(R_local). pose_blend_fn = (features, features_vjp), with
        features(R_local [L, J, 3, 3]) -> [L, F] and features_vjp(R_local, g [L, F]) ->
        [L, J, 3, 3]; default: SMPL's (R_j - I) of the non-root joints (F = 9 (J - 1)).
        R_local is the full local rotation R_init exp(o) (without S_init), so an SMPL rig
        (R_init = I) gets exactly SMPL's features.
    scale, offset [3]: the fitting frame, u = scale * x + offset (x in asset units).
    root_parent [4, 4]: fixed world transform above the root (glTF: non-joint ancestors).

    Per-frame parameters (P = 3 J + 3), p_init = 0:
        body_pose     3 (J - 1)  axis-angle offsets of the non-root joints, in joint order
        global_orient 3          offset of the root
        translation   3          root translation, applied as 0.1 * tr in fitting-frame units
    Local rotation = R_init @ exp(offset) (the offset turns a joint about its rest axes).

    Attributes besides the AnimationModel ones (which are in the fitting frame; rest_vertices
    is the posed mesh at p_init there): bind_vertices, parents, root, nonroot (joint indices
    of body_pose, in order), R_init, S_init [J, 3, 3], t_init [J, 3], inverse_bind,
    weights (sparse [N, J]), posedirs, scale, offset, root_parent, joint_names.
    """

    name = "lbs"
    jacobian_group = None

    def __init__(self, rest_vertices, faces, parents, joint_rest_local, inverse_bind,
                 skin_joints, skin_weights, posedirs=None, pose_blend_fn: PoseBlendFn | None = None,
                 scale: float = 1.0, offset=(0.0, 0.0, 0.0), joint_names=None, root_parent=None):
        self._forward_last = LastCall(self._forward_uncached)
        self._skin_cache = None  # (S, S^T) of skinning_matrix, built on first use
        self._posing_dtype = np.dtype(np.float64)  # the fit sets float32 (posing_dtype)
        V = np.asarray(rest_vertices, dtype=np.float64)
        F = np.asarray(faces)
        if V.ndim != 2 or V.shape[1] != 3 or not np.all(np.isfinite(V)):
            raise InputError(None, f"rest vertices must be finite [N, 3], got {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or F.size == 0 or F.min() < 0 or F.max() >= len(V):
            raise InputError(None, f"faces must be [M, 3] indices into {len(V)} vertices")
        parents = np.asarray(parents, dtype=np.int64)
        J = parents.shape[0]
        try:
            tree_levels(parents)
        except ValueError as exc:
            raise InputError(None, str(exc)) from None
        roots = np.flatnonzero(parents == -1)
        if len(roots) != 1:
            raise InputError(None, f"the joint tree must have exactly one root, got {len(roots)} "
                                   f"(joints {roots.tolist()})")
        names = list(joint_names) if joint_names is not None else [f"joint_{j}" for j in range(J)]
        if len(names) != J:
            raise InputError(None, f"{len(names)} joint names for {J} joints")
        T0 = np.asarray(joint_rest_local, dtype=np.float64)
        B = np.asarray(inverse_bind, dtype=np.float64)
        if T0.shape != (J, 4, 4) or B.shape != (J, 4, 4):
            raise InputError(None, f"joint_rest_local and inverse_bind must be [{J}, 4, 4], "
                                   f"got {T0.shape} and {B.shape}")
        if not (np.all(np.isfinite(T0)) and np.all(np.isfinite(B))):
            raise InputError(None, "joint transforms contain NaN or inf")
        R_init, S_init = polar_decomposition(T0[:, :3, :3])
        # det relative to the cube of the matrix size, so tiny (cm -> m) scales are fine
        size = np.linalg.norm(T0[:, :3, :3], axis=(1, 2)) + 1e-300
        bad = np.flatnonzero(np.linalg.det(T0[:, :3, :3]) <= 1e-9 * size ** 3)
        if bad.size:
            raise InputError(None, f"rest transforms of joints {[names[j] for j in bad]} mirror or "
                                   f"collapse space (det <= 0); not supported")
        sj = np.asarray(skin_joints)
        sw = np.asarray(skin_weights, dtype=np.float64)
        if sj.shape != sw.shape or sj.ndim != 2 or sj.shape[0] != len(V):
            raise InputError(None, f"skin_joints and skin_weights must both be [{len(V)}, k], "
                                   f"got {sj.shape} and {sw.shape}")
        if sj.size and (sj.min() < 0 or sj.max() >= J):
            raise InputError(None, f"skin joint indices must lie in [0, {J})")
        if np.any(sw < 0) or not np.all(np.isfinite(sw)):
            raise InputError(None, "skin weights must be finite and non-negative")
        sums = sw.sum(axis=1)
        off = np.abs(sums - 1) > WEIGHT_SUM_TOL
        if off.any():
            n = int(np.flatnonzero(off)[0])
            raise InputError(None, f"skin weights do not sum to one ({int(off.sum())} vertices, "
                                   f"e.g. vertex {n}: {sums[n]:.6g})")
        scale = float(scale)
        if not (np.isfinite(scale) and scale > 0):
            raise InputError(None, f"scale must be positive, got {scale}")

        self.bind_vertices = V
        self.faces = F.astype(np.int32)
        self.parents = parents
        self.root = int(roots[0])
        self.nonroot = np.delete(np.arange(J), self.root)
        self.joint_names = names
        self.R_init, self.S_init, self.t_init = R_init, S_init, T0[:, :3, 3].copy()
        self.inverse_bind = B
        self.skin_joints, self.skin_weights = sj.astype(np.int64), sw
        self.weights = skin_weight_matrix(sj, sw, J)
        self.scale = scale
        self.offset = np.asarray(offset, dtype=np.float64).reshape(3)
        self.root_parent = np.eye(4) if root_parent is None else np.asarray(root_parent, np.float64)
        if self.root_parent.shape != (4, 4) or not np.all(np.isfinite(self.root_parent)) or \
                abs(np.linalg.det(self.root_parent[:3, :3])) < 1e-12:
            raise InputError(None, "root_parent must be a finite, invertible [4, 4] transform")
        self._root_lin_inv = np.linalg.inv(self.root_parent[:3, :3])

        self.posedirs = None if posedirs is None else np.asarray(posedirs, dtype=np.float64)
        if pose_blend_fn is None:
            # partials, not lambdas: a fitted model (and a FitResult holding it) can be pickled
            pose_blend_fn = (functools.partial(smpl_pose_features, root=self.root),
                             functools.partial(smpl_pose_features_vjp, root=self.root))
        self._features, self._features_vjp = pose_blend_fn
        if self.posedirs is not None:
            n_feat = np.shape(self._features(np.broadcast_to(np.eye(3), (1, J, 3, 3))))[-1]
            if self.posedirs.shape != (len(V), 3, n_feat):
                raise InputError(None, f"posedirs must be [{len(V)}, 3, {n_feat}], "
                                       f"got {self.posedirs.shape}")

        nb = 3 * (J - 1)
        self.groups = [ParamGroup("body_pose", 0, nb), ParamGroup("global_orient", nb, nb + 3),
                       ParamGroup("translation", nb + 3, nb + 6)]
        self.p_init = np.zeros(nb + 6)
        self.rest_vertices = self.vertices(self.p_init[None])[0]

    @property
    def n_joints(self) -> int:
        return int(self.parents.shape[0])

    def vertex_subset(self, rows: np.ndarray) -> "LBSModel":
        """This rig posing only the vertices ``rows`` [n]: the per-vertex data (bind vertices,
        skin weights, blend shapes) are sliced, so an evaluation costs n / N of the mesh's."""
        rows = np.asarray(rows, dtype=np.int64)
        sub = copy.copy(self)
        sub._forward_last = LastCall(sub._forward_uncached)
        sub._skin_cache = None
        sub.bind_vertices = self.bind_vertices[rows]
        sub.skin_joints, sub.skin_weights = self.skin_joints[rows], self.skin_weights[rows]
        sub.weights = self.weights[rows]
        for name in ("posedirs", "exprdirs"):
            if getattr(self, name, None) is not None:
                setattr(sub, name, getattr(self, name)[rows])
        sub.rest_vertices = self.rest_vertices[rows]
        sub.faces = _subset_faces(self.faces, rows, len(self.rest_vertices))
        return sub

    # -- parameters -----------------------------------------------------------------------

    def _split(self, params):
        """params [L, P] -> (offsets [L, J, 3] per joint, tr [L, 3])."""
        p = np.asarray(params, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != self.n_params:
            raise ValueError(f"expected params [L, {self.n_params}], got {p.shape}")
        L, J = p.shape[0], self.n_joints
        o = np.empty((L, J, 3))
        o[:, self.nonroot] = p[:, self.group("body_pose").slice].reshape(L, J - 1, 3)
        o[:, self.root] = p[:, self.group("global_orient").slice]
        return o, p[:, self.group("translation").slice]

    def pack(self, offsets: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """Inverse of the parameter split: offsets [L, J, 3], translation [L, 3] -> params [L, P]."""
        o = np.asarray(offsets, dtype=np.float64)
        tr = np.asarray(translation, dtype=np.float64)
        return np.concatenate([o[:, self.nonroot].reshape(len(o), -1), o[:, self.root], tr], axis=1)

    # -- forward --------------------------------------------------------------------------

    def _forward(self, params):
        """All intermediates of one evaluation (the VJP needs them); those of the last params
        are kept, since vertices(p) is followed by vertices_vjp(p, g) at the same p."""
        return self._forward_last(params)

    def _forward_uncached(self, params):
        o, tr = self._split(params)
        L = o.shape[0]
        R_loc = self.R_init @ axis_angle_to_matrix(o)  # [L, J, 3, 3]
        lin = R_loc @ self.S_init
        t_loc = np.broadcast_to(self.t_init, (L,) + self.t_init.shape)
        Rw, tw = forward_kinematics(lin, t_loc, self.parents, self.root_parent)
        G = skinning_transforms(Rw, tw, self.inverse_bind)
        if self.posedirs is not None:
            v = pose_blend(self.bind_vertices, self.posedirs, self._features(R_loc))
        else:
            v = self.bind_vertices
        return dict(o=o, tr=tr, R_loc=R_loc, lin=lin, t_loc=t_loc, Rw=Rw, tw=tw, G=G, v=v)

    def vertices(self, params: np.ndarray) -> np.ndarray:
        """params [L, P] -> vertices [L, N, 3] in the fitting frame."""
        f = self._forward(params)
        if self._vertex_grad_needed:
            x = linear_blend_skinning(f["v"], self.weights, f["G"])
        else:
            S = self._skin_matrix()[0]
            if isinstance(S, np.ndarray):  # dense, with the affine column: one product
                return self._skin_affine(S, f["G"], f["tr"])
            x = skin_with_matrix(S, f["G"])
        return self.scale * x + self.offset + TRANSLATION_SCALE * f["tr"][:, None, :]

    def _skin_affine(self, S_ext, G, tr):
        """scale * skin(G) + offset + 0.1 tr as one product with S_ext = [S | 1] [N, 4J + 1]:
        the scale is folded into the transforms and the per-frame shift into the last row, so
        no further passes over the [L, N, 3] result are needed. -> [L, N, 3] (a view, of
        ``posing_dtype``)."""
        L, J = G.shape[:2]
        flat = np.empty((4 * J + 1, 3 * L), dtype=S_ext.dtype)
        flat[:4 * J] = (self.scale * G).transpose(1, 3, 0, 2).reshape(4 * J, 3 * L)
        flat[4 * J] = (self.offset + TRANSLATION_SCALE * np.asarray(tr)).ravel()
        return (S_ext @ flat).reshape(-1, L, 3).transpose(1, 0, 2)

    @property
    def _vertex_grad_needed(self) -> bool:
        # the bind-space vertices depend on the parameters only through blend shapes
        return self.posedirs is not None

    @property
    def posing_dtype(self) -> np.dtype:
        """The dtype of the dense skinning products (:meth:`vertices` and its VJP without blend
        shapes): float64 by default; the fit sets float32 on its model (its hot path:
        ``md_classic.pipeline.fit.FIT_POSING_DTYPE``). The joint transforms (forward kinematics,
        export) are float64 either way. Setting it rebuilds the cached skinning matrix."""
        return self._posing_dtype

    @posing_dtype.setter
    def posing_dtype(self, dtype) -> None:
        self._posing_dtype = np.dtype(dtype)
        self._skin_cache = None

    def _skin_matrix(self):
        """(S [N, 4J], S^T) of the fixed bind vertices (:func:`skinning_matrix`), built once;
        dense arrays of ``posing_dtype`` up to DENSE_SKIN_ENTRIES entries (a dense product runs
        ~5x faster than the sparse one at SMPL's size, benchmarks/speed.py), sparse (float64)
        beyond."""
        if self._skin_cache is None:
            S = skinning_matrix(self.bind_vertices, self.weights)
            if S.shape[0] * S.shape[1] <= DENSE_SKIN_ENTRIES:  # plus the affine column
                S = np.concatenate([S.toarray(), np.ones((S.shape[0], 1))], axis=1).astype(self._posing_dtype)
                self._skin_cache = (S, np.ascontiguousarray(S.T))
            else:
                self._skin_cache = (S, S.T.tocsr())
        return self._skin_cache

    def vertices_vjp(self, params: np.ndarray, g_vertices: np.ndarray) -> np.ndarray:
        """(params [L, P], dLoss/dvertices [L, N, 3]) -> dLoss/dparams [L, P]."""
        return self._vertices_vjp(params, g_vertices)[0]

    def _vertices_vjp(self, params, g_vertices):
        """(dLoss/d(pose and translation params) [L, 3J + 3], dLoss/d bind-space vertices)."""
        f = self._forward(params)
        g = np.asarray(g_vertices, dtype=np.float64)
        S_T = None if self._vertex_grad_needed else self._skin_matrix()[1]
        if isinstance(S_T, np.ndarray):  # dense [S | 1]^T: transforms and shift in one product
            L, N = g.shape[:2]
            # in posing_dtype; the [4J + 1, 3L] result (small) back in float64 for the chain
            flat = (S_T @ g.transpose(1, 0, 2).reshape(N, 3 * L).astype(S_T.dtype, copy=False)).astype(np.float64)
            g_v = None
            g_G = self.scale * flat[:-1].reshape(-1, 4, L, 3).transpose(2, 0, 3, 1)
            g_tr = TRANSLATION_SCALE * flat[-1].reshape(L, 3)
        elif self._vertex_grad_needed:
            g_tr = TRANSLATION_SCALE * np.einsum("lnk->lk", g)  # faster than g.sum(axis=1) (njf.py)
            g_v, g_G = linear_blend_skinning_vjp(f["v"], self.weights, f["G"], self.scale * g,
                                                 vertices_grad=True)
        else:
            g_tr = TRANSLATION_SCALE * np.einsum("lnk->lk", g)  # faster than g.sum(axis=1) (njf.py)
            g_v, g_G = None, skin_with_matrix_vjp(S_T, self.scale * g)
        g_Rw, g_tw = skinning_transforms_vjp(f["Rw"], f["tw"], self.inverse_bind, g_G)
        g_lin, _ = forward_kinematics_vjp(f["lin"], f["t_loc"], self.parents, g_Rw, g_tw,
                                          self.root_parent, R_world=f["Rw"])
        g_Rloc = g_lin @ np.swapaxes(self.S_init, -1, -2)
        if self.posedirs is not None:
            g_Rloc = g_Rloc + self._features_vjp(f["R_loc"], pose_blend_vjp(self.posedirs, g_v))
        g_E = np.swapaxes(self.R_init, -1, -2) @ g_Rloc
        return self.pack(axis_angle_to_matrix_vjp(f["o"], g_E), g_tr), g_v

    # -- outputs in asset units -----------------------------------------------------------

    def to_asset_units(self, x: np.ndarray) -> np.ndarray:
        """Fitting-frame points [..., 3] -> asset units: (x - offset) / scale."""
        return (np.asarray(x, dtype=np.float64) - self.offset) / self.scale

    def _asset_translation(self, tr: np.ndarray) -> np.ndarray:
        """Root translation params [L, 3] -> world displacement in asset units [L, 3]."""
        return TRANSLATION_SCALE * tr / self.scale

    def joints(self, params: np.ndarray) -> np.ndarray:
        """params [L, P] -> world joint positions [L, J, 3] in asset units."""
        f = self._forward(params)
        return f["tw"] + self._asset_translation(f["tr"])[:, None, :]

    def local_transforms(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """params [L, P] -> (R [L, J, 3, 3], t [L, J, 3]): each joint's local rotation and
        translation (asset units, relative to its parent) for export.

        The full local linear part is ``R @ S_init`` (S_init is the rest scale, unchanged by
        posing). The root translation parameter is moved into the root's local translation,
        expressed in ``root_parent``'s frame, so FK on these reproduces :meth:`joints`.
        """
        f = self._forward(params)
        t = np.array(f["t_loc"])
        t[:, self.root] += self._asset_translation(f["tr"]) @ self._root_lin_inv.T
        return f["R_loc"], t


class ExpressionLBSModel(LBSModel):
    """LBS with linear expression blend shapes (FLAME): bind vertices += s * exprdirs . psi.

    exprdirs [N, 3, E]; expression_scale s (the paper scales FLAME's coefficients by 5).
    Adds the parameter group ``expression`` (E per frame, p_init = 0) after the LBS groups.
    Joint positions stay those of the shaped template (the expression's effect on FLAME's
    regressed joints is not modelled).
    """

    def __init__(self, *args, exprdirs, expression_scale: float = 5.0, **kwargs):
        self.exprdirs = np.asarray(exprdirs, dtype=np.float64)
        self.expression_scale = float(expression_scale)
        self._n_expr = 0
        super().__init__(*args, **kwargs)
        P0, E = len(self.p_init), self.exprdirs.shape[2]
        if self.exprdirs.shape[:2] != self.bind_vertices.shape:
            raise InputError(None, f"exprdirs must be [N, 3, E] with N = {len(self.bind_vertices)}")
        self.groups = self.groups + [ParamGroup("expression", P0, P0 + E)]
        self._n_expr = E
        self.p_init = np.zeros(P0 + E)
        self.rest_vertices = self.vertices(self.p_init[None])[0]

    @property
    def _vertex_grad_needed(self) -> bool:
        return True

    def pack(self, offsets, translation):
        base = super().pack(offsets, translation)
        return base if not self._n_expr else np.concatenate([base, np.zeros((len(base), self._n_expr))], 1)

    def _forward_uncached(self, params):
        f = super()._forward_uncached(params)
        if self._n_expr:
            psi = np.asarray(params, np.float64)[:, self.group("expression").slice]
            f["v"] = f["v"] + self.expression_scale * np.einsum("nck,lk->lnc", self.exprdirs, psi)
        return f

    def vertices_vjp(self, params, g_vertices):
        g_p, g_v = self._vertices_vjp(params, g_vertices)
        if g_v.ndim == 2:
            g_v = np.broadcast_to(g_v, (len(params),) + g_v.shape)
        g_p[:, self.group("expression").slice] = self.expression_scale * np.einsum("nck,lnc->lk", self.exprdirs, g_v)
        return g_p
