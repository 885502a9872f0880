"""The fast (Gram) render loss equals the simple path: render the image, then cosine."""
import numpy as np

from helpers import OffsetModel, front_camera, icosphere, render_simple
from md_classic.objectives import ReferenceObjective, unit_features
from md_classic.core.render import cosine_distance
from md_classic.core.reproject import reproject_reference


def test_fast_render_loss_equals_simple_path():
    rng = np.random.default_rng(1)
    V, F = icosphere(2)
    L, A, h, w = 3, 16, 12, 16
    cam_video = front_camera((48, 64))
    cam = cam_video.scaled((h, w))
    feats = rng.standard_normal((L, A, h, w)).astype(np.float32)
    ref = unit_features(feats[0]).reshape(h, w, A)
    R = reproject_reference(V, F, ref, cam_video)
    model = OffsetModel(V, F)
    obj = ReferenceObjective(model, cam, feats, R)
    p = np.tile(model.p_init, (L, 1)) + 0.02 * rng.standard_normal((L, model.n_params))
    _, terms = obj.value(p)
    Vs = model.vertices(p)
    total = 0.0
    for l in range(L):
        img, _ = render_simple(R, F, Vs[l], cam)
        target = unit_features(feats[l]).reshape(h, w, A)
        total += cosine_distance(img, target).sum()
    simple = 5.0 * total / (L * h * w)
    assert abs(simple - terms["render"]) < 1e-5 * simple
    # fit error (foreground mean) agrees with the simple path too
    fe = obj.fit_error(p)
    img, buf = render_simple(R, F, Vs[1], cam)
    d = cosine_distance(img, unit_features(feats[1]).reshape(h, w, A))
    assert abs(d[buf.mask].mean() - fe[1]) < 1e-5
    # the unmoved mesh's error (one cast for every frame) equals fit_error of that pose repeated
    casts = obj.n_casts
    static = obj.static_error(p[1])
    assert obj.n_casts == casts + 1
    np.testing.assert_allclose(static, obj.fit_error(np.tile(p[1], (L, 1))), rtol=1e-12, atol=1e-14)
    rgb = ReferenceObjective(model, cam, feats, R, render_loss="mse")  # the RGB baseline's distance too
    np.testing.assert_allclose(rgb.static_error(p[2]), rgb.fit_error(np.tile(p[2], (L, 1))), rtol=1e-12)


def test_reprojection_visibility_and_features():
    V, F = icosphere(2)
    cam = front_camera((48, 64))
    A = 4
    rng = np.random.default_rng(0)
    ref = rng.standard_normal((12, 16, A)).astype(np.float32)
    R = reproject_reference(V, F, ref, cam)
    # the camera looks along +z from z = -2: the near (z < 0) hemisphere is visible
    assert R.visible_vertices[V[:, 2] < -0.2].all()
    assert not R.visible_vertices[V[:, 2] > 0.2].any()
    assert np.all(R.vertex_features[~R.visible_vertices] == 0)
    assert np.all(R.visible_vertices[F[R.render_faces]])
    # constant reference map: every visible vertex samples that constant (away from the border)
    const = np.ones((12, 16, A), np.float32) / 2
    Rc = reproject_reference(V, F, const, cam)
    assert np.allclose(Rc.vertex_features[Rc.visible_vertices], 0.5, atol=1e-6)
    # background of a constant map filled with its own mean stays constant
    assert np.allclose(Rc.background, 0.5, atol=1e-6)


def test_background_features_equal_the_filled_resize_definition():
    # resize_down(fill(resize_up(ref), footprint, mean of the upsampled map)), built densely
    from md_classic.core.reproject import background_features, resize_matrix

    rng = np.random.default_rng(4)
    h, w, A, H, W = 6, 10, 3, 24, 40
    ref = rng.standard_normal((h, w, A))
    footprint = np.zeros((H, W), bool)
    footprint[5:17, 8:30] = True
    footprint[20, 3] = True
    Uh, Uw = resize_matrix(h, H).toarray(), resize_matrix(w, W).toarray()
    Dh, Dw = resize_matrix(H, h).toarray(), resize_matrix(W, w).toarray()
    up = np.einsum("Yy,yxa,Xx->YXa", Uh, ref, Uw)
    up[footprint] = up.mean()
    want = np.einsum("yY,YXa,xX->yxa", Dh, up, Dw)
    np.testing.assert_allclose(background_features(ref.astype(np.float32), footprint), want, atol=1e-5)


def test_row_kron_is_the_kron_rows():
    import scipy.sparse as sp

    from md_classic.core.reproject import resize_matrix, row_kron

    X, Y = resize_matrix(5, 13).tocsr(), resize_matrix(7, 11).tocsr()
    ys, xs = np.array([0, 3, 12, 12, 6]), np.array([10, 0, 4, 5, 5])
    want = sp.kron(X, Y, format="csr")[ys * 11 + xs].toarray()
    np.testing.assert_allclose(row_kron(X[ys], Y[xs]).toarray(), want, atol=1e-15)


def test_blocked_and_lazy_face_gram_equal_the_formula(monkeypatch):
    import md_classic.core.render as render_mod
    from md_classic.core.render import LazyFaceGram, face_gram

    rng = np.random.default_rng(4)
    a = rng.standard_normal((30, 16)).astype(np.float32)
    faces = rng.integers(0, 30, (50, 3))
    f = a[faces].astype(np.float64)
    want = np.einsum("mia,mja->mij", f, f)
    monkeypatch.setattr(render_mod, "GRAM_CHUNK", 7)  # several blocks, a ragged last one
    np.testing.assert_array_equal(face_gram(a, faces), want)
    lazy = LazyFaceGram(a, faces)
    for local in (np.array([3, 3, 49]), np.arange(0, 50, 2), np.arange(50)[::-1]):
        np.testing.assert_array_equal(lazy[local], want[local])
    assert lazy.done.all() and len(lazy) == 50
