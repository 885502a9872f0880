"""The reference objective in torch autograd, independent of md_classic's hand-written VJPs.

Same function as :class:`md_classic.objectives.reference.ReferenceObjective` (``../shared/docs/REFERENCE.md``),
written the way the torch code computes it:

* posing in torch: for NJF the Poisson solve (a dense Cholesky factor of the reduced cotangent
  Laplacian, assembled in torch from the gradient operator and the face areas) and the rigid
  transform with a rotation vector -> unit quaternion -> matrix map (roma's convention);
  other models plug in through ``pose(params [L, P]) -> vertices [L, N, 3]``;
* face ids per pixel from md_classic's ray caster (the part PyTorch3D's rasteriser supplies
  without gradient), either frozen from given casts or cast afresh at the current pose;
* barycentrics recomputed in torch as PyTorch3D's hard rasteriser computes and differentiates
  them: 2-D barycentrics of the pixel centre in the projected triangle, then perspective
  corrected with the vertices' view depths. That equals the barycentrics of the pixel ray's
  intersection with the triangle's plane, which md_classic computes by triple products;
* the feature image is the barycentric blend of the hit face's vertex features composited over
  the background map, compared per pixel with the unit-normalised target by
  ``1 - torch.nn.functional.cosine_similarity``; mean over the window's frames and all pixels.

Only torch's autograd is used for gradients, so :meth:`TorchObjective.value_and_grad` is an
independent check of md_classic's analytic gradient.
"""
from __future__ import annotations

import warnings
from typing import Callable, Sequence

import numpy as np
import torch

from md_classic.core.camera import Camera
from md_classic.core.losses import LossWeights
from md_classic.models.base import AnimationModel
from md_classic.core.raycast import cast_face_ids
from md_classic.core.reproject import ReferenceFeatures
from md_classic.core.rotation import axis_angle_to_matrix  # numpy; only to check pose-blend features

EPS = 1e-8  # norm floor of torch.nn.functional.cosine_similarity and md_classic.core.render
TRANSLATION_SCALE = 0.1  # the torch code uses 0.1 * translation

PoseFn = Callable[[torch.Tensor], torch.Tensor]


# ----------------------------------------------------------------------------- rotations

