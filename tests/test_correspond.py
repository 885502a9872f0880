"""Semantic matching and the robust reprojection loss."""
import numpy as np
import pytest

from md_classic.core.camera import project
from md_classic.matching.correspond import (NOISY_SHARE, Matches, SmoothedFrames, UnitFrames, fuse_matches,
                                            geman_mcclure, huber, l2, match_two_scales, match_vertices,
                                            reprojection_loss, reprojection_loss_vjp, scale_disagreement,
                                            smooth_unit_features)
from md_classic.core.reproject import reproject_reference
from md_classic.objectives import unit_features
from md_classic.datasets.synthetic import make_case
from md_classic.testing import check_vjp


@pytest.fixture(scope="module")
def case():
    return make_case(n_frames=5, feature_size=(44, 80), n_channels=32, noise=0.0, amplitude=1.2)


def _setup(case, features=None):
    feats = case.features if features is None else features
    L, A, h, w = feats.shape
    ref = reproject_reference(case.vertices, case.faces, unit_features(feats[0]).reshape(h, w, A), case.camera)
    return ref.visible_vertices, case.camera.scaled((h, w)), UnitFrames(feats)


def test_matches_follow_the_true_motion(case):
    vis, cam, frames = _setup(case)
    m = match_vertices(case.vertices, vis, cam, frames, 0)
    assert m.uv.shape == (5, int(vis.sum()), 2)
    for l in (2, 4):
        true_uv, _ = project(case.gt_frames[l][m.vertices], cam)
        kept = m.weight[l] > 0
        assert kept.mean() > 0.5
        err = np.linalg.norm(m.uv[l][kept] - true_uv[kept], axis=1)
        assert np.median(err) < 0.5  # feature pixels
    assert np.all(m.weight[0] == 0)  # the pinned reference frame carries no information


def test_both_exact_score_paths_agree(case):
    vis, cam, frames = _setup(case)
    a = match_vertices(case.vertices, vis, cam, frames, 0, scores="pixels")
    b = match_vertices(case.vertices, vis, cam, frames, 0, scores="direct")
    same = np.all(np.abs(a.uv - b.uv) < 1e-3, axis=-1)
    assert same.mean() > 0.999  # float32 near-ties may flip a rare argmax
    np.testing.assert_allclose(a.cos[same], b.cos[same], atol=1e-5)


def test_channel_compression_is_exact_on_low_rank_features(case):
    # Features living in an 8-dimensional subspace of 32 channels: matching in the span of
    # the top 8 principal directions must reproduce the exact search.
    rng = np.random.default_rng(0)
    L, A, h, w = case.features.shape
    Q, _ = np.linalg.qr(rng.standard_normal((A, 8)))
    low = np.einsum("ak,lkp->lap", Q @ Q.T, case.features.reshape(L, A, -1)).reshape(L, A, h, w)
    vis, cam, frames = _setup(case, low.astype(np.float32))
    exact = match_vertices(case.vertices, vis, cam, frames, 0)
    pca = match_vertices(case.vertices, vis, cam, frames, 0, channels=8)
    same = np.all(np.abs(exact.uv - pca.uv) < 1e-3, axis=-1)
    assert same.mean() > 0.995
    # and a genuine compression of full-rank features changes the matches
    vis, cam, frames = _setup(case)
    rough = match_vertices(case.vertices, vis, cam, frames, 0, channels=2)
    full = match_vertices(case.vertices, vis, cam, frames, 0)
    assert np.mean(np.all(np.abs(rough.uv - full.uv) < 1e-3, axis=-1)) < 0.9


def test_a_frame_of_noise_gets_low_match_scores(case):
    rng = np.random.default_rng(1)
    feats = case.features.copy()
    feats[3] = rng.standard_normal(feats[3].shape).astype(np.float32)
    vis, cam, frames = _setup(case, feats)
    m = match_vertices(case.vertices, vis, cam, frames, 0)
    assert np.median(m.cos[2]) > 0.95
    assert np.median(m.cos[3]) < 0.8


@pytest.mark.parametrize("robust", ["huber", "geman_mcclure", "l2"])
def test_reprojection_loss_vjp(robust):
    rng = np.random.default_rng(2)
    uv = rng.standard_normal((3, 20, 2)) * 2
    tgt = rng.standard_normal((3, 20, 2))
    wgt = rng.random((3, 20))
    err = check_vjp(lambda u: np.array(reprojection_loss(u, tgt, wgt, robust, 1.3)),
                    lambda u, g: reprojection_loss_vjp(u, tgt, wgt, robust, 1.3, float(g)), [uv])
    assert err < 1e-6


