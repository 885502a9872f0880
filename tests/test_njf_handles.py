"""The handle-field NJF model: exact equivalence with full NJF, VJPs, weights, geometry."""
import numpy as np
import pytest
import trimesh

from md_classic.core.basis import cosine_basis, expand
from md_classic.models.njf import NJFModel
from md_classic.models.njf_handles import HandleNJFModel, farthest_point_sampling, handle_weights
from md_classic.testing import check_vjp


def _bumpy():
    m = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(3)
    V = np.asarray(m.vertices) * (1 + 0.1 * rng.standard_normal((len(m.vertices), 1)))
    return V * np.array([1.0, 0.6, 1.4]) + np.array([0.2, -0.1, 0.4]), np.asarray(m.faces)


@pytest.fixture(scope="module")
def models():
    V, F = _bumpy()
    njf = NJFModel(V, F)
    return njf, HandleNJFModel(njf, n_handles=24)


def test_weights_are_a_sparse_partition_of_unity(models):
    _, h = models
    W = h.W
    assert W.shape == (len(h.faces), 24)
    assert np.allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    assert W.min() >= 0.0
    assert W.nnz <= 3 * 4 * W.shape[0]  # k = 4 handles per vertex, 3 vertices per face
    assert len(set(h.centres.tolist())) == 24


def test_identity_handles_reproduce_the_rest_mesh(models):
    _, h = models
    V = h.vertices(h.p_init[None])
    assert np.abs(V[0] - h.rest_vertices).max() < 1e-12


def test_equals_full_njf_on_the_spanned_parameters(models):
    njf, h = models
    rng = np.random.default_rng(0)
    P = h.p_init + 0.1 * rng.standard_normal((3, h.n_params))
    full = h.full_params(P)
    assert full.shape == (3, njf.n_params)
    assert np.abs(h.vertices(P) - njf.vertices(full)).max() < 1e-10
    # the Jacobian of face i is the weighted mix of the handle Jacobians
    Hs = P[:, :9 * 24].reshape(3, 24, 9)
    Jf = full[:, :9 * len(h.faces)].reshape(3, -1, 9)
    i = 17
    w = h.W[i].toarray().ravel()
    assert np.allclose(Jf[:, i], np.einsum("b,lbk->lk", w, Hs))


def test_vertices_vjp_matches_finite_differences(models):
    _, h = models
    rng = np.random.default_rng(1)
    P = h.p_init + 0.1 * rng.standard_normal((2, h.n_params))
    assert check_vjp(h.vertices, h.vertices_vjp, [P]) < 1e-6


def test_full_deviation_commutes_with_the_basis(models):
    njf, h = models
    rng = np.random.default_rng(2)
    B = cosine_basis(6, 3, 0)
    C = 0.05 * rng.standard_normal((3, h.n_params))
    lhs = h.full_params(expand(B, C, h.p_init))
    rhs = expand(B, h.full_deviation(C), njf.p_init)
    assert np.abs(lhs - rhs).max() < 1e-12


def test_weights_follow_the_surface_not_euclidean_distance():
    # Two parallel plates joined at one end (a U shape): a handle on one plate must not
    # reach the other plate across the narrow gap, however close it is in space.
    plate = trimesh.creation.box(extents=(2.0, 0.05, 0.6))
    m = trimesh.util.concatenate([plate.copy().apply_translation((0, 0.1, 0)),
                                  plate.copy().apply_translation((0, -0.1, 0)),
                                  trimesh.creation.box(extents=(0.05, 0.25, 0.6)).apply_translation((1.0, 0, 0))])
    m = m.subdivide_to_size(0.05)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    njf_mesh = trimesh.Trimesh(V, F, process=True)
    njf_mesh.merge_vertices()
    V, F = np.asarray(njf_mesh.vertices), np.asarray(njf_mesh.faces)
    W, centres = handle_weights(V, F, 16)
    cent = V[F].mean(axis=1)
    # a handle centred on the top plate's far end, away from the joint
    top = np.flatnonzero((V[centres, 1] > 0.05) & (V[centres, 0] < -0.5))
    assert len(top), "farthest-point sampling put no handle on the top plate's far end"
    col = W[:, top[0]].toarray().ravel()
    far_bottom = (cent[:, 1] < -0.05) & (cent[:, 0] < -0.5)
    assert col[far_bottom].max() < 0.05 * col.max()


