"""Binary glTF 2.0 (.glb) export of a vertex animation as morph targets, and a reader for it.

The animation is stored as one mesh whose base ``POSITION`` is frame 0 and which carries one
morph target per frame holding ``frames[l] - frames[0]``. A single animation channel drives the
node's morph ``weights``: at key time ``l / fps`` target ``l`` has weight 1 and every other
target 0, so LINEAR interpolation between keys blends the two neighbouring frames exactly as a
per-vertex linear interpolation of positions would.

The file is written by hand (``json`` + ``struct``) following the glTF 2.0 specification:
GLB header, a JSON chunk padded with spaces, a BIN chunk padded with zeros, every buffer view
starting on a 4-byte boundary. :func:`read_morph_glb` parses a .glb generically (accessors,
buffer views, strides, component types, sparse accessors) rather than assuming our own layout,
so it also reads morph-target animations written by other tools.
"""
from __future__ import annotations

import base64
import json
import os
import struct

import numpy as np

from .atomic import atomic_write_bytes

GLB_MAGIC = 0x46546C67  # b"glTF" little-endian
GLB_VERSION = 2
CHUNK_JSON = 0x4E4F534A  # b"JSON"
CHUNK_BIN = 0x004E4942  # b"BIN\0"

# componentType codes from the glTF 2.0 specification
_COMPONENT_DTYPES = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
_TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_MODE_TRIANGLES = 4


def _pad4(n: int) -> int:
    return (n + 3) & ~3


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals [N, 3] of a triangle mesh (vertices [N, 3], faces [M, 3]).

    Vertices touched by no (non-degenerate) face get +z: glTF requires unit-length normals.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # the cross product's length is twice the area, so summing it weights by area for free
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    idx = f.ravel()
    for k in range(3):
        n[:, k] = np.bincount(idx, weights=np.repeat(fn[:, k], 3), minlength=len(v))
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-20
    n[ok] /= length[ok, None]
    n[~ok] = (0.0, 0.0, 1.0)
    return n


class _BinBuilder:
    """Accumulates buffer views and accessors for one GLB binary chunk."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0
        self.buffer_views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, data: np.ndarray, component_type: int, type_: str, target: int | None = None,
            min_max: bool = False) -> int:
        """Append ``data`` (already in its storage dtype) as a buffer view + accessor; returns the accessor index."""
        raw = np.ascontiguousarray(data).astype(data.dtype.newbyteorder("<"), copy=False).tobytes()
        # every view starts 4-byte aligned, which satisfies any component's alignment rule
        pad = _pad4(self.size) - self.size
        if pad:
            self.parts.append(b"\x00" * pad)
            self.size += pad
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.buffer_views.append(view)
        self.parts.append(raw)
        self.size += len(raw)
        width = _TYPE_SIZES[type_]
        acc = {"bufferView": len(self.buffer_views) - 1, "componentType": component_type,
               "count": int(data.size // width), "type": type_}
        if min_max:
            flat = data.reshape(-1, width)
            if np.issubdtype(data.dtype, np.floating):
                acc["min"] = [float(x) for x in flat.min(axis=0)]
                acc["max"] = [float(x) for x in flat.max(axis=0)]
            else:
                acc["min"] = [int(x) for x in flat.min(axis=0)]
                acc["max"] = [int(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def blob(self) -> bytes:
        data = b"".join(self.parts)
        return data + b"\x00" * (_pad4(len(data)) - len(data))


def _check_animation(frames: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    frames = np.asarray(frames)
    faces = np.asarray(faces)
    if frames.ndim != 3 or frames.shape[2] != 3 or frames.shape[0] < 1 or frames.shape[1] < 1:
        raise ValueError(f"frames must have shape [L, N, 3] with L, N >= 1, got {list(frames.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < 1:
        raise ValueError(f"faces must have shape [M, 3] with M >= 1, got {list(faces.shape)}")
    if not np.issubdtype(faces.dtype, np.integer):
        if not np.all(faces == np.round(faces)):
            raise ValueError("faces must hold integer vertex indices")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= frames.shape[1]:
        raise ValueError(f"faces index vertices outside [0, {frames.shape[1]})")
    if not np.all(np.isfinite(frames)):
        raise ValueError("frames contain NaN or inf")
    return frames.astype(np.float64), faces


def _atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory (no half-written files)."""
    atomic_write_bytes(path, data)