def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vectors [..., 3] -> rotation matrices [..., 3, 3] (roma.rotvec_to_rotmat's convention).

    Through the unit quaternion (sin(t/2) r/t, cos(t/2)), t = |r|; below t = 1e-3 the two
    coefficients are their Taylor series in t^2, so the map and its autograd are finite at r = 0.
    """
    t2 = (rotvec * rotvec).sum(-1, keepdim=True)
    small = t2 < 1e-6
    t2_safe = torch.where(small, torch.ones_like(t2), t2)
    theta = torch.sqrt(t2_safe)
    half_sinc = torch.where(small, 0.5 - t2 / 48 + t2 * t2 / 3840, torch.sin(0.5 * theta) / theta)
    w = torch.where(small, 1 - t2 / 8 + t2 * t2 / 384, torch.cos(0.5 * theta))[..., 0]
    xyz = rotvec * half_sinc
    x, y, z = xyz.unbind(-1)
    rows = [
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ]
    return torch.stack(rows, -2)


def rigid_transform(u: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor,
                    center: torch.Tensor) -> torch.Tensor:
    """u' = R(rot) (u - c) + c + 0.1 t per frame: u [L, N, 3]; rot, trans, center [L, 3]."""
    R = rotvec_to_matrix(rot)
    c = center[:, None, :]
    return torch.bmm(u - c, R.transpose(1, 2)) + c + TRANSLATION_SCALE * trans[:, None, :]


# ----------------------------------------------------------------------------- posing

def njf_gradient_operator(vertices: np.ndarray, faces: np.ndarray):
    """The NJF submodule's per-face gradient operator [3M, N] (``PoissonSystem.py``):
    ``igl.grad`` (rows dimension-major, d*M + f) with its rows interleaved face-major (3f + d),
    so that ``(G @ V).reshape(M, 3, 3)`` transposed per face are the Jacobians of V [N, 3]."""
    import igl
    import scipy.sparse as sp

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    M = F.shape[0]
    G = sp.csr_matrix(igl.grad(V, F))
    order = np.arange(3 * M).reshape(3, M).T.ravel()  # new row 3f + d <- old row d*M + f
    return G[order]


class NJFTorchPose:
    """NJF posing in torch: params [L, 9M + 9] -> vertices [L, N, 3].

    Jacobians -> Poisson solve ``L Phi = G^T A J`` with vertex 0 pinned, re-centred on the rest
    mesh's mean (the torch code: ``sol - mean(sol)`` plus ``vertex_offset``, the mean offset of
    the input mesh from the solved rest mesh) -> ``R (u - c) + c + 0.1 t``. Only the rest mesh
    is taken from md_classic: the gradient operator is built here as the NJF submodule builds
    it (:func:`njf_gradient_operator`); the face areas, the Laplacian ``G^T A G``, its Cholesky
    factor and the solve are torch. The solve runs in ``solve_dtype``
    (float64 by default, whatever the output dtype: a float32 solve is off by ~1e-5 on the
    unit-size demo mesh at the rest pose, float64 by ~1e-8 after rounding to float32); up to
    ``dense_inverse_max`` vertices it multiplies by the explicit inverse of the factor instead.
    """

    def __init__(self, model, dtype=torch.float64, solve_dtype=torch.float64,
                 dense_inverse_max: int = 4000):
        self.dtype, self.solve_dtype = dtype, solve_dtype
        V = torch.as_tensor(np.asarray(model.rest_vertices, np.float64), dtype=solve_dtype)
        F = torch.as_tensor(np.asarray(model.faces, np.int64))
        self.n_vertices, self.n_faces = V.shape[0], F.shape[0]
        e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
        area = 0.5 * torch.linalg.vector_norm(torch.linalg.cross(e1, e2), dim=1)
        G = njf_gradient_operator(model.rest_vertices, model.faces).tocoo()  # [3M, N]
        w = area.repeat_interleave(3)  # [3M]
        rows = torch.as_tensor(G.row.astype(np.int64))
        cols = torch.as_tensor(G.col.astype(np.int64))
        vals = torch.as_tensor(G.data, dtype=solve_dtype)
        self.G = torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, G.shape,
                                         check_invariants=True).coalesce()
        # G^T A: [N, 3M]
        self.GtA = torch.sparse_coo_tensor(torch.stack([cols, rows]), vals * w[rows],
                                           (G.shape[1], G.shape[0]), check_invariants=True).coalesce()
        with warnings.catch_warnings():  # sparse @ sparse goes through torch's beta CSR kernels
            warnings.simplefilter("ignore", UserWarning)
            lap = torch.sparse.mm(self.GtA, self.G).to_dense()  # [N, N] cotangent Laplacian
        self.chol = torch.linalg.cholesky(lap[1:, 1:])
        # Up to a few thousand vertices the explicit inverse (one GEMM per solve) is faster
        # than two triangular solves; beyond that its N^2 memory is not worth it.
        self.inverse = torch.cholesky_inverse(self.chol) if self.n_vertices <= dense_inverse_max else None
        self.rest_mean = V.mean(0)
        n_jac = 9 * self.n_faces
        self.slices = {g.name: g.slice for g in model.groups}
        if self.slices.get("jacobians") != slice(0, n_jac):
            raise ValueError("NJFTorchPose expects the NJF parameter layout [jacobians, rotation, "
                             "translation, center]")

    def poisson(self, J: torch.Tensor) -> torch.Tensor:
        """Per-face Jacobians J [L, M, 3, 3] (row k = gradient of coordinate k) -> [L, N, 3]."""
        L, M, N = J.shape[0], self.n_faces, self.n_vertices
        J = J.to(self.solve_dtype)
        # Target gradients in G's row layout: row 3i + d, column 3l + k holds J[l, i, k, d].
        field = J.permute(1, 3, 0, 2).reshape(3 * M, 3 * L)
        rhs = torch.sparse.mm(self.GtA, field)  # [N, 3L]
        x = self.inverse @ rhs[1:] if self.inverse is not None else torch.cholesky_solve(rhs[1:], self.chol)
        phi = torch.cat([torch.zeros_like(x[:1]), x], 0)
        phi = phi - phi.mean(0, keepdim=True)
        return phi.reshape(N, L, 3).permute(1, 0, 2) + self.rest_mean

    def __call__(self, params: torch.Tensor) -> torch.Tensor:
        L = params.shape[0]
        s = self.slices
        J = params[:, s["jacobians"]].reshape(L, self.n_faces, 3, 3)
        u = self.poisson(J).to(params.dtype)
        return rigid_transform(u, params[:, s["rotation"]], params[:, s["translation"]],
                               params[:, s["center"]])


def numpy_model_pose(model: AnimationModel) -> PoseFn:
    """Wrap ``model.vertices`` / ``model.vertices_vjp`` as a torch function.

    NOT an independent check (it uses md_classic's hand-written VJP); meant for running the
    torch optimiser on models that have no torch posing function yet.
    """

    class _Pose(torch.autograd.Function):
        @staticmethod
        def forward(ctx, p):
            pn = p.detach().to(torch.float64).cpu().numpy()
            ctx.pn = pn
            return torch.as_tensor(model.vertices(pn), dtype=p.dtype)

        @staticmethod
        def backward(ctx, g):
            gp = model.vertices_vjp(ctx.pn, g.detach().to(torch.float64).cpu().numpy())
            return torch.as_tensor(gp, dtype=g.dtype)

    return _Pose.apply


def pose_function(model: AnimationModel, dtype=torch.float64, allow_numpy: bool = False) -> PoseFn:
    """The torch posing function for ``model``.

    NJF: :class:`NJFTorchPose`; LBS models (``md_classic.models.lbs.LBSModel``):
    :class:`LBSTorchPose`. Anything else: pass ``pose=`` to
    :class:`TorchObjective`, or ``allow_numpy=True`` to wrap md_classic's own VJP
    (:func:`numpy_model_pose`; fine for the optimiser, useless for validating gradients).
    """
    from md_classic.models.njf import NJFModel

    if isinstance(model, NJFModel):
        return NJFTorchPose(model, dtype)
    lbs = _lbs_pose(model, dtype)
    if lbs is not None:
        return lbs
    if allow_numpy:
        return numpy_model_pose(model)
    raise NotImplementedError(
        f"no torch posing function for model {getattr(model, 'name', type(model).__name__)!r}: "
        "pass pose=callable(params [L, P]) -> vertices [L, N, 3], or allow_numpy=True")


