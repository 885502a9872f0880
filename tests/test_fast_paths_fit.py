"""Whole fits through the fast and the simple paths.

Per objective evaluation the candidate matching search and the exact full search agree to
1e-10 (the matches they share, and the correspondence objective on them); whole fits may differ
by what rounding does along a non-convex path, so the whole-fit test states a measured bound
(issue #13, restating issue #6's 1e-6). Dense and sparse skinning give the same evaluations to rounding
(tests/test_lbs.py), and the same fit for the first tens of L-BFGS iterations; over the full
300 their rounding differences grow (measured: 1e-13 after 40 iterations, 4e-6 after 150, 1e-4
after 150 + 150 and 2e-4 after 1000 + 1000 in the correspondence loss), so the whole default
fits agree to a looser tolerance only.

The fit runs an LBS rig's dense skinning products in float32 (``FIT_POSING_DTYPE``); the
comparisons of dense and sparse skinning run them in float64, where the two are the same
algebra, and the float32 path is compared with the float64 one: per evaluation to float32
rounding, whole fits to the bound measured below."""
import numpy as np
import pytest

from md_classic.pipeline.fit import fit
from md_classic.datasets.synthetic_rigs import make_rig_case, write_rig_glb


@pytest.fixture(scope="module")
def rig_case(tmp_path_factory):
    d = tmp_path_factory.mktemp("rig")
    c = make_rig_case("humanoid", "walk", n_frames=8, feature_size=(44, 80), n_channels=16, noise=0.02,
                      supersample=4)
    write_rig_glb(d / "rig.glb", c.rig)
    return c, d / "rig.glb"


def _fit(c, path, **kw):
    return fit(path, c.camera, c.features, model="skin", progress=False, **kw)


def test_dense_and_sparse_skinning_fits_agree(rig_case, monkeypatch):
    import md_classic.models.lbs as lbs_mod
    import md_classic.pipeline.fit as fit_mod

    from md_classic.optim.optimize import SmoothOptions

    monkeypatch.setattr(fit_mod, "FIT_POSING_DTYPE", np.float64)
    c, path = rig_case
    short = SmoothOptions(schedule=(("huber", 40),))
    dense, dense_short = _fit(c, path), _fit(c, path, smooth_options=short)
    monkeypatch.setattr(lbs_mod, "DENSE_SKIN_ENTRIES", 0)  # the sparse product
    sparse, sparse_short = _fit(c, path), _fit(c, path, smooth_options=short)
    assert dense_short.n_evaluations > 30
    assert sparse_short.extra["correspondence_loss"] == pytest.approx(
        dense_short.extra["correspondence_loss"], rel=1e-10)
    np.testing.assert_allclose(sparse_short.vertices, dense_short.vertices, atol=1e-6)
    assert sparse.extra["correspondence_loss"] == pytest.approx(dense.extra["correspondence_loss"], rel=1e-3)
    assert sparse.loss == pytest.approx(dense.loss, rel=1e-2)


