"""Realistic feature variants of the synthetic generator: mirror sharing across the asset's own
symmetry plane, temporal drift, a limb's dropout, the abrupt turn, coarse features."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import md_classic  # noqa: F401
except ImportError:  # running from a checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from md_classic.core.rotation import axis_angle_to_matrix
from md_classic.datasets.synthetic import (Realism, apply_turn, background_field, dropout_fade, feature_field,
                                           first_frame_visible, lateral_part, limb_labels, make_case,
                                           make_creature_mesh, mirror_map, realistic_video,
                                           realistic_vertex_features, render_feature_video, symmetry_plane,
                                           turn_frames)


def _mirrored_cloud(seed):
    """An asymmetric half (x > 0) and its mirror image, randomly rotated and shifted: the true
    plane normal and offset, the points [2n, 3], and each point's true mirror index."""
    rng = np.random.default_rng(seed)
    half = rng.standard_normal((600, 3)) * [0.4, 1.0, 0.6] + [0.5, 0.0, 0.0]
    half[:, 1] += 0.3 * half[:, 0] ** 2  # not an ellipsoid: no further symmetry planes
    half[:, 0] = np.abs(half[:, 0]) + 0.02
    pts = np.concatenate([half, half * [-1.0, 1.0, 1.0]])
    R = axis_angle_to_matrix(rng.standard_normal(3))
    t = rng.standard_normal(3)
    pts = pts @ R.T + t
    normal = R @ np.array([1.0, 0.0, 0.0])
    true_mirror = np.concatenate([np.arange(600, 1200), np.arange(600)])
    return normal, float(normal @ t), pts, true_mirror


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_symmetry_plane_found_on_a_randomly_rotated_mirrored_cloud(seed):
    normal, offset, pts, true_mirror = _mirrored_cloud(seed)
    n, off, score = symmetry_plane(pts)
    sign = np.sign(n @ normal)
    assert abs(n @ normal) > np.cos(np.radians(0.5))
    assert abs(sign * off - offset) < 1e-3
    assert score < 1e-4
    assert np.mean(mirror_map(pts, n, off) == true_mirror) > 0.99


def test_symmetry_plane_of_an_asymmetric_shape_scores_worse():
    _, _, pts, _ = _mirrored_cloud(0)
    rng = np.random.default_rng(5)
    lopsided = pts + 0.3 * rng.standard_normal(pts.shape) * (pts[:, :1] > pts[:, :1].mean())
    assert symmetry_plane(lopsided)[2] > 10 * symmetry_plane(pts)[2]


@pytest.fixture(scope="module")
def mesh():
    return make_creature_mesh(16, 24)


def test_full_sharing_makes_mirror_features_identical_and_none_keeps_them(mesh):
    V, _ = mesh
    base = feature_field(V, 16, seed=3)
    mirror = mirror_map(V)
    assert (mirror != np.arange(len(V))).mean() > 0.5  # most vertices are not on the plane
    shared = realistic_vertex_features(base, V, 4, share=1.0, drift=0.3, mirror=mirror)
    np.testing.assert_allclose(shared[:, mirror], shared, atol=1e-6)  # identical in every frame
    none = realistic_vertex_features(base, V, 4, share=0.0, drift=0.0, mirror=mirror)
    np.testing.assert_array_equal(none, np.repeat(base[None], 4, 0))
    # on an exactly mirrored point set the pairs are exact: half sharing halves their distance
    _, _, pts, true_mirror = _mirrored_cloud(1)
    base_c = feature_field(pts, 16, seed=3)
    half = realistic_vertex_features(base_c, pts, 1, share=0.5, mirror=true_mirror)[0]
    d_base = np.linalg.norm(base_c - base_c[true_mirror], axis=1)
    d_half = np.linalg.norm(half - half[true_mirror], axis=1)
    np.testing.assert_allclose(d_half, 0.5 * d_base, rtol=1e-4, atol=1e-6)  # closer, not equal
    with pytest.raises(ValueError):
        realistic_vertex_features(base, V, 4, share=1.0)


def test_drift_leaves_frame_zero_unchanged_and_grows_smoothly_to_its_size(mesh):
    V, _ = mesh
    base = feature_field(V, 16, seed=3)
    L, d = 9, 0.3
    f = realistic_vertex_features(base, V, L, drift=d)
    np.testing.assert_array_equal(f[0], base)
    rel = np.linalg.norm(f - base[None], axis=2) / np.linalg.norm(base, axis=1)[None]
    np.testing.assert_allclose(rel[-1], d, rtol=1e-4)
    np.testing.assert_allclose(rel, d * np.arange(L)[:, None] / (L - 1) * np.ones_like(rel[:1]), rtol=1e-4, atol=1e-6)
    # smooth over the surface: edge neighbours drift alike
    drift_dir = f[-1] - base
    nb = np.argsort(np.linalg.norm(V[:, None] - V[None], axis=2), axis=1)[:, 1]
    cos = np.sum(drift_dir * drift_dir[nb], 1) / (np.linalg.norm(drift_dir, axis=1) * np.linalg.norm(drift_dir[nb], axis=1))
    assert np.median(cos) > 0.9


