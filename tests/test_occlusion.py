"""The occlusion probe of the correspondence fit (issue 14): which vertices a posed mesh hides,
which reference vertices have a distant look-alike, and the fit that drops hidden vertices'
matches when the features confuse look-alike parts."""
from __future__ import annotations

import numpy as np
import pytest

from md_classic.config import FitConfig
from md_classic.core.raycast import seen_vertices
from md_classic.errors import InputError
from md_classic.matching.correspond import Matches
from md_classic.matching.occlusion import LOOKALIKE_SHARE, drop_hidden, lookalike_share

from helpers import front_camera, load_benchmark


def _two_squares(shift_back=0.0):
    """A front square at z=0 and a back square at z=1 behind it (shifted sideways by
    ``shift_back``), each two triangles; the camera at z=-2 looks along +z."""
    sq = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], float)
    back = sq * [0.6, 0.6, 1] + [shift_back, 0, 1.0]
    V = np.concatenate([sq, back])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return V, F


@pytest.mark.parametrize("backend", ["embreex", "open3d"])
def test_seen_vertices_hides_what_is_behind_and_follows_each_frame(backend):
    cam = front_camera((48, 64))
    V0, F = _two_squares()
    V1, _ = _two_squares(shift_back=1.6)  # the back square moved out from behind the front one
    seen = seen_vertices(np.stack([V0, V1]), F, cam, backend)
    assert seen.shape == (2, 8) and seen.dtype == bool
    assert seen[0, :4].all() and not seen[0, 4:].any()  # frame 0: the back square is covered
    assert seen[1].all()  # frame 1: both in view


def _matches(L, n, vertices=None):
    rng = np.random.default_rng(0)
    w = rng.uniform(0.2, 1.0, (L, n))
    w[0] = 0.0
    return Matches(np.arange(n) if vertices is None else np.asarray(vertices), rng.uniform(0, 10, (L, n, 2)), w,
                   np.ones((L, n)), np.zeros((L, n)), rng.uniform(0, 10, (n, 2)))


def test_seen_only_zeroes_exactly_the_hidden_pairs():
    m = _matches(3, 5, vertices=[4, 0, 2, 1, 3])  # matched vertices in another order
    seen = np.ones((3, 6), bool)
    seen[1, 2] = seen[2, 4] = False
    out = m.seen_only(seen)
    expect = m.weight.copy()
    expect[1, 2] = 0.0  # row of vertex 2
    expect[2, 0] = 0.0  # row of vertex 4
    np.testing.assert_array_equal(out.weight, expect)
    np.testing.assert_array_equal(out.uv, m.uv)  # nothing else changes
    assert m.weight[1, 2] > 0  # the input is not modified
    with pytest.raises(ValueError, match=r"seen must be \[L=3, N\]"):
        m.seen_only(np.ones((2, 6), bool))


def test_drop_hidden_counts_the_share_and_maps_a_vertex_subset():
    cam = front_camera((48, 64))
    V, F = _two_squares()
    Vs = np.stack([V, V])
    m = _matches(2, 8)
    m.weight[1] = 1.0
    kept, share = drop_hidden(m, Vs, F, cam, "embreex")
    assert np.all(kept.weight[1, 4:] == 0) and np.all(kept.weight[1, :4] == 1)
    assert share == pytest.approx(4 / 8)  # frame 0 carries no weight
    sub = _matches(2, 2, vertices=[0, 1])  # a subset numbering: its rows 0, 1 are mesh vertices 5, 1
    sub.weight[1] = 1.0
    kept, share = drop_hidden(sub, Vs, F, cam, "embreex", rows=np.array([5, 1]))
    np.testing.assert_array_equal(kept.weight[1], [0.0, 1.0])
    assert share == pytest.approx(0.5)


def _mirror_cloud(n=400, seed=0):
    rng = np.random.default_rng(seed)
    half = rng.uniform([0.3, -1, -0.3], [1.0, 1, 0.3], (n, 3))
    return np.concatenate([half, half * [-1, 1, 1]])


