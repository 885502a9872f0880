"""End-to-end fits on small generated cases."""
import numpy as np
import pytest

from md_classic.datasets.demo import motion_errors
from md_classic.pipeline.fit import fit
from md_classic.objectives import ReferenceObjective, unit_features
from md_classic.models.njf import NJFModel
from md_classic.optim.optimize import OptimizeOptions, curriculum_windows
from md_classic.core.reproject import reproject_reference
from md_classic.datasets.synthetic import make_case


@pytest.fixture(scope="module")
def case():
    return make_case(n_frames=16, feature_size=(44, 80), n_channels=16, noise=0.0, mesh_resolution=(16, 24))


def test_reference_frame_render_matches_features(case):
    """At p_init the rendered reference frame matches noise-free features (cos > 0.95)."""
    h, w = case.feature_size
    A = case.features.shape[1]
    ref = unit_features(case.features[0]).reshape(h, w, A)
    R = reproject_reference(case.vertices, case.faces, ref, case.camera)
    model = NJFModel(case.vertices, case.faces)
    obj = ReferenceObjective(model, case.camera.scaled((h, w)), case.features, R)
    err = obj.fit_error(np.tile(model.p_init, (len(case.features), 1)))
    assert 1 - err[0] > 0.95
    assert err[-1] > err[0]  # the static mesh does not explain the moved frames


def test_default_correspondence_fit_recovers_motion(case):
    r = fit((case.vertices, case.faces), case.camera, case.features, progress=False)
    assert r.extra["objective"] == "correspondence"
    e = motion_errors(r.vertices.astype(np.float64), case.gt_frames)
    assert e["ratio"] < 0.5, e
    assert np.abs(r.vertices[0] - case.vertices).max() < 1e-5
    assert set(r.terms) == {"render", "depth", "smooth", "fidelity", "jacobian"}  # exact reference terms
    assert "matches" in r.extra["correspondence_terms"]


def test_fit_recovers_motion(case):
    r = fit((case.vertices, case.faces), case.camera, case.features, progress=False, objective="reference",
            options=OptimizeOptions(n_stages=2, max_recasts=4))
    e = motion_errors(r.vertices.astype(np.float64), case.gt_frames)
    assert e["ratio"] < 0.5, e
    assert r.vertices.shape == case.gt_frames.shape and r.vertices.dtype == np.float32
    # the reference frame is pinned to the input mesh
    assert np.abs(r.vertices[0] - case.vertices).max() < 1e-5
    # the reported loss is the exact objective, lower than at the start, and matches a re-evaluation
    assert r.history[0]["loss"] > r.loss
    assert r.loss == min(h["loss"] for h in r.history)
    assert set(r.terms) == {"render", "depth", "smooth", "fidelity", "jacobian"}
    assert np.all(r.fit_error[1:] < 0.2)


def test_curriculum_windows_grow_from_reference():
    w = curriculum_windows(8, 3, 3)
    assert all(3 in x for x in w)
    assert len(w[-1]) == 8 and list(w[-1]) == list(range(8))
    assert all(len(a) <= len(b) for a, b in zip(w, w[1:]))
    assert w[0][0] == 3 and len(w[0]) > 1  # forward first, as the torch code grows its window


def test_interrupt_keeps_best(case, monkeypatch):
    """Ctrl-C during the optimisation returns the best result found so far."""
    import md_classic.optim.optimize as opt

    calls = {"n": 0}
    real = opt.minimize

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(opt, "minimize", flaky)
    r = fit((case.vertices, case.faces), case.camera, case.features, progress=False, objective="reference",
            options=OptimizeOptions(n_stages=2, max_recasts=4))
    assert r.interrupted and "interrupted" in r.message
    assert r.loss < r.history[0]["loss"]  # the two finished solves were kept


def test_interrupt_keeps_best_in_correspondence_fit(case, monkeypatch):
    """Ctrl-C inside the smooth L-BFGS returns the best point evaluated so far."""
    from helpers import interrupt_smooth_fit_after

    interrupt_smooth_fit_after(monkeypatch, 25)
    r = fit((case.vertices, case.faces), case.camera, case.features, progress=False)
    assert r.interrupted and "interrupted" in r.message
    assert np.isfinite(r.extra["correspondence_loss"]) and np.isfinite(r.loss)
    assert np.abs(r.vertices - case.vertices).max() > 1e-4  # moved from the start


def test_blas_threads_are_limited_inside_the_smooth_fit_and_restored():
    from md_classic.optim import optimize
    from md_classic._blas_threads import blas_thread_counts

    before = blas_thread_counts()
    seen = []

    class Probe:  # a 1-parameter quadratic that records the pools' sizes when evaluated
        model = type("M", (), {"p_init": np.zeros(1)})()
        n_evaluations = 0

        def value_and_grad(self, params, *, frames=None, casts=None, robust=None, grad=True):
            assert robust == "huber"  # the stage's penalty, passed per call
            seen.append(blas_thread_counts())
            v = float(np.sum((params - 1.0) ** 2))
            return v, 2 * (params - 1.0), {"q": v}

    r = optimize.minimize_smooth(Probe(), np.ones((3, 1)), optimize.SmoothOptions(schedule=(("huber", 5),)),
                                 progress=False)
    assert abs(r.params[0, 0] - 1.0) < 1e-6
    assert seen and all(all(k <= optimize.SMOOTH_BLAS_THREADS for k in c) for c in seen)
    assert blas_thread_counts() == before


def test_auto_backend_choice(monkeypatch):
    import sys as _sys

    from md_classic.config import resolve_backend

    monkeypatch.delitem(_sys.modules, "open3d", raising=False)
    assert resolve_backend("auto", "correspondence") == "embreex"  # few casts: skip open3d's import
    assert resolve_backend("auto", "reference") == "open3d"  # re-casts: open3d's faster casts
    assert resolve_backend("auto", "correspondence+render") == "open3d"
    assert resolve_backend("open3d", "correspondence") == "open3d"
    monkeypatch.setitem(_sys.modules, "open3d", object())  # already paid for: use it
    assert resolve_backend("auto", "correspondence") == "open3d"
