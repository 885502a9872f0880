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
from md_classic.io._archive import BoundedZip, read_npz_member
from md_classic.errors import reading, require_regular_file


@dataclass
class Tracks:
    """Validated tracks: vertices [n] int64 (input-mesh indices, distinct), uv [L, n, 2]
    float64 video pixels (finite wherever weight > 0), weight [L, n] float64 >= 0."""

    vertices: np.ndarray
    uv: np.ndarray
    weight: np.ndarray


def _vertices_problem(shape, dtype: np.dtype, n_vertices: int) -> str | None:
    if len(shape) != 1 or shape[0] == 0 or dtype.kind not in "iu":
        return (f"tracks 'vertices' must be a non-empty 1-D integer array [n], got shape "
                f"{tuple(shape)} of {dtype}")
    if shape[0] > n_vertices:
        return (f"tracks 'vertices' lists {shape[0]} vertices but the mesh has only "
                f"{n_vertices}, so some are repeated or outside the mesh")
    return None


def _uv_problem(shape, dtype: np.dtype, n_frames: int, n: int) -> str | None:
    if tuple(shape) != (n_frames, n, 2) or dtype.kind != "f":
        return (f"tracks 'uv' must be floats of shape [L, n, 2] = [{n_frames}, {n}, 2] (frames "
                f"of the video, tracked vertices, u/v), got {tuple(shape)} of {dtype}")
    return None


def _weight_problem(shape, dtype: np.dtype, n_frames: int, n: int) -> str | None:
    # Real numbers only: complex weights would lose their imaginary part silently.
    if tuple(shape) != (n_frames, n) or dtype.kind not in "iuf":
        return (f"tracks 'weight' must be real numbers of shape [L, n] = [{n_frames}, {n}], "
                f"got {tuple(shape)} of {dtype}")
    return None


def _read_npz(path: str, n_frames: int, n_vertices: int) -> dict:
    """The arrays 'vertices', 'uv' and 'weight' of a tracks .npz (those present).

    Only these members are read, and each header's shape is checked against what the video
    and mesh allow before its data is inflated, so memory is bounded by the size of valid
    tracks however large the archive's members claim to be.
    """
    require_file(path, "tracks", (".npz",))
    require_regular_file(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise InputError(path, f"corrupt or unreadable tracks file ({e})") from None
    out: dict = {}
    with zf, reading(path):
        bz = BoundedZip(path, zf)
        try:
            members = {n[:-4]: zf.getinfo(n) for n in zf.namelist() if n.endswith(".npy")}
            for key in members:
                out[key] = None  # listed in messages about missing arrays

            def read(key: str, problem) -> np.ndarray:
                def expect(shape, dtype):
                    if dtype.hasobject:
                        raise InputError(path, f"tracks {key!r} holds Python objects, not "
                                               "numbers")
                    message = problem(shape, dtype)
                    if message:
                        raise InputError(path, message)
                return read_npz_member(bz, members[key], f"tracks {key!r}", expect=expect)

            if "vertices" in members:
                out["vertices"] = read("vertices", lambda s, d: _vertices_problem(s, d, n_vertices))
                n = out["vertices"].shape[0]
                if "uv" in members:
                    out["uv"] = read("uv", lambda s, d: _uv_problem(s, d, n_frames, n))
                if "weight" in members:
                    out["weight"] = read("weight", lambda s, d: _weight_problem(s, d, n_frames, n))
        finally:
            bz.close()
    return out  # members other than the three are listed (as None) but never read


def load_tracks(source, n_frames: int, n_vertices: int) -> Tracks:
    """Read and check tracks from a .npz path or a mapping of arrays (see the module docstring).

    n_frames: the feature video's frame count L; n_vertices: the input mesh's vertex count.
    Raises InputError naming the file for a missing array, a wrong shape or dtype, indices out
    of range or repeated, negative or non-finite weights, or no usable track point.
    """
    name = os.fspath(source) if isinstance(source, (str, os.PathLike)) else None
    if name is not None:
        data = _read_npz(name, n_frames, n_vertices)
    else:
        data = dict(source)
    with reading(name):
        return _checked_tracks(data, name, n_frames, n_vertices)


def _checked_tracks(data: dict, name: str | None, n_frames: int, n_vertices: int) -> Tracks:
    for key in ("vertices", "uv"):
        if key not in data:
            raise InputError(name, f"tracks need an array {key!r} (found: "
                                   f"{', '.join(sorted(data)) or 'none'})")
    vertices = np.asarray(data["vertices"])
    problem = _vertices_problem(vertices.shape, vertices.dtype, n_vertices)
    if problem:
        raise InputError(name, problem)
    vertices = vertices.astype(np.int64)
    n = len(vertices)
    if vertices.min() < 0 or vertices.max() >= n_vertices:
        raise InputError(name, f"tracks 'vertices' index outside the mesh's {n_vertices} vertices "
                               f"(range {vertices.min()}..{vertices.max()})")
    if len(np.unique(vertices)) != n:
        raise InputError(name, "tracks 'vertices' lists a vertex more than once")
    uv = np.asarray(data["uv"])
    problem = _uv_problem(uv.shape, uv.dtype, n_frames, n)
    if problem:
        raise InputError(name, problem)
    uv = uv.astype(np.float64)
    if "weight" in data:
        weight = np.asarray(data["weight"])
        problem = _weight_problem(weight.shape, weight.dtype, n_frames, n)
        if problem:
            raise InputError(name, problem)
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
