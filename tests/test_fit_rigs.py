"""Fitting rigged characters: CesiumMan's walk (shared data) end to end, and skeletal export."""
import os
from pathlib import Path

import numpy as np
import pytest

from md_classic.core.camera import Camera, camera_from_pytorch3d
from md_classic.pipeline.fit import fit
from md_classic.core.metrics import mpjpe
from md_classic.models.gltf_skin import load_gltf_skin, posed_at, sample_animation
from md_classic.datasets.synthetic import feature_field, render_feature_video

DATA = Path(os.environ.get("MD_CLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
CESIUM = DATA / "cesium_man" / "CesiumMan.glb"
needs_cesium = pytest.mark.skipif(not CESIUM.exists(), reason=f"CesiumMan not found at {CESIUM} (set MD_CLASSIC_DATA)")


def front_camera_at(center, dist=2.6, size=(352, 640)):
    c0 = camera_from_pytorch3d(dist, 10.0, 30.0, image_size=size)
    return Camera(c0.K, c0.R, c0.t - c0.R @ center, c0.image_size)


@pytest.fixture(scope="module")
def cesium_case():
    asset = load_gltf_skin(CESIUM)
    clip = asset.animations[0]
    L = 12
    times = np.linspace(clip.start, clip.end, L)
    model = asset.to_model()
    params = sample_animation(asset, 0, times)
    V = model.to_asset_units(model.vertices(params))
    J = model.joints(params)
    start = posed_at(asset, 0, times[0])
    cam = front_camera_at((V[0].min(0) + V[0].max(0)) / 2)
    feats = render_feature_video(V, model.faces, feature_field(V[0], 16), cam, (44, 80), supersample=4,
                                 noise=0.01)
    return start, cam, feats, V, J


@needs_cesium
def test_cesium_walk_recovers_motion_and_exports(cesium_case, tmp_path):
    asset, cam, feats, V, J = cesium_case
    r = fit(asset, cam, feats, model="skin", progress=False)
    assert r.extra["objective"] == "correspondence"
    L = len(V)
    static = mpjpe(np.repeat(J[:1], L, 0), J).mean()
    err = mpjpe(r.joints, J).mean()
    assert err < 0.9 * static, (err, static)
    assert np.abs(r.vertices[0] - V[0]).max() < 1e-5  # reference frame pinned, asset units
    assert r.joints.shape == J.shape and len(r.joint_names) == J.shape[1]
    assert r.extra["match_stats"][1]["inlier_share"] > 0.5
    out = tmp_path / "out"
    r.save(out, fps=12, preview=False)
    z = np.load(out / "result.npz")
    assert z["joints"].shape == J.shape
    # animation.glb is a skeletal animation on the original skin: re-read, sample, skin
    back = load_gltf_skin(out / "animation.glb")
    m = back.to_model()
    clip = back.animations[0]
    keys = np.arange(L) / 12.0
    pv = m.to_asset_units(m.vertices(sample_animation(back, 0, keys)))
    diag = np.linalg.norm(V[0].max(0) - V[0].min(0))
    assert np.abs(pv - r.vertices).max() < 1e-4 * diag


def _scaled_asset(asset, k):
    """The same asset in other units (x k): vertices, joint offsets, bind matrices, ancestors."""
    import dataclasses

    def scale_t(T):
        T = np.array(T, dtype=np.float64, copy=True)
        T[..., :3, 3] *= k
        return T

    return dataclasses.replace(asset, bind_vertices=asset.bind_vertices * k, rest_local=scale_t(asset.rest_local),
                               inverse_bind=scale_t(asset.inverse_bind), root_parent=scale_t(asset.root_parent))


@needs_cesium
def test_cesium_in_centimetres_gives_the_same_fit(cesium_case, monkeypatch):
    """Fitting happens in a normalised frame: an asset in cm gives the metre result x 100.

    With float64 skinning products: the fit's float32 ones round differently in the two units,
    and along the non-convex path that difference grows (measured: joints 0.7% of the mesh
    diagonal apart after these 80 iterations), which would hide a units bug of that size."""
    import md_classic.pipeline.fit as fit_mod

    monkeypatch.setattr(fit_mod, "FIT_POSING_DTYPE", np.float64)
    asset, cam, feats, V, J = cesium_case
    from md_classic.optim.optimize import SmoothOptions

    opts = SmoothOptions(schedule=(("huber", 40), ("geman_mcclure", 40)))
    r_m = fit(asset, cam, feats, model="skin", progress=False, smooth_options=opts)
    cam_cm = Camera(cam.K, cam.R, 100.0 * cam.t, cam.image_size)
    r_cm = fit(_scaled_asset(asset, 100.0), cam_cm, feats, model="skin", progress=False, smooth_options=opts)
    diag = np.linalg.norm(V[0].max(0) - V[0].min(0))
    assert np.abs(r_cm.joints / 100.0 - r_m.joints).max() < 1e-3 * diag
    assert np.abs(r_cm.vertices / 100.0 - r_m.vertices).max() < 1e-3 * diag
    assert abs(r_cm.loss - r_m.loss) < 1e-4 * abs(r_m.loss)
