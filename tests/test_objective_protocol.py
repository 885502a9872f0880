"""The one objective protocol (md_classic.objectives.protocol.Objective): keyword-only arguments, the
robust penalty passed per call, and drivers that leave the objective unchanged."""
import numpy as np
import pytest

from md_classic.core.basis import cosine_basis
from md_classic.matching.correspond import UnitFrames, match_vertices
from md_classic.models.njf import NJFModel
from md_classic.objectives import (CastingObjective, CorrespondenceObjective, Objective, ReferenceObjective,
                                             RefinementObjective, unit_features)
from md_classic.optim.optimize import OptimizeOptions, SmoothOptions, minimize_frozen, minimize_smooth
from md_classic.core.reproject import reproject_reference
from md_classic.datasets.synthetic import make_case


@pytest.fixture(scope="module")
def objectives():
    c = make_case(n_frames=4, feature_size=(22, 40), n_channels=16, noise=0.0, mesh_resolution=(8, 12))
    L, A, h, w = c.features.shape
    ref = reproject_reference(c.vertices, c.faces, unit_features(c.features[0]).reshape(h, w, A), c.camera,
                              backend="embreex")
    cam = c.camera.scaled((h, w))
    m = match_vertices(c.vertices, ref.visible_vertices, cam, UnitFrames(c.features), 0)
    model = NJFModel(c.vertices, c.faces)
    corr = CorrespondenceObjective(model, cam, m)  # default penalty: huber
    refo = ReferenceObjective(model, cam, c.features, ref, backend="embreex")
    P = model.p_init[None] + 0.02 * np.random.default_rng(0).standard_normal((L, model.n_params))
    return dict(corr=corr, ref=refo, model=model, cam=cam, matches=m, P=P)


def test_every_objective_implements_the_protocol(objectives):
    corr, ref = objectives["corr"], objectives["ref"]
    refine = RefinementObjective(ref, corr)
    for obj in (corr, ref, refine):
        assert isinstance(obj, Objective)
    assert isinstance(ref, CastingObjective) and isinstance(refine, CastingObjective)
    assert not isinstance(corr, CastingObjective)  # smooth: nothing to cast


def test_arguments_after_params_are_keyword_only(objectives):
    corr, ref, P = objectives["corr"], objectives["ref"], objectives["P"]
    casts = ref.cast(P)
    with pytest.raises(TypeError):
        ref.value_and_grad(P, casts)  # the old positional (params, casts, frames) form
    with pytest.raises(TypeError):
        corr.value_and_grad(P, np.arange(2))  # the old positional (params, frames) form
    v, g, terms = ref.value_and_grad(P, casts=casts, frames=np.arange(3))
    assert np.all(g[3] == 0) and v == pytest.approx(sum(terms.values()))
    assert corr.value(P)[0] == corr.value_and_grad(P, grad=False)[0]


def test_arguments_that_do_not_apply_are_refused(objectives):
    corr, ref, P = objectives["corr"], objectives["ref"], objectives["P"]
    with pytest.raises(ValueError, match="no robust"):
        ref.value_and_grad(P, robust="huber")
    with pytest.raises(ValueError, match="casts"):
        corr.value_and_grad(P, casts=ref.cast(P))


@pytest.mark.parametrize("robust", ["huber", "geman_mcclure", "l2"])
def test_robust_per_call_equals_an_objective_built_with_it(objectives, robust):
    o, P = objectives, objectives["P"]
    built = CorrespondenceObjective(o["model"], o["cam"], o["matches"], robust=robust)
    v1, g1, t1 = o["corr"].value_and_grad(P, robust=robust)
    v2, g2, t2 = built.value_and_grad(P)
    assert v1 == v2 and t1 == t2 and np.array_equal(g1, g2)
    assert o["corr"].robust == "huber"  # unchanged by the call
    if robust != "huber":
        assert v1 != o["corr"].value_and_grad(P, grad=False)[0]  # the penalty did change the value


def test_refinement_match_term_takes_its_penalty(objectives):
    corr, ref, P = objectives["corr"], objectives["ref"], objectives["P"]
    casts = ref.cast(P)
    refine = RefinementObjective(ref, corr, robust="geman_mcclure")
    v, _, terms = refine.value_and_grad(P, casts=casts, grad=False)
    m, _ = corr.match_value_and_grad(P, robust="geman_mcclure", grad=False)
    assert terms["matches"] == m and v == ref.value_and_grad(P, casts=casts, grad=False)[0] + m
    # a per-call penalty overrides the one it was built with
    assert refine.value_and_grad(P, casts=casts, robust="l2", grad=False)[2]["matches"] == \
        corr.match_value_and_grad(P, robust="l2", grad=False)[0]


