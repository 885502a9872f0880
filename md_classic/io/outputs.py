"""Writing a fit's outputs: result.npz, frames/*.obj, animation.glb, preview.gif (+ .mp4),
report.json and report.html.

All files go into a temporary sibling directory that replaces the output directory only when
everything has been written, so an interrupted or failed run never leaves a half-written one;
md_classic replaces only a folder it wrote (or an empty one), see :mod:`.output_dir`.
"""
from __future__ import annotations

import json
import os

import numpy as np

from .. import interrupt
from .atomic import atomic_output_dir
from .output_dir import MARKER, check_fps, check_free_space, check_output_dir
from .gltf import write_morph_glb
from .mesh import save_obj


def json_default(o):
    """``json.dump(default=)`` for the report: numpy scalars and arrays as Python numbers and lists."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def estimate_output_bytes(result, preview: bool = True) -> int:
    """A generous estimate of the bytes :func:`write_outputs` writes for ``result``."""
    L, N = result.vertices.shape[:2]
    M = len(result.faces)
    om = getattr(result, "output_mesh", None)
    tex = 0
    if om is not None:  # the input mesh is written (corners may split: count 3 vertices per face)
        N, M = max(N, om.n_vertices, 3 * len(om.faces)), max(M, len(om.faces))
        if om.look is not None:  # vt/vn lines and corner indices per frame, textures twice
            N += 0 if om.look.uv is None else len(om.look.uv)
            M *= 3
            tex = 2 * sum(len(m.texture) for m in om.look.materials if m.texture is not None)
    P = result.params.shape[1] if result.params.ndim == 2 else 0
    per_frame_obj = 40 * N + 24 * M  # "v %.9g %.9g %.9g" lines and "f a b c" lines
    npz = 4 * (6 * L * N + 6 * M + L * P + L) + (0 if result.joints is None else result.joints.nbytes)
    glb = 12 * L * N + 12 * M + 8 * L * max(P, 1)
    # preview.gif (~1 byte per pixel of 3 panels of 240 px), its base64 copy in report.html, mp4
    gif = 4 * 260 * 800 * L if preview else 0
    return int(1.25 * (L * per_frame_obj + npz + glb + gif + tex)) + 2**20


def write_outputs(result, out_dir, fps: float = 16.0, preview: bool = True, extra=None,
                  force: bool = False, inputs=None) -> str:
    """Write every output of a :class:`md_classic.pipeline.fit.FitResult` into ``out_dir`` atomically.

    ``out_dir`` is replaced only if md_classic wrote it or it is empty, unless ``force``
    (never a folder holding one of ``inputs``, default ``result.input_files``, nor the current
    or home directory); otherwise, or when the disk lacks the space, an
    :class:`~md_classic.io.output_dir.OutputError` (an InputError) is raised before anything is
    written. Under the CLI's signal handlers one Ctrl-C/SIGTERM while writing is deferred
    until the folder is complete (:func:`md_classic.interrupt.deferred`).
    """
    fps = check_fps(fps)
    if inputs is None:
        inputs = getattr(result, "input_files", None) or ()
    final = check_output_dir(out_dir, inputs=inputs, force=force, need_bytes=0)
    out_dir = os.fspath(out_dir)
    existing = final.parent
    while not existing.exists():
        existing = existing.parent
    check_free_space(out_dir, os.fspath(existing), estimate_output_bytes(result, preview))
    with interrupt.deferred(out_dir):
        _write(result, out_dir, fps, preview, extra, force, inputs)
    return out_dir


def _write_input_mesh(om, V, frames_dir, glb_path, fps) -> None:
    """frames/*.obj and animation.glb of the input mesh (an io.look.OutputMesh) from its
    vertices V [L, N_in, 3]: the .mtl and textures beside the frames, the glb with TEXCOORD_0
    and the materials."""
    from .atomic import atomic_write_text
    from .look import glb_look, write_look_files, write_obj_frame

    mtllib = write_look_files(frames_dir, om.look)
    for l, v in enumerate(V):
        atomic_write_text(os.path.join(frames_dir, f"frame_{l:03d}.obj"),
                          write_obj_frame(v, om.faces, om.look, mtllib))
    vertex, faces, kw = glb_look(om.look, om.faces)
    write_morph_glb(glb_path, V[:, vertex], faces, fps=fps, **kw)


def _write(result, out_dir, fps, preview, extra, force, inputs) -> None:
    with atomic_output_dir(out_dir, force=force, inputs=inputs) as tmp:
        joints = {} if result.joints is None else {"joints": result.joints.astype(np.float32)}
        om = getattr(result, "output_mesh", None)
        V_in = None if om is None else om.frames(result.vertices)  # [L, N_in, 3]: the input mesh
        if om is not None and om.mode != "identity":  # the fitted mesh was not the input's
            joints.update(input_mesh_vertices=V_in, input_mesh_faces=np.asarray(om.faces, np.int32))
        np.savez(os.path.join(tmp, "result.npz"), **joints,
                 vertices=result.vertices.astype(np.float32),
                 faces=result.faces.astype(np.int32),
                 params=result.params.astype(np.float32),
                 fit_error=np.asarray(result.fit_error, dtype=np.float32),
                 reference_frame=np.int32(result.reference_frame))
        frames = os.path.join(tmp, "frames")
        os.makedirs(frames)
        if om is not None:  # the input mesh itself, with its UVs, normals and materials
            _write_input_mesh(om, V_in, frames, os.path.join(tmp, "animation.glb"), fps)
        else:
            for l, v in enumerate(result.vertices):
                save_obj(os.path.join(frames, f"frame_{l:03d}.obj"), v, result.faces)
        if result.glb_writer is not None:  # rigs: a skeletal animation on the original skin
            result.glb_writer(os.path.join(tmp, "animation.glb"), result.params.astype(np.float64), fps)
        elif om is None:
            write_morph_glb(os.path.join(tmp, "animation.glb"), result.vertices, result.faces, fps=fps)
        from ..viz.report_html import write_previews, write_report_html

        previews, still = write_previews(tmp, result, fps) if preview else (None, None)
        report = result.report()
        report["fps"] = fps
        # what a viewer needs to play the clip as fitted (glTF stores seconds, no scene range)
        L = int(result.vertices.shape[0])
        report["animation"] = {"name": "md_classic", "index": 0, "fps": fps, "n_frames": L,
                               "duration_s": (L - 1) / fps, "frame_range": [0, L - 1]}
        report["previews"] = previews
        report["files"] = sorted([MARKER, "result.npz", "frames/", "animation.glb", "report.json", "report.html"]
                                 + ([previews["gif"]] + ([previews["mp4"]] if previews["mp4"] else [])
                                    if previews else []))
        if extra is not None:
            extra(tmp)
        with open(os.path.join(tmp, "report.json"), "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=2, default=json_default)
        write_report_html(tmp, json.loads(json.dumps(report, default=json_default)), still)
