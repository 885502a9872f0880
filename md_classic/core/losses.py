"""The objectives' losses, each a pure function plus its VJP: the reference objective's
regularisers, the correspondence fit's priors and its robust reprojection loss.

Weights and normalisations are the torch implementation's (``../shared/docs/REFERENCE.md``):
means over the frames being optimised (the curriculum window) and over elements. The render
term lives in :mod:`md_classic.objectives.reference` because it needs the face buffers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, to_view, to_view_vjp, view_to_pixels, view_to_pixels_vjp


@dataclass(frozen=True)
class ParamGroup:
    """A named slice of the per-frame parameter vector (defined here, with the losses that
    read it, so the core needs no model; :mod:`md_classic.models.base` re-exports it).

    fidelity: whether the fidelity term (mean |p|) covers this group (NJF: not the Jacobians).
    """

    name: str
    start: int
    stop: int
    fidelity: bool = True

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)

    @property
    def size(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class LossWeights:
    """Weights of the reference objective (torch defaults: 5, 0.01, 0.1, 0.01, 0.5)."""

    render: float = 5.0
    depth: float = 0.01
    smooth: float = 0.1
    fidelity: float = 0.01
    jacobian: float = 0.5

    @classmethod
    def from_dict(cls, d: dict) -> "LossWeights":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown loss weight(s): {', '.join(sorted(unknown))}")
        return cls(**{k: float(v) for k, v in d.items()})


def _sign(x):
    # d|x|/dx, taking 0 at the kink as torch's abs backward does
    return np.sign(x)


DEPTH_KINK_TOL = 1e-9  # fitting-frame units (unit-sized mesh): far above rounding, far below motion


def depth_loss(view_z: np.ndarray, reference_delta: np.ndarray, weight: float) -> float:
    """``w * mean_{l,n} |(mean_n z^l - z^l_n) - (mean_n z^0 - z^0_n)|``.

    view_z: [L, N] view-space depth of every vertex in the frames of the window;
    reference_delta: [N] ``mean(z^0) - z^0_n`` of the reference pose.
    """
    delta = view_z.mean(axis=1, keepdims=True) - view_z
    return float(weight * np.abs(delta - reference_delta).mean())


def depth_loss_vjp(view_z: np.ndarray, reference_delta: np.ndarray, weight: float,
                   g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`depth_loss` w.r.t. ``view_z``: [L, N]."""
    return depth_loss_and_vjp(view_z, reference_delta, weight, g)[1]


def depth_loss_and_vjp(view_z: np.ndarray, reference_delta: np.ndarray, weight: float,
                       g: float = 1.0) -> tuple[float, np.ndarray]:
    """(:func:`depth_loss`, its gradient w.r.t. ``view_z`` [L, N]) from one pass over the
    residuals (the objective's hot path)."""
    L, N = view_z.shape
    d = view_z.mean(axis=1, keepdims=True) - view_z
    d -= reference_delta
    value = float(weight * np.abs(d).mean())
    # Subgradient 0 within DEPTH_KINK_TOL of the kink, not only at exactly 0: at p_init every
    # vertex sits on it, and whether d comes out as 0 or +-1e-17 depends on how a BLAS kernel
    # happened to round (frame count, dense or sparse skinning), which sent otherwise identical
    # fits down different paths (tests/test_fit_rigs.py, the cm/m check).
    s = _sign(d)
    s[np.abs(d) <= DEPTH_KINK_TOL] = 0.0
    s *= g * weight / (L * N)
    # delta_n = mean(z) - z_n: d/dz_m = 1/N - [n == m]
    return value, s.sum(axis=1, keepdims=True) / N - s


def smoothness_loss(params: np.ndarray, groups: list[ParamGroup], weight: float) -> float:
    """``w * sum_groups mean |p^{l+1} - p^l| / n_groups`` over consecutive frames. params [L, P]."""
    if params.shape[0] < 2:
        return 0.0
    d = np.diff(params, axis=0)
    return float(weight * sum(np.abs(d[:, g.slice]).mean() for g in groups) / len(groups))


