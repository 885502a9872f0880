"""Look-alike parts (issue 14): which reference vertices have a distant look-alike, the
candidate that continues a vertex's motion, which vertices a posed mesh shows, and the default
fit that uses them when the features confuse look-alike parts."""
from __future__ import annotations

import numpy as np
import pytest

from md_classic.config import FitConfig
from md_classic.core.raycast import seen_vertices
from md_classic.errors import InputError
from md_classic.matching.correspond import Matches
from md_classic.matching.lookalike import LOOKALIKE_SHARE, drop_hidden, lookalike_share, track_candidates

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


def _crossing(n_frames=9, speed=1.5, swap_after=4, margin=0.0):
    """Two points (vertices 0 and 1) that cross in the image: 0 moves right from x=10, 1 left
    from x=16; their features are alike, so from frame ``swap_after`` on each one's first match
    is the other's true place and its second candidate its own (second scores ``margin`` lower)."""
    L = n_frames
    t = np.arange(L, dtype=float)
    true = np.zeros((L, 2, 2))
    true[:, 0, 0], true[:, 1, 0] = 10 + speed * t, 16 - speed * t
    true[:, :, 1] = 5.0
    first, second = true.copy(), true[:, ::-1].copy()
    first[swap_after:], second[swap_after:] = true[swap_after:, ::-1], true[swap_after:]
    w = np.ones((L, 2))
    w[0] = 0.0
    cos = np.full((L, 2), 0.9)
    return true, Matches(np.arange(2), first, w, cos, np.zeros((L, 2)), true[0], second, cos - margin)


def test_track_candidates_follows_the_motion_through_a_crossing():
    true, m = _crossing()
    out, share = track_candidates(m, 0)
    np.testing.assert_allclose(out.uv, true)  # every swapped match moved back to its own place
    assert share == pytest.approx(2 * 5 / 16)  # frames 4-8 of both, over the 16 weighted matches
    assert out.alt_uv is None and out.alt_cos is None
    np.testing.assert_array_equal(out.weight, m.weight)  # moved, never dropped
    assert np.all(m.uv[4:, :, 0] != true[4:, :, 0])  # the input is not modified


def test_track_candidates_keeps_unambiguous_and_unweighted_matches():
    true, m = _crossing(margin=0.2)  # the second candidates score clearly worse: not ambiguous
    out, share = track_candidates(m, 0)
    np.testing.assert_array_equal(out.uv, m.uv) and share == 0.0
    true, m = _crossing()
    m.weight[:, 1] = 0.0  # a rejected match has no say and is not moved
    out, _ = track_candidates(m, 0)
    np.testing.assert_array_equal(out.uv[:, 1], m.uv[:, 1])
    np.testing.assert_allclose(out.uv[:, 0], true[:, 0])


def test_track_candidates_runs_both_ways_from_a_middle_reference():
    true, m = _crossing(n_frames=9, swap_after=0)
    # reference frame 4: frames 5-8 and 3-0 are tracked from it; in frame 4 the matches are given
    ref = 4
    m = Matches(m.vertices, m.uv, m.weight, m.cos, m.fb_error, true[ref], m.alt_uv, m.alt_cos)
    m.uv[ref] = true[ref]
    m.weight[:] = 1.0
    m.weight[ref] = 0.0
    out, _ = track_candidates(m, ref)
    # the points cross at frame 2 (x = 13): the tracks starting at frame 4 stay on their own side
    # down to frame 3; beyond the crossing the constant-velocity prediction still holds
    np.testing.assert_allclose(out.uv, true)
    with pytest.raises(ValueError, match="alternatives"):
        track_candidates(Matches(m.vertices, m.uv, m.weight, m.cos, m.fb_error, m.reference_uv), ref)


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


def test_lookalike_option_is_checked():
    assert FitConfig().correspondence.lookalike == "auto"
    with pytest.raises(InputError, match="lookalike"):
        FitConfig.from_kwargs(None, lookalike="sometimes")


