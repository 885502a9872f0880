"""md_classic's objective and analytic gradient against the torch autograd re-implementation.

Same inputs (a small synthetic case, NJF, float64, a random point near p_init), the same face
ids frozen from one md_classic cast; md_classic.reference.torch_objective shares none of
md_classic's VJPs. Skipped without torch.
"""
import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch not installed (validation extra): "
                                            "pip install torch==2.13.0")

from md_classic.models.njf import NJFModel  # noqa: E402
from md_classic.objectives import ReferenceObjective, unit_features  # noqa: E402
from md_classic.core.raycast import ray_barycentrics  # noqa: E402
from md_classic.reference.torch_objective import TorchObjective, rotvec_to_matrix  # noqa: E402
from md_classic.core.reproject import reproject_reference  # noqa: E402
from md_classic.core.rotation import axis_angle_to_matrix  # noqa: E402
from md_classic.datasets.synthetic import make_case  # noqa: E402

VALUE_RTOL = 1e-6
GRAD_RTOL = 1e-5
TERMS = ("render", "depth", "smooth", "fidelity", "jacobian")


def _build(case):
    L, A, h, w = case.features.shape
    model = NJFModel(case.vertices, case.faces)
    ref = reproject_reference(case.vertices, case.faces,
                              unit_features(case.features[0]).reshape(h, w, A), case.camera)
    return ReferenceObjective(model, case.camera.scaled((h, w)), case.features, ref)


@pytest.fixture(scope="module")
def setup():
    case = make_case(n_frames=4, feature_size=(22, 40), n_channels=16, supersample=4,
                     mesh_resolution=(12, 16))
    stock = obj = _build(case)
    model = obj.model
    rng = np.random.default_rng(7)
    L = obj.n_frames
    p = np.tile(model.p_init, (L, 1)) + 0.01 * rng.standard_normal((L, model.n_params))
    p[:, -9:] += 0.05 * rng.standard_normal((L, 9))  # rotation, translation, centre
    return obj, stock, TorchObjective.from_objective(obj), p


def _rel(a, b):
    return abs(a - b) / max(abs(b), 1e-300)


def _grad_rel(g, ref):
    return np.abs(g - ref).max() / np.abs(ref).max()


def test_njf_pose_matches(setup):
    obj, _, tobj, p = setup
    V = tobj.pose(torch.tensor(p)).numpy()
    ref = obj.model.vertices(p)
    assert np.abs(V - ref).max() < 1e-12 * np.abs(ref).max()


def test_rotation_matches_and_is_differentiable_at_zero():
    rng = np.random.default_rng(1)
    r = np.concatenate([np.zeros((1, 3)), 1e-5 * rng.standard_normal((3, 3)),
                        0.02 * rng.standard_normal((3, 3)), 2.0 * rng.standard_normal((5, 3))])
    R = rotvec_to_matrix(torch.tensor(r)).numpy()
    assert np.abs(R - axis_angle_to_matrix(r)).max() < 1e-13
    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    rotvec_to_matrix(x)[0, 1].backward()
    assert torch.isfinite(x.grad).all() and abs(float(x.grad[2]) + 1.0) < 1e-12  # dR01/dr_z = -1


def test_perspective_barycentrics_equal_ray_barycentrics(setup):
    obj, _, tobj, p = setup
    V = obj.model.vertices(p[:1])[0]
    cast = obj.cast_frame(V, 0)
    lam_np = ray_barycentrics(obj.origin, obj.dirs[cast.pixels], V[cast.tri])
    lam_t = tobj.barycentrics(torch.tensor(V), torch.as_tensor(cast.tri),
                              torch.as_tensor(cast.pixels)).numpy()
    assert np.abs(lam_t - lam_np).max() < 1e-10


@pytest.mark.parametrize("full_image", [True, False], ids=["full-image", "foreground"])
@pytest.mark.parametrize("window", [None, (1, 3)], ids=["all-frames", "window"])
def test_values_match_per_term(setup, window, full_image):
    obj, _, tobj, p = setup
    tobj.full_image = full_image
    frames = None if window is None else np.arange(*window)
    casts = obj.cast(p, frames)
    v, _, terms = obj.value_and_grad(p, casts=casts, frames=frames, grad=False)
    tv, _, tterms = tobj.value_and_grad(p, casts=casts, frames=frames, grad=False)
    assert set(terms) == set(tterms) == set(TERMS)
    for k in TERMS:
        assert _rel(tterms[k], terms[k]) < VALUE_RTOL, k
    assert _rel(tv, v) < VALUE_RTOL