class LBSTorchPose:
    """Linear blend skinning in torch for :class:`md_classic.models.lbs.LBSModel`: params [L, P] -> [L, N, 3].

    Same model, written independently of md_classic's LBS VJPs: local rotations
    ``R_init exp(o_j)`` (:func:`rotvec_to_matrix`) times the rest scale, forward kinematics
    joint by joint (parents first) under ``root_parent``, skinning transforms ``W_j B_j``,
    SMPL pose blend shapes (``posedirs`` with the default (R_j - I) features), FLAME's
    expression offsets (``expression_scale * exprdirs psi`` on the bind vertices), the blend
    ``x_n = sum_j w_nj G_j [v_n; 1]`` and the fitting frame ``scale x + offset + 0.1 tr``.
    Custom ``pose_blend_fn`` features are not supported (NotImplementedError).
    """

    def __init__(self, model, dtype=torch.float64):
        def tt(x):
            return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype)

        J = model.n_joints
        self.parents = [int(p) for p in model.parents]
        order, seen = [], set()
        for _ in range(J):  # parents before children (LBSModel has checked the tree)
            for j in range(J):
                if j not in seen and (self.parents[j] < 0 or self.parents[j] in seen):
                    order.append(j)
                    seen.add(j)
        self.order = order
        self.R_init, self.S_init, self.t_init = tt(model.R_init), tt(model.S_init), tt(model.t_init)
        self.B = tt(model.inverse_bind)
        self.A = tt(model.root_parent)
        self.W = tt(model.weights.toarray())  # [N, J]
        self.v = tt(model.bind_vertices)
        self.posedirs = None if model.posedirs is None else tt(model.posedirs)
        self.root = int(model.root)
        self.nonroot = torch.as_tensor(np.asarray(model.nonroot, np.int64))
        self.scale, self.offset = float(model.scale), tt(model.offset)
        self.slices = {g.name: g.slice for g in model.groups}
        # ExpressionLBSModel (FLAME): expression offsets on the bind vertices, before skinning
        n_expr = int(getattr(model, "_n_expr", 0) or 0)
        self.exprdirs = tt(model.exprdirs) if n_expr else None
        self.expression_scale = float(getattr(model, "expression_scale", 1.0))
        if self.posedirs is not None:
            rng = np.random.default_rng(0)
            R = axis_angle_to_matrix(rng.standard_normal((2, J, 3)))
            keep = np.delete(np.arange(J), self.root)
            expected = (R[:, keep] - np.eye(3)).reshape(2, -1)
            if not np.allclose(model._features(R), expected, atol=1e-12):
                raise NotImplementedError("LBSTorchPose supports SMPL's default pose-blend "
                                          "features only; pass pose= to TorchObjective")

    def __call__(self, params: torch.Tensor) -> torch.Tensor:
        L, J = params.shape[0], len(self.parents)
        s = self.slices
        o = params.new_zeros((L, J, 3))
        o = o.index_copy(1, self.nonroot, params[:, s["body_pose"]].reshape(L, J - 1, 3))
        o = o.index_copy(1, torch.tensor([self.root]), params[:, s["global_orient"]][:, None])
        R_loc = self.R_init @ rotvec_to_matrix(o)  # [L, J, 3, 3]
        lin = R_loc @ self.S_init
        Rw, tw = [None] * J, [None] * J
        A_lin, A_t = self.A[:3, :3], self.A[:3, 3]
        for j in self.order:
            p = self.parents[j]
            Rp, tp = (A_lin, A_t) if p < 0 else (Rw[p], tw[p])
            Rw[j] = Rp @ lin[:, j]
            tw[j] = ((Rp @ self.t_init[j][:, None])[..., 0] + tp).expand(L, 3)
        Rw, tw = torch.stack(Rw, 1), torch.stack(tw, 1)  # [L, J, 3, 3], [L, J, 3]
        G_lin = Rw @ self.B[:, :3, :3]
        G_t = (Rw @ self.B[:, :3, 3, None])[..., 0] + tw
        v = self.v
        if self.posedirs is not None:
            feats = (R_loc[:, self.nonroot] - torch.eye(3, dtype=R_loc.dtype)).reshape(L, -1)
            v = v + torch.einsum("ncf,lf->lnc", self.posedirs, feats)
        if self.exprdirs is not None:
            psi = params[:, s["expression"]]
            v = v + self.expression_scale * torch.einsum("nck,lk->lnc", self.exprdirs, psi)
        M_lin = torch.einsum("nj,ljab->lnab", self.W, G_lin)  # [L, N, 3, 3]
        M_t = torch.einsum("nj,lja->lna", self.W, G_t)
        vv = v.expand(L, *self.v.shape) if v.dim() == 2 else v
        x = (M_lin @ vv[..., None])[..., 0] + M_t
        tr = params[:, s["translation"]]
        return self.scale * x + self.offset + TRANSLATION_SCALE * tr[:, None, :]


def _lbs_pose(model, dtype) -> PoseFn | None:
    """:class:`LBSTorchPose` for ``md_classic.models.lbs.LBSModel`` instances, else None."""
    try:
        from md_classic.models.lbs import LBSModel
    except ImportError:  # pragma: no cover - the module is optional
        return None
    return LBSTorchPose(model, dtype) if isinstance(model, LBSModel) else None


# ----------------------------------------------------------------------------- camera

