import json
import struct

import numpy as np
import pytest
import trimesh

from md_classic.io.gltf import read_glb, read_morph_glb, write_morph_glb


def _animation(L=5, seed=0):
    """A small deforming icosphere: frames [L, N, 3] float32, faces [M, 3]."""
    rng = np.random.default_rng(seed)
    m = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(m.vertices)
    frames = v[None] + 0.1 * rng.standard_normal((L,) + v.shape)
    return frames.astype(np.float32), np.asarray(m.faces)


def _chunks(path):
    data = open(path, "rb").read()
    magic, version, length = struct.unpack_from("<III", data, 0)
    chunks, pos = [], 12
    while pos < length:
        clen, ctype = struct.unpack_from("<II", data, pos)
        chunks.append((ctype, clen, data[pos + 8:pos + 8 + clen]))
        pos += 8 + clen
    return data, magic, version, length, chunks


@pytest.mark.parametrize("normals", [True, False])
def test_roundtrip(tmp_path, normals):
    frames, faces = _animation()
    path = tmp_path / "anim.glb"
    write_morph_glb(path, frames, faces, fps=12.0, normals=normals)
    got, got_faces = read_morph_glb(path)
    assert got.dtype == np.float32 and got.shape == frames.shape
    np.testing.assert_allclose(got, frames, atol=1e-6)
    np.testing.assert_array_equal(got_faces, faces)


def test_roundtrip_single_frame_and_uint32_indices(tmp_path):
    rng = np.random.default_rng(1)
    n = 70000  # more vertices than uint16 can index
    frames = rng.standard_normal((1, n, 3)).astype(np.float32)
    faces = rng.integers(0, n, size=(200, 3))
    path = tmp_path / "big.glb"
    write_morph_glb(path, frames, faces)
    gltf, _ = read_glb(path)
    assert gltf["accessors"][gltf["meshes"][0]["primitives"][0]["indices"]]["componentType"] == 5125
    got, got_faces = read_morph_glb(path)
    np.testing.assert_allclose(got, frames, atol=1e-6)
    np.testing.assert_array_equal(got_faces, faces)


def test_structure(tmp_path):
    L = 4
    frames, faces = _animation(L)
    N, M = frames.shape[1], faces.shape[0]
    path = tmp_path / "anim.glb"
    write_morph_glb(path, frames, faces, fps=16.0)
    data, magic, version, length, chunks = _chunks(path)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    assert [c[0] for c in chunks] == [0x4E4F534A, 0x004E4942]
    assert all(c[1] % 4 == 0 for c in chunks)
    json_bytes, bin_bytes = chunks[0][2], chunks[1][2]
    body = json_bytes.rstrip(b" ")  # JSON chunk padding is spaces, BIN padding zeros
    assert len(json_bytes) - len(body) < 4 and body.endswith(b"}")
    g = json.loads(json_bytes)
    assert g["asset"]["version"] == "2.0" and g["asset"]["generator"] == "md_classic"
    assert g["buffers"][0]["byteLength"] <= len(bin_bytes)
    for view in g["bufferViews"]:
        assert view["byteOffset"] % 4 == 0
        assert view["byteOffset"] + view["byteLength"] <= len(bin_bytes)

    mesh = g["meshes"][0]
    assert mesh["extras"]["targetNames"] == [f"frame_{l:03d}" for l in range(L)]
    prim = mesh["primitives"][0]
    acc = g["accessors"]
    assert acc[prim["indices"]]["count"] == 3 * M
    assert acc[prim["indices"]]["componentType"] == 5123  # uint16 fits
    assert len(prim["targets"]) == L

    def floats(a):
        view = g["bufferViews"][a["bufferView"]]
        off = view["byteOffset"] + a.get("byteOffset", 0)
        width = {"SCALAR": 1, "VEC3": 3}[a["type"]]
        return np.frombuffer(bin_bytes, "<f4", a["count"] * width, off).reshape(a["count"], width)

    position_accessors = [prim["attributes"]["POSITION"]] + [t["POSITION"] for t in prim["targets"]]
    expected = [frames[0]] + [frames[l] - frames[0] for l in range(L)]
    for i, exp in zip(position_accessors, expected):
        a = acc[i]
        assert a["count"] == N and a["type"] == "VEC3" and a["componentType"] == 5126
        vals = floats(a)
        np.testing.assert_allclose(vals, exp, atol=1e-6)
        np.testing.assert_array_equal(a["min"], vals.min(axis=0))
        np.testing.assert_array_equal(a["max"], vals.max(axis=0))
    normal = floats(acc[prim["attributes"]["NORMAL"]])
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-5)

    anim = g["animations"][0]
    assert anim["channels"][0]["target"] == {"node": 0, "path": "weights"}
    sampler = anim["samplers"][anim["channels"][0]["sampler"]]
    assert sampler["interpolation"] == "LINEAR"
    t_in, t_out = acc[sampler["input"]], acc[sampler["output"]]
    np.testing.assert_allclose(floats(t_in)[:, 0], np.arange(L) / 16.0, atol=1e-7)
    assert t_in["min"] == [0.0] and t_in["max"] == pytest.approx([(L - 1) / 16.0])
    assert t_out["count"] == L * L
    np.testing.assert_array_equal(floats(t_out).reshape(L, L), np.eye(L))
    assert g["nodes"][0]["mesh"] == 0 and g["scenes"][g["scene"]]["nodes"] == [0]


def test_trimesh_loads_base_mesh(tmp_path):
    frames, faces = _animation()
    path = tmp_path / "anim.glb"
    write_morph_glb(path, frames, faces)
    loaded = trimesh.load(path)
    meshes = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    assert len(meshes) == 1
    mesh = meshes[0]
    assert len(mesh.vertices) == frames.shape[1]
    assert len(mesh.faces) == faces.shape[0]
    np.testing.assert_allclose(np.asarray(mesh.vertices), frames[0], atol=1e-6)


def test_rejects_bad_input(tmp_path):
    frames, faces = _animation()
    with pytest.raises(ValueError):
        write_morph_glb(tmp_path / "a.glb", frames[0], faces)
    with pytest.raises(ValueError):
        write_morph_glb(tmp_path / "a.glb", frames, faces + frames.shape[1])
    with pytest.raises(ValueError):
        write_morph_glb(tmp_path / "a.glb", frames, faces, fps=0)
    assert not list(tmp_path.iterdir())
