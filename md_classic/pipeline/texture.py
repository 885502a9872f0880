"""``md-classic texture``: single-view projective texturing, the CPU half of the paper's texturing.

The GPU side turns ``prepare``'s depth map and mask into a stylised image (a depth ControlNet);
this module puts that image back on the mesh, from the same camera:

* faces the camera sees (hit first by some pixel-centre ray at the image's resolution) take
  the image by projection: each corner's UV is its projected pixel position;
* hidden faces take the nearest visible texel: each corner gets the UV of the nearest (3-D)
  vertex of a seen face (the paper: "invisible vertices take the nearest visible vertex's
  texture coordinate");
* the texture is the image with the pixels off the mesh filled by the nearest on-mesh pixel's
  colour, so that filtering at the silhouette never pulls the image's background onto the mesh.

Outputs: ``textured.glb`` (glTF 2.0: POSITION, NORMAL, TEXCOORD_0, a PNG baseColor texture, in
the input mesh's coordinates), ``texture.png``, ``conditioning.png`` (the image on the mesh's
footprint over a background: the video model's input image), ``texture.json``.
"""
from __future__ import annotations

import io
import json
import os
import struct

import numpy as np

from ..core.camera import Camera, load_camera, project
from ..errors import InputError
from .prepare_inputs import load_png, refuse_foreign_output, save_png, write_json, write_marker


