"""Writing a fit's outputs: result.npz, frames/*.obj, animation.glb, preview.gif, report.json.

All files go into a temporary sibling directory that replaces the output directory only when
everything has been written, so an interrupted or failed run never leaves a half-written one.
"""
from __future__ import annotations

import json
import os

import numpy as np

from .atomic import atomic_output_dir
from .gltf import write_morph_glb
from .mesh import save_obj


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_outputs(result, out_dir, fps: float = 16.0, preview: bool = True, extra=None) -> str:
    """Write every output of a :class:`md_classic.fit.FitResult` into ``out_dir`` atomically."""
    out_dir = os.fspath(out_dir)
    with atomic_output_dir(out_dir) as tmp:
        joints = {} if result.joints is None else {"joints": result.joints.astype(np.float32)}
        np.savez(os.path.join(tmp, "result.npz"), **joints,
                 vertices=result.vertices.astype(np.float32),
                 faces=result.faces.astype(np.int32),
                 params=result.params.astype(np.float32),
                 fit_error=np.asarray(result.fit_error, dtype=np.float32),
                 reference_frame=np.int32(result.reference_frame))
        frames = os.path.join(tmp, "frames")
        os.makedirs(frames)
        for l, v in enumerate(result.vertices):
            save_obj(os.path.join(frames, f"frame_{l:03d}.obj"), v, result.faces)
        if result.glb_writer is not None:  # rigs: a skeletal animation on the original skin
            result.glb_writer(os.path.join(tmp, "animation.glb"), result.params.astype(np.float64), fps)
        else:
            write_morph_glb(os.path.join(tmp, "animation.glb"), result.vertices, result.faces, fps=fps)
        if preview:
            from ..preview import write_preview_gif

            write_preview_gif(os.path.join(tmp, "preview.gif"), result.fit_vertices, result.faces,
                              result.camera)
        report = result.report()
        report["fps"] = fps
        report["files"] = sorted(["result.npz", "frames/", "animation.glb", "report.json"]
                                 + (["preview.gif"] if preview else []))
        if extra is not None:
            extra(tmp)
        with open(os.path.join(tmp, "report.json"), "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=2, default=_json_default)
    return out_dir
