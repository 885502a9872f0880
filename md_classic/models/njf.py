"""Neural Jacobian Fields deformation (MotionDreamer's NJF model) with hand-written VJPs.

Per frame the parameters are per-face 3x3 Jacobians J_i (row k = gradient on face i of the
k-th output coordinate), a rotation vector, a translation and a rotation centre. Vertices are

    Phi = argmin_Phi sum_i |f_i| ||grad_i(Phi) - J_i||^2     (Poisson solve, L Phi = G^T A J)
    u   = Phi - mean(Phi) + mean(rest vertices)
    u'  = R(rot) (u - c) + c + 0.1 t.

L = G^T A G is the cotangent Laplacian. Its constant null space is removed by pinning one
vertex and then re-centring, so J = I reproduces the rest mesh exactly: G^T A maps I and the
per-face tangent projections P_i = G(rest) to the same right-hand side, because the gradients
of the hat functions are tangent to their faces and thus annihilate the normal part n n^T.

L is factorised once in ``__init__`` and the factor reused for all frames (one multi-RHS solve
per call) and for the adjoint (L is symmetric, so the adjoint solve is the same solve).
"""
from __future__ import annotations

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from md_classic.errors import InputError
from md_classic.models.base import AnimationModel, LastCall, ParamGroup
from md_classic.models.prepare import check_mesh_arrays, vertex_components, zero_area_faces
from md_classic.core.rotation import axis_angle_to_matrix, axis_angle_to_matrix_vjp

# The torch code multiplies the learnt translation by 0.1 (a step-size rescaling).
TRANSLATION_SCALE = 0.1


def rigid_transform(u: np.ndarray, rot: np.ndarray, trans: np.ndarray,
                    center: np.ndarray) -> np.ndarray:
    """u' = R(rot) (u - c) + c + 0.1 t per frame.

    u [L, N, 3]; rot, trans, center [L, 3] -> [L, N, 3].
    """
    u, rot, trans, center = (np.asarray(x, dtype=np.float64) for x in (u, rot, trans, center))
    R = axis_angle_to_matrix(rot)
    # Row-vector form u R^T + (c - R c + 0.1 t) per frame. A contiguous R^T lets numpy's
    # stacked matmul use BLAS (a transposed view took ~4x longer), and the constant is one
    # [L, 3] vector instead of two passes over u.
    Rt = np.ascontiguousarray(np.swapaxes(R, -1, -2))
    shift = center - np.einsum("lij,lj->li", R, center) + TRANSLATION_SCALE * trans
    return u @ Rt + shift[:, None, :]


def rigid_transform_vjp(u: np.ndarray, rot: np.ndarray, trans: np.ndarray, center: np.ndarray,
                        g: np.ndarray):
    """VJP of :func:`rigid_transform`.

    u [L, N, 3]; rot, trans, center [L, 3]; g = dLoss/du' [L, N, 3]
    -> (g_u [L, N, 3], g_rot [L, 3], g_trans [L, 3], g_center [L, 3]).
    """
    u, rot, center, g = (np.asarray(x, dtype=np.float64) for x in (u, rot, center, g))
    R = axis_angle_to_matrix(rot)
    g_u = g @ R  # R^T g_n per vertex, in row-vector form
    # einsum, not g.sum(axis=1): numpy reduces the middle axis of [L, N, 3] about 4x slower
    # (1 ms against 0.25 ms at N = 4098, L = 16; 15% of a handle-NJF fit; the fits came out
    # bit-identical)
    g_sum = np.einsum("lnk->lk", g)
    # sum_n g_n (u_n - c)^T = g^T u - g_sum c^T
    g_R = np.swapaxes(g, -1, -2) @ u - g_sum[:, :, None] * center[:, None, :]
    g_rot = axis_angle_to_matrix_vjp(rot, g_R)
    g_trans = TRANSLATION_SCALE * g_sum
    # c enters as +c and through -R c: sum_n (g_n - R^T g_n).
    g_center = g_sum - np.einsum("lnk->lk", g_u)
    return g_u, g_rot, g_trans, g_center


