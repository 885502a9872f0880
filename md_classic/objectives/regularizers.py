"""The reference objective's regularisers (depth, smoothness, fidelity, NJF Jacobian) over a
window, shared by every objective, and the view-depth helpers they use."""
from __future__ import annotations

import numpy as np

from ..core import losses
from ..core.camera import Camera
from ..core.losses import LossWeights
from ..models.base import AnimationModel


def _frame_major(V: np.ndarray) -> np.ndarray | None:
    """The [N, L, 3] C-contiguous array that V [L, N, 3] is a transposed view of (the LBS
    output's layout), or None when V is not laid out that way."""
    Vt = V.transpose(1, 0, 2)
    return Vt if Vt.flags.c_contiguous and not V.flags.c_contiguous else None


def view_depth(V: np.ndarray, camera: Camera) -> np.ndarray:
    """[L, N] view-space depth of vertices V [L, N, 3]: ``V @ R[2] + t[2]``, as one flat
    product on V's own memory layout (a product over a strided view took ~2x longer), returned
    C-contiguous (the depth term's row reductions ran ~1.4x slower on a transposed view)."""
    Vt = _frame_major(V)
    if Vt is None:
        return V @ camera.R[2] + camera.t[2]
    return np.ascontiguousarray((Vt.reshape(-1, 3) @ camera.R[2] + camera.t[2]).reshape(Vt.shape[:2]).T)


def depth_gradient_vertices(g_z: np.ndarray, camera: Camera, like: np.ndarray) -> np.ndarray:
    """VJP of :func:`view_depth`: g_z [L, N] -> dL/dV [L, N, 3] (``g_z[..., None] * R[2]``),
    laid out in memory as ``like`` [L, N, 3] is, so the model's VJP reads it without a
    transposing copy; filled one coordinate at a time (a broadcast product with a length-3
    inner axis ran ~2x slower)."""
    Vt = _frame_major(like)
    out = np.empty(like.shape) if Vt is None else np.empty(Vt.shape).transpose(1, 0, 2)
    r = camera.R[2]
    for c in range(3):
        np.multiply(g_z, r[c], out=out[..., c])
    return out


def regularizers(model: AnimationModel, P: np.ndarray, V: np.ndarray, camera: Camera,
                 reference_delta: np.ndarray, weights: LossWeights, grad: bool = True):
    """The reference's depth, smoothness, fidelity (and NJF Jacobian) terms over a window.

    P: [Lw, P] window parameters; V: [Lw, N, 3] their posed vertices.
    Returns (terms dict, dL/dV [Lw, N, 3] (in V's memory layout) or None, dL/dP [Lw, P] or None).
    """
    z = view_depth(V, camera)  # [Lw, N]
    groups = model.groups
    if grad:
        depth, gz = losses.depth_loss_and_vjp(z, reference_delta, weights.depth)
    else:
        depth = losses.depth_loss(z, reference_delta, weights.depth)
    terms = {"depth": depth,
             "smooth": losses.smoothness_loss(P, groups, weights.smooth),
             "fidelity": losses.fidelity_loss(P, groups, weights.fidelity)}
    jg = model.jacobian_group
    if jg is not None:
        terms["jacobian"] = losses.jacobian_loss(P, model.group(jg), weights.jacobian)
    if not grad:
        return terms, None, None
    gV = depth_gradient_vertices(gz, camera, V)
    gP = losses.smoothness_loss_vjp(P, groups, weights.smooth)
    gP += losses.fidelity_loss_vjp(P, groups, weights.fidelity)
    if jg is not None:
        gP += losses.jacobian_loss_vjp(P, model.group(jg), weights.jacobian)
    return terms, gV, gP


def reference_depth_delta(model: AnimationModel, camera: Camera) -> np.ndarray:
    """[N] ``mean(z^0) - z^0_n``: the reference pose's relative view depths (depth term)."""
    rest = model.vertices(model.p_init[None])[0]
    z0 = rest @ camera.R[2] + camera.t[2]
    return z0.mean() - z0
