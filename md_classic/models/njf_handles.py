"""NJF with the per-face Jacobians spanned by a few smooth handle fields (the fast NJF fit).

The full NJF parameters are 9 numbers per face and frame; with K temporal modes an 8000-vertex
mesh has ~1.1M unknowns, and at that size the optimiser's own vector work (L-BFGS history dot
products over 9 MB vectors, on this machine's memory bandwidth) and the two sparse Poisson
solves per evaluation dominate the fit. The motion in a feature video is smooth over the
surface, so the Jacobian field is restricted to

    J_i = sum_b W_ib H_b          (W [M, n_handles] sparse, rows a partition of unity)

with per-handle 3x3 Jacobians H_b. Because the Poisson stage is affine in J, the posed
vertices become a dense product with a precomputed response matrix:

    u = rest + Z (H - I)           Z [N, 3 n_handles], one multi-RHS solve at construction,

so an evaluation needs no sparse solve at all. The rigid part is linear in u too, so each
frame's posed vertices are one product with an extended response, ``[Z | rest | 1] A_l``
(:meth:`HandleNJFModel.vertices`): one dense [N, 3n + 4] x [3n + 4, 3L] product per evaluation
and one for its VJP, instead of passes over [L, N, 3] arrays for the Poisson part and again for
the rigid part. The result is an ordinary NJF parameter vector
(``full_params``), on which the exact reference objective is evaluated and outputs are written.

Handle weights: n_handles centres by farthest-point sampling; each centre's indicator diffused
over the surface by one implicit heat step ``(M + t L) w = M e_b`` (t = squared centre spacing),
so weights follow the mesh's connectivity, not Euclidean proximity (two touching limbs do not
share handles); each vertex keeps its ``k`` largest weights, renormalised; a face averages its
three vertices'.
"""
from __future__ import annotations

import igl
import numpy as np
import scipy.sparse as sp

from ..core.rotation import axis_angle_to_matrix, axis_angle_to_matrix_vjp
from .base import LastCall
from .njf import TRANSLATION_SCALE, JacobianFieldModel, NJFModel, factorize_spd


def farthest_point_sampling(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices [n] of ``n`` points of points [N, 3] by greedy farthest-point sampling."""
    N = len(points)
    n = min(int(n), N)
    idx = np.empty(n, dtype=np.int64)
    idx[0] = start
    d = np.sum((points - points[start]) ** 2, axis=1)
    for i in range(1, n):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.sum((points - points[idx[i]]) ** 2, axis=1))
    return idx


def handle_weights(vertices: np.ndarray, faces: np.ndarray, n_handles: int, k: int = 4):
    """Face weights W [M, n] (sparse CSR, rows sum to one) of ``n`` diffused handles.

    vertices [N, 3], faces [M, 3]. Returns (W, centres [n] vertex indices).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    N = len(V)
    centres = farthest_point_sampling(V, n_handles)
    n = len(centres)
    # Centre spacing ~ sqrt(surface area / n); diffuse over about that distance.
    area = 0.5 * igl.doublearea(V, F).sum()
    t = area / n
    lap = -igl.cotmatrix(V, F)  # positive semi-definite
    mass = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)
    solve = factorize_spd((mass + t * lap).tocsc())
    rhs = np.zeros((N, n))
    rhs[centres, np.arange(n)] = mass.diagonal()[centres]
    w = np.asarray(solve(rhs))  # [N, n]
    w = np.maximum(w, 0.0)
    k = min(k, n)
    top = np.argpartition(-w, k - 1, axis=1)[:, :k]  # [N, k]
    vals = np.take_along_axis(w, top, axis=1)
    vals /= np.maximum(vals.sum(axis=1, keepdims=True), 1e-300)
    Wv = sp.csr_matrix((vals.ravel(), top.ravel(), np.arange(0, N * k + 1, k)), shape=(N, n))
    # Face weights: mean of the three vertices' rows (still a partition of unity).
    pick = sp.csr_matrix((np.full(3 * len(F), 1.0 / 3.0), F.ravel(), np.arange(0, 3 * len(F) + 1, 3)),
                         shape=(len(F), N))
    W = (pick @ Wv).tocsr()
    W.eliminate_zeros()
    return W, centres