def test_turn_rotates_by_pi_over_three_frames_about_the_vertical():
    ang = turn_frames(16)
    assert ang[0] == 0 and ang[-1] == pytest.approx(np.pi)
    ramp = np.flatnonzero((ang > 0) & (ang < np.pi))
    assert 2 <= len(ramp) <= 3 and np.all(np.diff(ang) >= 0)
    rng = np.random.default_rng(0)
    frames = np.repeat(rng.standard_normal((1, 50, 3)), 16, 0)
    joints = frames[:, :5].copy()
    tv, tj = apply_turn(frames, joints)
    np.testing.assert_array_equal(tv[0], frames[0])
    c = frames[-1].mean(0)
    np.testing.assert_allclose(tv[-1][:, [0, 2]] - c[[0, 2]], -(frames[-1][:, [0, 2]] - c[[0, 2]]), atol=1e-12)
    np.testing.assert_allclose(tv[..., 1], frames[..., 1])
    np.testing.assert_allclose(tj, tv[:, :5])


def test_dropout_fades_one_lateral_part_for_a_few_frames(mesh):
    V, F = mesh
    n, off, _ = symmetry_plane(V)
    part = lateral_part(V, n, off, fraction=0.1)
    side = V @ n - off
    assert np.all(np.sign(side[part]) == np.sign(side[part].mean()))  # one side only
    fade = dropout_fade(10, part, len(V))
    frames = np.flatnonzero(fade.max(axis=1) > 0)
    assert fade[0].max() == 0 and 3 <= len(frames) <= 6 and fade.max() == 1.0
    assert np.all(fade[:, np.setdiff1d(np.arange(len(V)), part)] == 0)
    # rendered: where the part is gone the pixels show the background, elsewhere nothing changes
    case = make_case(n_frames=10, feature_size=(22, 40), n_channels=8, supersample=2, noise=0.0,
                     mesh_resolution=(16, 24))
    bg = background_field((22, 40), 8, seed=0)
    feats = case.vertex_features
    plain = render_feature_video(case.gt_frames, F, feats, case.camera, (22, 40), 2, background=bg)
    faded = render_feature_video(case.gt_frames, F, feats, case.camera, (22, 40), 2, background=bg, fade=fade)
    np.testing.assert_array_equal(faded[fade.max(axis=1) == 0], plain[fade.max(axis=1) == 0])
    l = int(np.flatnonzero(fade.max(axis=1) == 1)[0])
    changed = np.linalg.norm(faded[l] - plain[l], axis=0) > 1e-4
    assert changed.any()
    cos_bg = np.sum(faded[l] * bg.transpose(2, 0, 1), 0)
    assert np.median(cos_bg[changed]) > np.median(np.sum(plain[l] * bg.transpose(2, 0, 1), 0)[changed])


def test_dropout_part_is_one_the_camera_sees():
    """The dropped part is centred on a seen vertex: the furthest from the plane on its side, or
    on the other side when the camera sees none of this one; label groups mostly unseen are
    skipped."""
    V = np.array([[x, y, 0.0] for x in np.linspace(-1, 1, 9) for y in np.linspace(-1, 1, 5)])
    n, off = np.array([1.0, 0.0, 0.0]), 0.0
    everything = np.ones(len(V), bool)
    np.testing.assert_array_equal(lateral_part(V, n, off, fraction=0.1, visible=everything),
                                  lateral_part(V, n, off, fraction=0.1))
    # part[0] is the part's centre (distance 0 to itself)
    assert np.isclose(V[lateral_part(V, n, off, fraction=0.1)[0], 0], 1.0)  # unseen x = 1 edge ...
    part = lateral_part(V, n, off, fraction=0.1, visible=V[:, 0] < 0.3)
    assert np.isclose(V[part[0], 0], 0.25)  # ... the furthest seen vertex on the + side instead
    part = lateral_part(V, n, off, fraction=0.1, visible=V[:, 0] < 0)
    assert np.isclose(V[part[0], 0], -1.0) and np.all(V[part, 0] < 0)  # none seen there: the other side
    labels = (V[:, 0] > 0.5).astype(int) + 2 * (V[:, 0] < -0.5)  # groups: right edge 1, left edge 2, middle 0
    np.testing.assert_array_equal(np.unique(labels[lateral_part(V, n, off, labels=labels)]), [1])
    seen = lateral_part(V, n, off, labels=labels, visible=V[:, 0] < 0.5)  # the right edge unseen
    np.testing.assert_array_equal(np.unique(labels[seen]), [2])


