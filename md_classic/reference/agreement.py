"""Value and gradient agreement of md_classic's objective and its torch twin at common points.

For validation reports: at each given point (e.g. the start and the final parameters of a fit)
both implementations evaluate the same formula with the same face ids (one md_classic cast at
the point, frozen), term by term; each term's gradient is compared per parameter group. A row
per (point, term, group) says how far apart they are, so a wrong gradient block shows as the
group it is in. The torch twin defaults to ``semantics="md_classic"`` (md_classic's groups and
reference features): this checks md_classic's implementation of its own formula; how that
formula differs from the published code is :mod:`.published`'s business.

Torch is imported only when :func:`agreement` builds the twin itself.
"""
from __future__ import annotations

import dataclasses

import numpy as np

TERM_WEIGHTS = ("render", "depth", "smooth", "fidelity", "jacobian")


def _only(weights, term):
    return dataclasses.replace(weights, **{t: (getattr(weights, t) if t == term else 0.0)
                                           for t in TERM_WEIGHTS})


def agreement(objective, points: dict, torch_objective=None, *, frames=None) -> dict:
    """Per point, term and parameter group: values and gradients of both implementations.

    objective: :class:`md_classic.objectives.reference.ReferenceObjective` (anything with its
    ``value_and_grad(params, *, frames, casts, grad)``, ``cast``, ``weights`` and ``model``);
    points: {name: params [L, P]}; torch_objective: the torch twin (default:
    ``TorchObjective.from_objective(objective, semantics="md_classic")``, float64); frames: a
    contiguous window (default all).

    Returns {"rows": [{point, term, group, md, torch, abs_diff, rel_diff}], "worst": {term:
    largest rel_diff over points and groups}}. ``group`` is "value" for the term's value
    (rel_diff = |md - torch| / max(|md|, |torch|, 1e-12)), else a parameter group's name (the gradient's max |.| over that group's columns on each
    side, abs_diff = max |g_md - g_torch| there, rel_diff = abs_diff / max |g_md| over the whole
    gradient of that term, so a group whose gradient is tiny is not blown up). At the rest pose
    the depth term sits on its kink, where the two take different subgradients; those rows get
    a ``note`` and are left out of ``worst``. Frames left at the start pose (md_classic's
    reference frame) put only their own depth residuals on the kink: their rows of the depth
    gradient are left out of the comparison (``frames_left_out``).
    """
    if torch_objective is None:
        from .torch_objective import TorchObjective

        torch_objective = TorchObjective.from_objective(objective, semantics="md_classic")
    groups = list(objective.model.groups)
    rows, worst = [], {}
    w_md, w_t = objective.weights, torch_objective.weights
    for name, params in points.items():
        p = np.asarray(params, np.float64)
        rest_frames = np.all(np.abs(p - np.asarray(objective.model.p_init, np.float64)) <= 1e-12, axis=1)
        casts = objective.cast(p, frames) if frames is not None else objective.cast(p)
        _, _, terms = objective.value_and_grad(p, frames=frames, casts=casts, grad=False)
        _, _, tterms = torch_objective.value_and_grad(p, frames=frames, casts=casts, grad=False)
        for term in [t for t in TERM_WEIGHTS if t in terms]:
            a, b = float(terms[term]), float(tterms.get(term, np.nan))
            rel = abs(a - b) / max(abs(a), abs(b), 1e-12) if a != b else 0.0  # floor: 1e-12
            rows.append(dict(point=name, term=term, group="value", md=a, torch=b,
                             abs_diff=abs(a - b), rel_diff=rel))
            worst[term] = max(worst.get(term, 0.0), rel)
            objective.weights, torch_objective.weights = _only(w_md, term), _only(w_t, term)
            try:
                _, g, _ = objective.value_and_grad(p, frames=frames, casts=casts)
                _, tg, _ = torch_objective.value_and_grad(p, frames=frames, casts=casts)
            finally:
                objective.weights, torch_objective.weights = w_md, w_t
            # At the rest pose every depth residual sits on the |.| kink: md_classic takes the
            # subgradient 0 within DEPTH_KINK_TOL, torch's abs the sign of rounding noise.
            kink = term == "depth" and abs(a) <= 1e-12  # every residual (near) 0
            keep = slice(None)
            if term == "depth" and not kink and rest_frames.any() and len(rest_frames) == len(g):
                # A frame left at the start pose (md_classic's reference frame, which its basis
                # keeps there) has all its residuals on the kink; the depth term's gradient in a
                # frame depends on that frame's residuals only, so compare the other frames.
                keep = ~rest_frames
            scale = float(np.abs(g).max())
            for grp in groups:
                gm, gt = g[keep, grp.slice], tg[keep, grp.slice]
                d = float(np.abs(gm - gt).max()) if gm.size else 0.0
                rel = d / scale if scale > 0 else (0.0 if d == 0 else np.inf)
                row = dict(point=name, term=term, group=grp.name, md=float(np.abs(gm).max()) if gm.size else 0.0,
                           torch=float(np.abs(gt).max()) if gt.size else 0.0, abs_diff=d, rel_diff=rel)
                if not isinstance(keep, slice):
                    row["frames_left_out"] = np.flatnonzero(rest_frames).tolist()  # on the kink
                if kink and d > 0:
                    row["note"] = "depth kink (md_classic: subgradient 0 within 1e-9)"
                else:
                    worst[term] = max(worst[term], rel)
                rows.append(row)
    return {"rows": rows, "worst": worst}


def format_agreement(report: dict) -> str:
    """A plain-text table of :func:`agreement`'s rows."""
    head = f"{'point':<10} {'term':<9} {'group':<14} {'md_classic':>13} {'torch':>13} {'rel diff':>9}"
    lines = [head, "-" * len(head)]
    for r in report["rows"]:
        lines.append(f"{r['point']:<10} {r['term']:<9} {r['group']:<14} {r['md']:>13.6g} "
                     f"{r['torch']:>13.6g} {r['rel_diff']:>9.1e}" + (f"  {r['note']}" if "note" in r else ""))
    return "\n".join(lines)