class HandleNJFModel(JacobianFieldModel):
    """NJF restricted to handle Jacobian fields (see the module docstring).

    njf: the full :class:`~md_classic.models.njf.NJFModel` (same rest mesh); n_handles: number
    of handles; k: handles per vertex.

    Per-frame parameters (P = 9 n_handles + 9): [handle Jacobians (row-major 3x3 each), rotation,
    translation, centre], ``p_init`` = identity and zeros; the groups carry the same names as
    NJF's, so the reference regularisers apply to the handle Jacobians.

    Attributes: ``W`` [M, n] face weights; ``Z`` [N, 3n] Poisson response (column 3b + d: the
    re-centred vertices of the field ``W[:, b]`` in gradient direction d); ``centres`` [n].
    """

    name = "njf_handles"

    def __init__(self, njf: NJFModel, n_handles: int = 128, k: int = 4):
        self.njf = njf
        self.rest_vertices = njf.rest_vertices
        self.faces = njf.faces
        self.W, self.centres = handle_weights(njf.rest_vertices, njf.faces, n_handles, k)
        n = self.W.shape[1]
        M = self.faces.shape[0]
        self.n_handles = n
        # Field of handle b in gradient direction d: rows 3i + d (NJF's face-major layout),
        # column 3b + d, value W[i, b].
        coo = self.W.tocoo()
        field = sp.csr_matrix((np.tile(coo.data, 3),
                               (np.concatenate([3 * coo.row + d for d in range(3)]),
                                np.concatenate([3 * coo.col + d for d in range(3)]))),
                              shape=(3 * M, 3 * n))
        Z = njf.solve_gradient_field(field)  # [N, 3n]
        Z -= Z.mean(axis=0)
        self.Z = np.ascontiguousarray(Z)
        # [Z | rest | 1] [N, 3n + 4]: posing and its VJP are one product each (vertices())
        self._Z_ext64 = np.concatenate([self.Z, self.rest_vertices, np.ones((len(Z), 1))], axis=1)
        self.posing_dtype = njf.posing_dtype  # as the model it spans (the fit's: float32)
        self._deformed = LastCall(self.deformed)  # the base class's composed path (tests, benchmarks)
        self._deformed_vjp = self.deformed_vjp
        self._posing_last = LastCall(self._posing)  # vertices_vjp reuses vertices' A, D, R
        self._init_layout(n)

    @property
    def posing_dtype(self) -> np.dtype:
        """The dtype of the two posing products (:meth:`vertices`, :meth:`vertices_vjp`):
        the spanned NJF model's when built (float64 unless the fit set float32 on it:
        ``md_classic.pipeline.fit.FIT_POSING_DTYPE``). The per-frame 3x3 algebra and the
        returned gradient stay float64."""
        return self._posing_dtype

    @posing_dtype.setter
    def posing_dtype(self, dtype) -> None:
        self._posing_dtype = np.dtype(dtype)
        self._Z_ext = self._Z_ext64.astype(self._posing_dtype)
        self._Z_ext_T = np.ascontiguousarray(self._Z_ext.T)

    def _deviation_matrix(self, H: np.ndarray) -> np.ndarray:
        """H [L, n, 3, 3] -> D [3n, 3L] with D[3b + d, 3l + k] = H[l, b, k, d] - I[k, d]."""
        L = H.shape[0]
        D = H - np.eye(3)
        return D.transpose(1, 3, 0, 2).reshape(3 * self.n_handles, 3 * L)

    def deformed(self, H: np.ndarray) -> np.ndarray:
        """Handle Jacobians H [L, n, 3, 3] -> Poisson vertices [L, N, 3] (before the rigid part)."""
        L, N = H.shape[0], self.rest_vertices.shape[0]
        u = self.Z @ self._deviation_matrix(H)  # [N, 3L]
        return u.reshape(N, L, 3).transpose(1, 0, 2) + self.rest_vertices

    def deformed_vjp(self, H: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(H [L, n, 3, 3], dLoss/du [L, N, 3]) -> dLoss/dH [L, n, 3, 3] (the map is affine in
        H, which only supplies the shape)."""
        L, N = g.shape[0], g.shape[1]
        gD = self.Z.T @ np.ascontiguousarray(g.transpose(1, 0, 2).reshape(N, 3 * L))  # [3n, 3L]
        return gD.reshape(self.n_handles, 3, L, 3).transpose(2, 0, 3, 1)

    # -- posing: Poisson and rigid part in one product ------------------------------------

    def _posing(self, params: np.ndarray):
        """params [L, P] -> (A [3n + 4, 3L] with vertices = [Z | rest | 1] A, D [L, 3n, 3]
        (D_l[3b + d, k] = H[l, b, k, d] - I[k, d]), R [L, 3, 3], rot, center [L, 3]).

        Frame l's vertices are R_l (Z D_l + rest - c_l) + c_l + 0.1 t_l in column form, i.e.
        in row form Z (D_l R_l^T) + rest R_l^T + 1 (c_l - R_l c_l + 0.1 t_l)^T."""
        H, rot, trans, center = self._split(params)
        L, n = H.shape[0], self.n_handles
        R = axis_angle_to_matrix(rot)
        Rt = np.swapaxes(R, -1, -2)
        D = (H - np.eye(3)).transpose(0, 1, 3, 2).reshape(L, 3 * n, 3)
        A = np.empty((3 * n + 4, L, 3))
        A[:3 * n] = (D @ Rt).transpose(1, 0, 2)
        A[3 * n:3 * n + 3] = Rt.transpose(1, 0, 2)
        A[3 * n + 3] = center - np.einsum("lij,lj->li", R, center) + TRANSLATION_SCALE * trans
        return A.reshape(3 * n + 4, 3 * L), D, R, rot, center

    def vertices(self, params: np.ndarray) -> np.ndarray:
        """params [L, P] -> posed vertices [L, N, 3]; equal to ``rigid_transform(deformed(H),
        rot, trans, center)`` (the composition the base class evaluates) to rounding; with
        its VJP 1.2-1.9x faster per evaluation on the benchmark's NJF meshes
        (benchmarks/posing.py)."""
        A = self._posing_last(params)[0]
        L, N = A.shape[1] // 3, self._Z_ext.shape[0]
        # [N, L, 3] in memory, returned as the [L, N, 3] view (the objective's gather, depth and
        # scatter helpers read either layout without a copy, as for LBS)
        return (self._Z_ext @ A.astype(self._Z_ext.dtype, copy=False)).reshape(N, L, 3).transpose(1, 0, 2)

    def vertices_vjp(self, params: np.ndarray, g_vertices: np.ndarray) -> np.ndarray:
        """(params [L, P], dLoss/dvertices [L, N, 3]) -> dLoss/dparams [L, P].

        One product [Z | rest | 1]^T g gives per frame Z^T g_l [3n, 3], rest^T g_l [3, 3] and
        sum_n g_n [3]; everything else is per-frame 3x3 algebra."""
        _, D, R, rot, center = self._posing_last(params)
        g = np.asarray(g_vertices)
        L, N, n = g.shape[0], g.shape[1], self.n_handles
        gt = np.ascontiguousarray(g.transpose(1, 0, 2), dtype=self._Z_ext_T.dtype).reshape(N, 3 * L)
        G = (self._Z_ext_T @ gt).astype(np.float64, copy=False).reshape(-1, L, 3)
        ZG = G[:3 * n].transpose(1, 0, 2)  # [L, 3n, 3] Z^T g_l
        restG = G[3 * n:3 * n + 3].transpose(1, 0, 2)  # [L, 3, 3] rest^T g_l
        g_sum = G[3 * n + 3]  # [L, 3]
        # dLoss/dR_l = sum_n g_n (u_n - c)^T with u = Z D_l + rest
        g_R = (np.swapaxes(ZG, -1, -2) @ D + np.swapaxes(restG, -1, -2)
               - g_sum[:, :, None] * center[:, None, :])
        out = np.empty((L, self.n_params))
        n_jac = 9 * n
        # the Jacobian block: dLoss/dD_l = Z^T g_l R_l, back to H[l, b, k, d] row-major
        out[:, :n_jac].reshape(L, n, 3, 3)[...] = (ZG @ R).reshape(L, n, 3, 3).transpose(0, 1, 3, 2)
        out[:, n_jac:n_jac + 3] = axis_angle_to_matrix_vjp(rot, g_R)
        out[:, n_jac + 3:n_jac + 6] = TRANSLATION_SCALE * g_sum
        out[:, n_jac + 6:] = g_sum - np.einsum("lk,lkj->lj", g_sum, R)  # sum_n (g_n - R^T g_n)
        return out

    # -- to the full NJF parameters ---------------------------------------------------------

    def full_params(self, params: np.ndarray) -> np.ndarray:
        """params [L, P] -> the equivalent full NJF parameters [L, 9M + 9] (J = W H per face)."""
        H, rot, trans, center = self._split(params)
        L, n = H.shape[0], self.n_handles
        J = self.W @ H.reshape(L, n, 9).transpose(1, 0, 2).reshape(n, 9 * L)  # [M, 9L]
        M = J.shape[0]
        J = J.reshape(M, L, 9).transpose(1, 0, 2).reshape(L, 9 * M)
        return np.concatenate([J, rot, trans, center], axis=1)

    def full_deviation(self, coeffs: np.ndarray) -> np.ndarray:
        """Basis coefficients [K, P] (offsets from p_init) -> the full model's [K, 9M + 9]."""
        full = self.full_params(np.asarray(coeffs, np.float64) + self.p_init)
        return full - self.njf.p_init