@pytest.fixture(scope="module")
def walk_cases():
    pf = load_benchmark("pose_fitting")
    return pf, {v: pf.CASES["quadruped_walk"](0.02, realism=pf.variant_realism(v, 1.0, 0.3), **pf.QUICK)
                for v in ("unique", "realistic")}


def _fit(pf, case, **kw):
    from md_classic.pipeline.fit import fit

    r = fit(case["mesh"], case["camera"], case["features"], model=case["model"], progress=False, **kw)
    L = len(case["gt_joints"])
    err = pf.evaluate(case, r.vertices.astype(np.float64), r.joints.astype(np.float64))["MPJPE"]
    static = pf.evaluate(case, np.repeat(case["gt_vertices"][:1], L, 0), np.repeat(case["gt_joints"][:1], L, 0))
    return r, err / static["MPJPE"]


def test_auto_acts_only_where_distant_parts_look_alike(walk_cases):
    pf, cases = walk_cases
    r_u, _ = _fit(pf, cases["unique"])
    occ_u = r_u.report()["correspondence"]["lookalike"]
    assert occ_u["mode"] == "auto" and not occ_u["applied"] and occ_u["lookalike_share"] < LOOKALIKE_SHARE
    assert "switched_share" not in occ_u and "dropped_share" not in occ_u
    assert not any(s["stage"].startswith("occlusion probe") for s in r_u.stages)
    r_r, ratio_auto = _fit(pf, cases["realistic"])
    occ_r = r_r.report()["correspondence"]["lookalike"]
    assert occ_r["applied"] and occ_r["lookalike_share"] >= LOOKALIKE_SHARE
    assert 0.0 < occ_r["dropped_share"] < 1.0 and 0.0 < occ_r["switched_share"] < 0.5
    assert any(s["stage"].startswith("occlusion probe") for s in r_r.stages)
    # the point of it: on mirror-shared features the legs' matches sit on each other's places
    # (measured at this size: 0.315 of static without the look-alike handling, 0.250 with it)
    _, ratio_off = _fit(pf, cases["realistic"], lookalike="off")
    assert ratio_auto < 0.9 * ratio_off


def test_interrupt_in_the_probe_keeps_its_best_point(walk_cases, monkeypatch):
    from helpers import interrupt_smooth_fit_after

    pf, cases = walk_cases
    interrupt_smooth_fit_after(monkeypatch, 10)
    r, _ = _fit(pf, cases["realistic"])
    assert r.interrupted and "interrupted" in r.message
    assert np.isfinite(r.loss)
    assert np.abs(r.vertices - cases["realistic"]["gt_vertices"][0]).max() > 1e-5  # the probe had moved


def test_cesium_man_with_mirror_shared_features_gains_from_the_lookalike_handling():
    """The issue's headline case at the benchmark's size: CesiumMan's walk, mirror features
    shared, 30% drift (measured 0.740 of static without, 0.625 with the handling)."""
    pf = load_benchmark("pose_fitting")
    case = pf.CASES["cesium_walk"](0.02, realism=pf.variant_realism("realistic", 1.0, 0.3))
    if case is None:
        pytest.skip(f"CesiumMan.glb not found under {pf.DATA} (set MD_CLASSIC_DATA)")
    r, ratio_auto = _fit(pf, case)
    assert r.report()["correspondence"]["lookalike"]["applied"]
    _, ratio_off = _fit(pf, case, lookalike="off")
    assert ratio_auto < 0.9 * ratio_off


def _scripted_render_objective(monkeypatch, values):
    """Make the look-alike check's render objective return ``values`` in call order (the probe
    first, then the re-fit after its first stage, then the whole re-fit). Returns the calls."""
    import md_classic.pipeline.fit as fit_module

    calls = []

    def render_objective(prob, fit_model, params):
        calls.append(params)
        return values[len(calls) - 1]

    monkeypatch.setattr(fit_module, "_render_objective", render_objective)
    return calls