def test_stock_objective_matches_at_value_tolerance(setup):
    _, stock, tobj, p = setup
    tobj.full_image = True
    v, terms = stock.value(p)
    tv, tterms = tobj.value(p)  # both cast at p themselves
    assert _rel(tterms["render"], terms["render"]) < VALUE_RTOL
    assert _rel(tv, v) < VALUE_RTOL
    for k in ("depth", "smooth", "fidelity", "jacobian"):
        assert _rel(tterms[k], terms[k]) < VALUE_RTOL, k


@pytest.mark.parametrize("term", TERMS + ("total",))
@pytest.mark.parametrize("window", [None, (1, 3)], ids=["all-frames", "window"])
def test_gradients_match_per_term(setup, window, term):
    obj, _, tobj, p = setup
    tobj.full_image = False
    frames = None if window is None else np.arange(*window)
    casts = obj.cast(p, frames)
    w0, tw0 = obj.weights, tobj.weights
    if term != "total":
        only = dataclasses.replace(w0, **{t: (getattr(w0, t) if t == term else 0.0) for t in TERMS})
        obj.weights = tobj.weights = only
    try:
        _, g, _ = obj.value_and_grad(p, casts=casts, frames=frames)
        _, tg, _ = tobj.value_and_grad(p, casts=casts, frames=frames)
    finally:
        obj.weights, tobj.weights = w0, tw0
    assert np.abs(g).max() > 0
    assert _grad_rel(tg, g) < GRAD_RTOL
    if window is not None:
        outside = np.setdiff1d(np.arange(obj.n_frames), frames)
        assert np.all(tg[outside] == 0)


def _random_rig(rng, N=30, J=6, posedirs=True):
    from md_classic.models.lbs import LBSModel

    parents = np.array([3, 0, 0, -1, 3, 4])  # root 3, not in topological order
    V = rng.standard_normal((N, 3))
    F = rng.integers(0, N, size=(20, 3))

    def affine(s=1.0):
        A = np.eye(4)
        A[:3, :3] = s * axis_angle_to_matrix(rng.standard_normal(3))
        A[:3, 3] = rng.standard_normal(3)
        return A

    T0 = np.stack([affine() for _ in range(J)])
    T0[:, :3, :3] = T0[:, :3, :3] @ np.diag([1.1, 0.9, 1.2])
    B = np.stack([affine() for _ in range(J)])
    sj = np.stack([rng.choice(J, size=3, replace=False) for _ in range(N)])
    sw = rng.random((N, 3)) + 0.1
    sw /= sw.sum(axis=1, keepdims=True)
    pd = 0.1 * rng.standard_normal((N, 3, 9 * (J - 1))) if posedirs else None
    return LBSModel(V, F, parents, T0, B, sj, sw, posedirs=pd, scale=0.7, offset=(0.1, -0.2, 0.3),
                    root_parent=affine(1.3))


@pytest.mark.parametrize("posedirs", [False, True], ids=["plain", "pose-blend"])
def test_lbs_pose_and_vjp_match(posedirs):
    pytest.importorskip("md_classic.models.lbs", reason="md_classic.models.lbs not available")
    from md_classic.reference.torch_objective import pose_function

    rng = np.random.default_rng(3)
    model = _random_rig(rng, posedirs=posedirs)
    pose = pose_function(model)
    p = 0.4 * rng.standard_normal((3, model.n_params))
    pt = torch.tensor(p, requires_grad=True)
    V = pose(pt)
    ref = model.vertices(p)
    assert np.abs(V.detach().numpy() - ref).max() < 1e-12 * np.abs(ref).max()
    g = rng.standard_normal(ref.shape)
    (V * torch.tensor(g)).sum().backward()
    ref_g = model.vertices_vjp(p, g)
    assert _grad_rel(pt.grad.numpy(), ref_g) < 1e-10