def test_float32_skinning_agrees_with_float64(rig_case, monkeypatch):
    """The fit's float32 skinning products against float64: the objective and its gradient at
    the same parameters to float32 rounding; whole fits to a bound (measured on this case at
    commit time: correspondence loss 4e-4 relative after 40 iterations and 1.2e-4 after the
    default 300, exact loss 1.6e-3 / 3.7e-3, vertices 0.2% of the mesh diagonal; the same at
    one and two BLAS threads). Over 50 benchmark fits the errors were 1.009 of float64's
    (geometric mean; docs/issue14_realistic_features.md)."""
    import md_classic.pipeline.fit as fit_mod
    from md_classic.objectives import CorrespondenceObjective
    from md_classic.optim.optimize import SmoothOptions
    from md_classic.pipeline.fit import setup

    c, path = rig_case
    prob = setup(path, c.camera, c.features, model="skin", progress=False)
    model = prob.built.model
    assert model.posing_dtype == np.float32  # what the fit runs
    obj = CorrespondenceObjective(model, prob.camera, prob.matches, prob.config.weights.loss_weights(True))
    rng = np.random.default_rng(1)
    p = np.tile(model.p_init, (c.features.shape[0], 1)) + 0.05 * rng.standard_normal(
        (c.features.shape[0], model.p_init.shape[0]))
    v32, g32, _ = obj.value_and_grad(p)
    assert model.vertices(p).dtype == np.float32 and g32.dtype == np.float64
    model.posing_dtype = np.float64
    v64, g64, _ = obj.value_and_grad(p)
    assert model.vertices(p).dtype == np.float64
    assert v32 == pytest.approx(v64, rel=1e-5)
    np.testing.assert_allclose(g32, g64, rtol=1e-3, atol=1e-4 * np.abs(g64).max())

    short = SmoothOptions(schedule=(("huber", 40),))
    f32, f32_short = _fit(c, path), _fit(c, path, smooth_options=short)
    monkeypatch.setattr(fit_mod, "FIT_POSING_DTYPE", np.float64)
    f64, f64_short = _fit(c, path), _fit(c, path, smooth_options=short)
    diag = float(np.linalg.norm(np.ptp(f64.vertices[0], axis=0)))
    for a, b in ((f32_short, f64_short), (f32, f64)):
        assert a.extra["correspondence_loss"] == pytest.approx(b.extra["correspondence_loss"], rel=5e-3)
        assert a.loss == pytest.approx(b.loss, rel=2e-2)
        assert np.abs(a.vertices - b.vertices).max() < 0.01 * diag


def test_candidate_and_exact_matching_agree_per_evaluation(rig_case):
    """The candidate search's matches are the exact search's (up to rare near-ties, which a
    rounding difference can flip) and the correspondence objective on the shared matches is
    the same to 1e-10 at any parameters."""
    from md_classic.matching.correspond import Matches
    from md_classic.pipeline.fit import setup
    from md_classic.objectives import CorrespondenceObjective

    c, path = rig_case
    fast = setup(path, c.camera, c.features, model="skin", progress=False)
    exact = setup(path, c.camera, c.features, model="skin", progress=False, match_search="exact")
    a, b = fast.matches, exact.matches
    np.testing.assert_array_equal(a.vertices, b.vertices)
    same = np.all(np.abs(a.uv - b.uv) <= 1e-10, axis=-1) & ((a.weight > 0) == (b.weight > 0))
    assert same.mean() > 0.98
    np.testing.assert_allclose(a.weight[same], b.weight[same], rtol=1e-10, atol=1e-14)
    model = fast.built.model
    rng = np.random.default_rng(0)
    for _ in range(3):
        params = np.tile(model.p_init, (c.features.shape[0], 1)) + 0.02 * rng.standard_normal(
            (c.features.shape[0], model.p_init.shape[0]))
        vals = []
        for m in (a, b):
            shared = Matches(m.vertices, m.uv, np.where(same, m.weight, 0.0), m.cos, m.fb_error, m.reference_uv)
            obj = CorrespondenceObjective(model, fast.camera, shared, fast.config.weights.loss_weights(True))
            vals.append(obj.value_and_grad(params)[:2])
        assert vals[0][0] == pytest.approx(vals[1][0], rel=1e-10)
        np.testing.assert_allclose(vals[0][1], vals[1][1], rtol=1e-10, atol=1e-12 * np.abs(vals[1][1]).max())


# Whole default fits, candidate vs exact search, relative difference of the final exact loss
# (and of the correspondence loss): measured 0 (bit-identical) at OPENBLAS_NUM_THREADS=1, 2,
# 3, 4 and 8 on the 2-core machine of 2026-12-20; 1.9e-3 (0.0732069 vs 0.0730668) reported on
# a fresh clone elsewhere (issue #13), where rounding flipped a near-tie along the path. The
# bound is 5x the largest difference seen.
WHOLE_FIT_RTOL = 1e-2


def test_candidate_and_exact_matching_fits_end_at_the_same_loss(rig_case):
    c, path = rig_case
    fast = _fit(c, path)
    exact = _fit(c, path, match_search="exact")
    assert exact.loss == pytest.approx(fast.loss, rel=WHOLE_FIT_RTOL)
    assert exact.extra["correspondence_loss"] == pytest.approx(fast.extra["correspondence_loss"],
                                                               rel=WHOLE_FIT_RTOL)
