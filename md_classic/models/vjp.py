"""The registry of forward/VJP pairs: every public vector-Jacobian product of md_classic, each
with the inputs on which ``tests/test_vjp_registry.py`` checks it against float64 central
differences (:func:`md_classic.testing.check_vjp`).

A pair is registered once, next to the others in this file, autograd ``defvjp``-style::

    register_vjp(forward, vjp, make_inputs=lambda rng: VJPInputs([x], fun=..., vjp=...))

``make_inputs(rng)`` returns a :class:`VJPInputs`: the arguments (float64 arrays are the
differentiable ones, ``wrt``) and two adapters that say how ``forward`` and ``vjp`` are called
on them. The adapters receive the registered functions as their first argument, so a check
always exercises exactly the pair it names. A method is registered as the class's function
(``NJFModel.poisson_vertices``) and its adapters pass the instance.

The registry test fails when a public function or method named ``*_vjp`` anywhere in the
package is not registered here, so a new VJP cannot land without a gradient check.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ..testing import check_vjp


def _call(f, *args):
    return f(*args)


@dataclass(frozen=True)
class VJPInputs:
    """One gradient check of a pair.

    args: the arguments (the float arrays among them are perturbed unless ``wrt`` is given);
    fun: ``fun(forward, *args)`` -> array or tuple of arrays (default ``forward(*args)``);
    vjp: ``vjp(vjp_fn, *args, g)`` -> the gradients w.r.t. ``args[i] for i in wrt`` (one array
    when there is one; default ``vjp_fn(*args, g)``), ``g`` shaped like ``fun``'s output.
    """

    args: list
    fun: Callable = _call
    vjp: Callable = _call
    wrt: Sequence[int] | None = None


@dataclass(frozen=True)
class VJPPair:
    """A registered pair: ``vjp`` is the vector-Jacobian product of ``forward``."""

    name: str
    forward: Callable
    vjp: Callable
    make_inputs: Callable[[np.random.Generator], VJPInputs]
    tol: float = 1e-5

    def check(self, seed: int = 0) -> float:
        """Largest relative error of the VJP against central differences (float64)."""
        inp = self.make_inputs(np.random.default_rng(seed))
        return check_vjp(functools.partial(inp.fun, self.forward), functools.partial(inp.vjp, self.vjp),
                         inp.args, inp.wrt, seed=seed)


_REGISTRY: dict[str, VJPPair] = {}


def function_id(fn: Callable) -> str:
    """``"module:qualname"`` of a function, without the package prefix (``"core.camera:project_vjp"``,
    ``"models.njf:NJFModel.poisson_vertices_vjp"``)."""
    mod = fn.__module__.removeprefix("md_classic.")
    return f"{mod}:{fn.__qualname__}"


def register_vjp(forward: Callable, vjp: Callable | None = None, *,
                 make_inputs: Callable[[np.random.Generator], VJPInputs], name: str | None = None,
                 tol: float = 1e-5):
    """Register ``vjp`` as the VJP of ``forward``, checked on ``make_inputs(rng)``.

    Without ``vjp`` it returns a decorator for the VJP function. ``name`` (default: the VJP's
    :func:`function_id`) must be unique; give one when a VJP is registered on several inputs
    (e.g. one model method on two models). Returns the VJP, unchanged.
    """
    def add(v):
        key = name or function_id(v)
        if key in _REGISTRY:
            raise ValueError(f"a VJP pair named {key!r} is already registered")
        _REGISTRY[key] = VJPPair(key, forward, v, make_inputs, tol)
        return v

    return add if vjp is None else add(vjp)


def registered_vjps() -> dict[str, VJPPair]:
    """Every registered pair by name (md_classic's own pairs included)."""
    return dict(_REGISTRY)


def registered_function_ids() -> set[str]:
    """:func:`function_id` of every registered VJP."""
    return {function_id(p.vjp) for p in _REGISTRY.values()}


# ============================================================================ md_classic's pairs
# Small random inputs, float64; shapes as the functions' docstrings state.

def _register_core() -> None:
    from ..core import basis, camera, losses, raycast, render, rotation
    from ..core.camera import Camera

    def cam(skew: float = 3.0) -> Camera:
        # off-centre principal point and a skew entry: every K entry the projection uses
        K = np.array([[38.0, skew, 17.0], [0.0, 41.0, 12.5], [0.0, 0.0, 1.0]])
        R = rotation.axis_angle_to_matrix(np.array([0.2, -0.3, 0.1]))
        return Camera(K, R, np.array([0.1, -0.2, 2.5]), (30, 40))

    def points(rng, n=20):
        return rng.uniform(-0.5, 0.5, (n, 3))

    c = cam()
    register_vjp(camera.to_view, camera.to_view_vjp, make_inputs=lambda rng: VJPInputs(
        [points(rng)], fun=lambda f, x: f(x, c), vjp=lambda v, x, g: v(x, c, g)))
    register_vjp(camera.view_to_pixels, camera.view_to_pixels_vjp, make_inputs=lambda rng: VJPInputs(
        [camera.to_view(points(rng), c)], fun=lambda f, x: f(x, c), vjp=lambda v, x, g: v(x, c, g)))
    register_vjp(camera.project, camera.project_vjp, make_inputs=lambda rng: VJPInputs(
        [points(rng)], fun=lambda f, x: f(x, c), vjp=lambda v, x, g: v(x, c, g[0], g[1])))

    def bary_inputs(rng):
        origin = np.array([0.1, -0.2, -2.0])
        tri = rng.standard_normal((30, 3, 3)) * 0.5
        dirs = tri.mean(axis=1) + 0.05 * rng.standard_normal((30, 3)) - origin
        return VJPInputs([tri], fun=lambda f, t: f(origin, dirs, t), vjp=lambda v, t, g: v(origin, dirs, t, g))
    register_vjp(raycast.ray_barycentrics, raycast.ray_barycentrics_vjp, make_inputs=bary_inputs)

    def render_inputs(rng):
        h, w, A, N = 5, 6, 7, 9
        feats, faces = rng.standard_normal((N, A)), rng.integers(0, N, (12, 3))
        face_id = rng.integers(-1, 12, (h, w))  # background pixels included
        bg = rng.standard_normal((h, w, A))
        return VJPInputs([rng.dirichlet([2, 2, 2], (h, w))],
                         fun=lambda f, b: f(feats, faces, face_id, b, bg),
                         vjp=lambda v, b, g: v(feats, faces, face_id, b, bg, g))
    register_vjp(render.render_features, render.render_features_vjp, make_inputs=render_inputs)

    def cosine_inputs(rng):
        target = rng.standard_normal((5, 6, 7))
        return VJPInputs([rng.standard_normal((5, 6, 7))], fun=lambda f, x: f(x, target),
                         vjp=lambda v, x, g: v(x, target, g))
    register_vjp(render.cosine_distance, render.cosine_distance_vjp, make_inputs=cosine_inputs)

    def fg_cosine_inputs(rng):
        F, A = 25, 6
        vf = rng.standard_normal((F, 3, A))
        t = rng.standard_normal((F, A))
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        s, gram = np.einsum("fia,fa->fi", vf, t), np.einsum("fia,fja->fij", vf, vf)
        return VJPInputs([rng.dirichlet([3, 3, 3], F)], fun=lambda f, b: f(b, s, gram),
                         vjp=lambda v, b, g: v(b, s, gram, g))
    register_vjp(render.foreground_cosine, render.foreground_cosine_vjp, make_inputs=fg_cosine_inputs)

    def expand_inputs(rng):
        B = basis.cosine_basis(8, 4, reference_frame=2)
        p0 = rng.standard_normal(5)
        return VJPInputs([rng.standard_normal((4, 5))], fun=lambda f, x: f(B, x, p0),
                         vjp=lambda v, x, g: v(B, g))
    register_vjp(basis.expand, basis.expand_vjp, make_inputs=expand_inputs)

    # zero, tiny, around the Taylor threshold and large angles in one batch
    register_vjp(rotation.axis_angle_to_matrix, rotation.axis_angle_to_matrix_vjp,
                 make_inputs=lambda rng: VJPInputs([
                     rng.standard_normal((2, 7, 3)) / np.sqrt(3) * np.array([0, 1e-6, 1e-3, 0.049, 0.051, 1.0, 2.5])[:, None]]))

    # -- losses: [L, P] parameters over groups, a scalar loss (cotangent g a 0-d array)
    groups = [losses.ParamGroup("a", 0, 36, fidelity=False), losses.ParamGroup("b", 36, 39),
              losses.ParamGroup("c", 39, 42)]

    def group_loss(weight, grps):
        return lambda rng: VJPInputs([rng.standard_normal((5, 42))],
                                     fun=lambda f, x: np.array(f(x, grps, weight)),
                                     vjp=lambda v, x, g: v(x, grps, weight, float(g)))
    register_vjp(losses.smoothness_loss, losses.smoothness_loss_vjp, make_inputs=group_loss(0.1, groups))
    register_vjp(losses.fidelity_loss, losses.fidelity_loss_vjp, make_inputs=group_loss(0.1, groups))
    register_vjp(losses.acceleration_loss, losses.acceleration_loss_vjp, make_inputs=group_loss(0.7, groups[1:]))
    register_vjp(losses.jacobian_loss, losses.jacobian_loss_vjp, make_inputs=lambda rng: VJPInputs(
        [rng.standard_normal((5, 42))], fun=lambda f, x: np.array(f(x, groups[0], 0.5)),
        vjp=lambda v, x, g: v(x, groups[0], 0.5, float(g))))

    def isometry_inputs(rng):
        n = rng.standard_normal((4, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        p = rng.standard_normal((5, 42))
        p[:, :36] = 0.3 * p[:, :36] + np.tile(np.eye(3).ravel(), 4)  # Jacobians near identity
        return VJPInputs([p], fun=lambda f, x: np.array(f(x, groups[0], n, 0.8)),
                         vjp=lambda v, x, g: v(x, groups[0], n, 0.8, float(g)))
    register_vjp(losses.isometry_loss, losses.isometry_loss_vjp, make_inputs=isometry_inputs)

    def depth_inputs(pick):
        def make(rng):
            ref = rng.standard_normal(11) * 0.1
            return VJPInputs([rng.uniform(1, 3, (4, 11))], fun=lambda f, z: np.array(f(z, ref, 0.01)),
                             vjp=lambda v, z, g: pick(v(z, ref, 0.01, float(g))))
        return make
    register_vjp(losses.depth_loss, losses.depth_loss_vjp, make_inputs=depth_inputs(lambda out: out))
    # the fused value and gradient (the objective's hot path): its second output is the VJP
    register_vjp(losses.depth_loss, losses.depth_loss_and_vjp, make_inputs=depth_inputs(lambda out: out[1]))

    for robust in losses.ROBUST:
        def reproj_inputs(rng, robust=robust):
            tgt, wgt = rng.standard_normal((3, 20, 2)), rng.random((3, 20))
            uv = rng.standard_normal((3, 20, 2)) * 2  # residuals on both sides of Huber's knee
            return VJPInputs([uv], fun=lambda f, u: np.array(f(u, tgt, wgt, robust, 1.3)),
                             vjp=lambda v, u, g: v(u, tgt, wgt, robust, 1.3, float(g)))
        register_vjp(losses.reprojection_loss, losses.reprojection_loss_vjp, make_inputs=reproj_inputs,
                     name=f"core.losses:reprojection_loss_vjp[{robust}]")

        def term_inputs(rng, robust=robust):
            X = points(rng, 30)
            uv, _ = camera.project(X, c)
            tgt, wgt = uv + 2.0 * rng.standard_normal(uv.shape), rng.random(30)
            return VJPInputs([X], fun=lambda f, x: np.array(f(x, c, tgt, wgt, robust, 1.0, grad=False)[0]),
                             vjp=lambda v, x, g: float(g) * v(x, c, tgt, wgt, robust, 1.0)[1])
        register_vjp(losses.reprojection_term, losses.reprojection_term, make_inputs=term_inputs,
                     name=f"core.losses:reprojection_term[{robust}]")


def _register_models() -> None:
    from . import lbs, njf
    from .base import VertexSubsetModel
    from ..core.rotation import axis_angle_to_matrix

    # -- LBS pieces; joints deliberately not in topological order (joint 2 is the root)
    parents = np.array([2, 0, -1, 2, 3, 1, 0])
    J = len(parents)

    def affine(rng, scale=1.0):
        A = np.eye(4)
        A[:3, :3] = scale * axis_angle_to_matrix(rng.standard_normal(3))
        A[:3, 3] = rng.standard_normal(3)
        return A

    def fk_inputs(rng):
        A = affine(rng, 1.7)
        return VJPInputs([rng.standard_normal((2, J, 3, 3)), rng.standard_normal((2, J, 3))],
                         fun=lambda f, R, t: f(R, t, parents, A),
                         vjp=lambda v, R, t, g: v(R, t, parents, *g, root_parent=A))
    register_vjp(lbs.forward_kinematics, lbs.forward_kinematics_vjp, make_inputs=fk_inputs)

    def st_inputs(rng):
        B = np.stack([affine(rng) for _ in range(J)])
        return VJPInputs([rng.standard_normal((2, J, 3, 3)), rng.standard_normal((2, J, 3))],
                         fun=lambda f, R, t: f(R, t, B), vjp=lambda v, R, t, g: v(R, t, B, g))
    register_vjp(lbs.skinning_transforms, lbs.skinning_transforms_vjp, make_inputs=st_inputs)

    def weights(rng, N=12):
        return lbs.skin_weight_matrix(rng.integers(0, J, size=(N, 4)), rng.random((N, 4)), J)

    def lbs_inputs(rng):
        W = weights(rng)
        return VJPInputs([rng.standard_normal((12, 3)), rng.standard_normal((2, J, 3, 4))],
                         fun=lambda f, v_, G: f(v_, W, G), vjp=lambda v, v_, G, g: v(v_, W, G, g))
    register_vjp(lbs.linear_blend_skinning, lbs.linear_blend_skinning_vjp, make_inputs=lbs_inputs)

    def swm_inputs(rng):
        S = lbs.skinning_matrix(rng.standard_normal((12, 3)), weights(rng))
        return VJPInputs([rng.standard_normal((2, J, 3, 4))], fun=lambda f, G: f(S, G),
                         vjp=lambda v, G, g: v(S.T.tocsr(), g))
    register_vjp(lbs.skin_with_matrix, lbs.skin_with_matrix_vjp, make_inputs=swm_inputs)

    register_vjp(lbs.smpl_pose_features, lbs.smpl_pose_features_vjp, make_inputs=lambda rng: VJPInputs(
        [axis_angle_to_matrix(rng.standard_normal((2, J, 3)))], fun=lambda f, R: f(R, 2),
        vjp=lambda v, R, g: v(R, g, 2)))

    def pb_inputs(rng):
        pd, v0 = rng.standard_normal((10, 3, 9 * (J - 1))), rng.standard_normal((10, 3))
        return VJPInputs([rng.standard_normal((2, 9 * (J - 1)))], fun=lambda f, x: f(v0, pd, x),
                         vjp=lambda v, x, g: v(pd, g))
    register_vjp(lbs.pose_blend, lbs.pose_blend_vjp, make_inputs=pb_inputs)

    def rig(rng, cls=lbs.LBSModel, N=40, **kw):
        T0 = np.stack([affine(rng) for _ in range(J)])
        T0[:, :3, :3] = T0[:, :3, :3] @ np.diag([1.1, 0.9, 1.3])  # non-uniform rest scale
        B = np.stack([affine(rng) for _ in range(J)])
        sj = np.stack([rng.choice(J, size=3, replace=False) for _ in range(N)])
        sw = rng.random((N, 3)) + 0.1
        sw /= sw.sum(axis=1, keepdims=True)
        return cls(rng.standard_normal((N, 3)), rng.integers(0, N, size=(30, 3)), parents, T0, B, sj, sw,
                   posedirs=0.1 * rng.standard_normal((N, 3, 9 * (J - 1))), scale=0.7,
                   offset=(0.1, -0.2, 0.3), root_parent=affine(rng, 1.5), **kw)

    def model_inputs(build, scale=0.4):
        def make(rng):
            m = build(rng)
            p = m.p_init + scale * rng.standard_normal((3, m.n_params))
            return VJPInputs([p], fun=lambda f, x: f(m, x), vjp=lambda v, x, g: v(m, x, g))
        return make
    register_vjp(lbs.LBSModel.vertices, lbs.LBSModel.vertices_vjp, make_inputs=model_inputs(rig))
    register_vjp(lbs.ExpressionLBSModel.vertices, lbs.ExpressionLBSModel.vertices_vjp, make_inputs=model_inputs(
        lambda rng: rig(rng, lbs.ExpressionLBSModel, exprdirs=0.1 * rng.standard_normal((40, 3, 4)))))
    register_vjp(VertexSubsetModel.vertices, VertexSubsetModel.vertices_vjp, make_inputs=model_inputs(
        lambda rng: VertexSubsetModel(rig(rng), rng.permutation(40)[:15])))

    # -- NJF
    register_vjp(njf.rigid_transform, njf.rigid_transform_vjp, make_inputs=lambda rng: VJPInputs(
        [rng.standard_normal((3, 7, 3)), np.vstack([np.zeros(3), 0.8 * rng.standard_normal((2, 3))]),
         rng.standard_normal((3, 3)), rng.standard_normal((3, 3))]))  # frame 0 at zero rotation

    def sphere(rng):
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=1)
        V = np.asarray(m.vertices) * (1 + 0.1 * rng.standard_normal((len(m.vertices), 1)))
        return V * np.array([1.0, 0.7, 1.3]) + np.array([0.3, -0.2, 0.5]), np.asarray(m.faces)

    def njf_model(rng):
        return njf.NJFModel(*sphere(rng))

    def handles_model(rng):
        from .njf_handles import HandleNJFModel

        return HandleNJFModel(njf_model(rng), n_handles=6)

    def field_inputs(build):
        def make(rng):
            m = build(rng)
            J_ = np.eye(3) + 0.2 * rng.standard_normal((2, m.n_blocks, 3, 3))
            return VJPInputs([J_], fun=lambda f, x: f(m, x), vjp=lambda v, x, g: v(m, x, g))
        return make
    register_vjp(njf.NJFModel.poisson_vertices, njf.NJFModel.poisson_vertices_vjp,
                 make_inputs=field_inputs(njf_model))
    register_vjp(njf.JacobianFieldModel.vertices, njf.JacobianFieldModel.vertices_vjp,
                 make_inputs=model_inputs(njf_model, 0.2), name="models.njf:NJFModel.vertices_vjp")
    from .njf_handles import HandleNJFModel
    register_vjp(HandleNJFModel.deformed, HandleNJFModel.deformed_vjp, make_inputs=field_inputs(handles_model))
    # the handle model poses in one fused product (its own vertices / vertices_vjp); the
    # composition of deformed and rigid_transform it replaces is checked against it in
    # tests/test_njf_handles.py
    register_vjp(HandleNJFModel.vertices, HandleNJFModel.vertices_vjp,
                 make_inputs=model_inputs(handles_model, 0.2))


_register_core()
_register_models()