def test_dropout_changes_the_video_even_where_the_furthest_part_faces_away():
    """Seen from the side of the symmetry plane opposite to the furthest part (as the benchmark's
    tube is), the dropout still fades a part the camera sees: the video changes in the faded
    frames (a fade of an unseen part would leave it unchanged and test nothing)."""
    from md_classic.datasets.synthetic_rigs import look_at_camera

    V, F = make_creature_mesh(16, 24)
    n, off, _ = symmetry_plane(V)
    c = V.mean(0)
    cam = look_at_camera(c - 4.0 * np.linalg.norm(np.ptp(V, 0)) * n, c, (44, 80))
    frames = np.repeat(V[None], 10, axis=0)
    seen = first_frame_visible(frames, F, cam, (22, 40))
    assert 0 < seen.mean() < 1
    side = V @ n - off
    assert not seen[np.argmax(side)]  # the old choice: the furthest vertex, facing away
    base, bg = feature_field(V, 8, seed=1), background_field((22, 40), 8, seed=2)
    kw = dict(noise=0.0, supersample=2)
    plain = realistic_video(frames, F, base, V, cam, (22, 40), Realism(share=1.0), bg, **kw)
    faded = realistic_video(frames, F, base, V, cam, (22, 40), Realism(share=1.0, dropout=True), bg, **kw)
    fade_frames = np.flatnonzero(np.abs(faded - plain).reshape(10, -1).max(axis=1) > 1e-4)
    assert len(fade_frames) >= 3 and fade_frames.min() > 0


def test_limb_labels_pick_a_chain_of_a_rig():
    from md_classic.datasets.synthetic_rigs import make_humanoid

    rig = make_humanoid()
    labels = limb_labels(rig.parents, rig.skin_joints, rig.skin_weights)
    V = rig.to_model().rest_vertices
    n, off, score = symmetry_plane(V)
    assert score < 0.01
    part = lateral_part(V, n, off, labels=labels)
    assert 0.03 * len(V) <= len(part) <= 0.25 * len(V)
    assert len(np.unique(labels[part])) == 1
    side = V[part] @ n - off
    assert np.mean(np.sign(side) == np.sign(side.mean())) > 0.95


def test_realistic_case_and_coarse_video_size():
    kw = dict(n_frames=4, feature_size=(22, 40), n_channels=8, supersample=2, noise=0.0, mesh_resolution=(16, 24))
    unique = make_case(**kw)
    same = make_case(**kw, realism=Realism())
    np.testing.assert_array_equal(unique.features, same.features)
    real = make_case(**kw, realism=Realism(share=1.0, drift=0.3))
    np.testing.assert_allclose(real.features.shape, unique.features.shape)
    assert not np.allclose(real.features[1], unique.features[1])
    coarse = make_case(**kw, realism=Realism(share=1.0, video_to_feature=16))
    assert coarse.camera.image_size == (22 * 16, 40 * 16)
    turned = make_case(**kw, realism=Realism(turn=True))
    np.testing.assert_array_equal(turned.gt_frames[0], unique.gt_frames[0])
    assert not np.allclose(turned.gt_frames[-1], unique.gt_frames[-1])


def test_a_second_view_can_fade_the_first_views_part():
    """``dropout_visible``: the part is chosen among the given vertices instead of those this
    camera sees, so a second view of the clip loses the first view's part. Passing this camera's
    own first-frame visibility changes nothing; passing another camera's changes the part."""
    from md_classic.datasets.synthetic_rigs import look_at_camera

    V, F = make_creature_mesh(16, 24)
    n, off, _ = symmetry_plane(V)
    c = V.mean(0)
    d = 4.0 * np.linalg.norm(np.ptp(V, 0))
    cam_a = look_at_camera(c - d * n, c, (44, 80))  # from the side opposite the furthest part
    cam_b = look_at_camera(c + d * n, c, (44, 80))  # from the furthest part's side
    frames = np.repeat(V[None], 10, axis=0)
    seen_a, seen_b = (first_frame_visible(frames, F, cam, (22, 40)) for cam in (cam_a, cam_b))
    assert not np.array_equal(seen_a, seen_b)
    base, bg = feature_field(V, 8, seed=1), background_field((22, 40), 8, seed=2)
    kw = dict(noise=0.0, supersample=2)
    r = Realism(share=1.0, dropout=True)
    own = realistic_video(frames, F, base, V, cam_b, (22, 40), r, bg, **kw)
    np.testing.assert_array_equal(
        realistic_video(frames, F, base, V, cam_b, (22, 40), r, bg, dropout_visible=seen_b, **kw), own)
    part_a, part_b = (lateral_part(V, n, off, visible=s) for s in (seen_a, seen_b))
    assert len(np.intersect1d(part_a, part_b)) < len(part_a)  # the two cameras' own parts differ
    other = realistic_video(frames, F, base, V, cam_b, (22, 40), r, bg, dropout_visible=seen_a, **kw)
    assert np.abs(other - own).max() > 1e-3