def test_the_refit_is_discarded_where_the_probe_renders_better(walk_cases, monkeypatch):
    """The check behind the re-fit: where the exact render objective prefers the probe (its
    pose, not the look-alikes, was wrong), the probe continues on all the tracked matches."""
    pf, cases = walk_cases
    calls = _scripted_render_objective(monkeypatch, [1.0, 1.1, 1.05])  # close after stage 1, worse at the end
    r, _ = _fit(pf, cases["realistic"])
    rec = r.report()["correspondence"]["lookalike"]
    assert len(calls) == 3 and rec["kept"] == "tracked"
    assert rec["render_objective"] == {"probe": 1.0, "refit_first_stage": 1.1, "refit": 1.05}
    names = [s["stage"] for s in r.stages]
    assert names[0].startswith("occlusion probe")
    assert [n for n in names if n.startswith("re-fit (discarded)")] == [
        "re-fit (discarded): matches 1/2 (huber)", "re-fit (discarded): matches 2/2 (geman_mcclure)"]
    assert names[-2:] == ["tracked fit: matches 1/2 (huber)", "tracked fit: matches 2/2 (geman_mcclure)"]
    # and the other way round: the re-fit kept, its stages last, named as one schedule
    calls = _scripted_render_objective(monkeypatch, [1.0, 1.1, 0.9])
    r, _ = _fit(pf, cases["realistic"])
    rec = r.report()["correspondence"]["lookalike"]
    assert len(calls) == 3 and rec["kept"] == "refit"
    assert [s["stage"] for s in r.stages][-2:] == ["matches 1/2 (huber)", "matches 2/2 (geman_mcclure)"]
    assert not any(s["stage"].startswith(("re-fit (discarded)", "tracked fit")) for s in r.stages)


def test_a_refit_far_behind_after_its_first_stage_is_given_up_there(walk_cases, monkeypatch):
    """Past REFIT_GIVE_UP_RATIO after the first stage the re-fit's second stage is not run: the
    probe continues straight away, and the record says why."""
    import md_classic.pipeline.fit as fit_module

    pf, cases = walk_cases
    ratio = fit_module.REFIT_GIVE_UP_RATIO
    calls = _scripted_render_objective(monkeypatch, [1.0, 1.01 * ratio])
    r, _ = _fit(pf, cases["realistic"])
    rec = r.report()["correspondence"]["lookalike"]
    assert len(calls) == 2 and rec["kept"] == "tracked"
    assert rec["render_objective"] == {"probe": 1.0, "refit_first_stage": 1.01 * ratio}
    names = [s["stage"] for s in r.stages]
    assert [n for n in names if n.startswith("re-fit")] == ["re-fit (discarded): matches 1/2 (huber)"]
    assert names[-1] == "tracked fit: matches 2/2 (geman_mcclure)"
    # just inside the ratio the re-fit runs on (and is kept where it ends better)
    calls = _scripted_render_objective(monkeypatch, [1.0, 0.99 * ratio, 0.5])
    r, _ = _fit(pf, cases["realistic"])
    assert len(calls) == 3 and r.report()["correspondence"]["lookalike"]["kept"] == "refit"


def test_a_schedule_run_in_pieces_gives_the_same_fit(walk_cases):
    """The smooth driver's stages are independent L-BFGS runs, each from the previous stage's
    result: the second stage started from the first's result is the whole schedule's second
    stage (so a fit stopped between stages holds exactly the first stage's result)."""
    from md_classic.core.basis import cosine_basis
    from md_classic.optim.optimize import SmoothOptions, minimize_smooth
    from md_classic.pipeline.fit import setup

    pf, cases = walk_cases
    case = cases["realistic"]
    prob = setup(case["mesh"], case["camera"], case["features"], model=case["model"], progress=False)
    from md_classic.pipeline.fit import _correspondence_objective

    corr = _correspondence_objective(prob, prob.built.model, prob.matches,
                                     prob.config.weights.loss_weights(correspondence=True),
                                     [(v.camera, v.matches) for v in prob.views])
    B = cosine_basis(corr.n_frames, 4, prob.reference_frame)
    schedule = (("huber", 12), ("geman_mcclure", 12))
    whole = minimize_smooth(corr, B, SmoothOptions(schedule=schedule), progress=False)
    first = minimize_smooth(corr, B, SmoothOptions(schedule=schedule[:1]), progress=False)
    second = minimize_smooth(corr, B, SmoothOptions(schedule=schedule[1:]), progress=False, start=first.coeffs)
    np.testing.assert_array_equal(second.coeffs, whole.coeffs)


