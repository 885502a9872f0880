import numpy as np

from helpers import front_camera, icosphere
from md_classic.core.raycast import cast_face_buffer, cast_face_ids


def test_backends_agree_and_barycentrics_reconstruct_hits():
    V, F = icosphere(3)
    cam = front_camera((40, 56))
    a = cast_face_ids(V, F, cam, "open3d")
    b = cast_face_ids(V, F, cam, "embreex")
    assert (a >= 0).sum() > 200
    assert np.mean(a == b) > 0.995  # both are Embree; ties on shared edges may differ
    buf = cast_face_buffer(V, F, cam)
    m = buf.mask
    assert np.allclose(buf.bary[m].sum(1), 1, atol=1e-5)
    assert (buf.bary[m] > -1e-4).all()
    # hit points lie on the sphere (radius 0.5 polyhedron: within the flat-face sag)
    from md_classic.core.camera import pixel_rays
    o, d = pixel_rays(cam)
    hits = o + buf.depth.ravel()[m.ravel(), None] * d[m.ravel()]
    r = np.linalg.norm(hits, axis=1)
    assert np.all((r > 0.48) & (r < 0.5001))
    # interpolating vertices with the barycentrics reproduces the same points
    P = np.einsum("fi,fij->fj", buf.bary[m].astype(np.float64), V[F[buf.face_id[m]]])
    assert np.abs(P - hits).max() < 1e-4


def test_miss_everything():
    V, F = icosphere(1)
    cam = front_camera((8, 8), dist=-2.0)  # mesh behind the camera
    buf = cast_face_buffer(V, F, cam)
    assert not buf.mask.any() and np.isinf(buf.depth).all()


def test_points_inside_a_closed_mesh_by_ray_parity():
    import trimesh

    from md_classic.core.raycast import points_inside

    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.5, 1.5, (3000, 3))
    truth = (np.abs(pts) < np.array([1.0, 0.5, 0.25])).all(axis=1)
    got = points_inside(box.vertices, box.faces, pts)
    assert got.dtype == bool and got.shape == (3000,)
    np.testing.assert_array_equal(got, truth)
    # two spheres that overlap, as one mesh: a point just outside one sphere's surface and
    # inside the other counts as inside (what the fit's interpenetration measures); trimesh's
    # contains_points agrees everywhere
    a = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    b = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    b.apply_translation((1.2, 0.0, 0.0))
    both = trimesh.util.concatenate([a, b])
    probe = np.array([[1.02, 0.0, 0.0], [-1.05, 0.0, 0.0], [0.1, 0.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(points_inside(both.vertices, both.faces, probe), [True, False, True, False])
    cloud = rng.uniform(-1.5, 2.7, (4000, 3))
    np.testing.assert_array_equal(points_inside(both.vertices, both.faces, cloud),
                                  both.ray.contains_points(cloud))
