"""Write an :class:`~md_classic.models.lbs.LBSModel` and an animation of it as a skinned .glb.

For rigs that have no glTF of their own (SMPL, SMAL, FLAME fits, the procedural characters of
:mod:`md_classic.datasets.synthetic_rigs`), this builds a fresh glTF 2.0 file by hand (``json`` +
``struct``, following the specification):

- one mesh in the bind pose (``POSITION`` = ``model.bind_vertices``, asset units), with
  ``NORMAL``, ``JOINTS_n`` / ``WEIGHTS_n`` (as many sets of 4 as the widest vertex needs) and
  triangle indices;
- one node per model joint (node index = joint index, named ``model.joint_names``), stored as
  TRS = the model's rest split ``t_init``, ``R_init``, ``diag(S_init)``, children from
  ``model.parents``; a non-identity ``model.root_parent`` becomes one extra, unanimated parent
  node (``matrix``) above the root joint, which is exactly how the glTF loader reads it back;
- one skin (joints in model order, ``inverseBindMatrices`` = ``model.inverse_bind``) and a scene
  root node carrying mesh + skin (its own transform is ignored by skinning, as glTF requires);
- with ``params``, one animation: a rotation and a translation channel per joint, keys at
  ``l / fps`` seconds, LINEAR (slerp), values from :meth:`LBSModel.local_transforms`.

Pose blend shapes (``model.posedirs``, SMPL's pose correctives) are not part of glTF skinning.
By default (``pose_correctives=True``) they are baked per frame: morph target ``l`` holds frame
``l``'s corrective displacement in bind space, and a ``weights`` channel switches target ``l`` on
at key ``l`` (glTF applies morph targets before skinning, as SMPL does), so the keys reproduce
:meth:`LBSModel.vertices` exactly and in-between times blend neighbouring correctives linearly.
``load_gltf_skin`` / ``sample_animation`` ignore morph animation, so a model re-read from such a
file has no pose blend shapes. With ``pose_correctives=False`` (or without ``params``) the file
omits them entirely; its rest pose then differs from the model's wherever the correctives are
non-zero at p_init (never for SMPL-style rigs, whose rest rotations are identities).
"""
from __future__ import annotations

import json
import os
import struct
from typing import TYPE_CHECKING

import numpy as np

from md_classic.io.atomic import atomic_write_bytes
from md_classic.io.gltf import (ARRAY_BUFFER, CHUNK_BIN, CHUNK_JSON, ELEMENT_ARRAY_BUFFER, GLB_MAGIC,
                                GLB_VERSION, BinBuilder, pad4, vertex_normals)
from md_classic.core.rotation import matrix_to_quaternion

if TYPE_CHECKING:  # a type only: the writer reads an LBSModel's arrays (layer test allow-list)
    from md_classic.models.lbs import LBSModel

_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_SHEAR_TOL = 1e-6  # off-diagonal part of S_init, relative to its largest entry


