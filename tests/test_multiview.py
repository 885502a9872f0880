"""Several views of one motion: the correspondence objective's extra match terms, fit and CLI."""
import json

import numpy as np
import pytest

from md_classic.cli import main
from md_classic.errors import InputError
from md_classic.pipeline.fit import fit
from md_classic.core.metrics import mpjpe
from md_classic.objectives import CorrespondenceObjective
from md_classic.datasets.synthetic_rigs import make_rig_case, write_rig_glb
from md_classic.testing import check_vjp

SIZE = dict(n_frames=8, feature_size=(44, 80), n_channels=16, noise=0.02, supersample=4)


@pytest.fixture(scope="module")
def two_views(tmp_path_factory):
    d = tmp_path_factory.mktemp("views")
    a = make_rig_case("humanoid", "jump", **SIZE)
    b = make_rig_case("humanoid", "jump", azimuth_deg=120.0, **SIZE)
    assert np.array_equal(a.gt_joints, b.gt_joints)  # the same motion, another camera
    write_rig_glb(d / "rig.glb", a.rig)
    for name, c in (("a", a), ("b", b)):
        (d / f"camera_{name}.json").write_text(json.dumps(c.camera_json))
        np.save(d / f"features_{name}.npy", c.features)
    return a, b, d


def _ratio(joints, case):
    static = np.repeat(case.gt_joints[:1], len(case.gt_joints), 0)
    return mpjpe(joints, case.gt_joints)[1:].mean() / mpjpe(static, case.gt_joints)[1:].mean()


def test_view_terms_add_and_their_gradient_is_exact(two_views):
    from dataclasses import replace

    from md_classic.matching.correspond import UnitFrames, match_vertices
    from md_classic.pipeline.fit import setup_problem, setup_view

    a, b, d = two_views
    prob = setup_problem(d / "rig.glb", a.camera, a.features, model="skin", backend="embreex")
    m = prob.built.model
    m.posing_dtype = np.float64  # a gradient check (the fit's float32 products: tests/test_fast_paths_fit.py)
    first = match_vertices(m.rest_vertices, prob.reference.visible_vertices, prob.camera,
                           UnitFrames(a.features), 0)
    view = setup_view(prob, b.camera, b.features)
    one = CorrespondenceObjective(m, prob.camera, first)
    both = CorrespondenceObjective(m, prob.camera, first, views=[(view.camera, view.matches)])
    second = CorrespondenceObjective(m, view.camera, view.matches)
    L = a.features.shape[0]
    rng = np.random.default_rng(0)
    p = np.tile(m.p_init, (L, 1)) + 0.05 * rng.standard_normal((L, m.n_params))
    v1, g1, t1 = one.value_and_grad(p)
    v2, g2, t2 = both.value_and_grad(p)
    vs, gs = second.match_value_and_grad(p)
    assert vs > 0 and t2["matches"] == t1["matches"] and np.isclose(t2["matches_view2"], vs)
    assert np.isclose(v2, v1 + vs) and np.allclose(g2, g1 + gs)
    err = check_vjp(lambda x: np.array(both.value_and_grad(x, grad=False)[0]),
                    lambda x, g: float(g) * both.value_and_grad(x)[1], [p])
    assert err < 1e-5
    short = replace(view.matches, uv=view.matches.uv[:3], weight=view.matches.weight[:3])
    with pytest.raises(ValueError, match="frames"):
        CorrespondenceObjective(m, prob.camera, first, views=[(view.camera, short)])


def test_a_second_view_recovers_the_depth_one_view_misses(two_views):
    a, b, d = two_views
    one = fit(d / "rig.glb", a.camera, a.features, model="skin", progress=False)
    two = fit(d / "rig.glb", a.camera, a.features, model="skin", progress=False,
              views=[(b.camera, b.features)])
    r1, r2 = _ratio(one.joints, a), _ratio(two.joints, a)
    assert r2 < 0.7 * r1, (r1, r2)
    assert two.extra["views"] == 2 and len(two.extra["view_match_stats"]) == 1
    assert "matches_view2" in two.extra["correspondence_terms"]
    assert "views" not in one.extra


def test_bad_views_are_refused_with_the_file_named(two_views, tmp_path):
    a, b, d = two_views
    short = tmp_path / "short.npy"
    np.save(short, b.features[:5])
    with pytest.raises(InputError, match="short.npy.*5 frames"):
        fit(d / "rig.glb", a.camera, a.features, model="skin", progress=False, views=[(b.camera, str(short))])
    pj = tmp_path / "params.json"
    pj.write_text(json.dumps({"dist": 2.0, "elev": 10.0, "azim_offset": 0.0, "y_offset": 0.0}))
    with pytest.raises(InputError, match="params.json.*convention"):
        fit(d / "rig.glb", a.camera, a.features, model="skin", progress=False,
            views=[(str(pj), b.features)], image_size=(352, 640))
    with pytest.raises(InputError, match="correspondence objective only"):
        fit(d / "rig.glb", a.camera, a.features, model="skin", progress=False, objective="reference",
            views=[(b.camera, b.features)])
    with pytest.raises(InputError, match="pairs"):
        fit(d / "rig.glb", a.camera, a.features, model="skin", progress=False, views=[b.camera])


def test_cli_takes_further_views(two_views, tmp_path):
    a, b, d = two_views
    out = tmp_path / "out"
    rc = main(["fit", "--mesh", str(d / "rig.glb"), "--model", "skin", "--camera", str(d / "camera_a.json"),
               "--features", str(d / "features_a.npy"), "--view", str(d / "camera_b.json"),
               str(d / "features_b.npy"), "--out", str(out), "--quiet", "--no-preview"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["views"] == 2 and len(rep["view_match_stats"]) == 1
    assert rep["view_match_stats"][0][1]["inlier_share"] > 0.3


def test_a_second_view_helps_on_features_that_confuse_left_and_right(tmp_path):
    """Both videos share each mirror pair's feature and drift (issue 14's realistic variant): the
    look-alike handling runs, and the second view still recovers much of what one view misses
    (measured 0.32 -> 0.17 of the static error; full size in docs/realistic_features_two_views.md)."""
    from md_classic.datasets.synthetic import Realism

    realism = Realism(share=1.0, drift=0.3)
    a = make_rig_case("humanoid", "walk", realism=realism, **SIZE)
    b = make_rig_case("humanoid", "walk", azimuth_deg=120.0, realism=realism, **SIZE)
    write_rig_glb(tmp_path / "rig.glb", a.rig)
    one = fit(tmp_path / "rig.glb", a.camera, a.features, model="skin", progress=False)
    two = fit(tmp_path / "rig.glb", a.camera, a.features, model="skin", progress=False,
              views=[(b.camera, b.features)])
    assert one.correspondence.lookalike["applied"] and two.correspondence.lookalike["applied"]
    r1, r2 = _ratio(one.joints, a), _ratio(two.joints, a)
    assert r2 < 0.7 * r1, (r1, r2)
