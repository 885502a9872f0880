"""Ambiguous correspondences (md_classic.optim.ambiguity) and the plausibility quality signals."""
from __future__ import annotations

import numpy as np
import pytest

from md_classic.optim.ambiguity import (CandidateCorrespondenceObjective, candidate_pairs, tracking_windows,
                                        vertex_groups)
from md_classic.core.camera import project
from md_classic.matching.correspond import Matches, UnitFrames, match_vertices
from md_classic.matching.quality import body_rotation_steps, fitted_cosine, interpenetration
from md_classic.datasets.synthetic import Realism, make_case
from md_classic.testing import check_vjp


def _visible(case):
    from md_classic.core.raycast import cast_face_ids, visibility_from_face_ids

    cam = case.camera.scaled((88, 160))
    return visibility_from_face_ids(cast_face_ids(case.vertices, case.faces, cam, "embreex"), case.faces,
                                    len(case.vertices))[1] > 0


def _humanoid_matches(realism):
    """Matches with alternatives of the procedural humanoid's reference-visible vertices."""
    from md_classic.core.raycast import cast_face_ids, visibility_from_face_ids
    from md_classic.datasets.synthetic_rigs import make_rig_case

    c = make_rig_case("humanoid", "walk", n_frames=4, feature_size=(44, 80), n_channels=16, supersample=2,
                      noise=0.0, realism=realism)
    V0, F = c.gt_vertices[0], c.rig.faces
    vis = visibility_from_face_ids(cast_face_ids(V0, F, c.camera.scaled((88, 160)), "embreex"), F, len(V0))[1]
    cam = c.camera.scaled((44, 80))
    frames = UnitFrames(c.features)
    return (match_vertices(V0, vis, cam, frames, 0),
            match_vertices(V0, vis, cam, frames, 0, alternatives=3.0))


def test_alternatives_leave_first_matches_unchanged_and_find_shared_places():
    plain, alt = _humanoid_matches(Realism(share=1.0))
    np.testing.assert_array_equal(plain.uv, alt.uv)
    np.testing.assert_array_equal(plain.weight, alt.weight)
    assert plain.alt_uv is None and alt.alt_uv.shape == alt.uv.shape
    found = np.isfinite(alt.alt_cos[1:])  # second peaks (local maxima) only
    assert found.mean() > 0.3
    d = np.linalg.norm(alt.alt_uv[1:] - alt.uv[1:], axis=-1)[found]
    # integer peaks more than 3 px apart (>= sqrt 10), each refined by at most 1 px per axis
    assert np.all(d >= np.sqrt(10.0) - 2 * np.sqrt(2.0) - 1e-9) and np.median(d) > 3.0
    assert np.all(alt.alt_cos[1:][found] <= alt.cos[1:][found] + 1e-6)  # the first match is the best place
    # shared mirror features: a second place nearly as good is common; with unique ones rare
    amb = np.mean(alt.alt_cos[1:] >= alt.cos[1:] - 0.05)
    _, alt_u = _humanoid_matches(None)
    amb_u = np.mean(alt_u.alt_cos[1:] >= alt_u.cos[1:] - 0.05)
    assert amb > 0.2 and amb > 3 * amb_u
    # the subset keeps the alternatives aligned with their vertices
    sub = alt.subset(alt.vertices[::2])
    np.testing.assert_array_equal(sub.alt_uv, alt.alt_uv[:, ::2])
    np.testing.assert_array_equal(sub.alt_cos, alt.alt_cos[:, ::2])


def _toy_problem():
    from md_classic.datasets.synthetic_rigs import make_humanoid

    rig = make_humanoid()
    model = rig.to_model()
    L = 3
    rng = np.random.default_rng(0)
    from md_classic.core.camera import Camera

    K = np.array([[80.0, 0, 40], [0, 80.0, 22], [0, 0, 1]])
    cam = Camera(K, np.eye(3), np.array([0.0, 0.0, 2.5]), (44, 80))
    rows = np.arange(0, len(model.rest_vertices), 37)
    uv_ref, _ = project(model.rest_vertices[rows], cam)
    n = len(rows)
    uv = np.repeat(uv_ref[None], L, 0) + rng.normal(0, 0.3, (L, n, 2))
    alt_uv = uv + rng.normal(0, 4.0, (L, n, 2))
    cos = np.full((L, n), 0.9)
    alt_cos = np.where(rng.random((L, n)) < 0.5, 0.89, 0.5)
    weight = np.full((L, n), 0.9 ** 4)
    weight[0] = 0
    m = Matches(rows, uv, weight, cos, np.zeros((L, n)), uv_ref, alt_uv, alt_cos)
    return model, cam, m


def test_candidate_objective_uses_the_nearer_target_and_its_gradient_is_exact():
    model, cam, m = _toy_problem()
    obj = CandidateCorrespondenceObjective(model, cam, m, robust="geman_mcclure")
    L = m.uv.shape[0]
    rng = np.random.default_rng(1)
    P = model.p_init[None].repeat(L, 0) + 0.02 * rng.standard_normal((L, len(model.p_init)))
    P[0] = model.p_init
    # the match term equals the plain objective's with each ambiguous target replaced by the nearer
    nearer = obj.assignment(P)
    assert nearer.any() and not nearer[~obj._has_alt].any()
    m2 = Matches(m.vertices, np.where(nearer[..., None], m.alt_uv, m.uv), obj.matches.weight, m.cos, m.fb_error,
                 m.reference_uv)
    from md_classic.objectives import CorrespondenceObjective

    plain = CorrespondenceObjective(model, cam, m2, robust="geman_mcclure")
    np.testing.assert_allclose(obj.value_and_grad(P)[2]["matches"], plain.value_and_grad(P)[2]["matches"], rtol=1e-12)
    # gradient (away from ties, the assignment is locally constant)
    P64 = P.astype(np.float64)
    err = check_vjp(lambda x: np.array([obj.value_and_grad(x, grad=False)[0]]),
                    lambda x, g: obj.value_and_grad(x)[1] * g[0], [P64], eps=1e-6)
    assert err < 1e-5


