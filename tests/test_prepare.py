import numpy as np
import pytest
import trimesh

from md_classic.errors import InputError
from md_classic.models.njf import NJFModel
from md_classic.models.prepare import prepare_mesh, vertex_components, zero_area_faces


def _sphere(subdivisions=2, offset=0.0, radius=1.0):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices) + offset, np.asarray(m.faces)


def test_unchanged_mesh_is_returned_as_is():
    V, F = _sphere()
    out = prepare_mesh(V, F)
    assert not out.changed
    assert out.notes == []
    np.testing.assert_array_equal(out.vertices, V)
    np.testing.assert_array_equal(out.faces, F)
    np.testing.assert_array_equal(out.kept_vertex_index, np.arange(len(V)))


def test_keeps_largest_component_in_order():
    # Small component first so the big one's vertices are renumbered.
    Vs, Fs = _sphere(1, offset=5.0, radius=0.3)
    Vb, Fb = _sphere(2)
    V = np.concatenate([Vs, Vb])
    F = np.concatenate([Fs, Fb + len(Vs)])
    out = prepare_mesh(V, F)
    assert out.changed
    np.testing.assert_array_equal(out.vertices, Vb)
    np.testing.assert_array_equal(out.faces, Fb)
    np.testing.assert_array_equal(out.kept_vertex_index, np.arange(len(Vb)) + len(Vs))
    np.testing.assert_array_equal(V[out.kept_vertex_index], out.vertices)
    assert any("component" in n for n in out.notes)


def test_largest_by_face_count_and_order_kept_when_interleaved():
    # Big component's vertices interleaved with the small one's: relative order must survive.
    Vs, Fs = _sphere(1, offset=5.0)
    Vb, Fb = _sphere(2)
    n = len(Vs) + len(Vb)
    rng = np.random.default_rng(0)
    slots = rng.permutation(n)
    small_idx, big_idx = np.sort(slots[:len(Vs)]), np.sort(slots[len(Vs):])
    V = np.empty((n, 3))
    V[small_idx], V[big_idx] = Vs, Vb
    F = np.concatenate([small_idx[Fs], big_idx[Fb]])
    out = prepare_mesh(V, F)
    np.testing.assert_array_equal(out.kept_vertex_index, big_idx)
    np.testing.assert_array_equal(out.vertices, Vb)
    np.testing.assert_array_equal(out.faces, Fb)


def test_removes_degenerate_faces_and_their_vertices():
    V, F = _sphere(1)
    a, b = F[0, 0], F[0, 1]
    V2 = np.concatenate([V, [(V[a] + V[b]) / 2]])  # only used by a collinear face
    F2 = np.concatenate([F[:5], [[a, a, b]], F[5:], [[a, b, len(V)]]])
    out = prepare_mesh(V2, F2)
    assert out.changed
    np.testing.assert_array_equal(out.faces, F)
    np.testing.assert_array_equal(out.vertices, V)
    np.testing.assert_array_equal(out.kept_vertex_index, np.arange(len(V)))
    assert any("zero-area" in n for n in out.notes)


def test_unreferenced_vertices_dropped():
    V, F = _sphere(1)
    V2 = np.concatenate([[[9.0, 9.0, 9.0]], V])
    out = prepare_mesh(V2, F + 1)
    assert out.changed
    np.testing.assert_array_equal(out.vertices, V)
    np.testing.assert_array_equal(out.faces, F)
    np.testing.assert_array_equal(out.kept_vertex_index, np.arange(1, len(V) + 1))


def test_decimates_large_sphere():
    m = trimesh.creation.uv_sphere(radius=1.0, count=[100, 100])
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    assert len(V) > 19000
    out = prepare_mesh(V, F, max_vertices=8000)
    assert out.changed
    assert out.kept_vertex_index is None
    assert 4000 < len(out.vertices) <= 8000
    assert any("decimated" in n for n in out.notes)
    # Still a sphere, and clean enough for the NJF model.
    np.testing.assert_allclose(np.linalg.norm(out.vertices, axis=1), 1.0, atol=0.02)
    assert not zero_area_faces(out.vertices, out.faces).any()
    assert vertex_components(len(out.vertices), out.faces)[0] == 1
    NJFModel(out.vertices, out.faces)


def test_decimates_to_small_budget():
    V, F = _sphere(3)
    out = prepare_mesh(V, F, max_vertices=200)
    assert len(out.vertices) <= 200
    assert out.kept_vertex_index is None


def test_rejects_bad_input():
    V, F = _sphere(1)
    with pytest.raises(InputError):
        prepare_mesh(V[:, :2], F)
    with pytest.raises(InputError):
        prepare_mesh(V, F[:, :2])
    with pytest.raises(InputError):
        prepare_mesh(V, F + len(V))
    with pytest.raises(InputError):
        prepare_mesh(V, np.zeros((0, 3), dtype=int))
    with pytest.raises(InputError, match="zero area"):
        prepare_mesh(V, np.array([[0, 0, 1], [1, 1, 2]]))
