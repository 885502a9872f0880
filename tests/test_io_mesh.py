"""Mesh loading (native OBJ parser, trimesh formats), saving and the reference normalisation."""
from __future__ import annotations

import numpy as np
import pytest

from md_classic.errors import InputError
from md_classic.io.mesh import denormalize, load_mesh, normalize_like_reference, save_obj

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_obj_corner_forms_comments_and_order(tmp_path):
    p = write(tmp_path, "m.obj", """# a comment
mtllib m.mtl
o thing
v 0 0 0
v 1 0 0 1.0
  v\t0 1 0
vt 0 0
vt 1 0
vn 0 0 1
v 0 0 1 0.5 0.5 0.5
g group
usemtl stuff
s off
f 1 3 2
f 1/1 2/2 4/1
f 1//1 4//1 3//1
f 2/1/1 3/2/1 4/1/1
""")
    v, f = load_mesh(p)
    assert v.dtype == np.float64 and f.dtype == np.int64
    np.testing.assert_array_equal(v, TETRA_V)
    np.testing.assert_array_equal(f, TETRA_F)


def test_obj_negative_indices_are_relative(tmp_path):
    p = write(tmp_path, "neg.obj", """v 0 0 0
v 1 0 0
v 0 1 0
f -3 -1 -2
v 0 0 1
f -4 -3 -1
f 1 -1 -2
""")
    _, f = load_mesh(p)
    np.testing.assert_array_equal(f, [[0, 2, 1], [0, 1, 3], [0, 3, 2]])


def test_obj_trailing_comments(tmp_path):
    p = write(tmp_path, "tc.obj", "v 0 0 0 # origin\nv 1 0 0\nv 0 1 0\nf 1 2 3 # the face\n"
                                  "f 3 2 1   \n")
    v, f = load_mesh(p)
    np.testing.assert_array_equal(v, TETRA_V[:3])
    np.testing.assert_array_equal(f, [[0, 1, 2], [2, 1, 0]])


def test_obj_line_continuation_and_crlf(tmp_path):
    p = tmp_path / "c.obj"
    p.write_bytes(b"v 0 0 0\r\nv 1 0 0\r\nv 0 1 \\\n0\r\nf 1 2 3\r\n")
    v, f = load_mesh(p)
    np.testing.assert_array_equal(v, TETRA_V[:3])
    np.testing.assert_array_equal(f, [[0, 1, 2]])


def test_obj_large_random_mesh_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.standard_normal((5000, 3)).astype(np.float32)
    f = rng.integers(0, 5000, (9000, 3))
    save_obj(tmp_path / "big.obj", v, f)
    v2, f2 = load_mesh(tmp_path / "big.obj")
    np.testing.assert_array_equal(v2.astype(np.float32), v)  # %.9g round-trips float32
    np.testing.assert_array_equal(f2, f)


def test_save_obj_text(tmp_path):
    save_obj(tmp_path / "t.obj", TETRA_V[:3] * 0.5, np.array([[0, 1, 2]]))
    assert (tmp_path / "t.obj").read_text() == "v 0 0 0\nv 0.5 0 0\nv 0 0.5 0\nf 1 2 3\n"
    with pytest.raises(ValueError, match="face index out of range"):
        save_obj(tmp_path / "x.obj", TETRA_V, np.array([[0, 1, 4]]))


