"""2-D point tracks of mesh vertices supplied by the user (``fit(tracks=...)``, ``--tracks``).

A point tracker run on the RGB video (or any other source of correspondences) can replace
md_classic's feature matching. Tracks are a .npz file, or a mapping, with

- ``vertices`` [n] int: input-mesh vertex indices (the mesh file's vertex order);
- ``uv`` [L, n, 2] float: each vertex's image position in every frame, in video pixels of the
  camera's resolution (u right, v down, the top-left image corner at (0, 0), so the first
  pixel's centre is (0.5, 0.5)); NaN where the vertex was not tracked;
- ``weight`` [L, n] float >= 0, optional (default 1): confidence; 0 drops a track point.

Everything is checked here so that a wrong file fails with one message naming it.
"""
from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass

import numpy as np

from md_classic.errors import InputError, require_file


@dataclass
class Tracks:
    """Validated tracks: vertices [n] int64 (input-mesh indices, distinct), uv [L, n, 2]
    float64 video pixels (finite wherever weight > 0), weight [L, n] float64 >= 0."""

    vertices: np.ndarray
    uv: np.ndarray
    weight: np.ndarray


def _read_npz(path: str) -> dict:
    require_file(path, "tracks", (".npz",))
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise InputError(path, f"corrupt or unreadable tracks file ({e})") from None


def load_tracks(source, n_frames: int, n_vertices: int) -> Tracks:
    """Read and check tracks from a .npz path or a mapping of arrays (see the module docstring).

    n_frames: the feature video's frame count L; n_vertices: the input mesh's vertex count.
    Raises InputError naming the file for a missing array, a wrong shape or dtype, indices out
    of range or repeated, negative or non-finite weights, or no usable track point.
    """
    name = os.fspath(source) if isinstance(source, (str, os.PathLike)) else None
    data = _read_npz(name) if name is not None else dict(source)
    for key in ("vertices", "uv"):
        if key not in data:
            raise InputError(name, f"tracks need an array {key!r} (found: {', '.join(sorted(data)) or 'none'})")
    vertices = np.asarray(data["vertices"])
    if vertices.ndim != 1 or vertices.size == 0 or not np.issubdtype(vertices.dtype, np.integer):
        raise InputError(name, f"tracks 'vertices' must be a non-empty 1-D integer array [n], got "
                               f"shape {vertices.shape} of {vertices.dtype}")
    vertices = vertices.astype(np.int64)
    n = len(vertices)
    if vertices.min() < 0 or vertices.max() >= n_vertices:
        raise InputError(name, f"tracks 'vertices' index outside the mesh's {n_vertices} vertices "
                               f"(range {vertices.min()}..{vertices.max()})")
    if len(np.unique(vertices)) != n:
        raise InputError(name, "tracks 'vertices' lists a vertex more than once")
    uv = np.asarray(data["uv"])
    if uv.shape != (n_frames, n, 2) or not np.issubdtype(uv.dtype, np.floating):
        raise InputError(name, f"tracks 'uv' must be floats of shape [L, n, 2] = [{n_frames}, {n}, 2] "
                               f"(frames of the video, tracked vertices, u/v), got {uv.shape} of {uv.dtype}")
    uv = uv.astype(np.float64)
    if "weight" in data:
        weight = np.asarray(data["weight"])
        if weight.shape != (n_frames, n) or not np.issubdtype(weight.dtype, np.number):
            raise InputError(name, f"tracks 'weight' must be numbers of shape [L, n] = [{n_frames}, {n}], "
                                   f"got {weight.shape} of {weight.dtype}")
        weight = weight.astype(np.float64)
        if not np.isfinite(weight).all() or (weight < 0).any():
            raise InputError(name, "tracks 'weight' must be finite and >= 0")
    else:
        weight = np.ones((n_frames, n))
    untracked = ~np.isfinite(uv).all(axis=2)
    if np.isinf(uv).any():
        raise InputError(name, "tracks 'uv' holds infinite values (use NaN for an untracked point)")
    weight = np.where(untracked, 0.0, weight)
    uv = np.where(untracked[..., None], 0.0, uv)
    if not (weight > 0).any():
        raise InputError(name, "the tracks have no usable point (every weight is 0 or every uv NaN)")
    return Tracks(vertices, uv, weight)