def test_robust_penalties_shapes_and_derivatives():
    e2 = np.linspace(0.0, 25.0, 101)
    for fn in (huber, geman_mcclure, l2):
        rho, drho = fn(e2, 2.0)
        num = np.gradient(rho, e2)
        assert np.allclose(drho[1:-1], num[1:-1], rtol=0.05, atol=1e-3)
    rho, _ = geman_mcclure(np.array([1e6]), 1.0)
    assert rho[0] < 0.5  # redescending: bounded by s^2 / 2


@pytest.mark.parametrize("robust", ["huber", "geman_mcclure"])
def test_fused_reprojection_term_equals_the_composed_path(case, robust):
    from md_classic.core.camera import project_vjp
    from md_classic.matching.correspond import reprojection_term

    rng = np.random.default_rng(5)
    cam = case.camera.scaled((44, 80))
    X = case.gt_frames[2][:200] + 0.01 * rng.standard_normal((200, 3))
    tgt = project(case.gt_frames[3][:200], cam)[0]
    wgt = rng.random(200)
    value, g = reprojection_term(X, cam, tgt, wgt, robust, 1.0)
    uv, _ = project(X, cam)
    ref = reprojection_loss(uv[None], tgt[None], wgt[None], robust, 1.0)
    g_ref = project_vjp(X, cam, reprojection_loss_vjp(uv[None], tgt[None], wgt[None], robust, 1.0)[0])
    assert abs(value - ref) <= 1e-12 * max(1.0, abs(ref))
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-14)
    err = check_vjp(lambda x: np.array(reprojection_term(x, cam, tgt, wgt, robust, 1.0)[0]),
                    lambda x, gg: float(gg) * reprojection_term(x, cam, tgt, wgt, robust, 1.0)[1], [X])
    assert err < 1e-6


@pytest.mark.parametrize("channels", [8, 96])
def test_candidate_search_equals_the_exact_search(channels):
    # 8 channels: candidates ranked by the exact footprint scores; 96 (> 2 x 32): ranked in
    # the footprint's principal subspace, then rescored exactly.
    case = make_case(n_frames=4, feature_size=(44, 80), n_channels=channels, noise=0.02, amplitude=1.2, seed=3)
    vis, cam, frames = _setup(case)
    exact = match_vertices(case.vertices, vis, cam, frames, 0, search="exact")
    cand = match_vertices(case.vertices, vis, cam, frames, 0)  # the default search
    same = np.all(np.abs(exact.uv - cand.uv) < 1e-4, axis=-1)
    assert same.mean() > 0.999
    np.testing.assert_allclose(cand.cos[same], exact.cos[same], atol=1e-5)
    np.testing.assert_array_equal(cand.weight > 0, exact.weight > 0)


def test_candidate_search_with_a_zero_margin_still_finds_good_matches(case):
    # the margin only widens the candidate set: at 0 each footprint pixel keeps just its own
    # best target pixel (and neighbours), which must still track the motion
    vis, cam, frames = _setup(case)
    m = match_vertices(case.vertices, vis, cam, frames, 0, margin=0.0)
    true_uv, _ = project(case.gt_frames[2][m.vertices], cam)
    kept = m.weight[2] > 0
    assert np.median(np.linalg.norm(m.uv[2][kept] - true_uv[kept], axis=1)) < 0.5
    with pytest.raises(ValueError, match="search"):
        match_vertices(case.vertices, vis, cam, frames, 0, search="fast")


def test_matches_subset_renumbers_to_the_rows(case):
    vis, cam, frames = _setup(case)
    m = match_vertices(case.vertices, vis, cam, frames, 0)
    rows = np.sort(np.random.default_rng(0).choice(len(case.vertices), 200, replace=False))
    sub = m.subset(rows)
    inside = np.isin(m.vertices, rows)
    assert len(sub.vertices) == inside.sum()
    np.testing.assert_array_equal(rows[sub.vertices], m.vertices[inside])
    np.testing.assert_array_equal(sub.uv, m.uv[:, inside])
    np.testing.assert_array_equal(sub.weight, m.weight[:, inside])


