"""The quality signal flags corrupted frames without ground truth."""
import numpy as np
import pytest

from md_classic.pipeline.fit import fit
from md_classic.optim.optimize import SmoothOptions
from md_classic.datasets.synthetic import feature_field, make_case, render_feature_video


@pytest.fixture(scope="module")
def case():
    return make_case(n_frames=16, feature_size=(44, 80), n_channels=16, noise=0.01, mesh_resolution=(16, 24))


def _fit(case, feats):
    return fit((case.vertices, case.faces), case.camera, feats, progress=False, objective="correspondence",
               smooth_options=SmoothOptions(schedule=(("huber", 40), ("geman_mcclure", 40))))


@pytest.fixture(scope="module")
def clean(case):
    return _fit(case, case.features).extra["quality"]


def test_clean_video_is_not_flagged(clean):
    q = clean
    assert q["ok"] and q["flagged"] == [], q["frames"]
    assert all(f["inlier_share"] > 0.5 for f in q["frames"][1:])
    # the fit explains most of what the unmoved mesh leaves unexplained
    assert 0.0 <= q["relative_render_error"] < 0.3
    assert q["frames"][0]["static_cosine"] == pytest.approx(q["frames"][0]["cosine"])  # the reference pose
    assert all(f["static_cosine"] < f["cosine"] for f in q["frames"][2:])


def test_relative_render_error_is_the_ratio_over_the_other_frames():
    from md_classic.matching.quality import relative_render_error

    fit_error = np.array([0.0, 0.1, np.nan, 0.3])
    static = np.array([0.5, 0.4, 0.2, 0.2])
    # frame 0 is the reference, frame 2 has no fit error: (0.1 + 0.3) / (0.4 + 0.2)
    assert relative_render_error(fit_error, static, 0) == pytest.approx(0.4 / 0.6)
    assert relative_render_error(fit_error, static, 1) == pytest.approx(0.3 / 0.7)
    assert relative_render_error(static, static, 0) == pytest.approx(1.0)  # not moving
    assert np.isnan(relative_render_error(np.array([0.1, np.nan]), np.array([0.1, 0.2]), 0))
    assert relative_render_error(np.array([0.0, 0.0]), np.array([0.0, 0.0]), 0) == 0.0
    assert relative_render_error(np.array([0.0, 0.1]), np.array([0.0, 0.0]), 0) == np.inf


def test_swapped_in_features_are_flagged(case, clean):
    """Frames whose features come from another object's video are flagged."""
    other = render_feature_video(case.gt_frames, case.faces, feature_field(case.vertices, 16, seed=7),
                                 case.camera, case.feature_size, supersample=4)
    feats = case.features.copy()
    feats[[5, 11]] = other[[5, 11]]
    q = _fit(case, feats).extra["quality"]
    assert {5, 11} <= set(q["flagged"]), q["frames"]
    assert len(q["flagged"]) <= 4
    assert q["risk"] > 2 * clean["risk"]  # frames no motion of this mesh can render


def test_shuffled_frames_are_flagged(case, clean):
    feats = case.features.copy()
    feats[[3, 13]] = case.features[[13, 3]]
    q = _fit(case, feats).extra["quality"]
    assert {3, 13} & set(q["flagged"]), q["frames"]
    assert q["risk"] > 2 * clean["risk"]


def test_a_part_that_vanishes_from_the_features_is_flagged_in_those_frames():
    """The issue-14 dropout variant: a limb fades into the background in frames 5-9 (gone in
    6-8); the frames where the limb's features are gone carry the flag, the unique-feature fit
    of the same motion none."""
    from helpers import load_benchmark

    pf = load_benchmark("pose_fitting")
    flag = "part of the object does not match the video"
    lost = {}
    for v in ("unique", "dropout"):
        case = pf.CASES["humanoid_walk"](0.02, realism=pf.variant_realism(v, 1.0, 0.3))
        r = fit(case["mesh"], case["camera"], case["features"], model="skin", progress=False)
        frames = r.extra["quality"]["frames"]
        lost[v] = {f["frame"] for f in frames if flag in f["flags"]}
        assert all(0.0 <= f["lost_share"] <= 1.0 for f in frames)
    assert lost["unique"] == set()
    assert lost["dropout"] <= set(range(5, 10)) and len(lost["dropout"] & {6, 7, 8}) >= 2