def test_quads_refused(tmp_path):
    p = write(tmp_path, "quad.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                                    "f 1 2 3 4\nf 1 2 3\nf 1/1 2/2 3/3 4/4\n")
    with pytest.raises(InputError, match=r"quad\.obj: non-triangle faces: 2 faces with more than "
                                         r"3 vertices; triangulate the mesh first"):
        load_mesh(p)


@pytest.mark.parametrize("name, text, message", [
    ("empty.obj", "# nothing\n", r"empty mesh: no vertices"),
    ("nofaces.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", r"empty mesh: no faces"),
    ("lines.obj", "v 0 0 0\nv 1 0 0\nl 1 2\n", r"not a triangle mesh"),
    ("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 inf\nf 1 2 3\n",
     r"non-finite vertex coordinates \(NaN or inf\) in 2 vertices"),
    ("range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", r"face index out of range"),
    ("negrange.obj", "v 0 0 0\nv 1 0 0\nf -1 -2 -3\nv 0 1 0\n", r"face index out of range"),
    ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", r"face index 0 is invalid"),
    ("shortv.obj", "v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"malformed vertex line 'v 0 0'"),
    ("badv.obj", "v 0 0 x\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"malformed vertex coordinates"),
    ("shortf.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", r"malformed face line 'f 1 2'"),
    ("badf.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 a\n", r"malformed face line 'f 1 2 a'"),
])
def test_obj_errors(tmp_path, name, text, message):
    p = write(tmp_path, name, text)
    with pytest.raises(InputError, match=name.replace(".", r"\.") + ": " + message):
        load_mesh(p)


def test_file_level_errors(tmp_path):
    with pytest.raises(InputError, match=r"missing\.obj: file not found"):
        load_mesh(tmp_path / "missing.obj")
    (tmp_path / "m.fbx").write_text("x")
    with pytest.raises(InputError, match=r"m\.fbx: unsupported mesh file extension '\.fbx'"):
        load_mesh(tmp_path / "m.fbx")
    (tmp_path / "bin.obj").write_bytes(b"\x00\x01\x02garbage")
    with pytest.raises(InputError, match=r"bin\.obj: unreadable \.obj file"):
        load_mesh(tmp_path / "bin.obj")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat garbage\n")
    with pytest.raises(InputError, match=r"bad\.ply: could not read mesh"):
        load_mesh(tmp_path / "bad.ply")
    (tmp_path / "d.obj").mkdir()
    with pytest.raises(InputError, match=r"d\.obj: is a directory"):
        load_mesh(tmp_path / "d.obj")


@pytest.mark.parametrize("ext", [".ply", ".off", ".stl", ".glb"])
def test_trimesh_formats(tmp_path, ext):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.Trimesh(TETRA_V, TETRA_F, process=False)
    p = tmp_path / f"m{ext}"
    mesh.export(p)
    v, f = load_mesh(p)
    assert v.dtype == np.float64 and f.dtype == np.int64
    # STL stores each triangle's corners separately, so compare the triangles themselves
    np.testing.assert_allclose(v[f], TETRA_V[TETRA_F], atol=1e-6)
    if ext in (".ply", ".off"):
        np.testing.assert_allclose(v, TETRA_V)  # vertex order kept (process=False)


def test_gltf_scene_flattened_in_world_space(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.Trimesh(TETRA_V, TETRA_F, process=False), node_name="a",
                       transform=trimesh.transformations.translation_matrix([10, 0, 0]))
    scene.add_geometry(trimesh.Trimesh(TETRA_V, TETRA_F, process=False), node_name="b")
    scene.export(tmp_path / "s.glb")
    v, f = load_mesh(tmp_path / "s.glb")
    assert v.shape == (8, 3) and f.shape == (8, 3)
    assert v[:, 0].max() == pytest.approx(11.0) and v[:, 0].min() == pytest.approx(0.0)


def test_point_cloud_is_not_a_mesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(tmp_path / "pc.ply")
    with pytest.raises(InputError, match=r"pc\.ply: not a triangle mesh"):
        load_mesh(tmp_path / "pc.ply")


def test_normalize_like_reference():
    rng = np.random.default_rng(3)
    v = rng.standard_normal((200, 3)) * [3.0, 1.0, 0.5] + [5.0, -2.0, 1.0]
    n, scale, offset = normalize_like_reference(v)
    # the torch code's steps, written out
    ref = (v - v.min()) / (v.max() - v.min())
    ref = ref - ref.min(axis=0)
    ref = ref - ref.max(axis=0) / 2
    np.testing.assert_array_equal(n, ref)
    np.testing.assert_allclose(v * scale + offset, n, atol=1e-14)
    np.testing.assert_allclose(denormalize(n, scale, offset), v, atol=1e-12)
    np.testing.assert_allclose(n.min(axis=0), -n.max(axis=0), atol=1e-15)  # centred per axis
    assert isinstance(scale, float) and offset.shape == (3,)
    with pytest.raises(InputError, match="all coincide"):
        normalize_like_reference(np.ones((4, 3)))