class _Recorder:
    """Wraps an objective and records the keyword arguments of every evaluation."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.model, self.n_frames = inner.model, inner.n_frames
        self.reference_frame = getattr(inner, "reference_frame", 0)

    n_evaluations = property(lambda self: self.inner.n_evaluations)
    n_casts = property(lambda self: getattr(self.inner, "n_casts", 0))

    def cast(self, params, frames=None):
        return self.inner.cast(params, frames)

    def value_and_grad(self, params, **kw):
        self.calls.append(kw)
        return self.inner.value_and_grad(params, **kw)

    def value(self, params, **kw):
        self.calls.append(dict(kw, value=True))
        return self.inner.value(params, **kw)


def test_the_smooth_driver_passes_each_stage_penalty_and_leaves_the_objective_alone(objectives):
    rec = _Recorder(objectives["corr"])
    B = cosine_basis(rec.n_frames, 2, 0)
    res = minimize_smooth(rec, B, SmoothOptions(schedule=(("huber", 3), ("geman_mcclure", 3))), progress=False)
    seen = [c["robust"] for c in rec.calls]
    first_gm = seen.index("geman_mcclure")
    assert set(seen[:first_gm]) == {"huber"} and set(seen[first_gm:]) == {"geman_mcclure"}
    assert objectives["corr"].robust == "huber" and not hasattr(rec, "robust")
    assert [s["robust"] for s in res.stages] == ["huber", "geman_mcclure"]


def test_the_frozen_driver_speaks_the_protocol(objectives):
    rec = _Recorder(objectives["ref"])
    B = cosine_basis(rec.n_frames, 2, 0)
    minimize_frozen(rec, B, OptimizeOptions(n_stages=1, max_recasts=1, inner_iterations=2), progress=False)
    frozen = [c for c in rec.calls if "casts" in c]
    assert frozen and all(c["casts"] is not None and "frames" in c for c in frozen)


def test_last_call_never_pairs_a_value_with_another_key(monkeypatch):
    """An interrupt between storing a new forward value and its key left the cache answering the
    old key with the new value (a Ctrl-C mid-fit then crashed the final evaluation)."""
    import types

    import md_classic.models.base as base

    calls = []

    def fn(x):
        calls.append(x.copy())
        return x * 2.0

    cache = base.LastCall(fn)
    x1, x2 = np.ones((2, 3)), np.full((8, 3), 5.0)
    assert np.array_equal(cache(x1), x1 * 2)

    real = base.np
    raised = []

    def array(*a, **k):  # the interrupt lands while the new key is being stored
        if not raised:
            raised.append(True)
            raise KeyboardInterrupt
        return real.array(*a, **k)

    shim = types.SimpleNamespace(**{n: getattr(real, n) for n in dir(real) if not n.startswith("__")})
    shim.array = array
    monkeypatch.setattr(base, "np", shim)
    with pytest.raises(KeyboardInterrupt):
        cache(x2)
    monkeypatch.setattr(base, "np", real)
    assert np.array_equal(cache(x1), x1 * 2)  # recomputed, not x2's value
    assert np.array_equal(cache(x2), x2 * 2)
    assert len(calls) == 4


def test_the_smooth_driver_asks_between_stages_whether_to_go_on(objectives):
    corr = objectives["corr"]
    B = cosine_basis(corr.n_frames, 2, 0)
    schedule = SmoothOptions(schedule=(("huber", 3), ("geman_mcclure", 3), ("geman_mcclure", 3)))
    asked = []
    res = minimize_smooth(corr, B, schedule, progress=False,
                          go_on=lambda stage, params: asked.append((stage, params.shape)) or True)
    assert asked == [(1, (corr.n_frames, corr.model.n_params)), (2, (corr.n_frames, corr.model.n_params))]
    assert len(res.stages) == 3 and res.message == "converged"
    stopped = minimize_smooth(corr, B, schedule, progress=False, go_on=lambda stage, params: False)
    assert stopped.message == "stopped after stage 1" and not stopped.interrupted
    assert [s["robust"] for s in stopped.stages] == ["huber"]