def published_camera(dist: float, elev: float, azim: float, y_offset=0.0,
                     image_size: tuple[int, int] = (704, 1280), fov: float = 60.0) -> Camera:
    """The torch code's camera (``render.py`` ``sample_circular_cams``), built here in torch.

    PyTorch3D's ``look_at_view_transform(dist, elev, azim)`` (``renderer/cameras.py``:
    degrees, looking at the origin, +Y up: eye ``dist (cos e sin a, sin e, cos e cos a)``,
    camera z towards the origin, x = up x z, y = z x x, normalised with eps 1e-5;
    ``X_view = X_world R + T`` with R's columns the axes and ``T = -R^T eye``; in float64
    here, float32 there), then
    ``T = T + y_offset`` with numpy/torch broadcasting, so a scalar ``y_offset`` moves all three
    components of T (the shipped params.json files give lists). ``FoVPerspectiveCameras``
    (vertical fov 60 deg, aspect 1): the shorter image side spans NDC [-1, 1]; PyTorch3D's
    view (+X left, +Y up) is flipped to OpenCV (x right, y down) for the returned
    :class:`~md_classic.core.camera.Camera` (which md_classic's ray caster reads).
    """
    d64 = torch.float64
    e, a = torch.deg2rad(torch.tensor(float(elev), dtype=d64)), torch.deg2rad(torch.tensor(float(azim), dtype=d64))
    eye = float(dist) * torch.stack([torch.cos(e) * torch.sin(a), torch.sin(e), torch.cos(e) * torch.cos(a)])
    def unit(v):
        return torch.nn.functional.normalize(v, dim=0, eps=1e-5)

    z = unit(-eye)
    x = unit(torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=d64), z))
    y = unit(torch.linalg.cross(z, x))
    if bool(torch.isclose(x, torch.zeros((), dtype=d64), atol=5e-3).all()):  # PyTorch3D's fallback
        x = unit(torch.linalg.cross(y, z))
    R_p3d = torch.stack([x, y, z], 1)  # columns: camera axes in world coordinates
    T = -R_p3d.T @ eye + torch.as_tensor(np.asarray(y_offset, np.float64), dtype=d64)
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=d64))
    H, W = (int(s) for s in image_size)
    f = (min(H, W) / 2.0) / np.tan(np.radians(fov) / 2.0)
    K = np.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K, (flip @ R_p3d.T).numpy(), (flip @ T).numpy(), (H, W))


