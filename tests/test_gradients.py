"""The objectives' gradients against float64 central differences, through the one shared checker.

The core's and the models' VJPs are checked one by one through the registry
(md_classic/models/vjp.py, tests/test_vjp_registry.py). Face buffers are held fixed (the hard
rasteriser differentiates barycentrics only).
"""
import numpy as np
import pytest

from helpers import OffsetModel, front_camera, icosphere
from md_classic.core import basis, losses
from md_classic.objectives import ReferenceObjective, unit_features
from md_classic.core.reproject import reproject_reference
from md_classic.testing import check_vjp

TOL = 1e-5
rng = np.random.default_rng(42)


def test_fused_depth_loss_equals_the_two_calls():
    z = rng.uniform(1, 3, (4, 11))
    ref = z[1].mean() - z[1]  # frame 1 in the reference pose: every residual on the kink
    for zz in (z, np.asarray(z.T.copy()).T):  # contiguous and transposed layouts
        v, g = losses.depth_loss_and_vjp(zz, ref, 0.01, 2.0)
        assert v == losses.depth_loss(zz, ref, 0.01)
        np.testing.assert_array_equal(g, losses.depth_loss_vjp(zz, ref, 0.01, 2.0))


def test_view_depth_on_every_layout():
    from md_classic.objectives import depth_gradient_vertices, view_depth

    cam = front_camera()
    base = rng.standard_normal((9, 4, 3))  # [N, L, 3] memory, the LBS output's layout
    for V in (base.transpose(1, 0, 2), np.ascontiguousarray(base.transpose(1, 0, 2))):
        np.testing.assert_allclose(view_depth(V, cam), V @ cam.R[2] + cam.t[2], rtol=1e-14, atol=1e-14)
        gz = rng.standard_normal(V.shape[:2])
        gV = depth_gradient_vertices(gz, cam, V)
        assert gV.strides == V.strides  # laid out as V, so the model's VJP needs no copy
        np.testing.assert_array_equal(gV, gz[..., None] * cam.R[2])
        err = check_vjp(lambda x: view_depth(x, cam), lambda x, g: depth_gradient_vertices(g, cam, x), [V])
        assert err < TOL


def test_temporal_basis_pins_the_reference_frame():
    B = basis.cosine_basis(8, 4, reference_frame=2)
    p0 = rng.standard_normal(5)
    c = rng.standard_normal((4, 5))
    assert np.allclose(basis.expand(B, c, p0)[2], p0)  # reference frame pinned


def _scene(L=3, A=8):
    V, F = icosphere(2)
    cam_video = front_camera((48, 64))
    cam = cam_video.scaled((12, 16))
    feats = rng.standard_normal((L, A, 12, 16)).astype(np.float32)
    ref = unit_features(feats[0]).reshape(12, 16, A)
    R = reproject_reference(V, F, ref, cam_video)
    model = OffsetModel(V, F)
    return ReferenceObjective(model, cam, feats, R), model


def test_objective_with_frozen_face_ids():
    obj, model = _scene()
    p = np.tile(model.p_init, (3, 1)) + 0.01 * rng.standard_normal((3, model.n_params))
    casts = obj.cast(p)
    f = lambda x: np.array(obj.value_and_grad(x, casts=casts, grad=False)[0])
    vjp = lambda x, g: obj.value_and_grad(x, casts=casts)[1] * g
    assert check_vjp(f, vjp, [p]) < TOL


def test_objective_window_gradient_is_zero_outside_window():
    obj, model = _scene(L=4)
    p = np.tile(model.p_init, (4, 1)) + 0.01 * rng.standard_normal((4, model.n_params))
    win = np.arange(1, 3)
    casts = obj.cast(p, win)
    f = lambda x: np.array(obj.value_and_grad(x, casts=casts, frames=win, grad=False)[0])
    vjp = lambda x, g: obj.value_and_grad(x, casts=casts, frames=win)[1] * g
    assert check_vjp(f, vjp, [p]) < TOL
    g = obj.value_and_grad(p, casts=casts, frames=win)[1]
    assert np.all(g[[0, 3]] == 0) and np.any(g[1] != 0)


def test_objective_mse_render_loss_gradient_and_simple_path():
    """The RGB baseline's MSE render loss: VJP, and equality with render-then-compare."""
    from helpers import render_simple

    V, F = icosphere(2)
    cam_video = front_camera((48, 64))
    cam = cam_video.scaled((12, 16))
    L, A = 3, 3
    feats = rng.uniform(0, 1, (L, A, 12, 16))
    ref = feats[0].reshape(A, -1).T.reshape(12, 16, A)
    R = reproject_reference(V, F, ref, cam_video)
    model = OffsetModel(V, F)
    # L1 regularisers are checked on their own above; their kinks at 0 make an FD check of the
    # sum flaky, so this test isolates the render term
    obj = ReferenceObjective(model, cam, feats, R, render_loss="mse",
                             weights=losses.LossWeights(depth=0.0, smooth=0.0, fidelity=0.0))
    p = np.tile(model.p_init, (L, 1)) + 0.01 * rng.standard_normal((L, model.n_params))
    casts = obj.cast(p)
    f = lambda x: np.array(obj.value_and_grad(x, casts=casts, grad=False)[0])
    assert check_vjp(f, lambda x, g: obj.value_and_grad(x, casts=casts)[1] * g, [p]) < TOL
    Vs = model.vertices(p)
    total = 0.0
    for l in range(L):
        img, _ = render_simple(R, F, Vs[l], cam)
        total += np.sum((img - feats[l].reshape(A, -1).T.reshape(12, 16, A)) ** 2) / A
    assert abs(5.0 * total / (L * 12 * 16) - obj.value(p)[1]["render"]) < 1e-5 * obj.value(p)[1]["render"]