def write_morph_glb(path: str | os.PathLike, frames: np.ndarray, faces: np.ndarray,
                    fps: float = 16.0, normals: bool = True) -> None:
    """Write a vertex animation as a binary glTF 2.0 file with one morph target per frame.

    frames: [L, N, 3] vertex positions per frame; faces: [M, 3] triangle vertex indices;
    fps: playback rate (key ``l`` sits at time ``l / fps`` seconds).
    normals: also store frame 0's vertex normals and per-target normal displacements, so
    viewers shade the deforming mesh correctly (costs another N * 12 bytes per frame).
    """
    frames, faces = _check_animation(frames, faces)
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    L, N, _ = frames.shape

    b = _BinBuilder()
    # 65535 is the primitive-restart value for uint16, which glTF forbids as an index
    if N <= 65535:
        idx = b.add(faces.astype(np.uint16).ravel(), 5123, "SCALAR", _ELEMENT_ARRAY_BUFFER, min_max=True)
    else:
        idx = b.add(faces.astype(np.uint32).ravel(), 5125, "SCALAR", _ELEMENT_ARRAY_BUFFER, min_max=True)

    base = frames[0].astype(np.float32)
    attributes = {"POSITION": b.add(base, 5126, "VEC3", _ARRAY_BUFFER, min_max=True)}
    if normals:
        n0 = vertex_normals(frames[0], faces)
        attributes["NORMAL"] = b.add(n0.astype(np.float32), 5126, "VEC3", _ARRAY_BUFFER)

    targets = []
    for l in range(L):
        # displacement from the *stored* base, so base + target reproduces frames[l] in float32
        disp = (frames[l] - base.astype(np.float64)).astype(np.float32)
        target = {"POSITION": b.add(disp, 5126, "VEC3", _ARRAY_BUFFER, min_max=True)}
        if normals:
            dn = (vertex_normals(frames[l], faces) - n0).astype(np.float32)
            target["NORMAL"] = b.add(dn, 5126, "VEC3", _ARRAY_BUFFER)
        targets.append(target)

    times = (np.arange(L, dtype=np.float64) / fps).astype(np.float32)
    t_in = b.add(times, 5126, "SCALAR", min_max=True)
    weights = np.eye(L, dtype=np.float32)  # row k = all target weights at key k
    t_out = b.add(weights.ravel(), 5126, "SCALAR")

    names = [f"frame_{l:03d}" for l in range(L)]
    gltf = {
        "asset": {"version": "2.0", "generator": "md_classic"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "animated_mesh"}],
        "meshes": [{
            "name": "animated_mesh",
            "primitives": [{"attributes": attributes, "indices": idx, "mode": _MODE_TRIANGLES,
                            "targets": targets}],
            # rest pose = frame 0 (target 0 is a zero displacement, so its weight is harmless)
            "weights": [1.0] + [0.0] * (L - 1),
            "extras": {"targetNames": names},
        }],
        "animations": [{
            "name": "morph",
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            "samplers": [{"input": t_in, "output": t_out, "interpolation": "LINEAR"}],
        }],
        "buffers": [],
        "bufferViews": b.buffer_views,
        "accessors": b.accessors,
    }
    bin_chunk = b.blob()
    gltf["buffers"].append({"byteLength": len(bin_chunk)})

    json_bytes = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    json_bytes += b" " * (_pad4(len(json_bytes)) - len(json_bytes))
    total = 12 + 8 + len(json_bytes) + 8 + len(bin_chunk)
    out = b"".join([
        struct.pack("<III", GLB_MAGIC, GLB_VERSION, total),
        struct.pack("<II", len(json_bytes), CHUNK_JSON), json_bytes,
        struct.pack("<II", len(bin_chunk), CHUNK_BIN), bin_chunk,
    ])
    _atomic_write(path, out)


# ----------------------------------------------------------------------------- reading

def read_glb(path: str | os.PathLike) -> tuple[dict, bytes | None]:
    """Parse a .glb container: returns (glTF JSON dict, BIN chunk bytes or None)."""
    with open(path, "rb") as fh:
        data = fh.read()
    if len(data) < 12:
        raise ValueError(f"{os.fspath(path)}: too short for a GLB file")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC:
        raise ValueError(f"{os.fspath(path)}: not a binary glTF file (bad magic)")
    if version != 2:
        raise ValueError(f"{os.fspath(path)}: unsupported GLB version {version}")
    if length > len(data):
        raise ValueError(f"{os.fspath(path)}: truncated GLB ({len(data)} of {length} bytes)")
    gltf, bin_chunk = None, None
    pos = 12
    while pos + 8 <= length:
        clen, ctype = struct.unpack_from("<II", data, pos)
        body = data[pos + 8:pos + 8 + clen]
        if ctype == CHUNK_JSON and gltf is None:
            gltf = json.loads(body.decode("utf-8"))
        elif ctype == CHUNK_BIN and bin_chunk is None:
            bin_chunk = body
        pos += 8 + _pad4(clen)  # unknown chunk types are skipped, as the spec requires
    if gltf is None:
        raise ValueError(f"{os.fspath(path)}: GLB has no JSON chunk")
    return gltf, bin_chunk


def _buffer_bytes(gltf: dict, index: int, bin_chunk: bytes | None, base_dir: str) -> bytes:
    buf = gltf["buffers"][index]
    uri = buf.get("uri")
    if uri is None:
        if index != 0 or bin_chunk is None:
            raise ValueError(f"buffer {index} has no uri and there is no GLB BIN chunk")
        return bin_chunk
    if uri.startswith("data:"):
        return base64.b64decode(uri.split(",", 1)[1])
    with open(os.path.join(base_dir, uri), "rb") as fh:
        return fh.read()