def test_gather_pairs_on_every_layout():
    from md_classic.objectives import gather_pairs

    rng = np.random.default_rng(5)
    base = rng.standard_normal((7, 4, 3))  # [N, L, 3] memory
    li, vi = rng.integers(0, 4, 20), rng.integers(0, 7, 20)
    for V in (base.transpose(1, 0, 2), np.ascontiguousarray(base.transpose(1, 0, 2)),
              base.transpose(1, 0, 2)[:, ::2]):
        vv = vi % V.shape[1]
        np.testing.assert_array_equal(gather_pairs(V, li, vv), V[li, vv])


def test_scatter_add_pairs_on_every_layout():
    from md_classic.objectives import scatter_add_pairs

    rng = np.random.default_rng(6)
    base = rng.standard_normal((7, 4, 3))
    flat = rng.choice(28, 15, replace=False)  # unique (frame, vertex) pairs
    li, vi = flat // 7, flat % 7
    g = rng.standard_normal((15, 3))
    for V in (base.transpose(1, 0, 2), np.ascontiguousarray(base.transpose(1, 0, 2)),
              base.transpose(1, 0, 2)[:, ::-1]):
        G, want = V.copy(order="K"), np.array(V)
        want[li, vi] += g
        scatter_add_pairs(G, li, vi, g)
        np.testing.assert_array_equal(G, want)


