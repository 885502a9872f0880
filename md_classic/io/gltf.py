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
import re
import stat
import struct
import urllib.parse

import numpy as np

from ..errors import InputError, parse_json, reading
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
ARRAY_BUFFER = 34962  # bufferView.target of vertex attributes
ELEMENT_ARRAY_BUFFER = 34963  # bufferView.target of indices
_MODE_TRIANGLES = 4


def pad4(n: int) -> int:
    """``n`` rounded up to a multiple of 4 (glTF aligns buffer views and GLB chunks to 4 bytes)."""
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


def corner_normals(vertices: np.ndarray, faces: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """Area-weighted unit normals [n_groups, 3]: group g's normal sums the normals of the faces
    with a corner in g (groups [M, 3], one per face corner; e.g. an OBJ's vn indices, so a
    hard edge, whose sides use different vn, stays hard). Empty groups get +z."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    idx = np.asarray(groups, np.int64).ravel()
    n = np.stack([np.bincount(idx, weights=np.repeat(fn[:, k], 3), minlength=n_groups) for k in range(3)],
                 axis=1)
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-20
    n[ok] /= length[ok, None]
    n[~ok] = (0.0, 0.0, 1.0)
    return n


class BinBuilder:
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
        pad = pad4(self.size) - self.size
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
        return data + b"\x00" * (pad4(len(data)) - len(data))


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
                    fps: float = 16.0, normals: bool = True, *, texcoords: np.ndarray | None = None,
                    normal_groups: np.ndarray | None = None, primitives=None, look: dict | None = None,
                    name: str = "md_classic") -> None:
    """Write a vertex animation as a binary glTF 2.0 file with one morph target per frame.

    frames: [L, N, 3] vertex positions per frame; faces: [M, 3] triangle vertex indices;
    fps: playback rate (key ``l`` sits at time ``l / fps`` seconds).
    normals: also store frame 0's vertex normals and per-target normal displacements, so
    viewers shade the deforming mesh correctly (costs another N * 12 bytes per frame).
    texcoords: [N, 2] TEXCOORD_0 (glTF convention, t down); normal_groups: [N] vertices of one
    group share one normal (vertices split at a UV seam stay smooth); primitives: list of
    (face rows [k], material index or None), one primitive each sharing the vertex data
    (default: all faces, no material); look: {"materials", "textures", "samplers": glTF JSON
    lists, "images": [(bytes, mime)]} (the images are embedded). name: the animation's name.
    """
    frames, faces = _check_animation(frames, faces)
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    L, N, _ = frames.shape
    if normal_groups is not None:
        groups = np.asarray(normal_groups, np.int64)
        n_groups = int(groups.max()) + 1
        corner_groups = groups[faces]

        def frame_normals(v):
            return corner_normals(v, faces, corner_groups, n_groups)[groups]
    else:
        def frame_normals(v):
            return vertex_normals(v, faces)
    if primitives is None:
        primitives = [(np.arange(len(faces)), None)]

    b = BinBuilder()
    idx = []
    for rows, _ in primitives:
        # 65535 is the primitive-restart value for uint16, which glTF forbids as an index
        f = faces[np.asarray(rows, np.int64)]
        if N <= 65535:
            idx.append(b.add(f.astype(np.uint16).ravel(), 5123, "SCALAR", ELEMENT_ARRAY_BUFFER, min_max=True))
        else:
            idx.append(b.add(f.astype(np.uint32).ravel(), 5125, "SCALAR", ELEMENT_ARRAY_BUFFER, min_max=True))

    base = frames[0].astype(np.float32)
    attributes = {"POSITION": b.add(base, 5126, "VEC3", ARRAY_BUFFER, min_max=True)}
    if normals:
        n0 = frame_normals(frames[0])
        attributes["NORMAL"] = b.add(n0.astype(np.float32), 5126, "VEC3", ARRAY_BUFFER)
    if texcoords is not None:
        tc = np.asarray(texcoords, np.float32)
        if tc.shape != (N, 2) or not np.all(np.isfinite(tc)):
            raise ValueError(f"texcoords must be finite [{N}, 2], got {list(tc.shape)}")
        attributes["TEXCOORD_0"] = b.add(tc, 5126, "VEC2", ARRAY_BUFFER)

    targets = []
    for l in range(L):
        # displacement from the *stored* base, so base + target reproduces frames[l] in float32
        disp = (frames[l] - base.astype(np.float64)).astype(np.float32)
        target = {"POSITION": b.add(disp, 5126, "VEC3", ARRAY_BUFFER, min_max=True)}
        if normals:
            dn = (frame_normals(frames[l]) - n0).astype(np.float32)
            target["NORMAL"] = b.add(dn, 5126, "VEC3", ARRAY_BUFFER)
        targets.append(target)

    times = (np.arange(L, dtype=np.float64) / fps).astype(np.float32)
    t_in = b.add(times, 5126, "SCALAR", min_max=True)
    weights = np.eye(L, dtype=np.float32)  # row k = all target weights at key k
    t_out = b.add(weights.ravel(), 5126, "SCALAR")

    images = []
    for data, mime in (look or {}).get("images", []):
        b.add(np.frombuffer(data, np.uint8), 5121, "SCALAR")
        b.accessors.pop()  # an image is a bare buffer view, not an accessor
        images.append({"bufferView": len(b.buffer_views) - 1, "mimeType": mime})
    prims = []
    materials = (look or {}).get("materials") or []
    for (rows, material), ind in zip(primitives, idx):
        attrs = attributes
        # TEXCOORD_0 only where the material samples a texture (validators flag it unused)
        if "TEXCOORD_0" in attrs and (material is None or '"index"' not in json.dumps(materials[material])):
            attrs = {k: v for k, v in attributes.items() if k != "TEXCOORD_0"}
        prim = {"attributes": attrs, "indices": ind, "mode": _MODE_TRIANGLES, "targets": targets}
        if material is not None:
            prim["material"] = int(material)
        prims.append(prim)

    names = [f"frame_{l:03d}" for l in range(L)]
    gltf = {
        "asset": {"version": "2.0", "generator": "md_classic"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "animated_mesh"}],
        "meshes": [{
            "name": "animated_mesh",
            "primitives": prims,
            # rest pose = frame 0 (target 0 is a zero displacement, so its weight is harmless)
            "weights": [1.0] + [0.0] * (L - 1),
            "extras": {"targetNames": names},
        }],
        "animations": [{
            "name": name,
            # glTF keeps seconds only; the fitted frame rate and range, for tools that read extras
            "extras": {"fps": fps, "frame_range": [0, L - 1]},
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            "samplers": [{"input": t_in, "output": t_out, "interpolation": "LINEAR"}],
        }],
        "buffers": [],
        "bufferViews": b.buffer_views,
        "accessors": b.accessors,
    }
    for key in ("materials", "textures", "samplers", "extensionsUsed"):
        if (look or {}).get(key):
            gltf[key] = look[key]
    if images:
        gltf["images"] = images
    bin_chunk = b.blob()
    gltf["buffers"].append({"byteLength": len(bin_chunk)})

    json_bytes = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    json_bytes += b" " * (pad4(len(json_bytes)) - len(json_bytes))
    total = 12 + 8 + len(json_bytes) + 8 + len(bin_chunk)
    out = b"".join([
        struct.pack("<III", GLB_MAGIC, GLB_VERSION, total),
        struct.pack("<II", len(json_bytes), CHUNK_JSON), json_bytes,
        struct.pack("<II", len(bin_chunk), CHUNK_BIN), bin_chunk,
    ])
    _atomic_write(path, out)


# ----------------------------------------------------------------------------- reading
#
# Everything below treats the file as hostile: the JSON's structure is checked before it is
# walked, every buffer view and accessor is checked against the bytes actually present before
# a numpy view is built, and buffers are read only from data: URIs or regular files inside the
# asset's folder, at most byteLength bytes each. Problems raise ValueError (an InputError
# naming the file where the path is known); callers wrap them with errors.reading.

_MAX_JSON_DEPTH = 64  # the glTF schema nests about 8 deep; this leaves room for extras
_MIN_STRIDE, _MAX_STRIDE = 4, 252  # byteStride bounds from the specification
_ZEROS_FLOOR = 1 << 20  # bytes a bufferView-less accessor may always claim (tiny files)
_URI_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")
MALFORMED = (KeyError, IndexError, TypeError, AttributeError)  # a structure we did not check


def read_glb(path: str | os.PathLike) -> tuple[dict, bytes | None]:
    """Parse a .glb container: returns (glTF JSON dict, BIN chunk bytes or None).

    The JSON's structure is checked (:func:`check_structure`); InputError naming the file
    for anything malformed.
    """
    with reading(path, "glTF file"):
        with open(path, "rb") as fh:
            data = fh.read()
    if len(data) < 12:
        raise InputError(path, "too short for a GLB file")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC:
        raise InputError(path, "not a binary glTF file (bad magic)")
    if version != 2:
        raise InputError(path, f"unsupported GLB version {version}")
    if length > len(data):
        raise InputError(path, f"truncated GLB ({len(data)} of {length} bytes)")
    gltf, bin_chunk = None, None
    pos = 12
    while pos + 8 <= length:
        clen, ctype = struct.unpack_from("<II", data, pos)
        if pos + 8 + clen > length:
            raise InputError(path, f"GLB chunk at byte {pos} claims {clen} bytes, beyond the "
                                   f"file's {length}")
        body = data[pos + 8:pos + 8 + clen]
        if ctype == CHUNK_JSON and gltf is None:
            gltf = parse_json(path, body, "glTF JSON chunk", _MAX_JSON_DEPTH)
        elif ctype == CHUNK_BIN and bin_chunk is None:
            bin_chunk = body
        pos += 8 + pad4(clen)  # unknown chunk types are skipped, as the spec requires
    if gltf is None:
        raise InputError(path, "GLB has no JSON chunk")
    _check_structure_of(path, gltf)
    return gltf, bin_chunk


def read_gltf(path: str | os.PathLike) -> tuple[dict, bytes | None]:
    """A .glb (by its magic) or a .gltf JSON file -> (checked JSON dict, BIN chunk or None)."""
    with reading(path, "glTF file"):
        with open(path, "rb") as fh:
            magic = fh.read(4)
    if magic == b"glTF":
        return read_glb(path)
    with reading(path, "glTF file"):
        with open(path, "rb") as fh:
            data = fh.read()
    gltf = parse_json(path, data, "glTF file", _MAX_JSON_DEPTH)
    _check_structure_of(path, gltf)
    return gltf, None


# ----------------------------------------------------------------------------- structure

# What each top-level array's entries may hold, for the fields md_classic reads:
# "index:<array>" an index into that array, "indices:<array>" a list of them, "count" an
# integer >= 0, "int", "str", "bool", "numbers" / "numbers:N" a list of (N) numbers, "object".
_SCHEMA = {
    "scenes": {"nodes": "indices:nodes"},
    "nodes": {"children": "indices:nodes", "mesh": "index:meshes", "skin": "index:skins",
              "camera": "index:cameras", "matrix": "numbers:16", "translation": "numbers:3",
              "rotation": "numbers:4", "scale": "numbers:3", "weights": "numbers"},
    "meshes": {"primitives": "objects", "weights": "numbers"},
    "skins": {"joints": "indices:nodes", "inverseBindMatrices": "index:accessors",
              "skeleton": "index:nodes"},
    "accessors": {"bufferView": "index:bufferViews", "byteOffset": "count", "componentType": "int",
                  "count": "count", "type": "str", "normalized": "bool", "sparse": "object"},
    "bufferViews": {"buffer": "index:buffers", "byteOffset": "count", "byteLength": "count",
                    "byteStride": "count"},
    "buffers": {"byteLength": "count", "uri": "str"},
    "images": {"uri": "str", "bufferView": "index:bufferViews", "mimeType": "str"},
    "animations": {"channels": "objects", "samplers": "objects"},
}
_REQUIRED = {"accessors": ("componentType", "count", "type"), "bufferViews": ("buffer", "byteLength"),
             "buffers": ("byteLength",), "skins": ("joints",)}
_PRIMITIVE = {"attributes": "object", "indices": "index:accessors", "mode": "int",
              "targets": "objects", "material": "index:materials"}
_SPARSE = {"count": "count", "indices": "object", "values": "object"}
_SPARSE_PART = {"bufferView": "index:bufferViews", "byteOffset": "count", "componentType": "int"}
_SAMPLER = {"input": "index:accessors", "output": "index:accessors", "interpolation": "str"}
_CHANNEL = {"target": "object"}
_TARGET = {"node": "index:nodes", "path": "str"}


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_fields(gltf: dict, obj, spec: dict, where: str, required=()) -> None:
    if not isinstance(obj, dict):
        raise ValueError(f"{where} is a {type(obj).__name__}, expected an object")
    for key in required:
        if key not in obj:
            raise ValueError(f"{where} has no {key!r}")
    for key, kind in spec.items():
        if key not in obj:
            continue
        v, at = obj[key], f"{where}.{key}"
        kind, _, arg = kind.partition(":")
        if kind in ("index", "indices"):
            n = len(gltf.get(arg, []))
            vals = v if kind == "indices" else [v]
            if kind == "indices" and not isinstance(v, list):
                raise ValueError(f"{at} is {_short(v)}, expected a list of indices into {arg}")
            for x in vals:
                if not _is_int(x) or not 0 <= x < n:
                    raise ValueError(f"{at} is {_short(v)}, expected "
                                     f"{'indices' if kind == 'indices' else 'an index'} into "
                                     f"{arg} (0..{n - 1})" if n else
                                     f"{at} is {_short(v)}, but the file has no {arg}")
        elif kind == "count" and not (_is_int(v) and v >= 0):
            raise ValueError(f"{at} is {_short(v)}, expected an integer >= 0")
        elif kind == "int" and not _is_int(v):
            raise ValueError(f"{at} is {_short(v)}, expected an integer")
        elif kind == "str" and not isinstance(v, str):
            raise ValueError(f"{at} is {_short(v)}, expected a string")
        elif kind == "bool" and not isinstance(v, bool):
            raise ValueError(f"{at} is {_short(v)}, expected true or false")
        elif kind == "object" and not isinstance(v, dict):
            raise ValueError(f"{at} is {_short(v)}, expected an object")
        elif kind == "objects":
            if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
                raise ValueError(f"{at} is {_short(v)}, expected a list of objects")
        elif kind == "numbers":
            if (not isinstance(v, list) or (arg and len(v) != int(arg))
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise ValueError(f"{at} is {_short(v)}, expected a list of "
                                 f"{arg + ' ' if arg else ''}numbers")


def _short(v) -> str:
    text = json.dumps(v) if isinstance(v, (dict, list, str, int, float, bool, type(None))) else repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def check_structure(gltf) -> None:
    """ValueError unless every part of the glTF JSON md_classic reads has the right type and
    every index it holds points at an existing entry (nodes, meshes, accessors, ...).

    After this, readers may index the document without further type or range checks.
    """
    if not isinstance(gltf, dict):
        raise ValueError(f"the glTF JSON is a {type(gltf).__name__}, expected an object")
    for key in _SCHEMA:
        if key in gltf and not isinstance(gltf[key], list):
            raise ValueError(f"{key} is {_short(gltf[key])}, expected a list")
    for key in ("materials", "cameras", "textures"):
        if key in gltf and not isinstance(gltf[key], list):
            raise ValueError(f"{key} is {_short(gltf[key])}, expected a list")
    if "scene" in gltf:
        _check_fields(gltf, gltf, {"scene": "index:scenes"}, "glTF")
    ext = gltf.get("extensionsRequired", [])
    if not isinstance(ext, list) or not all(isinstance(e, str) for e in ext):
        raise ValueError("extensionsRequired must be a list of strings")
    for key, spec in _SCHEMA.items():
        for i, obj in enumerate(gltf.get(key, [])):
            _check_fields(gltf, obj, spec, f"{key}[{i}]", _REQUIRED.get(key, ()))
    for m, mesh in enumerate(gltf.get("meshes", [])):
        for p, prim in enumerate(mesh.get("primitives", [])):
            where = f"meshes[{m}].primitives[{p}]"
            _check_fields(gltf, prim, _PRIMITIVE, where, ("attributes",))
            sets = [(f"{where}.attributes", prim["attributes"])]
            sets += [(f"{where}.targets[{t}]", tgt) for t, tgt in enumerate(prim.get("targets", []))]
            for at, attrs in sets:
                for name, v in attrs.items():
                    _check_fields(gltf, {name: v}, {name: "index:accessors"}, at)
    for a, acc in enumerate(gltf.get("accessors", [])):
        if "sparse" in acc:
            where = f"accessors[{a}].sparse"
            _check_fields(gltf, acc["sparse"], _SPARSE, where, ("count", "indices", "values"))
            _check_fields(gltf, acc["sparse"]["indices"], _SPARSE_PART, f"{where}.indices",
                          ("bufferView", "componentType"))
            _check_fields(gltf, acc["sparse"]["values"], _SPARSE_PART, f"{where}.values",
                          ("bufferView",))
    for a, anim in enumerate(gltf.get("animations", [])):
        samplers = anim.get("samplers", [])
        for s, smp in enumerate(samplers):
            _check_fields(gltf, smp, _SAMPLER, f"animations[{a}].samplers[{s}]", ("input", "output"))
        for c, ch in enumerate(anim.get("channels", [])):
            where = f"animations[{a}].channels[{c}]"
            _check_fields(gltf, ch, _CHANNEL, where, ("sampler", "target"))
            if not _is_int(ch["sampler"]) or not 0 <= ch["sampler"] < len(samplers):
                raise ValueError(f"{where}.sampler is {_short(ch['sampler'])}, expected an index "
                                 f"into animations[{a}].samplers (0..{len(samplers) - 1})")
            _check_fields(gltf, ch["target"], _TARGET, f"{where}.target")


def _check_structure_of(path, gltf) -> None:
    try:
        check_structure(gltf)
    except ValueError as exc:
        raise InputError(path, f"malformed glTF: {exc}") from None


# ----------------------------------------------------------------------------- buffers

def resolve_local_uri(base_dir: str, uri, what: str) -> str:
    """The real path of a file a glTF references by relative ``uri`` from ``base_dir``.

    ValueError unless the URI is relative (no scheme, not absolute) and, with symlinks
    resolved, names something inside ``base_dir``: a file never makes md_classic read
    outside its own folder.
    """
    if not isinstance(uri, str) or not uri or "\x00" in uri:
        raise ValueError(f"{what} has an invalid uri {_short(uri)}")
    if _URI_SCHEME.match(uri):
        raise ValueError(f"{what} uri {_short(uri)} is not a relative file reference (only "
                         f"data: URIs and files inside the asset's folder are read)")
    rel = urllib.parse.unquote(uri.split("#", 1)[0].split("?", 1)[0])
    if not rel or os.path.isabs(rel) or rel.startswith(("/", "\\")) or "\x00" in rel:
        raise ValueError(f"{what} uri {_short(uri)} is an absolute path; only files inside the "
                         f"asset's folder are read")
    base = os.path.realpath(base_dir)
    real = os.path.realpath(os.path.join(base, rel))
    if os.path.commonpath([base, real]) != base:
        raise ValueError(f"{what} uri {_short(uri)} points outside the asset's folder {base}")
    return real


def read_local_file(real: str, what: str, limit: int | None = None) -> bytes:
    """At most ``limit`` bytes (all if None) of the regular file ``real`` (ValueError for
    devices, FIFOs, directories; opened non-blocking so a FIFO cannot hang the read)."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(real, flags)
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{what} {os.path.basename(real)!r} is not a regular file")
        if limit is not None and st.st_size < limit:
            raise ValueError(f"{what} file {os.path.basename(real)!r} has {st.st_size} bytes, "
                             f"fewer than its byteLength {limit}")
        return fh.read(-1 if limit is None else limit)


def check_local_uris(path, gltf: dict, kinds=("images",)) -> None:
    """InputError naming ``path`` unless every uri of the given kinds ("images", "buffers")
    is a data: URI or names a regular file inside the asset's folder. For images this runs
    when the asset is loaded, long before an export embeds them; for a mesh read through
    trimesh it runs before trimesh opens anything."""
    base_dir = os.path.dirname(os.path.abspath(os.fspath(path)))
    for kind in kinds:
        entries = gltf.get(kind, [])
        if not isinstance(entries, list):
            raise InputError(path, f"malformed glTF: {kind} is not a list")
        for i, entry in enumerate(entries):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if uri is None or (isinstance(uri, str) and uri.startswith("data:")):
                continue
            what = f"{kind[:-1]} {i}"
            with reading(path, "glTF file"):
                try:
                    real = resolve_local_uri(base_dir, uri, what)
                    if not stat.S_ISREG(os.stat(real).st_mode):
                        raise ValueError(f"{what} uri {_short(uri)} is not a regular file")
                except FileNotFoundError:
                    raise InputError(path, f"{what} uri {_short(uri)}: file not found") from None
                except ValueError as exc:
                    raise InputError(path, str(exc)) from None


def _data_uri(uri: str, what: str, length: int | None) -> bytes:
    header, sep, payload = uri.partition(",")
    if not sep or not header.endswith(";base64"):
        raise ValueError(f"{what} has a data: URI that is not base64")
    if length is not None and len(payload) * 3 // 4 + 3 < length:
        raise ValueError(f"{what}: its data: URI holds fewer bytes than its byteLength {length}")
    data = base64.b64decode(payload, validate=True)
    if length is not None and len(data) < length:
        raise ValueError(f"{what}: its data: URI holds {len(data)} bytes, fewer than its "
                         f"byteLength {length}")
    return data if length is None else data[:length]


def buffer_bytes(gltf: dict, index: int, bin_chunk: bytes | None, base_dir: str) -> bytes:
    """Buffer ``index``'s first byteLength bytes (GLB BIN chunk, data: URI or local file)."""
    buf = gltf["buffers"][index]
    length = buf["byteLength"]
    what = f"buffer {index}"
    uri = buf.get("uri")
    if uri is None:
        if index != 0 or bin_chunk is None:
            raise ValueError(f"{what} has no uri and there is no GLB BIN chunk")
        if len(bin_chunk) < length:
            raise ValueError(f"{what}: the GLB BIN chunk has {len(bin_chunk)} bytes, fewer than "
                             f"its byteLength {length}")
        return bin_chunk[:length]
    if uri.startswith("data:"):
        return _data_uri(uri, what, length)
    return read_local_file(resolve_local_uri(base_dir, uri, what), what, length)


def used_buffers(gltf: dict) -> list[int]:
    """Indices of the buffers some bufferView uses, ascending (the others are never read)."""
    return sorted({int(v["buffer"]) for v in gltf.get("bufferViews", [])})


class BufferCache:
    """Buffer bytes on first use, for :func:`read_accessor`."""

    def __init__(self, gltf: dict, bin_chunk: bytes | None, base_dir: str):
        self.gltf, self.bin_chunk, self.base_dir = gltf, bin_chunk, base_dir
        self.cache: dict[int, bytes] = {}
        self._total: int | None = None

    def __call__(self, i: int) -> bytes:
        if i not in self.cache:
            self.cache[i] = buffer_bytes(self.gltf, i, self.bin_chunk, self.base_dir)
        return self.cache[i]

    def total(self) -> int:
        """Bytes of all used buffers (what a zero-filled accessor may claim, see read_accessor)."""
        if self._total is None:
            self._total = sum(len(self(i)) for i in used_buffers(self.gltf))
        return self._total


# ----------------------------------------------------------------------------- accessors

def _component(code, where: str) -> np.dtype:
    if code not in _COMPONENT_DTYPES:
        raise ValueError(f"{where}: componentType {_short(code)} is not a glTF component type")
    return np.dtype(_COMPONENT_DTYPES[code]).newbyteorder("<")


def _read_view(gltf, view_index, offset, count, dtype, width, buffers, where="accessor",
               strided=True) -> np.ndarray:
    """``count`` elements of ``width`` components from a buffer view -> [count, width].

    Every byte range is checked against the view and the view against its buffer before any
    array is built; strided (interleaved) rows are cut out of a padded, reshaped byte array,
    so no view can reach outside the buffer whatever the file claims.
    ``strided=False``: ignore byteStride (sparse indices and values are tightly packed).
    """
    view = gltf["bufferViews"][view_index]
    buf = buffers(view["buffer"])
    v_off, v_len = view.get("byteOffset", 0), view["byteLength"]
    if v_off + v_len > len(buf):
        raise ValueError(f"bufferView {view_index} (bytes {v_off}..{v_off + v_len}) overruns "
                         f"buffer {view['buffer']} of {len(buf)} bytes")
    dtype = np.dtype(dtype).newbyteorder("<")
    comp = dtype.itemsize
    item = comp * width
    stride = view.get("byteStride") if strided else None
    if stride is None:
        stride = item
    elif not (_MIN_STRIDE <= stride <= _MAX_STRIDE and stride % comp == 0 and stride >= item):
        raise ValueError(f"{where}: bufferView {view_index} byteStride {stride} is invalid for "
                         f"elements of {width} x {comp} bytes (need {_MIN_STRIDE}..{_MAX_STRIDE}, a "
                         f"multiple of {comp}, at least {item})")
    if count == 0:
        return np.zeros((0, width), dtype=dtype)
    extent = offset + (count - 1) * stride + item
    if extent > v_len:
        raise ValueError(f"{where}: {count} elements of {item} bytes at byteOffset {offset}"
                         f"{f' with byteStride {stride}' if stride != item else ''} need {extent} "
                         f"bytes, but bufferView {view_index} has {v_len}")
    lo = v_off + offset
    if stride == item:
        return np.frombuffer(buf, dtype=dtype, count=count * width, offset=lo).reshape(count, width)
    span = count * stride
    if lo + span <= len(buf):
        raw = np.frombuffer(buf, dtype=np.uint8, count=span, offset=lo)
    else:  # the last element's row padding lies past the buffer's end: copy, padded
        raw = np.zeros(span, dtype=np.uint8)
        raw[:extent - offset] = np.frombuffer(buf, dtype=np.uint8, count=extent - offset, offset=lo)
    rows = raw.reshape(count, stride)[:, :item]
    return np.ascontiguousarray(rows).view(dtype).reshape(count, width)


def read_accessor(gltf: dict, index: int, bin_chunk: bytes | None = None,
                  base_dir: str = ".", buffers=None) -> np.ndarray:
    """Accessor ``index`` as an array [count, components] (float64 if normalized, else native).

    The JSON must have passed :func:`check_structure`. ValueError for any accessor or view
    that does not fit its data. An accessor without bufferView is zeros (the spec); its size
    may not exceed the file's buffers (or 1 MiB), so a tiny file cannot claim terabytes.
    ``buffers``: a shared buffer source (``BufferCache``), else one is made from bin_chunk/base_dir.
    """
    if buffers is None:
        buffers = BufferCache(gltf, bin_chunk, base_dir)
    acc = gltf["accessors"][index]
    where = f"accessor {index}"
    dtype = _component(acc["componentType"], where)
    if acc["type"] not in _TYPE_SIZES:
        raise ValueError(f"{where}: type {_short(acc['type'])} is not a glTF accessor type")
    width = _TYPE_SIZES[acc["type"]]
    count = acc["count"]
    if "bufferView" in acc:
        out = _read_view(gltf, acc["bufferView"], acc.get("byteOffset", 0), count, dtype, width,
                         buffers, where).copy()
    else:
        need = count * width * dtype.itemsize
        allowed = max(buffers.total(), _ZEROS_FLOOR)
        if need > allowed:
            raise ValueError(f"{where} has no bufferView and claims {count} elements "
                             f"({need} bytes of zeros), more than the file's {allowed} bytes of "
                             f"buffers could describe")
        out = np.zeros((count, width), dtype=dtype)  # the spec: no bufferView means zeros
    sparse = acc.get("sparse")
    if sparse:
        si, sv, n = sparse["indices"], sparse["values"], sparse["count"]
        if not 1 <= n <= count:
            raise ValueError(f"{where}: sparse count {n} must lie in 1..{count}")
        idt = _component(si["componentType"], f"{where} sparse indices")
        if idt.kind != "u":
            raise ValueError(f"{where}: sparse indices must be unsigned integers")
        ind = _read_view(gltf, si["bufferView"], si.get("byteOffset", 0), n, idt, 1, buffers,
                         f"{where} sparse indices", strided=False)[:, 0].astype(np.int64)
        if ind.max() >= count:
            raise ValueError(f"{where}: sparse index {int(ind.max())} is beyond its {count} elements")
        val = _read_view(gltf, sv["bufferView"], sv.get("byteOffset", 0), n, dtype, width, buffers,
                         f"{where} sparse values", strided=False)
        out[ind] = val
    if acc.get("normalized", False):
        if dtype.kind == "f":
            raise ValueError(f"{where}: normalized is only allowed for integer components")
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

    Returns (frames [L, N, 3] float32, faces [M, 3] int64). InputError naming the file for
    anything malformed.
    """
    gltf, bin_chunk = read_glb(path)
    with reading(path, "glTF file", malformed=MALFORMED):
        return _morph_frames(path, gltf, bin_chunk)


def _morph_frames(path, gltf, bin_chunk):
    base_dir = os.path.dirname(os.path.abspath(os.fspath(path)))
    buffers = BufferCache(gltf, bin_chunk, base_dir)

    def acc(i):
        return read_accessor(gltf, i, buffers=buffers)

    nodes = gltf.get("nodes", [])
    node_index = next((i for i, n in enumerate(nodes) if "mesh" in n), None)
    if node_index is None:
        raise InputError(path, "no node references a mesh")
    mesh = gltf["meshes"][nodes[node_index]["mesh"]]
    if not mesh.get("primitives"):
        raise InputError(path, "the mesh has no primitives")
    prim = mesh["primitives"][0]
    if prim.get("mode", _MODE_TRIANGLES) != _MODE_TRIANGLES:
        raise InputError(path, f"primitive mode {prim['mode']} is not TRIANGLES")
    if "POSITION" not in prim["attributes"]:
        raise InputError(path, "the primitive has no POSITION")

    base = acc(prim["attributes"]["POSITION"]).astype(np.float64)
    N = len(base)
    if "indices" in prim:
        faces = acc(prim["indices"]).astype(np.int64).reshape(-1, 3)
    else:
        faces = np.arange(N, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= N):
        raise InputError(path, f"face indices outside [0, {N})")
    targets = [acc(t["POSITION"]).astype(np.float64) if "POSITION" in t else np.zeros((N, 3))
               for t in prim.get("targets", [])]
    if any(t.shape != (N, 3) for t in targets):
        raise InputError(path, f"morph targets must hold {N} VEC3 displacements")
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

    # L frames of N vertices come from L x T weights and T x N displacements: with T = 1 a
    # small file could claim a huge product, so the frames may not outgrow the file's data
    need = len(weights) * N * 3 * 8
    allowed = 8 * max(buffers.total(), _ZEROS_FLOOR)
    if need > allowed:
        raise InputError(path, f"{len(weights)} frames of {N} vertices ({need} bytes) from "
                               f"{buffers.total()} bytes of buffers: refusing to expand that much")
    frames = np.repeat(base[None], len(weights), axis=0)
    if T:
        frames += np.einsum("kt,tnc->knc", weights, np.stack(targets))
    return frames.astype(np.float32), faces