def test_farthest_point_sampling_spreads_points():
    rng = np.random.default_rng(4)
    pts = rng.uniform(size=(2000, 3))
    idx = farthest_point_sampling(pts, 20)
    d = np.linalg.norm(pts[idx][:, None] - pts[idx][None], axis=-1) + np.eye(20) * 9
    assert len(set(idx.tolist())) == 20 and d.min() > 0.1


def test_fused_posing_equals_the_composition_it_replaces(models):
    # vertices() poses with one product [Z | rest | 1] A; the base class composes the Poisson
    # part (deformed) and rigid_transform. Same numbers to rounding, forward and VJP, with
    # rotations, translations and centres away from zero.
    from md_classic.models.njf import JacobianFieldModel

    _, h = models
    rng = np.random.default_rng(5)
    P = h.p_init + 0.3 * rng.standard_normal((4, h.n_params))
    g = rng.standard_normal((4, len(h.rest_vertices), 3))
    fused, composed = h.vertices(P), JacobianFieldModel.vertices(h, P)
    # [N, L, 3] in memory (the LBS output's layout, read by the objective's helpers as it is)
    assert fused.transpose(1, 0, 2).flags.c_contiguous and fused.shape == composed.shape
    assert np.abs(fused - composed).max() < 1e-12 * np.abs(composed).max()
    g_fused, g_composed = h.vertices_vjp(P, g), JacobianFieldModel.vertices_vjp(h, P, g)
    assert np.abs(g_fused - g_composed).max() < 1e-12 * np.abs(g_composed).max()


def test_float32_posing_agrees_with_float64(models):
    """The fit poses the handle model in float32 (``posing_dtype``, set by the fit:
    FIT_POSING_DTYPE): vertices and VJP agree with float64 to float32 rounding, and the VJP
    comes back float64. Whole fits: over 30 benchmark NJF fits (creature, tube, bunny x 5
    variants x drift seeds 0-1) the errors were 0.999x float64's (geometric mean)."""
    _, h = models
    rng = np.random.default_rng(6)
    P = h.p_init + 0.3 * rng.standard_normal((4, h.n_params))
    g = rng.standard_normal((4, len(h.rest_vertices), 3))
    v64, g64 = h.vertices(P), h.vertices_vjp(P, g)
    try:
        h.posing_dtype = np.float32
        v32, g32 = h.vertices(P), h.vertices_vjp(P, g)
    finally:
        h.posing_dtype = np.float64
    assert v32.dtype == np.float32 and g32.dtype == np.float64
    assert np.abs(v32 - v64).max() < 1e-5 * np.abs(v64).max()
    assert np.abs(g32 - g64).max() < 1e-4 * np.abs(g64).max()
    np.testing.assert_array_equal(h.vertices(P), v64)  # switched back: the float64 numbers again


def test_the_fit_poses_handle_fields_in_float32(monkeypatch):
    import md_classic.models.njf_handles as nh
    from md_classic.datasets.synthetic import make_case
    from md_classic.optim.optimize import SmoothOptions
    from md_classic.pipeline.fit import FIT_POSING_DTYPE, fit

    seen = []
    orig = nh.HandleNJFModel.vertices_vjp

    def spy(self, params, g):
        seen.append(self.posing_dtype)
        return orig(self, params, g)

    monkeypatch.setattr(nh.HandleNJFModel, "vertices_vjp", spy)
    c = make_case(n_frames=4, feature_size=(24, 32), n_channels=8, supersample=2)
    fit((c.vertices, c.faces), c.camera, c.features, progress=False,
        smooth_options=SmoothOptions(schedule=(("huber", 3),)))
    assert seen and all(d == FIT_POSING_DTYPE == np.float32 for d in seen)