def test_lookalike_share_tells_shared_from_unique_features():
    X = _mirror_cloud()
    from md_classic.datasets.synthetic import feature_field

    unique = feature_field(X, 32, seed=1)  # the benchmarks' smooth field: no two far places alike
    folded = X.copy()
    folded[:, 0] = np.abs(folded[:, 0])
    shared = feature_field(folded, 32, seed=1)  # mirror points (x -> -x) share one feature
    vis = np.ones(len(X), bool)
    assert lookalike_share(unique, vis, X) < LOOKALIKE_SHARE
    assert lookalike_share(shared, vis, X) > 0.9
    # only visible vertices count, as look-alikes and as queries
    vis_left = X[:, 0] < 0
    assert lookalike_share(shared, vis_left, X) < LOOKALIKE_SHARE
    assert lookalike_share(shared, np.zeros(len(X), bool), X) == 0.0
    # the sampled test agrees with the full one
    full = lookalike_share(shared, vis, X, max_vertices=len(X))
    assert abs(lookalike_share(shared, vis, X, max_vertices=200) - full) < 0.1


def test_occlusion_option_is_checked():
    assert FitConfig().correspondence.occlusion == "auto"
    with pytest.raises(InputError, match="occlusion"):
        FitConfig.from_kwargs(None, occlusion="sometimes")


@pytest.fixture(scope="module")
def wave_cases():
    pf = load_benchmark("pose_fitting")
    return pf, {v: pf.CASES["humanoid_wave"](0.02, realism=pf.variant_realism(v, 1.0, 0.3), **pf.QUICK)
                for v in ("unique", "realistic")}


def _fit(pf, case, **kw):
    from md_classic.pipeline.fit import fit

    r = fit(case["mesh"], case["camera"], case["features"], model=case["model"], progress=False, **kw)
    L = len(case["gt_joints"])
    err = pf.evaluate(case, r.vertices.astype(np.float64), r.joints.astype(np.float64))["MPJPE"]
    static = pf.evaluate(case, np.repeat(case["gt_vertices"][:1], L, 0), np.repeat(case["gt_joints"][:1], L, 0))
    return r, err / static["MPJPE"]


def test_auto_runs_the_probe_only_where_distant_parts_look_alike(wave_cases):
    pf, cases = wave_cases
    r_u, _ = _fit(pf, cases["unique"])
    occ_u = r_u.report()["correspondence"]["occlusion"]
    assert occ_u["mode"] == "auto" and not occ_u["applied"] and occ_u["lookalike_share"] < LOOKALIKE_SHARE
    assert not any(s["stage"].startswith("occlusion probe") for s in r_u.stages)
    r_r, ratio_auto = _fit(pf, cases["realistic"])
    occ_r = r_r.report()["correspondence"]["occlusion"]
    assert occ_r["applied"] and occ_r["lookalike_share"] >= LOOKALIKE_SHARE
    assert 0.0 < occ_r["dropped_share"] < 1.0
    assert any(s["stage"].startswith("occlusion probe") for s in r_r.stages)
    # the point of it: on mirror-shared features the waving arms' hidden matches sat on the
    # other arm (measured 0.71 of static without the probe, 0.41 with it)
    _, ratio_off = _fit(pf, cases["realistic"], occlusion="off")
    assert ratio_auto < 0.8 * ratio_off


def test_interrupt_in_the_probe_keeps_its_best_point(wave_cases, monkeypatch):
    import md_classic.optim.optimize as opt

    pf, cases = wave_cases
    real = opt.minimize

    def interrupted(fun, x0, **kw):
        n = {"k": 0}

        def f(x):
            n["k"] += 1
            if n["k"] == 10:
                raise KeyboardInterrupt
            return fun(x)

        return real(f, x0, **kw)

    monkeypatch.setattr(opt, "minimize", interrupted)
    r, _ = _fit(pf, cases["realistic"])
    assert r.interrupted and "interrupted" in r.message
    assert np.isfinite(r.loss)
    assert np.abs(r.vertices - cases["realistic"]["gt_vertices"][0]).max() > 1e-5  # the probe had moved