def _read_view(gltf, view_index, offset, count, dtype, width, buffers) -> np.ndarray:
    """``count`` elements of ``width`` components from a buffer view, honouring byteStride."""
    view = gltf["bufferViews"][view_index]
    buf = buffers(view["buffer"])
    start = view.get("byteOffset", 0) + offset
    item = np.dtype(dtype).itemsize * width
    stride = view.get("byteStride", item) or item
    if count == 0:
        return np.zeros((0, width), dtype=dtype)
    if stride == item:
        return np.frombuffer(buf, dtype=np.dtype(dtype).newbyteorder("<"), count=count * width,
                             offset=start).reshape(count, width)
    # interleaved: view each element row through a strided byte window
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(buf, dtype=np.uint8, offset=start), shape=(count, item), strides=(stride, 1))
    return np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder("<")).reshape(count, width)


def read_accessor(gltf: dict, index: int, bin_chunk: bytes | None = None,
                  base_dir: str = ".") -> np.ndarray:
    """Accessor ``index`` as an array [count, components] (float64 if normalized, else native)."""
    cache: dict[int, bytes] = {}

    def buffers(i):
        if i not in cache:
            cache[i] = _buffer_bytes(gltf, i, bin_chunk, base_dir)
        return cache[i]

    acc = gltf["accessors"][index]
    dtype = _COMPONENT_DTYPES[acc["componentType"]]
    width = _TYPE_SIZES[acc["type"]]
    count = acc["count"]
    if "bufferView" in acc:
        out = _read_view(gltf, acc["bufferView"], acc.get("byteOffset", 0), count, dtype, width,
                         buffers).copy()
    else:
        out = np.zeros((count, width), dtype=dtype)  # the spec: no bufferView means zeros
    sparse = acc.get("sparse")
    if sparse:
        si, sv = sparse["indices"], sparse["values"]
        ind = _read_view(gltf, si["bufferView"], si.get("byteOffset", 0), sparse["count"],
                         _COMPONENT_DTYPES[si["componentType"]], 1, buffers)[:, 0].astype(np.int64)
        val = _read_view(gltf, sv["bufferView"], sv.get("byteOffset", 0), sparse["count"],
                         dtype, width, buffers)
        out[ind] = val
    if acc.get("normalized", False):
        # signed types map to [-1, 1] with max(c / max_int, -1), unsigned to [0, 1]
        info = np.iinfo(dtype)
        out = np.maximum(out.astype(np.float64) / info.max, -1.0)
    return out


def read_morph_glb(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read back a morph-target vertex animation from a .glb file.

    Uses the first mesh primitive (triangles) of the first node that has a mesh; each keyframe
    of the animation channel that drives that node's ``weights`` becomes one frame
    ``base + sum_t w_t * target_t``. Without such a channel the mesh's default weights give a
    single frame.

    Returns (frames [L, N, 3] float32, faces [M, 3] int64).
    """
    gltf, bin_chunk = read_glb(path)
    base_dir = os.path.dirname(os.path.abspath(os.fspath(path)))

    def acc(i):
        return read_accessor(gltf, i, bin_chunk, base_dir)

    nodes = gltf.get("nodes", [])
    node_index = next((i for i, n in enumerate(nodes) if "mesh" in n), None)
    if node_index is None:
        raise ValueError(f"{os.fspath(path)}: no node references a mesh")
    mesh = gltf["meshes"][nodes[node_index]["mesh"]]
    prim = mesh["primitives"][0]
    if prim.get("mode", _MODE_TRIANGLES) != _MODE_TRIANGLES:
        raise ValueError(f"{os.fspath(path)}: primitive mode {prim['mode']} is not TRIANGLES")

    base = acc(prim["attributes"]["POSITION"]).astype(np.float64)
    N = len(base)
    if "indices" in prim:
        faces = acc(prim["indices"]).astype(np.int64).reshape(-1, 3)
    else:
        faces = np.arange(N, dtype=np.int64).reshape(-1, 3)
    targets = [acc(t["POSITION"]).astype(np.float64) if "POSITION" in t else np.zeros((N, 3))
               for t in prim.get("targets", [])]
    T = len(targets)

    weights = None
    for anim in gltf.get("animations", []):
        for ch in anim.get("channels", []):
            tgt = ch.get("target", {})
            if tgt.get("node") == node_index and tgt.get("path") == "weights":
                sampler = anim["samplers"][ch["sampler"]]
                keys = acc(sampler["input"]).shape[0]
                w = acc(sampler["output"]).astype(np.float64).ravel()
                if sampler.get("interpolation") == "CUBICSPLINE":
                    # each key stores (in-tangent, value, out-tangent); keep the values
                    w = w.reshape(keys, 3, T)[:, 1]
                weights = w.reshape(keys, T)
                break
        if weights is not None:
            break
    if weights is None:
        default = nodes[node_index].get("weights", mesh.get("weights", [0.0] * T))
        weights = np.asarray(default, dtype=np.float64).reshape(1, T)

    frames = np.repeat(base[None], len(weights), axis=0)
    if T:
        frames += np.einsum("kt,tnc->knc", weights, np.stack(targets))
    return frames.astype(np.float32), faces