def test_late_kept_ratio_compares_the_far_frames_with_the_near_ones():
    from md_classic.matching.lookalike import late_kept_ratio

    L, n = 16, 40
    w = np.full((L, n), 0.5)
    w[0] = 0.0  # the reference frame carries no match
    assert late_kept_ratio(w, 0) == pytest.approx(1.0)
    w[12:, 20:] = 0.0  # the last quarter keeps half its matches: a turn
    assert late_kept_ratio(w, 0) == pytest.approx(0.5)
    assert late_kept_ratio(w * 0.01, 0) == pytest.approx(0.5)  # kept or not, not how strongly
    w[8:10, :30] = 0.0  # a dip in mid-clip (a part fading out and back) is not a turn
    assert late_kept_ratio(w, 0) == pytest.approx(0.5)
    # the reference frame in mid-clip: near = its neighbours, far = both ends of the clip
    m = np.full((L, n), 1.0)
    m[8] = 0.0
    m[:2, :10] = 0.0
    m[14:, :10] = 0.0
    assert late_kept_ratio(m, 8) == pytest.approx(0.75)
    assert late_kept_ratio(np.ones((7, n)), 0) == 1.0  # fewer than two frames per quarter
    z = np.ones((L, n))
    z[1:5] = 0.0
    assert late_kept_ratio(z, 0) == 1.0  # nothing kept near the reference: no verdict


@pytest.mark.parametrize("variant, turned", [("realistic", False), ("dropout", False), ("turn", True)])
def test_a_turned_body_shows_in_the_matches_before_any_fit(variant, turned):
    """The benchmark's humanoid wave at full size (measured 0.55-0.61 on its abrupt turn, 0.89
    on its realistic and dropout variants, drift seeds 0-1): only the turn falls below
    TURNED_KEPT_RATIO."""
    from md_classic.matching.lookalike import TURNED_KEPT_RATIO, late_kept_ratio
    from md_classic.pipeline.fit import setup

    pf = load_benchmark("pose_fitting")
    case = pf.CASES["humanoid_wave"](0.02, realism=pf.variant_realism(variant, 1.0, 0.3))
    prob = setup(case["mesh"], case["camera"], case["features"], model=case["model"], progress=False)
    assert prob.lookalike["applied"]
    ratio = late_kept_ratio(prob.matches.weight, prob.reference_frame)
    assert (ratio < TURNED_KEPT_RATIO) == turned
    assert ratio < 0.7 if turned else ratio > 0.85


def test_the_refit_is_not_run_where_the_object_turned(walk_cases, monkeypatch):
    """Below TURNED_KEPT_RATIO the probe continues straight away: no re-fit stages, no render
    objective computed, the record says so."""
    import md_classic.matching.lookalike as lookalike_module

    pf, cases = walk_cases
    calls = _scripted_render_objective(monkeypatch, [])
    monkeypatch.setattr(lookalike_module, "late_kept_ratio", lambda weight, reference_frame: 0.5)
    r, _ = _fit(pf, cases["realistic"])
    rec = r.report()["correspondence"]["lookalike"]
    assert rec["late_kept_ratio"] == 0.5 and rec["kept"] == "tracked" and "render_objective" not in rec
    assert calls == []
    names = [s["stage"] for s in r.stages]
    assert names == ["occlusion probe: matches 1/1 (huber)", "tracked fit: matches 1/2 (huber)",
                     "tracked fit: matches 2/2 (geman_mcclure)"]
    # above the ratio the re-fit runs as before
    monkeypatch.setattr(lookalike_module, "late_kept_ratio", lambda weight, reference_frame: 0.9)
    calls = _scripted_render_objective(monkeypatch, [1.0, 1.1, 0.9])
    r, _ = _fit(pf, cases["realistic"])
    assert len(calls) == 3 and r.report()["correspondence"]["lookalike"]["kept"] == "refit"