def _continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip signs of quaternions [L, J, 4] so consecutive keys have a non-negative dot product.

    Same rotations; viewers that blend components then take the short way between keys.
    """
    q = np.array(q, dtype=np.float64)
    for l in range(1, len(q)):
        q[l, np.sum(q[l] * q[l - 1], axis=-1) < 0] *= -1.0
    return q


def _influences(model: LBSModel) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex (joints [N, 4 s], weights [N, 4 s]) from the model's sparse weights.

    Repeated joints of a vertex are merged (the sparse matrix sums them), influences are sorted
    by decreasing weight and padded with zero weights to whole JOINTS_n / WEIGHTS_n sets.
    """
    W = model.weights.toarray()  # [N, J]; dense is fine for body-model sizes (N J < 1e7)
    k = max(int((W > 0).sum(axis=1).max()), 1)
    k = 4 * ((k + 3) // 4)
    order = np.argsort(-W, axis=1, kind="stable")[:, :min(k, W.shape[1])]
    w = np.take_along_axis(W, order, axis=1)
    j = np.where(w > 0, order, 0)  # unused slots name joint 0 with weight 0
    pad = k - w.shape[1]
    if pad:
        w = np.pad(w, ((0, 0), (0, pad)))
        j = np.pad(j, ((0, 0), (0, pad)))
    return j, w


def _rest_trs(model: LBSModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation [J, 3], quaternion [J, 4], scale [J, 3]) of the rest pose; ValueError on shear."""
    S = model.S_init
    diag = np.diagonal(S, axis1=1, axis2=2)
    off = np.abs(S - diag[:, :, None] * np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(off > _SHEAR_TOL * np.abs(S).max(axis=(1, 2)))
    if bad.size:
        names = [model.joint_names[b] for b in bad]
        raise ValueError(f"rest transforms of joints {names} are sheared; glTF TRS cannot hold them")
    return model.t_init, matrix_to_quaternion(model.R_init), diag


def write_lbs_glb(path: str | os.PathLike, model: LBSModel, faces: np.ndarray | None = None,
                  params: np.ndarray | None = None, fps: float = 16.0,
                  pose_correctives: bool = True, name: str = "md_classic") -> None:
    """Write ``model`` (mesh in the bind pose, skeleton, skin) and optionally its animation.

    faces [M, 3] (default ``model.faces``); params [L, P] (the model's per-frame parameters) or
    None for a file without animation; fps: key ``l`` sits at ``l / fps`` seconds.
    pose_correctives: bake ``model.posedirs`` as per-frame morph targets (see the module
    docstring); ignored when the model has none or ``params`` is None. Written atomically.
    The result loads with :func:`md_classic.models.gltf_skin.load_gltf_skin`, which gives back
    the same joints (same order), bind mesh, skin and rest pose.
    """
    F = np.asarray(model.faces if faces is None else faces)
    V = np.asarray(model.bind_vertices, dtype=np.float64)
    N, J = len(V), model.n_joints
    if F.ndim != 2 or F.shape[1] != 3 or F.size == 0 or F.min() < 0 or F.max() >= N:
        raise ValueError(f"faces must be [M, 3] indices into {N} vertices")
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    t0, q0, s0 = _rest_trs(model)

    b = BinBuilder()
    # 65535 is the primitive-restart value for uint16 indices, which glTF forbids
    big = N > 65535
    indices = b.add(F.astype(np.uint32 if big else np.uint16).ravel(), _UINT if big else _USHORT,
                    "SCALAR", ELEMENT_ARRAY_BUFFER, min_max=True)
    attributes = {"POSITION": b.add(V.astype(np.float32), _FLOAT, "VEC3", ARRAY_BUFFER, min_max=True),
                  "NORMAL": b.add(vertex_normals(V, F).astype(np.float32), _FLOAT, "VEC3",
                                  ARRAY_BUFFER)}
    sj, sw = _influences(model)
    jtype, jdtype = (_UBYTE, np.uint8) if J <= 256 else (_USHORT, np.uint16)
    for s in range(sj.shape[1] // 4):
        cols = slice(4 * s, 4 * s + 4)
        attributes[f"JOINTS_{s}"] = b.add(sj[:, cols].astype(jdtype), jtype, "VEC4", ARRAY_BUFFER)
        attributes[f"WEIGHTS_{s}"] = b.add(sw[:, cols].astype(np.float32), _FLOAT, "VEC4",
                                           ARRAY_BUFFER)
    # MAT4 accessors are column-major
    ibm = b.add(np.ascontiguousarray(model.inverse_bind.transpose(0, 2, 1)).astype(np.float32),
                _FLOAT, "MAT4")

    children = [[] for _ in range(J)]
    for j, p in enumerate(model.parents):
        if p >= 0:
            children[int(p)].append(j)
    nodes = []
    for j in range(J):
        node = {"name": model.joint_names[j], "translation": [float(x) for x in t0[j]],
                "rotation": [float(x) for x in q0[j]], "scale": [float(x) for x in s0[j]]}
        if children[j]:
            node["children"] = children[j]
        nodes.append(node)
    top = model.root
    if not np.allclose(model.root_parent, np.eye(4), rtol=0, atol=1e-12):
        # column-major, as glTF stores matrices; never animated, so a matrix node is allowed
        nodes.append({"name": "root_parent", "children": [model.root],
                      "matrix": [float(x) for x in model.root_parent.T.ravel()]})
        top = len(nodes) - 1
    mesh_node = len(nodes)
    nodes.append({"name": "skinned_mesh", "mesh": 0, "skin": 0})
    primitive = {"attributes": attributes, "indices": indices, "mode": 4}
    mesh = {"name": "skinned_mesh", "primitives": [primitive]}
    gltf = {
        "asset": {"version": "2.0", "generator": "md_classic lbs_glb"},
        "scene": 0,
        "scenes": [{"nodes": [top, mesh_node]}],
        "nodes": nodes,
        "meshes": [mesh],
        "skins": [{"joints": list(range(J)), "inverseBindMatrices": ibm, "skeleton": top}],
    }

    if params is not None:
        p = np.asarray(params, dtype=np.float64)
        R, t = model.local_transforms(p)
        L = len(p)
        if L < 1 or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise ValueError("params must be finite [L, P] with L >= 1")
        q = _continuous_quaternions(matrix_to_quaternion(R))
        times = b.add((np.arange(L) / fps).astype(np.float32), _FLOAT, "SCALAR", min_max=True)
        samplers, channels = [], []
        for j in range(J):
            for path_, data, type_ in (("rotation", q[:, j], "VEC4"), ("translation", t[:, j], "VEC3")):
                samplers.append({"input": times, "interpolation": "LINEAR",
                                 "output": b.add(np.ascontiguousarray(data, dtype=np.float32),
                                                 _FLOAT, type_)})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": path_}})
        if pose_correctives and model.posedirs is not None:
            # The model's own forward pass gives the corrected bind-space vertices per frame
            # (its pose-feature function is whatever the model was built with).
            disp = model._forward(p)["v"] - V  # [L, N, 3]
            primitive["targets"] = [{"POSITION": b.add(disp[l].astype(np.float32), _FLOAT, "VEC3",
                                                       ARRAY_BUFFER, min_max=True)}
                                    for l in range(L)]
            mesh["weights"] = [0.0] * L  # the bind pose carries no corrective
            mesh["extras"] = {"targetNames": [f"pose_corrective_{l:03d}" for l in range(L)]}
            samplers.append({"input": times, "interpolation": "LINEAR",
                             "output": b.add(np.eye(L, dtype=np.float32).ravel(), _FLOAT, "SCALAR")})
            channels.append({"sampler": len(samplers) - 1,
                             "target": {"node": mesh_node, "path": "weights"}})
        gltf["animations"] = [{"name": name, "samplers": samplers, "channels": channels}]

    bin_chunk = b.blob()
    gltf["buffers"] = [{"byteLength": len(bin_chunk)}]
    gltf["bufferViews"] = b.buffer_views
    gltf["accessors"] = b.accessors
    json_bytes = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    json_bytes += b" " * (pad4(len(json_bytes)) - len(json_bytes))
    total = 12 + 8 + len(json_bytes) + 8 + len(bin_chunk)
    atomic_write_bytes(path, b"".join([
        struct.pack("<III", GLB_MAGIC, GLB_VERSION, total),
        struct.pack("<II", len(json_bytes), CHUNK_JSON), json_bytes,
        struct.pack("<II", len(bin_chunk), CHUNK_BIN), bin_chunk,
    ]))
