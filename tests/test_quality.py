"""The quality signal flags corrupted frames without ground truth."""
import os
from pathlib import Path

import numpy as np
import pytest

from md_classic.pipeline.fit import fit
from md_classic.optim.optimize import SmoothOptions
from md_classic.datasets.synthetic import feature_field, make_case, render_feature_video

DATA = Path(os.environ.get("MD_CLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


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


def test_vanished_share_counts_vertices_that_stop_matching_not_those_that_never_match():
    """A patch that matches all clip long and stops in frames 6-8 is counted there; vertices
    that match poorly in every frame (noise, drift, a thin part) are not counted at all."""
    from md_classic.matching.quality import vanished_shares

    rng = np.random.default_rng(0)
    L, n = 16, 1000
    fitted = 0.9 + 0.05 * rng.standard_normal((L, n))
    fitted[:, :100] = 0.3 + 0.04 * rng.standard_normal((L, 100))  # never match: not counted
    fitted[6:9, 100:140] = 0.2  # a patch (4%) vanishes in frames 6-8
    fitted[0] = 1.0
    s = vanished_shares(fitted, reference_frame=0)
    assert s.shape == (L,)
    np.testing.assert_allclose(s[6:9], 0.04)
    assert np.all(s[[l for l in range(L) if l not in (6, 7, 8)]] == 0.0)
    # the plain share below 0.5 sees the patch as a rise of 0.04 on a floor of about 0.1
    plain = (fitted < 0.5).mean(axis=1)
    assert plain[6] - np.median(plain[1:]) < 0.06  # the old rule's threshold: missed
    assert vanished_shares(fitted[:, :0], 0).tolist() == [0.0] * L
    assert vanished_shares(fitted[:1], 0).tolist() == [0.0]


@pytest.mark.skipif(not (DATA / "bunny" / "data.obj").exists(),
                    reason="needs ../shared/data/bunny (the torch repository's bunny); set MD_CLASSIC_DATA")
def test_a_small_part_that_vanishes_is_flagged_on_the_bunny():
    """The bunny's dropout part is 8% of its vertices (under 5% of the matched ones): the
    faded frames (6-8) are flagged, the same bend on realistic features without the dropout is
    not. Measured: the plain share of lost vertices (the earlier rule) rose by 0.045 there,
    below its 0.06 threshold, and flagged nothing."""
    from helpers import load_benchmark

    pf = load_benchmark("pose_fitting")
    flag = "part of the object does not match the video"
    got = {}
    for v in ("realistic", "dropout"):
        case = pf.build_case("bunny_bend", 0.02, v)
        r = fit(case["mesh"], case["camera"], case["features"], model=case["model"],
                image_size=case.get("image_size"), progress=False)
        frames = r.extra["quality"]["frames"]
        got[v] = {f["frame"] for f in frames if flag in f["flags"]}
        assert all(0.0 <= f["vanished_share"] <= f["lost_share"] <= 1.0 for f in frames)
    assert got["realistic"] == set()
    assert got["dropout"] <= set(range(5, 10)) and len(got["dropout"] & {6, 7, 8}) >= 2, got


def test_every_flag_reason_is_explained_in_the_report_docs_as_in_the_code():
    """docs/report.md's table of flags is FLAG_HELP's, row for row (one source for report.html
    and the docs), and every reason the code emits has its entry."""
    import re

    from md_classic.matching import quality as Q

    page = (Path(__file__).resolve().parents[1] / "docs" / "report.md").read_text()
    for reason, (when, cause, todo) in Q.FLAG_HELP.items():
        assert f"| `{reason}` | {when} | {cause} | {todo} |" in page, reason
    src = Path(Q.__file__).read_text()
    emitted = set(re.findall(r"(?:reasons|\[\"flags\"\])\.append\((\w+)\)", src))
    assert emitted and {getattr(Q, name) for name in emitted} == set(Q.FLAG_HELP)
