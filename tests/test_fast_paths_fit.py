"""Whole fits through the fast and the simple paths.

Per objective evaluation the candidate matching search and the exact full search agree to
1e-10 (the matches they share, and the correspondence objective on them); whole fits may differ
by what rounding does along a non-convex path, so the whole-fit test states a measured bound
(issue #13, restating issue #6's 1e-6). Dense and sparse skinning give the same evaluations to rounding
(tests/test_lbs.py), and the same fit for the first tens of L-BFGS iterations; over the full
300 their rounding differences grow (measured: 1e-13 after 40 iterations, 4e-6 after 150, 1e-4
after 150 + 150 and 2e-4 after 1000 + 1000 in the correspondence loss), so the whole default
fits agree to a looser tolerance only."""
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

    from md_classic.optim.optimize import SmoothOptions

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