def _fill_background(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """image [H, W, 3] uint8, mask [H, W] bool -> the image with every pixel off the mask
    replaced by the nearest on-mask pixel's colour (Euclidean distance transform)."""
    from scipy.ndimage import distance_transform_edt

    if mask.all():
        return image.copy()
    _, (ii, jj) = distance_transform_edt(~mask, return_indices=True)
    return image[ii, jj]


def project_texture(vertices: np.ndarray, faces: np.ndarray, camera: Camera, backend: str = "open3d") -> dict:
    """Per-corner UVs of a projective texture from ``camera`` (its image_size is the image's).

    vertices [N, 3] (in the camera's frame), faces [M, 3]. Returns ``corner_uv`` [M, 3, 2]
    (glTF texture coordinates: (u / W, v / H), origin at the image's top-left), ``seen_faces``
    [M] bool, ``seen_vertices`` [N] bool, ``mask`` [H, W] bool (the footprint), ``face_id``
    [H, W]. Raises InputError(None, ...) if the camera sees no face.
    """
    from scipy.spatial import cKDTree

    from ..core.raycast import cast_face_ids, visibility_from_face_ids

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    H, W = camera.image_size
    face_id = cast_face_ids(V, F, camera, backend)
    seen_faces, seen_vertices = visibility_from_face_ids(face_id, F, len(V))
    if not seen_faces.any():
        raise InputError(None, "the camera sees none of the mesh")
    uv_pix, _ = project(V, camera)
    uv = uv_pix / np.array([W, H], np.float64)
    seen_idx = np.flatnonzero(seen_vertices)
    _, nearest = cKDTree(V[seen_idx]).query(V)
    donor = seen_idx[nearest]  # each vertex's nearest seen vertex (itself when seen)
    corner = np.where(seen_faces[:, None], F, donor[F])  # hidden faces: all corners from donors
    corner_uv = np.clip(uv[corner], 0.0, 1.0)
    return {"corner_uv": corner_uv, "corner_vertex": F, "seen_faces": seen_faces,
            "seen_vertices": seen_vertices, "mask": face_id >= 0, "face_id": face_id}


def _png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    return buf.getvalue()


def write_textured_glb(path, vertices: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray,
                       texture: np.ndarray) -> dict:
    """A glTF 2.0 binary of one textured mesh.

    vertices [N, 3] and faces [M, 3] (the output's coordinates), corner_uv [M, 3, 2],
    texture [h, w, 3] uint8. Corners sharing a vertex and a UV share one glTF vertex (seams
    between different UVs get their own), in face order. Returns {"vertices", "faces"}
    counts of the written primitive.
    """
    from ..io.gltf import ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER, BinBuilder, pad4, vertex_normals

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    uv32 = np.asarray(corner_uv, np.float32).reshape(-1, 2)
    keys = np.concatenate([F.reshape(-1, 1).astype(np.float64), uv32.astype(np.float64)], axis=1)
    uniq, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # glTF vertices in first-use order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    idx = rank[inverse.ravel()].reshape(-1, 3)
    src = F.reshape(-1)[first[order]]
    pos = V[src].astype(np.float32)
    nrm = vertex_normals(V, F)[src].astype(np.float32)
    tex = uv32[first[order]]

    b = BinBuilder()
    n = len(pos)
    if n < 65535:
        ind = b.add(idx.astype(np.uint16).ravel(), 5123, "SCALAR", ELEMENT_ARRAY_BUFFER, min_max=True)
    else:
        ind = b.add(idx.astype(np.uint32).ravel(), 5125, "SCALAR", ELEMENT_ARRAY_BUFFER, min_max=True)
    attrs = {"POSITION": b.add(pos, 5126, "VEC3", ARRAY_BUFFER, min_max=True),
             "NORMAL": b.add(nrm, 5126, "VEC3", ARRAY_BUFFER),
             "TEXCOORD_0": b.add(tex, 5126, "VEC2", ARRAY_BUFFER)}
    png = _png_bytes(texture)
    # the image's bufferView: no accessor, no target (glTF forbids a target on image views)
    pad = pad4(b.size) - b.size
    if pad:
        b.parts.append(b"\x00" * pad)
        b.size += pad
    b.buffer_views.append({"buffer": 0, "byteOffset": b.size, "byteLength": len(png)})
    b.parts.append(png)
    b.size += len(png)
    image_view = len(b.buffer_views) - 1
    bin_chunk = b.blob()
    gltf = {
        "asset": {"version": "2.0", "generator": "md_classic texture"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "textured_mesh"}],
        "meshes": [{"name": "textured_mesh",
                    "primitives": [{"attributes": attrs, "indices": ind, "mode": 4, "material": 0}]}],
        "materials": [{"name": "projected", "doubleSided": True,
                       "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                "roughnessFactor": 1.0}}],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}],
        "images": [{"bufferView": image_view, "mimeType": "image/png"}],
        "buffers": [{"byteLength": len(bin_chunk)}],
        "bufferViews": b.buffer_views,
        "accessors": b.accessors,
    }
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * (pad4(len(js)) - len(js))
    total = 12 + 8 + len(js) + 8 + len(bin_chunk)
    data = b"".join([struct.pack("<III", 0x46546C67, 2, total), struct.pack("<II", len(js), 0x4E4F534A), js,
                     struct.pack("<II", len(bin_chunk), 0x004E4942), bin_chunk])
    with open(path, "wb") as fh:
        fh.write(data)
    return {"vertices": int(n), "faces": int(len(F))}


def _parse_color(text: str) -> np.ndarray:
    try:
        c = [int(x) for x in text.split(",")]
    except ValueError:
        c = []
    if len(c) != 3 or not all(0 <= x <= 255 for x in c):
        raise InputError(None, f"--background-color must be R,G,B in 0..255, got {text!r}")
    return np.array(c, np.uint8)


def texture_mesh(mesh, camera, image, out_dir, *, background=None, background_color="255,255,255") -> dict:
    """Project ``image`` (a stylised PNG seen by ``camera``) onto ``mesh``; write out_dir.

    camera: a params.json (the mesh is normalised as the torch code does, as the fit does) or
    an opencv camera JSON (mesh coordinates); its resolution is scaled to the image's (same
    aspect ratio required). background: an image of the same size for conditioning.png
    (default: ``background_color``, white as the torch code's DynamiCrafter setting).
    Returns the texture.json summary.
    """
    from ..io.atomic import atomic_output_dir
    from ..io.mesh import load_mesh, normalize_like_reference

    refuse_foreign_output(out_dir, inputs=[mesh, camera, image, background])
    mesh, camera, image = os.fspath(mesh), os.fspath(camera), os.fspath(image)
    V, F = load_mesh(mesh)
    img = load_png(image)
    if img.dtype != np.uint8:
        raise InputError(image, "the stylised image must be 8-bit RGB(A)")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    rgb = img[..., :3]
    H, W = rgb.shape[:2]
    cam, normalise = load_camera(camera, (H, W) if _is_params(camera) else None)
    if not normalise and tuple(cam.image_size) != (H, W):
        h0, w0 = cam.image_size
        if abs((h0 / w0) / (H / W) - 1.0) > 0.01:
            raise InputError(image, f"image of {H}x{W} does not have the camera's aspect ratio ({h0}x{w0})")
        cam = cam.scaled((H, W))
    V_cam = normalize_like_reference(V)[0] if normalise else V
    try:
        tex = project_texture(V_cam, F, cam)
    except InputError as e:
        raise InputError(camera, e.problem) from None
    mask = tex["mask"]
    if background is not None:
        bg = load_png(background)
        if bg.dtype != np.uint8 or bg.shape[:2] != (H, W):
            raise InputError(background, f"background must be an 8-bit image of {H}x{W}")
        bg = bg[..., :3] if bg.ndim == 3 else np.repeat(bg[..., None], 3, axis=2)
    else:
        bg = np.broadcast_to(_parse_color(background_color), (H, W, 3))
    conditioning = np.where(mask[..., None], rgb, bg).astype(np.uint8)
    texture = _fill_background(rgb, mask)
    summary = {"written_by": "md_classic texture", "mesh": os.path.abspath(mesh),
               "camera": os.path.abspath(camera), "image": os.path.abspath(image), "size": [H, W],
               "faces": int(len(F)), "seen_faces": int(tex["seen_faces"].sum()),
               "seen_vertices": int(tex["seen_vertices"].sum()), "footprint_pixels": int(mask.sum()),
               "hidden_faces": "corners take the UV of the nearest seen vertex",
               "coordinates": "textured.glb is in the input mesh's coordinates"}
    with atomic_output_dir(out_dir) as tmp:
        t = os.fspath(tmp)
        summary["gltf"] = write_textured_glb(os.path.join(t, "textured.glb"), V, F, tex["corner_uv"], texture)
        save_png(os.path.join(t, "texture.png"), texture)
        save_png(os.path.join(t, "conditioning.png"), conditioning)
        write_json(os.path.join(t, "texture.json"), summary)
        write_marker(t, "texture")
    return summary


def _is_params(path: str) -> bool:
    try:
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
    except (OSError, ValueError):
        return False  # load_camera reports the problem
    return isinstance(d, dict) and d.get("convention") != "opencv"


def add_texture_arguments(subparsers) -> None:
    p = subparsers.add_parser("texture", help="project a stylised image onto the mesh: textured glTF + "
                                              "the conditioning image")
    p.add_argument("--mesh", required=True, help="the mesh (e.g. prepare's mesh.obj)")
    p.add_argument("--camera", required=True, help="camera JSON the image was made from (params.json / camera.json)")
    p.add_argument("--image", required=True, help="stylised image (PNG), e.g. a depth ControlNet's output")
    p.add_argument("--out", required=True, help="new output folder (or one md_classic wrote)")
    p.add_argument("--background", default=None, help="background image for conditioning.png (same size)")
    p.add_argument("--background-color", default="255,255,255", help="background colour R,G,B (default white)")
    p.set_defaults(run=run_texture)


def run_texture(args) -> int:
    s = texture_mesh(args.mesh, args.camera, args.image, args.out, background=args.background,
                     background_color=args.background_color)
    print(f"md-classic: textured {s['seen_faces']} of {s['faces']} faces from the image "
          f"(the rest from the nearest seen texel) -> {os.path.abspath(args.out)}")
    return 0