def smoothness_loss_vjp(params: np.ndarray, groups: list[ParamGroup], weight: float,
                        g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`smoothness_loss` w.r.t. ``params``: [L, P]."""
    out = np.zeros_like(params)
    if params.shape[0] < 2:
        return out
    d = np.diff(params, axis=0)
    for grp in groups:
        sd = g * weight * _sign(d[:, grp.slice]) / (d.shape[0] * grp.size * len(groups))
        out[1:, grp.slice] += sd
        out[:-1, grp.slice] -= sd
    return out


def fidelity_loss(params: np.ndarray, groups: list[ParamGroup], weight: float) -> float:
    """``w * sum_{fidelity groups} mean |p^l| / (n_groups - 1)`` (absolute values, not offsets)."""
    sel = [g for g in groups if g.fidelity]
    if not sel:
        return 0.0
    return float(weight * sum(np.abs(params[:, g.slice]).mean() for g in sel) / max(len(groups) - 1, 1))


def fidelity_loss_vjp(params: np.ndarray, groups: list[ParamGroup], weight: float,
                      g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`fidelity_loss` w.r.t. ``params``: [L, P]."""
    out = np.zeros_like(params)
    denom = max(len(groups) - 1, 1)
    for grp in groups:
        if grp.fidelity:
            x = params[:, grp.slice]
            out[:, grp.slice] = g * weight * _sign(x) / (x.size * denom)
    return out


_EYE9 = np.eye(3).ravel()


def jacobian_loss(params: np.ndarray, group: ParamGroup, weight: float) -> float:
    """NJF: ``w * (mean (J - I)^2 + mean |J - I|) / 2`` over frames, faces and the 9 entries."""
    d = params[:, group.slice].reshape(params.shape[0], -1, 9) - _EYE9
    return float(weight * ((d ** 2).mean() + np.abs(d).mean()) / 2)


def jacobian_loss_vjp(params: np.ndarray, group: ParamGroup, weight: float,
                      g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`jacobian_loss` w.r.t. ``params``: [L, P]."""
    out = np.zeros_like(params)
    d = params[:, group.slice].reshape(params.shape[0], -1, 9) - _EYE9
    gd = g * weight * (2 * d + _sign(d)) / (2 * d.size)
    out[:, group.slice] = gd.reshape(params.shape[0], -1)
    return out


def isometry_loss(params: np.ndarray, group: ParamGroup, normals: np.ndarray, weight: float) -> float:
    """NJF isometry prior ``w * mean_i |(J_i P_i)^T (J_i P_i) - P_i|_F^2``, P_i = I - n_i n_i^T.

    Unlike the reference's ``J - I`` term it does not penalise rotating a face, only stretching
    it within its tangent plane, so bends cost nothing (used by the correspondence fit).
    params: [L, P]; normals: [M, 3] unit rest-face normals.
    """
    J = params[:, group.slice].reshape(params.shape[0], -1, 3, 3)
    Pm = np.eye(3) - normals[:, :, None] * normals[:, None, :]
    M = J @ Pm
    D = np.swapaxes(M, -1, -2) @ M - Pm
    return float(weight * np.mean(np.sum(D ** 2, axis=(-1, -2))))


def isometry_loss_vjp(params: np.ndarray, group: ParamGroup, normals: np.ndarray, weight: float,
                      g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`isometry_loss` w.r.t. ``params``: [L, P]."""
    L = params.shape[0]
    J = params[:, group.slice].reshape(L, -1, 3, 3)
    Pm = np.eye(3) - normals[:, :, None] * normals[:, None, :]
    M = J @ Pm
    D = np.swapaxes(M, -1, -2) @ M - Pm
    gJ = g * weight * 4.0 * (M @ D) @ Pm / (L * J.shape[1])
    out = np.zeros_like(params)
    out[:, group.slice] = gJ.reshape(L, -1)
    return out


# A temporal prior of the correspondence fit (not in the torch objective):
# ``w * sum_groups mean_{l, i} (p^{l+1}_i - 2 p^l_i + p^{l-1}_i)^2 / n_groups`` over the window's
# frames, a quadratic penalty on the second difference. It damps the frame-to-frame jitter that
# noisy matches put into the high temporal modes while costing little on smooth motion (its
# cost grows as the fourth power of a cosine mode's frequency).

def acceleration_loss(params: np.ndarray, groups: list[ParamGroup], weight: float) -> float:
    """params [L, P] -> the weighted mean squared second difference (0 for fewer than 3 frames)."""
    if params.shape[0] < 3 or not groups:
        return 0.0
    a = params[2:] - 2.0 * params[1:-1] + params[:-2]
    return float(weight * sum(np.mean(a[:, g.slice] ** 2) for g in groups) / len(groups))


def acceleration_loss_vjp(params: np.ndarray, groups: list[ParamGroup], weight: float,
                          g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`acceleration_loss` w.r.t. ``params``: [L, P]."""
    out = np.zeros_like(params, dtype=np.float64)
    if params.shape[0] < 3 or not groups:
        return out
    a = params[2:] - 2.0 * params[1:-1] + params[:-2]
    for grp in groups:
        ga = np.zeros_like(a)
        ga[:, grp.slice] = g * weight * 2.0 * a[:, grp.slice] / (a.shape[0] * grp.size * len(groups))
        out[2:] += ga
        out[1:-1] -= 2.0 * ga
        out[:-2] += ga
    return out


# ------------------------------------------------------------------ robust reprojection loss
# (the correspondence objective's match term; md_classic.matching.correspond re-exports these)

def huber(e2: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Huber penalty of squared residual norms e2 -> (rho, d rho / d e2)."""
    e = np.sqrt(e2)
    quad = e <= scale
    rho = np.where(quad, 0.5 * e2, scale * (e - 0.5 * scale))
    drho = np.where(quad, 0.5, 0.5 * scale / np.maximum(e, 1e-12))
    return rho, drho


def geman_mcclure(e2: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Geman-McClure penalty ``(s^2 / 2) e^2 / (e^2 + s^2)`` -> (rho, d rho / d e2)."""
    s2 = scale * scale
    rho = 0.5 * s2 * e2 / (e2 + s2)
    drho = 0.5 * s2 * s2 / (e2 + s2) ** 2
    return rho, drho


def l2(e2: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Plain least squares ``e^2 / 2`` -> (rho, d rho / d e2)."""
    return 0.5 * e2, np.full_like(e2, 0.5)


ROBUST = {"huber": huber, "geman_mcclure": geman_mcclure, "l2": l2}


def reprojection_loss(uv: np.ndarray, target: np.ndarray, weight: np.ndarray, robust: str = "huber",
                      scale: float = 1.0) -> float:
    """Weighted mean robust penalty of reprojection residuals.

    uv, target: [L, n, 2] projected and matched positions (pixels); weight: [L, n].
    """
    e2 = np.sum((uv - target) ** 2, axis=-1)
    rho, _ = ROBUST[robust](e2, scale)
    return float(np.sum(weight * rho) / max(weight.sum(), 1e-12))


def reprojection_loss_vjp(uv: np.ndarray, target: np.ndarray, weight: np.ndarray,
                          robust: str = "huber", scale: float = 1.0, g: float = 1.0) -> np.ndarray:
    """Gradient of :func:`reprojection_loss` w.r.t. ``uv``: [L, n, 2]."""
    r = uv - target
    e2 = np.sum(r ** 2, axis=-1)
    _, drho = ROBUST[robust](e2, scale)
    return (g * 2.0 * weight * drho / max(weight.sum(), 1e-12))[..., None] * r


def reprojection_term(points: np.ndarray, camera: Camera, target: np.ndarray, weight: np.ndarray,
                      robust: str = "huber", scale: float = 1.0, grad: bool = True):
    """:func:`reprojection_loss` of the projected points and its gradient w.r.t. the points,
    in one pass (the objective's hot path; equal to composing :func:`~md_classic.core.camera.project`,
    :func:`reprojection_loss` and their VJPs, tested).

    points [m, 3], target [m, 2], weight [m] (flattened matches: pass only weight > 0 entries;
    the loss is normalised by the weights' sum either way). Returns (value, g_points [m, 3] or
    None).
    """
    x = to_view(points, camera)  # one view-space transform serves value and gradient
    r = view_to_pixels(x, camera)
    r -= target
    ru, rv = r[:, 0], r[:, 1]
    e2 = ru * ru + rv * rv
    rho, drho = ROBUST[robust](e2, scale)
    norm = 1.0 / max(float(weight.sum()), 1e-12)
    value = float(np.dot(weight, rho) * norm)
    if not grad:
        return value, None
    c = (2.0 * norm) * weight * drho
    ru *= c  # r becomes d value / d uv = c r, in place (no [m, 2] broadcast temporaries)
    rv *= c
    return value, to_view_vjp(points, camera, view_to_pixels_vjp(x, camera, r))