def torch_reproject(vertices: np.ndarray, faces: np.ndarray, reference: np.ndarray,
                    video_camera: Camera, feature_size: tuple[int, int], backend: str = "open3d",
                    chunk: int = 32) -> ReferenceFeatures:
    """The reference frame's features on the mesh, computed in torch (``set_vertex_features``).

    vertices [N, 3] (the start pose), faces [M, 3], reference [h, w, A] unit features,
    video_camera at the video resolution (H, W). Face ids at (H, W) from md_classic's ray
    caster (PyTorch3D's rasteriser in the torch code); everything else in torch: visible faces
    own a pixel, visible vertices belong to visible faces; each visible vertex samples the map
    by ``torch.nn.functional.grid_sample(align_corners=True)`` at ``(screen - 0.5) / (size - 1)``
    of its projection; the background is the map resized to (H, W) (``interpolate``, bilinear,
    antialiased: torchvision's ``Resize``), the footprint filled with that image's scalar mean,
    resized to ``feature_size``. Channels are processed ``chunk`` at a time (float32), so the
    [A, H, W] video-size image is never held whole.
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    N = V.shape[0]
    H, W = video_camera.image_size
    ids = torch.as_tensor(cast_face_ids(V, F, video_camera, backend).astype(np.int64))
    footprint = ids >= 0
    vis_f = torch.unique(ids[footprint])
    visible_faces = torch.zeros(F.shape[0], dtype=torch.bool)
    visible_faces[vis_f] = True
    visible = torch.zeros(N, dtype=torch.bool)
    visible[torch.as_tensor(F)[vis_f].reshape(-1)] = True
    K, R, t = (torch.as_tensor(np.asarray(x, np.float64)) for x in (video_camera.K, video_camera.R, video_camera.t))
    xv = torch.as_tensor(V)[visible] @ R.T + t
    screen = (xv[:, :2] @ K[:2, :2].T) / xv[:, 2:3] + K[:2, 2]
    grid = (screen - 0.5) / (torch.tensor([W, H], dtype=torch.float64) - 1) * 2 - 1
    fmap = torch.from_numpy(np.array(reference, np.float32)).permute(2, 0, 1)[None]  # [1, A, h, w]
    A = fmap.shape[1]
    sampled = torch.nn.functional.grid_sample(fmap, grid[None, None].to(torch.float32), mode="bilinear",
                                              align_corners=True)[0, :, 0].T  # [n_visible, A]
    vertex_features = torch.zeros((N, A), dtype=torch.float32)
    vertex_features[visible] = sampled

    def up(x):
        return torch.nn.functional.interpolate(x, size=(H, W), mode="bilinear", antialias=True,
                                               align_corners=False)

    total = 0.0
    for c in range(0, A, chunk):
        total += float(up(fmap[:, c:c + chunk]).double().sum())
    mean = total / (A * H * W)
    background = torch.empty((A,) + tuple(feature_size), dtype=torch.float32)
    for c in range(0, A, chunk):
        big = up(fmap[:, c:c + chunk])
        big[:, :, footprint] = mean
        background[c:c + chunk] = torch.nn.functional.interpolate(
            big, size=tuple(feature_size), mode="bilinear", antialias=True, align_corners=False)[0]
    vis_np = visible.numpy()
    render_faces = np.flatnonzero(vis_np[F].all(axis=1))
    return ReferenceFeatures(vertex_features.numpy(), vis_np, visible_faces.numpy(), render_faces,
                             background.permute(1, 2, 0).contiguous().numpy(), footprint.numpy())


# ----------------------------------------------------------------------------- objective

class Hits:
    """Face ids of one frame: ``pixels`` [F] flat pixel indices, ``tri`` [F, 3] vertex ids."""

    __slots__ = ("pixels", "tri")

    def __init__(self, pixels, tri):
        self.pixels = torch.as_tensor(np.asarray(pixels, np.int64))
        self.tri = torch.as_tensor(np.asarray(tri, np.int64)).reshape(-1, 3)


class TorchObjective:
    """The reference objective with torch autograd (mirrors ReferenceObjective's interface).

    model, camera (feature resolution), features [L, A, h, w], reference, reference_frame,
    weights, backend: as :class:`md_classic.objectives.reference.ReferenceObjective`.
    pose: torch posing function (default :func:`pose_function`); dtype: torch dtype of the
    rendering and losses (float64 for validation, float32 to run like the torch code);
    full_image: compare the whole composited image per pixel, as the torch code (default), or
    only the foreground plus precomputed background distances (same value, faster; see
    :meth:`render_distance_sum`). Holds the unit targets of all frames, [L, h*w, A] in
    ``dtype`` (577 MB for 16 frames of 640 x 88 x 160 in float32).

    semantics: ``"published"`` (default): the regularisers average over the published
    parameter list (:mod:`.published`; ``kind`` names the body model, "smpl" / "smal" /
    "flame"), and the depth term is in the model's native units; ``"md_classic"``: over
    md_classic's ``model.groups``, exactly as :class:`~md_classic.objectives.reference.ReferenceObjective`
    (for parity tests). p_init: the start pose, where the optimiser starts and the reference
    frame is reprojected: ``"published"`` (NJF: the tangent projections ``I - n n^T``; SMPL:
    the A-pose) or ``"identity"`` (md_classic's ``model.p_init``: identity Jacobians, zero
    pose; default: "published" with published semantics, else "identity"). reproject: compute the per-vertex features, visibility and background in torch
    (:func:`torch_reproject`) at the start pose instead of taking ``reference`` from
    md_classic (default: yes for published semantics; needs ``video_size`` or a
    ``reference`` with its footprint). camera_params: ``{dist, elev, azim, y_offset}``: build
    the camera in torch (:func:`published_camera`) instead of taking ``camera``.
    """

    def __init__(self, model: AnimationModel, camera: Camera, features: np.ndarray,
                 reference: ReferenceFeatures | None, reference_frame: int = 0,
                 weights: LossWeights | None = None, backend: str = "open3d",
                 pose: PoseFn | None = None, dtype=torch.float64, full_image: bool = True, *,
                 semantics: str = "published", kind: str | None = None, p_init: str | None = None,
                 reproject: bool | None = None, camera_params: dict | None = None,
                 video_size: tuple[int, int] | None = None):
        from .published import published_layout

        if semantics not in ("published", "md_classic"):
            raise ValueError(f"semantics must be 'published' or 'md_classic', got {semantics!r}")
        if p_init is None:
            p_init = "published" if semantics == "published" else "identity"
        if p_init not in ("published", "identity"):
            raise ValueError(f"p_init must be 'published' or 'identity', got {p_init!r}")
        self.model = model
        self.semantics, self.p_init_name = semantics, p_init
        self.full_image = bool(full_image)
        self.features = features
        self.reference_frame = int(reference_frame)
        self.weights = weights or LossWeights()
        self.backend = backend
        self.dtype = dtype
        self.pose = pose if pose is not None else pose_function(model, dtype)
        self.n_frames, self.n_channels, self.h, self.w = features.shape
        if video_size is None:
            video_size = reference.footprint.shape if reference is not None else (self.h, self.w)
        self.video_size = tuple(int(x) for x in video_size)
        if camera_params is not None:
            cp = dict(camera_params)
            camera = published_camera(cp["dist"], cp["elev"], cp.get("azim", cp.get("azim_offset", 0.0)),
                                      cp.get("y_offset", 0.0), (self.h, self.w))
        self.camera = camera
        self.camera_params = camera_params
        self.layout = published_layout(model, kind) if semantics == "published" else None
        if self.layout is None:
            self.q_start = None
            self.p_start = np.asarray(model.p_init, np.float64)
            if p_init == "published":
                lay = published_layout(model, kind)
                self.p_start = lay.to_model(lay.q_init[None])[0]
        else:
            self.q_start = (self.layout.q_init if p_init == "published"
                            else self.layout.from_model(np.asarray(model.p_init, np.float64)[None])[0])
            self.p_start = self.layout.to_model(self.q_start[None])[0]
        self.faces = np.asarray(model.faces, dtype=np.int64)

        def tt(x):
            return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype)

        self.p_init = tt(self.p_start)
        if reproject is None:
            reproject = semantics == "published" or reference is None
        self.reprojected = bool(reproject)
        if reproject:
            with torch.no_grad():
                V0 = self.pose(torch.as_tensor(self.p_start[None], dtype=dtype))[0].to(torch.float64).numpy()
            f0 = np.array(features[self.reference_frame], dtype=np.float32)
            x = f0.reshape(self.n_channels, -1)
            x = x / np.maximum(np.linalg.norm(x, axis=0, keepdims=True), EPS)
            H, W = self.video_size
            video_camera = camera.scaled((H, W))
            reference = torch_reproject(V0, self.faces, x.T.reshape(self.h, self.w, self.n_channels),
                                        video_camera, (self.h, self.w), backend)
        self.reference = reference
        self.render_faces = np.asarray(reference.render_faces, dtype=np.int64)
        self._cast_faces = self.faces[self.render_faces]
        self.K, self.R, self.t = tt(camera.K), tt(camera.R), tt(camera.t)
        v, u = np.mgrid[0:self.h, 0:self.w].astype(np.float64) + 0.5
        self.pixel_uv = tt(np.stack([u.ravel(), v.ravel()], 1))  # [h*w, 2] pixel centres
        self.vertex_features = tt(reference.vertex_features)  # [N, A]
        self.background = tt(reference.background).reshape(self.h * self.w, self.n_channels)
        self.targets = torch.empty((self.n_frames, self.h * self.w, self.n_channels), dtype=dtype)
        for l in range(self.n_frames):
            # np.array copies: the features may be a read-only memory map
            x = torch.from_numpy(np.array(features[l], dtype=np.float32)).to(dtype)
            x = x.reshape(self.n_channels, -1).T
            self.targets[l] = x / torch.linalg.vector_norm(x, dim=1, keepdim=True).clamp_min(EPS)
        # 1 - cos(background, target) per frame and pixel (used when full_image is False)
        self.background_distance = torch.stack([
            1 - torch.nn.functional.cosine_similarity(self.background, self.targets[l], dim=-1, eps=EPS)
            for l in range(self.n_frames)])
        with torch.no_grad():
            z0 = self.view_depth(self.pose(self.p_init[None]))[0]
        self.reference_delta = z0.mean() - z0
        self.groups = list(model.groups)
        jg = model.jacobian_group
        self.jacobian_slice = model.group(jg).slice if jg is not None else None
        if self.layout is not None:
            lay = self.layout
            ok = lay.index >= 0
            self._q_cols = torch.as_tensor(lay.index[ok])
            self._p_cols = torch.as_tensor(np.flatnonzero(ok))
            self._p_scale = tt(lay.scale[ok])
            self._p_const = tt(lay.const)
            self._q_start_t = tt(self.q_start)
        self.n_casts = 0
        self.n_evaluations = 0

    # ------------------------------------------------------------------ published vector

    def to_model(self, q: torch.Tensor) -> torch.Tensor:
        """Published parameters q [L, Q] -> md_classic's p [L, P] (differentiable)."""
        p = self._p_const.expand(q.shape[0], -1).clone()
        return p.index_copy(1, self._p_cols, q[:, self._q_cols] * self._p_scale)

    def from_model(self, p: torch.Tensor) -> torch.Tensor:
        """md_classic's p [L, P] -> published q [L, Q] (values without a counterpart, e.g.
        SMPL's scale, at the start pose's)."""
        q = self._q_start_t.expand(p.shape[0], -1).clone()
        return q.index_copy(1, self._q_cols, p[:, self._p_cols] / self._p_scale)

    @classmethod
    def from_objective(cls, objective, pose: PoseFn | None = None, dtype=torch.float64,
                       full_image: bool = True, **options):
        """The torch twin of a :class:`md_classic.objectives.reference.ReferenceObjective` (same inputs;
        ``options``: semantics, kind, p_init, reproject, camera_params as the constructor)."""
        return cls(objective.model, objective.camera, objective.features, objective.reference,
                   objective.reference_frame, objective.weights, objective.backend, pose, dtype,
                   full_image, **options)

    # ------------------------------------------------------------------ face ids

    def cast(self, vertices) -> list[Hits]:
        """Fresh ray casts (md_classic's ray caster) of posed vertices [Lw, N, 3] (no gradient)."""
        V = vertices.detach().to(torch.float64).cpu().numpy() if isinstance(vertices, torch.Tensor) \
            else np.asarray(vertices, np.float64)
        out = []
        for Vi in V:
            ids = cast_face_ids(Vi, self._cast_faces, self.camera, self.backend).ravel()
            pixels = np.flatnonzero(ids >= 0)
            out.append(Hits(pixels, self.faces[self.render_faces[ids[pixels]]]))
            self.n_casts += 1
        return out

    @staticmethod
    def hits_from_casts(casts, frames) -> list[Hits]:
        """Face ids frozen in md_classic casts ``{frame: FrameCast}`` (uses .pixels and .tri only)."""
        return [Hits(casts[int(l)].pixels, casts[int(l)].tri) for l in frames]

    # ------------------------------------------------------------------ pieces

    def view(self, vertices: torch.Tensor) -> torch.Tensor:
        """World points [..., 3] -> OpenCV view space [..., 3]."""
        return vertices @ self.R.T + self.t

    def view_depth(self, vertices: torch.Tensor) -> torch.Tensor:
        return vertices @ self.R[2] + self.t[2]

    def barycentrics(self, vertices: torch.Tensor, tri: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """Perspective-correct barycentrics [F, 3] of pixel centres in their hit faces (PyTorch3D style).

        vertices: [n, 3] posed (world); tri: [F, 3] indices into ``vertices``; pixels: [F] flat
        pixel indices. Screen-space edge functions of the projected triangle at the pixel
        centre, then ``l_i ∝ b_i / z_i`` (written as b0 z1 z2, b1 z0 z2, b2 z0 z1).
        """
        x = self.view(vertices)  # [n, 3]
        z = x[:, 2]
        uv = (x[:, :2] @ self.K[:2, :2].T) / z[:, None] + self.K[:2, 2]  # [n, 2] pixel coordinates
        p = self.pixel_uv[pixels]  # [F, 2]
        a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
        z0, z1, z2 = z[tri[:, 0]], z[tri[:, 1]], z[tri[:, 2]]

        def edge(s, e, q):  # 2-D cross product (e - s) x (q - s)
            return (e[:, 0] - s[:, 0]) * (q[:, 1] - s[:, 1]) - (e[:, 1] - s[:, 1]) * (q[:, 0] - s[:, 0])

        w0, w1, w2 = edge(b, c, p), edge(c, a, p), edge(a, b, p)
        top = torch.stack([w0 * z1 * z2, w1 * z0 * z2, w2 * z0 * z1], -1)
        return top / top.sum(-1, keepdim=True)

    def blend(self, vertices: torch.Tensor, hits: Sequence[Hits]):
        """Foreground of posed vertices [Lw, N, 3]: (flat indices [F] into the window's
        [Lw * h * w] pixels, blended features [F, A]) - the hit face's vertex features
        weighted by the barycentrics, all frames in one batch."""
        Lw, N = vertices.shape[:2]
        hw = self.h * self.w
        flat = torch.cat([h.pixels + i * hw for i, h in enumerate(hits)])
        if len(flat) == 0:
            return flat, self.vertex_features.new_zeros((0, self.n_channels))
        tri = torch.cat([h.tri + i * N for i, h in enumerate(hits)])
        pixels = torch.cat([h.pixels for h in hits])
        lam = self.barycentrics(vertices.reshape(-1, 3), tri, pixels)
        vf = self.vertex_features
        local = tri.remainder(N)
        return flat, (lam[:, 0:1] * vf[local[:, 0]] + lam[:, 1:2] * vf[local[:, 1]]
                      + lam[:, 2:3] * vf[local[:, 2]])

    def render(self, vertices: torch.Tensor, hits: Sequence[Hits]) -> torch.Tensor:
        """Feature images [Lw, h*w, A] of posed vertices [Lw, N, 3] with the given face ids:
        the background map composited with the foreground of :meth:`blend`."""
        Lw = vertices.shape[0]
        flat, values = self.blend(vertices, hits)
        image = self.background.repeat(Lw, 1)  # [Lw * hw, A]
        if len(flat):
            image = image.index_put((flat,), values)
        return image.reshape(Lw, self.h * self.w, self.n_channels)

    def render_distance_sum(self, vertices: torch.Tensor, hits: Sequence[Hits], first: int) -> torch.Tensor:
        """Sum over the window's pixels of ``1 - cos(rendered, target)`` (window starts at ``first``).

        ``full_image``: render the composited images and compare every pixel, as the torch code
        does. Otherwise the same sum from the foreground pixels plus the background pixels'
        precomputed distances (equal, since a background pixel's value never depends on the
        parameters; several times faster).
        """
        Lw = vertices.shape[0]
        targets = self.targets[first:first + Lw]
        if self.full_image:
            img = self.render(vertices, hits)
            return (1 - torch.nn.functional.cosine_similarity(img, targets, dim=-1, eps=EPS)).sum()
        flat, values = self.blend(vertices, hits)
        bg = self.background_distance[first:first + Lw].reshape(-1)
        total = bg.sum() - bg[flat].sum()
        if len(flat):
            cos = torch.nn.functional.cosine_similarity(
                values, targets.reshape(-1, self.n_channels)[flat], dim=-1, eps=EPS)
            total = total + (1 - cos).sum()
        return total

    # ------------------------------------------------------------------ objective

    def evaluate(self, params: torch.Tensor, frames=None, hits: Sequence[Hits] | None = None,
                 casts=None):
        """Objective over the contiguous window ``frames`` at md_classic's params [L, P] (a tensor).

        Face ids: ``hits`` (list per window frame), else md_classic ``casts``, else a fresh
        cast at the current pose (the exact objective). Returns (total, terms, vertices [Lw, N, 3]).
        With published semantics the regularisers read :meth:`from_model` of the params.
        """
        return self._evaluate(params, None, frames, hits, casts)

    def evaluate_published(self, q: torch.Tensor, frames=None, hits: Sequence[Hits] | None = None,
                           casts=None):
        """As :meth:`evaluate`, at published parameters q [L, Q] (published semantics only)."""
        if self.layout is None:
            raise ValueError("evaluate_published needs semantics='published'")
        return self._evaluate(None, q, frames, hits, casts)

    def _window(self, frames):
        frames = np.arange(self.n_frames) if frames is None else np.asarray(frames)
        lo, hi = int(frames[0]), int(frames[-1]) + 1
        if len(frames) != hi - lo or np.any(np.diff(frames) != 1):
            raise ValueError("frames must be a contiguous increasing window")
        return frames, lo, hi

    def _evaluate(self, params, q, frames, hits, casts):
        frames, lo, hi = self._window(frames)
        if q is not None:
            Q = q[lo:hi]
            P = self.to_model(Q)
        else:
            P = params[lo:hi]
            Q = self.from_model(P) if self.layout is not None else None
        V = self.pose(P)
        if hits is None:
            hits = self.hits_from_casts(casts, frames) if casts is not None else self.cast(V)
        wt = self.weights
        n_pixels = (hi - lo) * self.h * self.w
        terms = {"render": wt.render * self.render_distance_sum(V, hits, lo) / n_pixels}
        z = self.view_depth(V)  # [Lw, N]
        delta = z.mean(1, keepdim=True) - z
        depth_scale = 1.0 if self.layout is None else self.layout.depth_scale
        terms["depth"] = wt.depth * depth_scale * (delta - self.reference_delta).abs().mean()
        if self.layout is None:
            terms.update(self._md_classic_regularisers(P))
        else:
            terms.update(self._published_regularisers(Q))
        total = sum(terms.values())
        self.n_evaluations += 1
        return total, terms, V

    def _md_classic_regularisers(self, P):
        wt, groups, out = self.weights, self.groups, {}
        if P.shape[0] > 1:
            d = P[1:] - P[:-1]
            out["smooth"] = wt.smooth * sum(d[:, g.slice].abs().mean() for g in groups) / len(groups)
        else:
            out["smooth"] = P.new_zeros(())
        fid = [g for g in groups if g.fidelity]
        out["fidelity"] = (wt.fidelity * sum(P[:, g.slice].abs().mean() for g in fid)
                           / max(len(groups) - 1, 1)) if fid else P.new_zeros(())
        if self.jacobian_slice is not None:
            eye = torch.eye(3, dtype=P.dtype).reshape(9)
            dj = P[:, self.jacobian_slice].reshape(P.shape[0], -1, 9) - eye
            out["jacobian"] = wt.jacobian * ((dj ** 2).mean() + dj.abs().mean()) / 2
        return out

    def _published_regularisers(self, Q):
        """base_mesh.py fit_pose: smoothness sums mean |q^{l+1} - q^l| over the optimised
        groups and divides by their number n; fidelity sums mean |q| over the optimised groups
        but the Jacobians and divides by n - 1; Jacobians: (mean (J - I)^2 + mean |J - I|) / 2."""
        wt, out = self.weights, {}
        opt = self.layout.optimised
        n = len(opt)
        if Q.shape[0] > 1:
            d = Q[1:] - Q[:-1]
            out["smooth"] = wt.smooth * sum(d[:, g.slice].abs().mean() for g in opt) / n
        else:
            out["smooth"] = Q.new_zeros(())
        fid = [g for g in opt if not g.jacobian]
        out["fidelity"] = (wt.fidelity * sum(Q[:, g.slice].abs().mean() for g in fid)
                           / max(n - 1, 1)) if fid else Q.new_zeros(())
        jac = [g for g in opt if g.jacobian]
        if jac:
            eye = torch.eye(3, dtype=Q.dtype).reshape(9)
            dj = Q[:, jac[0].slice].reshape(Q.shape[0], -1, 9) - eye
            out["jacobian"] = wt.jacobian * ((dj ** 2).mean() + dj.abs().mean()) / 2
        return out

    def fit_errors(self, params: np.ndarray) -> np.ndarray:
        """The torch code's ``fitting_errors`` [L]: per frame, mean over the pixels covered by
        the mesh of ``1 - cos(rendered, target)``, rendering ALL faces (``set_only=False``;
        invisible vertices carry zero features, cosine 0), at md_classic params [L, P]."""
        with torch.no_grad():
            V = self.pose(torch.as_tensor(np.asarray(params, np.float64), dtype=self.dtype))
            out = []
            for l in range(V.shape[0]):
                ids = cast_face_ids(V[l].to(torch.float64).numpy(), self.faces, self.camera,
                                    self.backend).ravel()
                pixels = np.flatnonzero(ids >= 0)
                self.n_casts += 1
                if len(pixels) == 0:
                    out.append(float("nan"))
                    continue
                _, values = self.blend(V[l:l + 1], [Hits(pixels, self.faces[ids[pixels]])])
                cos = torch.nn.functional.cosine_similarity(values, self.targets[l][torch.as_tensor(pixels)],
                                                            dim=-1, eps=EPS)
                out.append(float((1 - cos).mean()))
        return np.asarray(out)

    def value_and_grad(self, params: np.ndarray, *, frames=None, casts=None, robust: str | None = None,
                       grad: bool = True):
        """numpy in/out twin of ReferenceObjective.value_and_grad (the keyword-only
        :class:`~md_classic.objectives.protocol.Objective` protocol; no robust term), gradient by autograd.

        Returns (value, gradient [L, P] (zero outside the window) or None, terms dict of floats).
        """
        if robust is not None:
            raise ValueError(f"the reference objective has no robust match term (robust={robust!r} given)")
        p = torch.tensor(np.asarray(params, np.float64), dtype=self.dtype, requires_grad=grad)
        with torch.set_grad_enabled(grad):
            total, terms, _ = self.evaluate(p, frames, casts=casts)
        g = None
        if grad:
            total.backward()
            g = p.grad.detach().to(torch.float64).numpy()
        return float(total.detach()), g, {k: float(v.detach()) for k, v in terms.items()}

    def value(self, params: np.ndarray, *, frames=None, robust: str | None = None) -> tuple[float, dict]:
        """The exact objective (fresh cast at ``params``) over ``frames``: (value, terms)."""
        v, _, terms = self.value_and_grad(params, frames=frames, robust=robust, grad=False)
        return v, terms
