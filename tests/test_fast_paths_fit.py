"""Whole fits through the fast and the simple paths.

The candidate matching search ends at the same final loss as the exact full search (issue #6:
to 1e-6 relative). Dense and sparse skinning give the same evaluations to rounding
(tests/test_lbs.py), and the same fit for the first tens of L-BFGS iterations; over the full
300 their rounding differences grow (measured: 1e-13 after 40 iterations, 4e-6 after 150, 1e-4
after 150 + 150 and 2e-4 after 1000 + 1000 in the correspondence loss), so the whole default
fits agree to a looser tolerance only."""
import numpy as np
import pytest

from md_classic.fit import fit
from md_classic.synthetic_rigs import make_rig_case, write_rig_glb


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

    from md_classic.optimize import SmoothOptions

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


def test_candidate_and_exact_matching_fits_end_at_the_same_loss(rig_case):
    c, path = rig_case
    fast = _fit(c, path)
    exact = _fit(c, path, match_search="exact")
    assert exact.loss == pytest.approx(fast.loss, rel=1e-6)
    assert exact.extra["correspondence_loss"] == pytest.approx(fast.extra["correspondence_loss"], rel=1e-6)