def factorize_spd(A: sp.csc_matrix):
    """Factorise the SPD matrix A [n, n] once; returns solve(b [n, k]) -> x [n, k]."""
    try:
        from sksparse.cholmod import cholesky  # optional; a Cholesky beats LU when present
    except ImportError:
        cholesky = None
    if cholesky is not None:
        return cholesky(A)  # the Factor object is callable: factor(b) solves A x = b
    # A is SPD: no pivoting is needed, and a symmetric fill-reducing ordering on A + A^T
    # gives about half the fill of the default COLAMD ordering.
    lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options=dict(SymmetricMode=True))
    return lu.solve


_factorize = factorize_spd  # the name NJFModel calls (tests count factorisations through it)


class JacobianFieldModel(AnimationModel):
    """The NJF parameter layout and posing shared by :class:`NJFModel` and the handle-field
    model: per frame ``n_blocks`` 3x3 Jacobians (row-major), a rotation vector, a translation
    and a rotation centre (P = 9 n_blocks + 9; ``p_init`` = identity Jacobians and zeros), and
    vertices ``rigid_transform(deform(J), rot, trans, center)``.

    Subclasses call :meth:`_init_layout` and set ``self._deformed`` (J [L, n_blocks, 3, 3] ->
    [L, N, 3], a :class:`~md_classic.models.base.LastCall` so the VJP reuses the forward pass)
    and implement ``_deformed_vjp(J, g [L, N, 3]) -> [L, n_blocks, 3, 3]``.
    """

    jacobian_group = "jacobians"

    def _init_layout(self, n_blocks: int) -> None:
        self.n_blocks = int(n_blocks)
        n_jac = 9 * self.n_blocks
        self.groups = [
            ParamGroup("jacobians", 0, n_jac, fidelity=False),
            ParamGroup("rotation", n_jac, n_jac + 3),
            ParamGroup("translation", n_jac + 3, n_jac + 6),
            ParamGroup("center", n_jac + 6, n_jac + 9),
        ]
        self.p_init = np.concatenate([np.tile(np.eye(3).ravel(), self.n_blocks), np.zeros(9)])

    def _split(self, params: np.ndarray):
        """params [L, P] -> (J [L, n_blocks, 3, 3], rot, trans, center [L, 3])."""
        p = np.asarray(params, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != self.n_params:
            raise ValueError(f"expected params [L, {self.n_params}], got {p.shape}")
        n_jac = 9 * self.n_blocks
        J = p[:, :n_jac].reshape(p.shape[0], self.n_blocks, 3, 3)
        return J, p[:, n_jac:n_jac + 3], p[:, n_jac + 3:n_jac + 6], p[:, n_jac + 6:n_jac + 9]

    def vertices(self, params: np.ndarray) -> np.ndarray:
        """params [L, P] -> posed vertices [L, N, 3]."""
        J, rot, trans, center = self._split(params)
        return rigid_transform(self._deformed(J), rot, trans, center)

    def vertices_vjp(self, params: np.ndarray, g_vertices: np.ndarray) -> np.ndarray:
        """(params [L, P], dLoss/dvertices [L, N, 3]) -> dLoss/dparams [L, P]."""
        J, rot, trans, center = self._split(params)
        u = self._deformed(J)
        g_u, g_rot, g_trans, g_center = rigid_transform_vjp(u, rot, trans, center, g_vertices)
        L, n_jac = J.shape[0], 9 * self.n_blocks
        out = np.empty((L, self.n_params))
        # Write the (transposed-view) Jacobian gradient straight into place: one copy, not two.
        out[:, :n_jac].reshape(J.shape)[...] = self._deformed_vjp(J, g_u)
        out[:, n_jac:n_jac + 3] = g_rot
        out[:, n_jac + 3:n_jac + 6] = g_trans
        out[:, n_jac + 6:] = g_center
        return out


class NJFModel(JacobianFieldModel):
    """NJF deformation of a fixed triangle mesh.

    vertices [N, 3], faces [M, 3]: the rest mesh (one connected component, no zero-area faces;
    see :func:`md_classic.models.prepare.prepare_mesh`). float32 input is accepted; all
    computation is float64.

    Per-frame parameters (P = 9M + 9): [jacobians (M*9, row-major per face), rotation (3),
    translation (3), centre (3)]; ``p_init`` = identity Jacobians and zeros.

    Attributes besides the AnimationModel ones: ``rest_mean`` [3]; ``face_areas`` [M];
    ``G`` [3M, N] sparse gradient operator with face-major rows (row 3i + d is d/dx_d on
    face i, so ``(G @ X).reshape(M, 3, 3).transpose(0, 2, 1)`` are the Jacobians of X [N, 3]);
    ``n_factorizations`` (1 after construction, and it stays 1); ``n_solves`` (number of
    multi-RHS solves with the stored factor, forward and adjoint; one per call for all
    frames).
    """

    name = "njf"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        V, F = check_mesh_arrays(vertices, faces)
        hint = "; clean it with md_classic.models.prepare.prepare_mesh first"
        bad = zero_area_faces(V, F)
        if bad.any():
            raise InputError(None, f"mesh has {int(bad.sum())} zero-area (degenerate) faces"
                                   + hint)
        n_comp, _ = vertex_components(V.shape[0], F)
        if n_comp != 1:
            raise InputError(None, f"mesh is not one connected component ({n_comp} components, "
                                   f"counting unreferenced vertices)" + hint)
        N, M = V.shape[0], F.shape[0]
        self.rest_vertices = V.copy()
        self.faces = F.astype(np.int32)
        self.rest_mean = V.mean(axis=0)
        self.face_areas = igl.doublearea(V, F) / 2.0

        # igl.grad stacks rows dimension-major (row d*M + i); reorder face-major (row 3i + d)
        # so that G @ Phi [N, 3] reshapes to [M, 3 (d), 3 (k)] = transposed per-face Jacobians.
        G = igl.grad(V, F).tocsr()
        perm = (np.arange(3)[None, :] * M + np.arange(M)[:, None]).ravel()
        self.G = G[perm].tocsr()  # [3M, N]
        self._w = np.repeat(self.face_areas, 3)  # [3M] area weight of each gradient row
        self._GtA = (self.G.T @ sp.diags(self._w)).tocsr()  # [N, 3M]
        lap = (self._GtA @ self.G).tocsc()  # [N, N], cotangent Laplacian
        # Pin vertex 0 (Phi_0 = 0). The right-hand side always sums to zero (G 1 = 0), so the
        # dropped equation holds automatically and the reduced system is SPD.
        self.n_factorizations = 0
        self.n_solves = 0
        self._solve_reduced = self._factorize(lap[1:, 1:].tocsc())
        self._deformed = LastCall(self.poisson_vertices)
        self._deformed_vjp = self.poisson_vertices_vjp
        self._init_layout(M)

    # -- linear algebra -------------------------------------------------------------------

    def _factorize(self, A: sp.csc_matrix):
        # The only place a factorisation happens, so n_factorizations counts them honestly.
        self.n_factorizations += 1
        return _factorize(A)

    def _solve(self, b: np.ndarray) -> np.ndarray:
        """Solve L x = b with x_0 = 0: b [N, K] -> x [N, K]."""
        x = np.zeros_like(b)
        x[1:] = self._solve_reduced(np.ascontiguousarray(b[1:]))
        self.n_solves += 1
        return x

    def solve_gradient_field(self, field) -> np.ndarray:
        """Pinned Poisson solution x [N, K] of ``L x = G^T A field`` for K target gradient fields
        ``field`` [3M, K] (dense or sparse, G's face-major rows), with the stored factor: the
        un-centred vertices whose per-face gradients best match each field (for models built on
        NJF's Poisson stage, e.g. :class:`~md_classic.models.njf_handles.HandleNJFModel`)."""
        rhs = self._GtA @ field
        return self._solve(np.asarray(rhs.todense()) if sp.issparse(rhs) else rhs)

    def params_from_vertices(self, frames: np.ndarray) -> np.ndarray:
        """NJF parameters [L, P] that pose the mesh exactly at the given vertices [L, N, 3].

        Per face, J maps the rest frame (two edges and the normal, scaled as an edge) to the
        posed one: the tangent part is the piecewise-linear map's gradient, which the Poisson
        solve reproduces exactly; carrying the normal along keeps J a rotation for rigid
        motion (the Jacobian regulariser sees only the deformation). Rotation and centre are
        zero, the translation carries each frame's mean. For validation, e.g. scoring a known
        ground-truth motion with the exact objective (benchmarks/vs_torch.py).
        """
        X = np.asarray(frames, dtype=np.float64)
        N = self.rest_vertices.shape[0]
        if X.ndim != 3 or X.shape[1:] != (N, 3):
            raise ValueError(f"expected vertices [L, {N}, 3], got {X.shape}")
        F = self.faces

        def face_frames(V):  # [..., M, 3, 3], columns e1, e2, n (|n| = sqrt(2 area))
            e1, e2 = V[..., F[:, 1], :] - V[..., F[:, 0], :], V[..., F[:, 2], :] - V[..., F[:, 0], :]
            n = np.cross(e1, e2)
            n = n / np.sqrt(np.linalg.norm(n, axis=-1, keepdims=True))
            return np.stack([e1, e2, n], axis=-1)

        J = face_frames(X) @ np.linalg.inv(face_frames(self.rest_vertices))  # [L, M, 3, 3]
        L = X.shape[0]
        params = np.zeros((L, self.n_params))
        n_jac = 9 * self.n_blocks
        params[:, :n_jac] = J.reshape(L, -1)
        # the Poisson output is centred on the rest mean; the translation moves it
        params[:, n_jac + 3:n_jac + 6] = (X.mean(axis=1) - self.rest_mean) / TRANSLATION_SCALE
        return params

    # -- Poisson stage --------------------------------------------------------------------

    def poisson_vertices(self, J: np.ndarray) -> np.ndarray:
        """Per-face Jacobians J [L, M, 3, 3] -> vertices [L, N, 3] (all frames in one solve)."""
        J = np.asarray(J, dtype=np.float64)
        L, M, N = J.shape[0], self.faces.shape[0], self.rest_vertices.shape[0]
        if J.shape != (L, M, 3, 3):
            raise ValueError(f"expected Jacobians [L, {M}, 3, 3], got {J.shape}")
        # Target gradients in G's layout: row 3i + d, column 3l + k holds J[l, i, k, d].
        field = J.transpose(1, 3, 0, 2).reshape(3 * M, 3 * L)
        phi = self._solve(self._GtA @ field)  # [N, 3L]
        phi -= phi.mean(axis=0)
        return phi.reshape(N, L, 3).transpose(1, 0, 2) + self.rest_mean

    def poisson_vertices_vjp(self, J: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(J [L, M, 3, 3], dLoss/dvertices [L, N, 3]) -> dLoss/dJ [L, M, 3, 3].

        The map is affine in J, so J only supplies the shape.
        """
        g = np.asarray(g, dtype=np.float64)
        L, M, N = g.shape[0], self.faces.shape[0], self.rest_vertices.shape[0]
        if g.shape != (L, N, 3) or np.shape(J)[0] != L:
            raise ValueError(f"expected g [L, {N}, 3] matching J, got {g.shape}")
        # Adjoint of (re-centre o pinned solve o G^T A): centre, same solve (L symmetric), A G.
        gc = g - g.mean(axis=1, keepdims=True)
        y = self._solve(np.ascontiguousarray(gc.transpose(1, 0, 2).reshape(N, 3 * L)))
        g_field = self._w[:, None] * (self.G @ y)  # [3M, 3L]
        return g_field.reshape(M, 3, L, 3).transpose(2, 0, 3, 1)