def test_rescue_readmits_ambiguous_rejected_matches_only():
    model, cam, m = _toy_problem()
    m.weight[1, :5] = 0.0  # failed the forward-backward check
    w, _, has = candidate_pairs(m)
    amb = np.isfinite(m.alt_cos) & (m.alt_cos >= m.cos - 0.05)
    assert np.all((w[1, :5] > 0) == amb[1, :5])
    assert np.all(w[0] == 0)
    w_norescue, _, _ = candidate_pairs(m, rescue=False)
    assert np.all(w_norescue[1, :5] == 0)


def test_tracking_windows_grow_outwards_and_cover_the_clip():
    ws = tracking_windows(16, 0, 4)
    assert [w[-1] for w in ws] == [4, 8, 12, 15] and all(w[0] == 0 for w in ws)
    ws = tracking_windows(9, 4, 2)
    assert list(ws[0]) == [2, 3, 4, 5, 6] and list(ws[-1]) == list(range(9))


def test_vertex_groups_follow_the_rig_chains():
    from md_classic.datasets.synthetic_rigs import make_humanoid

    rig = make_humanoid()
    g = vertex_groups(rig.to_model())
    V = rig.vertices
    names = rig.joint_names
    hand_l = np.flatnonzero(rig.skin_joints[:, 0] == names.index("l_hand"))
    hand_r = np.flatnonzero(rig.skin_joints[:, 0] == names.index("r_hand"))
    assert len(np.unique(g[hand_l])) == 1 and g[hand_l][0] != g[hand_r][0]
    assert 4 <= len(np.unique(g)) < rig.n_joints
    assert vertex_groups(object()) is None
    assert len(g) == len(V)


def test_interpenetration_detects_a_part_pushed_into_the_body():
    case = make_case(n_frames=2, feature_size=(22, 40), n_channels=4, supersample=2, noise=0.0,
                     mesh_resolution=(16, 24))
    V = case.vertices
    frames = np.stack([V, V.copy()])
    top = V[:, 1] > 0.3  # fold the head down into the belly
    frames[1, top] = V[top] * [1.0, -1.0, 1.0] * 0.6 + [0.0, 0.05, 0.0]
    pen = interpenetration(frames, case.faces)
    assert pen[0] < 0.01 and pen[1] > 0.05


def test_body_rotation_steps_see_the_turn():
    from md_classic.datasets.synthetic import apply_turn

    rng = np.random.default_rng(2)
    frames = np.repeat(rng.standard_normal((1, 200, 3)), 8, 0)
    turned, _ = apply_turn(frames)
    steps = np.degrees(body_rotation_steps(turned))
    assert steps.max() == pytest.approx(60.0, abs=0.1) and np.sum(steps > 1) == 3
    assert np.all(np.degrees(body_rotation_steps(frames)) < 1e-4)


def test_fitted_cosine_drops_where_the_fit_leaves_the_object():
    case = make_case(n_frames=3, feature_size=(44, 80), n_channels=16, supersample=2, noise=0.0,
                     mesh_resolution=(16, 24))
    cam = case.camera.scaled(case.feature_size)
    vis = np.flatnonzero(_visible(case))
    from md_classic.core.reproject import bilinear_weights

    uv, _ = project(case.vertices, cam)
    T = case.features[0].reshape(16, -1).T
    a = np.asarray(bilinear_weights(uv - 0.5, case.feature_size) @ T)
    good = fitted_cosine(case.gt_frames, vis, a, case.features, cam)
    shifted = case.gt_frames + [0.3, 0.0, 0.0]
    bad = fitted_cosine(shifted, vis, a, case.features, cam)
    assert good[0] > 0.95 and np.all(good > 0.7) and np.all(bad < good - 0.2)


def test_fit_with_candidates_runs_reports_and_refuses_unknown_modes():
    from md_classic.errors import InputError
    from md_classic.pipeline.fit import fit
    from md_classic.optim.optimize import SmoothOptions

    case = make_case(n_frames=4, feature_size=(22, 40), n_channels=8, supersample=2, noise=0.0,
                     mesh_resolution=(16, 24), realism=Realism(share=1.0))
    with pytest.raises(InputError, match="ambiguity"):
        fit((case.vertices, case.faces), case.camera, case.features, progress=False, ambiguity="bogus")
    r = fit((case.vertices, case.faces), case.camera, case.features, progress=False, ambiguity="candidates",
            smooth_options=SmoothOptions(schedule=(("huber", 10), ("geman_mcclure", 10))))
    assert r.extra["ambiguity"]["mode"] == "candidates"
    assert 0.0 <= r.extra["ambiguity"]["alternative_share"] <= 1.0
    q = r.extra["quality"]
    assert {"interpenetration", "fitted_cosine", "turn_deg"} <= set(q["frames"][1])
    assert np.isfinite(q["risk"]) and r.vertices.shape == (4,) + case.vertices.shape


def test_the_options_schema_offers_exactly_the_ambiguity_modes():
    from md_classic.optim import ambiguity
    from md_classic.config import AMBIGUITY_MODES, FitConfig

    assert AMBIGUITY_MODES == ambiguity.AMBIGUITY_MODES
    assert FitConfig().correspondence.ambiguity == "off"