def test_one_pair_index_serves_both_layouts_and_shapes():
    # its element indices are cached per layout and shape: reuse across them must not mix up
    from md_classic.objectives import PairIndex

    rng = np.random.default_rng(7)
    flat = rng.choice(28, 15, replace=False)
    pairs = PairIndex(flat // 7, flat % 7)
    for _ in range(2):
        for V in (rng.standard_normal((7, 4, 3)).transpose(1, 0, 2), rng.standard_normal((4, 7, 3)),
                  rng.standard_normal((4, 9, 3)), rng.standard_normal((9, 4, 3)).transpose(1, 0, 2)):
            np.testing.assert_array_equal(pairs.gather(V), V[pairs.li, pairs.vi])
            g = rng.standard_normal((15, 3))
            want = np.array(V)
            want[pairs.li, pairs.vi] += g
            pairs.scatter_add(V, g)
            np.testing.assert_array_equal(V, want)


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_frames_normalised_on_demand_equal_unit_features(case, dtype):
    from md_classic.matching.correspond import GivenUnitFrame
    from md_classic.objectives import ReferenceObjective

    feats = case.features.astype(dtype)
    L, A, h, w = feats.shape
    vis, cam, _ = _setup(case, feats)
    ref = reproject_reference(case.vertices, case.faces, unit_features(feats[0]).reshape(h, w, A), case.camera)
    from helpers import OffsetModel

    obj = ReferenceObjective(OffsetModel(case.vertices, case.faces), cam, feats, ref)
    rng = np.random.default_rng(3)
    pixels = rng.choice(h * w, 50, replace=False)
    basis = np.linalg.qr(rng.standard_normal((A, 6)))[0].astype(np.float32)
    for frames in (UnitFrames(feats), UnitFrames(feats, obj.pixel_norms)):
        for l in range(L):
            want = unit_features(feats[l])
            fr = frames.frame(l)
            np.testing.assert_array_equal(frames(l), want)
            np.testing.assert_array_equal(fr.rows(pixels), want[pixels])
            np.testing.assert_allclose(fr.project(basis), want @ basis, rtol=1e-5, atol=1e-6)
            given = GivenUnitFrame(want)
            np.testing.assert_array_equal(given.rows(pixels), want[pixels])
    # the matches are the same whichever frame reader the matching is given
    a = match_vertices(case.vertices, vis, cam, UnitFrames(feats, obj.pixel_norms), 0)
    plain = type("Plain", (), {"n_frames": L, "__call__": lambda self, l: unit_features(feats[l])})()
    b = match_vertices(case.vertices, vis, cam, plain, 0)
    np.testing.assert_array_equal(a.uv, b.uv)
    np.testing.assert_array_equal(a.weight, b.weight)


def test_bilinear_refinement_is_closer_than_the_soft_argmax(case):
    vis, cam, frames = _setup(case)
    err = {}
    for refine in ("bilinear", "softargmax"):
        m = match_vertices(case.vertices, vis, cam, frames, 0, refine=refine)
        e = []
        for l in range(1, 5):
            kept = m.weight[l] > 0
            true_uv, _ = project(case.gt_frames[l][m.vertices], cam)
            e.append(np.linalg.norm(m.uv[l] - true_uv, axis=1)[kept])
        err[refine] = np.median(np.concatenate(e))
    assert err["bilinear"] < 0.9 * err["softargmax"], err
    with pytest.raises(ValueError, match="refine"):
        match_vertices(case.vertices, vis, cam, frames, 0, refine="quadratic")


def _match_errors(case, m) -> np.ndarray:
    """Errors (feature pixels) of the kept matches of frames 1.. against the true projections."""
    cam = case.camera.scaled(case.features.shape[2:])
    e = []
    for l in range(1, m.uv.shape[0]):
        kept = m.weight[l] > 0
        true_uv, _ = project(case.gt_frames[l][m.vertices], cam)
        e.append(np.linalg.norm(m.uv[l] - true_uv, axis=1)[kept])
    return np.concatenate(e)


def _median_error(case, m):
    e = _match_errors(case, m)
    return float(np.median(e)), len(e) / (m.weight[1:].size)


def test_smoothing_is_a_renormalised_gaussian_blur():
    import scipy.ndimage as ndi

    rng = np.random.default_rng(0)
    h, w, A = 9, 13, 5
    X = rng.standard_normal((A, h, w)).astype(np.float32)
    T = unit_features(X)  # [h*w, A]
    got = smooth_unit_features(T, (h, w), 0.7)
    want = ndi.gaussian_filter(T.reshape(h, w, A).astype(np.float64), (0.7, 0.7, 0), mode="nearest", truncate=3.0)
    want = want.reshape(-1, A)
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    assert got.shape == (h * w, A) and np.abs(got - want).max() < 1e-5
    const = np.tile(T[:1], (h * w, 1))  # a constant field is left as it is
    assert np.abs(smooth_unit_features(const, (h, w), 1.0) - const).max() < 1e-6
    frames = SmoothedFrames(UnitFrames(X[None]), (h, w), 0.7)
    assert frames.n_frames == 1 and np.abs(frames.frame(0).unit() - got).max() < 1e-6


def test_fusion_keeps_passing_fine_matches_and_fills_in_coarse_ones():
    L, n = 2, 4
    base = dict(vertices=np.arange(n), cos=np.ones((L, n)), fb_error=np.zeros((L, n)),
                reference_uv=np.zeros((n, 2)))
    fine_uv = np.zeros((L, n, 2))
    coarse_uv = fine_uv + [3.0, 0.0]  # the coarse scale disagrees by 3 px everywhere
    fine_w = np.array([[0, 0, 0, 0], [0.8, 0.8, 0.0, 0.0]])
    coarse_w = np.array([[0, 0, 0, 0], [0.6, 0.0, 0.6, 0.0]])
    fine = Matches(uv=fine_uv, weight=fine_w, **base)
    coarse = Matches(uv=coarse_uv, weight=coarse_w, **base)
    m = fuse_matches(fine, coarse, coarse_weight=0.5)
    assert np.allclose(m.weight[1], [0.8, 0.8, 0.3, 0.0])  # fine, fine, coarse (fine failed), none
    assert np.allclose(m.uv[1, :2], 0.0) and np.allclose(m.uv[1, 2], [3.0, 0.0])
    assert np.all(m.weight[0] == 0)
    with pytest.raises(ValueError, match="same vertices"):
        fuse_matches(fine, Matches(**{**base, "vertices": np.arange(1, n + 1)}, uv=coarse_uv, weight=coarse_w))


def test_two_scales_beat_one_on_noisy_features():
    noisy = make_case(n_frames=5, feature_size=(44, 80), n_channels=32, noise=0.15, amplitude=1.2)
    vis, cam, frames = _setup(noisy)
    one = match_vertices(noisy.vertices, vis, cam, frames, 0)
    two = match_two_scales(noisy.vertices, vis, cam, frames, 0)
    e1, e2 = _match_errors(noisy, one), _match_errors(noisy, two)
    # more matches within a pixel of the truth, and no worse a median: the coarse matches that
    # fill in where the fine ones failed are mostly good ones
    assert (e2 <= 1).sum() > 1.3 * (e1 <= 1).sum() and np.median(e2) <= np.median(e1), \
        ((e1 <= 1).sum(), (e2 <= 1).sum(), np.median(e1), np.median(e2))
    passed = one.weight > 0
    assert np.array_equal(two.uv[passed], one.uv[passed])  # passing fine matches are kept as they are
    off = match_two_scales(noisy.vertices, vis, cam, frames, 0, sigma=0.0)
    assert np.array_equal(off.uv, one.uv) and np.array_equal(off.weight, one.weight)


def test_scale_disagreement_and_the_dropped_pairs():
    L, n = 3, 4
    base = dict(vertices=np.arange(n), cos=np.ones((L, n)), fb_error=np.zeros((L, n)),
                reference_uv=np.zeros((n, 2)))
    fine_uv = np.zeros((L, n, 2))
    coarse_uv = fine_uv.copy()
    coarse_uv[:, 0] = [3.0, 0.0]  # vertex 0: 3 px apart in every frame
    coarse_uv[:, 1] = [1.5, 0.0]  # vertex 1: within DISAGREE_PX
    w = np.ones((L, n))
    w[2, 3] = 0.0  # vertex 3 unmatched at fine scale in frame 2
    fine, coarse = Matches(uv=fine_uv, weight=w, **base), Matches(uv=coarse_uv, weight=np.ones((L, n)), **base)
    share, disagree = scale_disagreement(fine, coarse, reference_frame=0)
    assert share == pytest.approx(2 / 7)  # frames 1-2: 7 pairs both matched, vertex 0 twice apart
    assert disagree[:, 0].all() and not disagree[:, 1:].any()  # the reference frame counted in the mask only
    m = fuse_matches(fine, coarse, coarse_weight=0.5, drop=disagree)
    assert np.all(m.weight[:, 0] == 0) and np.all(m.weight[:, 1:3] == 1) and m.weight[2, 3] == 0.5


def test_noisy_features_drop_the_pairs_the_two_scales_disagree_on():
    """Mirror-shared features with strong noise: many confident fine matches land far off, so the
    two scales disagree on many pairs; those pairs are dropped, which leaves fewer bad matches.
    Clean features: nothing is dropped and the matches are those of noisy_share=1."""
    from md_classic.datasets.synthetic import Realism

    noisy = make_case(n_frames=5, feature_size=(44, 80), n_channels=32, noise=0.15, amplitude=1.2,
                      realism=Realism(share=1.0))
    vis, cam, frames = _setup(noisy)
    kept_all = match_two_scales(noisy.vertices, vis, cam, frames, 0, noisy_share=1.0)
    dropped = match_two_scales(noisy.vertices, vis, cam, frames, 0)
    assert not kept_all.scales["noisy"] and dropped.scales["noisy"]
    assert dropped.scales["disagreement"] == kept_all.scales["disagreement"] > NOISY_SHARE
    gone = (kept_all.weight > 0) & (dropped.weight == 0)
    assert gone.any() and not ((dropped.weight > 0) & (kept_all.weight == 0)).any()
    np.testing.assert_array_equal(dropped.uv, kept_all.uv)  # the kept pairs are untouched
    bad = lambda m: np.mean(_match_errors(noisy, m) > 2.0)  # noqa: E731
    assert bad(dropped) < bad(kept_all), (bad(dropped), bad(kept_all))
    clean = make_case(n_frames=5, feature_size=(44, 80), n_channels=32, noise=0.0, amplitude=1.2)
    vis, cam, frames = _setup(clean)
    a = match_two_scales(clean.vertices, vis, cam, frames, 0)
    b = match_two_scales(clean.vertices, vis, cam, frames, 0, noisy_share=1.0)
    assert not a.scales["noisy"] and a.scales["disagreement"] < NOISY_SHARE
    np.testing.assert_array_equal(a.weight, b.weight)


def test_two_scales_at_many_channels_match_in_principal_directions(case):
    from md_classic.matching import correspond

    vis, cam, frames = _setup(case)
    full = match_two_scales(case.vertices, vis, cam, frames, 0)
    old = correspond.COARSE_CHANNELS
    try:
        correspond.COARSE_CHANNELS = 8  # the 32-channel case takes the projected path
        proj = match_two_scales(case.vertices, vis, cam, frames, 0)
    finally:
        correspond.COARSE_CHANNELS = old
    e_full, _ = _median_error(case, full)
    e_proj, kept = _median_error(case, proj)
    assert kept > 0.5 and e_proj < max(1.5 * e_full, 0.3), (e_full, e_proj)
