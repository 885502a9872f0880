"""md_classic's fit and the published torch optimiser side by side on one case.

:func:`run_published` runs the published optimiser alone on a pose-fitting benchmark case
(``benchmarks/pose_fitting.py``) and scores it like md_classic's rows there.
:func:`compare` runs :func:`md_classic.pipeline.fit.fit` and
:func:`md_classic.reference.torch_optimizer.fit_reference` on the same mesh, camera and
features and scores both results with md_classic's exact objective (fresh ray casts at the
result), so the numbers are comparable: wall time, objective evaluations / iterations (each
with its unit), the value of every loss term, the per-frame fit error and, given ground-truth
vertices, the mean per-vertex error (PVE) of both and of the static first frame (rigs with
ground-truth joints: MPJPE and PA-MPJPE too), and a ground-truth row where the model can write
the truth (NJF). The value and gradient agreement of md_classic's objective and its torch twin
at the start and at both results (:mod:`.agreement`), the ray-casting backend and the load
average go in the report too. It writes a JSON report and a PNG of md_classic's exact
reference objective at each optimiser's evaluated iterates versus time (drawn with Pillow;
md_classic's correspondence fits minimise another objective, so their exact curve has the
start and end points only, and says so).

This module imports torch only when :func:`compare` or :func:`run_published` runs, so the CLI
can register ``md-classic compare`` (:func:`add_compare_arguments`, :func:`run_compare`)
without torch.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from md_classic.errors import InputError

TORCH_HINT = "pip install torch==2.13.0 (or: pip install -e '.[torch]')"


# ----------------------------------------------------------------------------- problem set-up

@dataclass
class Problem:
    """The fitting problem exactly as :func:`md_classic.pipeline.fit.fit` builds it.

    model / objective: the animation model and ReferenceObjective (fitting frame); scale, offset:
    fitting frame = input * scale + offset; kept_vertex_index: input index of each fitted
    vertex (None after decimation); faces: [M, 3] of the fitted mesh; joints: params [L, P] ->
    joint positions [L, J, 3] in the input's units (rigs; None otherwise), as ``fit`` reports them.
    """

    model: object
    objective: object
    faces: np.ndarray
    scale: float
    offset: np.ndarray
    kept_vertex_index: np.ndarray | None
    setup_seconds: float
    joints: Callable | None = None

    def to_input(self, fit_vertices: np.ndarray) -> np.ndarray:
        """Fitting-frame vertices [..., 3] -> the input mesh's coordinates."""
        return (np.asarray(fit_vertices, np.float64) - self.offset) / self.scale


def _problem_of(prob) -> Problem:
    """The scoring view of a :class:`md_classic.pipeline.fit.FitProblem`."""
    b = prob.built
    kept = b.kept_vertex_index if prob.config.model.name == "njf" else np.arange(len(b.model.rest_vertices))
    setup_seconds = float(prob.timings.get("model_setup", 0.0) + prob.timings.get("reprojection", 0.0))
    return Problem(b.model, prob.objective, np.asarray(b.faces, np.int64), float(b.scale),
                   np.asarray(b.offset, np.float64), kept, setup_seconds, b.joints)


# compare's default ray-casting front-end (both optimisers re-cast: open3d's faster casts)
COMPARE_DEFAULTS = {"backend": "open3d", "progress": False}


def build_problem(mesh, camera, features, config=None, **overrides) -> Problem:
    """The model and exact objective exactly as :func:`md_classic.pipeline.fit.fit` builds them
    (through :func:`md_classic.pipeline.fit.setup_problem`'s stages, which ``fit`` itself uses; no
    matching). config / overrides: a :class:`~md_classic.config.FitConfig` and fit's keywords
    (default backend open3d)."""
    from md_classic.config import FitConfig
    from md_classic.pipeline.fit import load_problem

    cfg = FitConfig.from_kwargs(config, **({} if config is not None else COMPARE_DEFAULTS), **overrides)
    return _problem_of(load_problem(mesh, camera, features, cfg.resolve(warn=False)))


# ----------------------------------------------------------------------------- scoring

def _score(problem: Problem, params: np.ndarray, gt: np.ndarray | None, gt_joints=None) -> dict:
    """Exact objective (all frames, fresh casts), its terms, per-frame fit error, PVE and, for
    rigs with ground-truth joints [L, J, 3] (input units), MPJPE and PA-MPJPE
    (:mod:`md_classic.core.metrics`)."""
    from md_classic.datasets.demo import motion_errors

    obj = problem.objective
    p = np.asarray(params, np.float64)
    value, terms = obj.value(p)
    fit_error = obj.fit_error(p)
    out = {"loss": float(value), "terms": {k: float(v) for k, v in terms.items()},
           "fit_error": [float(x) for x in fit_error], "mean_fit_error": float(np.nanmean(fit_error))}
    if gt is not None:
        V = problem.to_input(problem.model.vertices(p))
        errs = motion_errors(V, gt)
        out["pve"] = errs["fit"]
        out["pve_static"] = errs["static"]
        out["pve_over_static"] = errs["ratio"]
        out["pve_per_frame"] = [float(x) for x in np.linalg.norm(V - gt, axis=-1).mean(axis=1)]
    if gt_joints is not None and problem.joints is not None:
        from md_classic.core.metrics import mpjpe, pa_mpjpe

        J = np.asarray(problem.joints(p), np.float64)
        out["mpjpe"] = float(np.mean(mpjpe(J, gt_joints)))
        out["pa_mpjpe"] = float(np.mean(pa_mpjpe(J, gt_joints)))
    return out


def _ground_truth_joints(problem: Problem, gt_joints, n_frames: int) -> tuple[np.ndarray | None, str]:
    """gt_joints [L, J, 3] checked against the rig's joints; (None, why) when not usable."""
    if gt_joints is None:
        return None, ""
    if problem.joints is None:
        return None, "MPJPE not computed: the model has no joints (NJF)"
    gj = np.asarray(gt_joints, np.float64)
    J = np.asarray(problem.joints(np.tile(problem.model.p_init, (1, 1))))
    if gj.ndim != 3 or gj.shape[0] != n_frames or gj.shape[1:] != J.shape[1:]:
        raise InputError(None, f"gt_joints must be [L={n_frames}, J={J.shape[1]}, 3], got {list(gj.shape)}")
    return gj, ""


def truth_row(problem: Problem, gt: np.ndarray | None, gt_joints=None) -> tuple[dict | None, str]:
    """The exact objective at the ground truth where the model can express it.

    NJF: :meth:`~md_classic.models.njf.NJFModel.params_from_vertices` of the true vertices in
    the fitting frame (per-face deformation gradients with the normal carried along, so a rigid
    motion costs no Jacobian charge; zero rotation and centre; the frame mean as translation):
    of the ways to write a vertex motion in NJF's parameters, the one whose Jacobian
    regulariser charges only the deformation. Rigs: the truth's rig parameters are not known
    from its vertices, so no row (returned reason). Returns (row or None, note).
    """
    if gt is None:
        return None, ""
    model = problem.model
    if not hasattr(model, "params_from_vertices"):
        return None, f"no ground-truth row: {type(model).__name__} parameters cannot be recovered from vertices"
    X = gt * problem.scale + problem.offset  # input -> fitting frame
    params = model.params_from_vertices(X)
    row = _score(problem, params, gt, gt_joints)
    row["parametrisation"] = ("NJF params_from_vertices: per-face deformation gradients (normal "
                              "carried along), zero rotation and centre, frame mean as translation")
    return row, ""


def _ground_truth(problem: Problem, gt_vertices, n_frames: int) -> tuple[np.ndarray | None, str]:
    if gt_vertices is None:
        return None, ""
    gt = np.asarray(gt_vertices, np.float64)
    n_fit = problem.model.rest_vertices.shape[0]
    if gt.ndim != 3 or gt.shape[0] != n_frames or gt.shape[2] != 3:
        raise InputError(None, f"gt_vertices must be [L={n_frames}, N, 3], got {list(gt.shape)}")
    kept = problem.kept_vertex_index  # None after decimation: no correspondence
    if kept is not None and len(kept) == n_fit and (len(kept) == 0 or gt.shape[1] > int(kept.max())):
        return gt[:, kept], ""
    return None, (f"PVE not computed: the fitted mesh ({n_fit} vertices) has no vertex "
                  f"correspondence with gt_vertices ({gt.shape[1]} vertices)")


# ----------------------------------------------------------------------------- the torch run

def _torch_dtype(dtype: str):
    """torch's dtype for ``"float32"`` / ``"float64"``; InputError without torch or for others."""
    try:
        import torch
    except ImportError as e:  # pragma: no cover - exercised only without torch
        raise InputError(None, f"the torch reference needs torch ({e}); {TORCH_HINT}") from None
    torch_dtype = {"float32": torch.float32, "float64": torch.float64}.get(str(dtype))
    if torch_dtype is None:
        raise InputError(None, f"dtype must be float32 or float64, got {dtype!r}")
    return torch_dtype


def run_torch_reference(problem: Problem, *, iters: int = 1001, lr: float = 5e-4, seed: int = 0,
                        layout: str = "published", dtype: str = "float32", evaluate=None,
                        evaluate_every: int = 0, time_limit: float | None = None,
                        progress: bool = False, threads: int | None = None):
    """The published optimiser on ``problem``'s exact objective, through its torch twin.

    Arguments as :func:`~md_classic.reference.torch_optimizer.fit_reference` (dtype:
    ``"float32"`` as the torch code, or ``"float64"``). The torch objective compares only the
    foreground plus precomputed background distances (same value as the full image, faster).
    Returns (TorchFitResult, the TorchObjective, its set-up seconds).
    """
    torch_dtype = _torch_dtype(dtype)
    from .torch_objective import TorchObjective
    from .torch_optimizer import fit_reference

    t0 = time.perf_counter()
    tobj = TorchObjective.from_objective(problem.objective, dtype=torch_dtype, full_image=False)
    setup = time.perf_counter() - t0
    res = fit_reference(tobj, iters=iters, lr=lr, seed=seed, layout=layout, evaluate=evaluate,
                        evaluate_every=evaluate_every, time_limit=time_limit, progress=progress,
                        threads=threads)
    return res, tobj, setup


def run_published(case: dict, iters: int = 1001, evaluate=None, seed: int = 0, *, lr: float = 5e-4,
                  layout: str = "published", dtype: str = "float32", threads: int | None = None,
                  progress: bool = False) -> dict | None:
    """The published optimiser on one ``benchmarks/pose_fitting.py`` case, scored like its md rows.

    case: {"mesh", "camera", "features", "model", "gt_vertices" [L, N, 3], "gt_joints"
    [L, J, 3] or None, optional "image_size"} in the input's coordinates. The problem is built
    exactly as :func:`md_classic.pipeline.fit.fit` builds it for that case (same model, image size and
    fitting frame, reference frame 0); the torch optimiser runs ``iters`` Adam iterations
    (lr, seed, layout, dtype, threads: :func:`run_torch_reference`); the result is mapped back
    to the input's coordinates (``(x - offset) / scale``, vertices in the input's vertex order;
    joints as ``fit`` reports them).

    Returns ``evaluate(case, vertices [L, N, 3], joints [L, J, 3] or None)`` (without
    ``evaluate``: {"vertices", "joints"}) updated with ``seconds`` (wall time, set-up and the
    final exact evaluation included, as for ``fit``), ``evaluations`` (iterations run),
    ``optimisation_seconds``, ``reference_loss`` (md_classic's exact reference objective at the
    final parameters, as ``fit`` reports ``loss``) and ``torch_loss`` (the torch objective's
    value there, untimed). None when the fitted mesh does not correspond vertex for vertex to
    ``gt_vertices`` (decimated or preprocessed), as the benchmark's md rows.
    """
    _torch_dtype(dtype)
    t0 = time.perf_counter()
    gt = np.asarray(case["gt_vertices"])
    problem = build_problem(case["mesh"], case["camera"], case["features"],
                          image_size=case.get("image_size"), model=case.get("model", "njf"))
    kept = problem.kept_vertex_index
    n_fit = problem.model.rest_vertices.shape[0]
    if (gt.ndim != 3 or gt.shape[0] != problem.objective.n_frames or gt.shape[1] != n_fit
            or kept is None or len(kept) != n_fit or not np.array_equal(np.sort(kept), np.arange(n_fit))):
        return None
    res, tobj, _ = run_torch_reference(problem, iters=iters, lr=lr, seed=seed, layout=layout,
                                     dtype=dtype, progress=progress, threads=threads)
    obj, params = problem.objective, res.params
    reference_loss = float(obj.value_and_grad(params, casts=obj.cast(params), grad=False)[0])
    vertices = np.empty((len(params), n_fit, 3))
    vertices[:, kept] = problem.to_input(problem.model.vertices(params))  # input vertex order
    joints = None if problem.joints is None else np.asarray(problem.joints(params), np.float64)
    seconds = time.perf_counter() - t0
    gj = case.get("gt_joints")
    if joints is not None and gj is not None and joints.shape != np.shape(gj):
        return None
    out = {"vertices": vertices, "joints": joints} if evaluate is None else dict(evaluate(case, vertices, joints))
    out.update(seconds=seconds, evaluations=int(res.n_iterations), optimisation_seconds=float(res.seconds),
               reference_loss=reference_loss, torch_loss=float(tobj.value(params)[0]))
    return out


# ----------------------------------------------------------------------------- labels

def md_driver(objective: str) -> tuple[str, str]:
    """(md_classic's driver, the objective its own loss history records) for fit's ``objective``."""
    if objective == "reference":
        return ("L-BFGS with frozen face ids and re-casts (minimize_frozen)",
                "md_classic's exact reference objective (all frames, fresh casts)")
    if objective == "correspondence+render":
        return ("L-BFGS on the smoothed correspondence objective (minimize_smooth), then L-BFGS with "
                "frozen face ids on correspondence + render (minimize_frozen)",
                "the refinement objective (correspondence + render), not the reference objective")
    return ("L-BFGS on the smoothed correspondence objective (minimize_smooth)",
            f"the {objective} objective (feature matches), not the reference objective")


def md_iterations(stages: list) -> tuple[int, str]:
    """md_classic's iteration count and its unit from FitResult.stages: frozen-face-id stages
    count their L-BFGS solves (each up to ``inner_iterations`` L-BFGS iterations, one ray cast);
    minimize_smooth's stages record objective evaluations, not L-BFGS iterations."""
    frozen = sum(int(s["inner_solves"]) for s in stages if "inner_solves" in s)
    smooth = sum(int(s.get("evaluations", 0)) for s in stages if "inner_solves" not in s)
    units = []
    if any("inner_solves" in s for s in stages):
        units.append("frozen-face-id L-BFGS solves (one ray cast each)")
    if any("inner_solves" not in s for s in stages):
        units.append("L-BFGS objective evaluations of minimize_smooth (it does not record iterations)")
    return frozen + smooth, " + ".join(units) or "none (no stage ran)"


def agreement_report(objective, points: dict) -> dict:
    """:func:`~md_classic.reference.agreement.agreement` of md_classic's objective and its float64
    torch twin (md_classic's semantics, same face ids) at ``points`` {name: params [L, P]},
    plus a per-point, per-term summary (value of each, relative value difference, worst
    gradient group)."""
    from .agreement import agreement

    out = agreement(objective, points)
    summary = []
    for name in points:
        for term in dict.fromkeys(r["term"] for r in out["rows"] if r["point"] == name):
            rs = [r for r in out["rows"] if r["point"] == name and r["term"] == term]
            val = next(r for r in rs if r["group"] == "value")
            grads = [r for r in rs if r["group"] != "value"]
            worst = max(grads, key=lambda r: r["rel_diff"]) if grads else None
            summary.append({"point": name, "term": term, "md": val["md"], "torch": val["torch"],
                            "value_rel_diff": val["rel_diff"],
                            "grad_rel_diff": None if worst is None else worst["rel_diff"],
                            "grad_worst_group": None if worst is None else worst["group"],
                            **({"note": worst["note"]} if worst is not None and "note" in worst else {})})
    out["summary"] = summary
    out["twin"] = "TorchObjective.from_objective(semantics='md_classic', float64), md_classic's face ids"
    return out


def format_agreement_summary(agree: dict) -> str:
    """The agreement summary as a short plain-text table."""
    head = f"{'point':<11} {'term':<9} {'md_classic':>12} {'torch':>12} {'value rel':>9} {'grad rel':>9}  worst group"
    lines = [head]
    for r in agree["summary"]:
        g = "-" if r["grad_rel_diff"] is None else f"{r['grad_rel_diff']:.1e}"
        lines.append(f"{r['point']:<11} {r['term']:<9} {r['md']:>12.6g} {r['torch']:>12.6g} "
                     f"{r['value_rel_diff']:>9.1e} {g:>9}  {r['grad_worst_group'] or '-'}"
                     + (" (depth kink)" if "note" in r else ""))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- an external run

# The published code (lukasuz/MotionDreamer at 2bf0d9e) writes no parameter file: fit_pose
# returns out["params"] = og_params (one tensor per entry of the model's parameter list,
# frames first) and run.py renders the out entries to PNG/MP4 only. So an external run is read
# from an .npz that a run saves itself: one array per published group, named as in
# :func:`md_classic.reference.published.published_layout` (NJF: jacobians, rot, transl,
# center; SMPL: body_pose, global_orient, transl, scale; SMAL: theta, trans; FLAME:
# global_orient, neck_pose, transl, expression, jaw_pose, leye_pose, reye_pose), each
# [L, ...] with size values per frame (e.g. jacobians [L, M, 3, 3]), in the published units.
# Groups that pose nothing or are frozen (SMPL scale, FLAME eyes) may be left out: they take
# the published start value.

def _check_npz_member(path, zf, info, name: str, n_frames: int, size: int) -> None:
    """One .npz member's declared sizes against [n_frames, size] values, before reading it:
    numpy allocates what the .npy header claims, whatever the member's real length."""
    import zipfile

    from numpy.lib import format as npy

    want = n_frames * size
    if info.file_size > want * 8 + 4096:
        raise InputError(path, f"group {name!r} declares {info.file_size} bytes, more than "
                               f"[{n_frames}, {size}] values")
    try:
        with zf.open(info) as fh:
            version = npy.read_magic(fh)
            read = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
            shape, _, dtype = read(fh)
    except (ValueError, OSError, zipfile.BadZipFile) as e:
        raise InputError(path, f"cannot read group {name!r} ({e})") from None
    if int(np.prod(shape, dtype=np.float64)) != want or dtype.hasobject:
        raise InputError(path, f"group {name!r} must be [{n_frames}, ...] with {size} values per "
                               f"frame, got {dtype} {list(shape)}")


def load_torch_params(path, model, n_frames: int) -> tuple[np.ndarray, dict]:
    """An external torch run's parameters from ``path`` (.npz, no pickles) -> md_classic's
    parameters [L, P] of ``model`` (through the published layout's map) and a record
    {file, layout kind, groups read, groups defaulted}. InputError naming the file for a
    missing or unknown group, a wrong shape, a non-finite value or an unreadable file;
    declared sizes are checked before any array is read."""
    import zipfile

    from .published import published_layout

    layout = published_layout(model)
    groups = {g.name: g for g in layout.groups}
    try:
        with zipfile.ZipFile(path) as zf:
            members = {n[:-4] if n.endswith(".npy") else n: zf.getinfo(n) for n in zf.namelist()}
            unknown = sorted(set(members) - set(groups))
            if unknown:
                raise InputError(path, f"unknown parameter group(s) {unknown}; the published {layout.kind} "
                                       f"groups are {list(groups)}")
            for name, info in members.items():  # bounded memory: sizes checked before reading
                _check_npz_member(path, zf, info, name, n_frames, groups[name].size)
    except (OSError, zipfile.BadZipFile) as e:
        raise InputError(path, f"cannot read the torch parameters as .npz ({e})") from None
    q = np.tile(layout.q_init, (n_frames, 1))
    read, defaulted = [], []
    with np.load(path, allow_pickle=False) as z:
        for name, g in groups.items():
            if name not in members:
                poses = bool(np.any((layout.index >= g.start) & (layout.index < g.start + g.size)))
                if g.optimised and poses:
                    raise InputError(path, f"parameter group {name!r} ([{n_frames}, {g.size}] values) missing")
                defaulted.append(name)
                continue
            try:
                a = np.asarray(z[name])
            except ValueError as e:
                raise InputError(path, f"cannot read group {name!r} ({e})") from None
            if a.dtype.kind not in "fiu" or a.ndim < 1 or a.shape[0] != n_frames or a[0].size != g.size:
                raise InputError(path, f"group {name!r} must be [{n_frames}, ...] with {g.size} values "
                                       f"per frame, got {a.dtype} {list(a.shape)}")
            a = a.reshape(n_frames, g.size).astype(np.float64)
            if not np.isfinite(a).all():
                raise InputError(path, f"group {name!r} has non-finite values")
            q[:, g.slice] = a
            read.append(name)
    return layout.to_model(q), {"file": os.fspath(path), "layout": layout.kind,
                                "groups_read": read, "groups_defaulted": defaulted}


def score_external(problem: Problem, params: np.ndarray, record: dict, gt=None, gt_joints=None) -> dict:
    """An external run's parameters [L, P] scored like the other rows (exact objective, PVE,
    MPJPE); its driver and iterations are not in the file."""
    row = _score(problem, params, gt, gt_joints)
    row.update({"driver": f"external torch run ({os.path.basename(record['file'])})",
                "iterations": None, "iterations_unit": "not recorded in the parameter file",
                **record})
    if record["layout"] == "njf":
        row["frame_note"] = ("rot / transl / center are read in md_classic's fitting frame; the "
                             "published code fits its own normalised mesh (/ vertices.max()), so "
                             "they are comparable only where the two frames agree (the Jacobians are "
                             "unaffected by a uniform scale and shift)")
    return row


# ----------------------------------------------------------------------------- compare

def compare(mesh, camera, features, config=None, *, gt_vertices=None, iters: int = 1001, lr: float = 5e-4,
            seed: int = 0, layout: str = "published", dtype: str = "float32",
            evaluate_every: int = 25, torch_time_limit: float | None = None,
            threads: int | None = None, fit_kwargs: dict | None = None, gt_joints=None,
            torch_params=None, check_agreement: bool = True,
            out_json=None, out_png=None, **overrides) -> dict:
    """Run md_classic.fit and the torch reference optimiser on one case; return the report.

    mesh, camera, features, config and overrides (fit's keywords, e.g. ``model="skin"``,
    ``objective="reference"``, ``stages=2``; ``fit_kwargs``: more of them as a dict): as
    :func:`md_classic.pipeline.fit.fit`, except that compare defaults to the open3d backend and no
    progress output. md_classic's fit runs on the problem :func:`md_classic.pipeline.fit.setup`
    builds, and the torch optimiser and the scores use that problem's exact objective.
    gt_vertices: [L, N, 3] ground truth in the input mesh's coordinates (optional). iters, lr,
    seed, layout: the torch optimiser (:func:`~md_classic.reference.torch_optimizer.fit_reference`);
    dtype: its torch dtype ("float32" as the torch code, or "float64"); evaluate_every:
    iterations between exact objective evaluations for the loss curve (untimed); threads:
    torch threads for the torch run (default: torch's setting). gt_joints: [L, J, 3] true joints
    (rigs: MPJPE, PA-MPJPE). torch_params: path of an external torch run's parameters
    (:func:`load_torch_params`), scored as the row ``external``. check_agreement: the
    value and gradient agreement of md_classic's objective and its torch twin at the start and
    at each result (:func:`md_classic.reference.agreement.agreement`; key ``agreement``).
    out_json / out_png: where to write the report and the loss-versus-time plot (skipped when
    None).
    """
    _torch_dtype(dtype)  # torch present and the dtype valid, before any work
    from md_classic.config import FitConfig
    from md_classic.pipeline.fit import setup, solve

    kw = {**({} if config is not None else COMPARE_DEFAULTS), **overrides, **(fit_kwargs or {})}
    prob = setup(mesh, camera, features, FitConfig.from_kwargs(config, **kw))
    problem = _problem_of(prob)
    progress = prob.config.output.progress
    obj = problem.objective
    L = obj.n_frames
    reference_frame = prob.reference_frame
    gt, gt_note = _ground_truth(problem, gt_vertices, L)

    gj, gj_note = _ground_truth_joints(problem, gt_joints, L)
    ext = None if torch_params is None else load_torch_params(torch_params, problem.model, L)  # before the runs
    load_before = list(os.getloadavg())

    # md_classic, on the same problem
    md = solve(prob)

    # torch reference
    res, _, torch_setup = run_torch_reference(
        problem, iters=iters, lr=lr, seed=seed, layout=layout, dtype=dtype,
        evaluate=lambda p: obj.value(p)[0], evaluate_every=evaluate_every,
        time_limit=torch_time_limit, progress=progress, threads=threads)
    load_after = list(os.getloadavg())

    p_static = np.tile(problem.model.p_init, (L, 1))
    driver, minimised = md_driver(md.config.objective)
    iterations, iterations_unit = md_iterations(md.stages)
    md_score = _score(problem, md.params, gt, gj)
    static = _score(problem, p_static, gt, gj)
    md_opt_s = float(md.timings.get("optimisation", float("nan")))
    if md.config.objective == "reference":  # the driver's own history is the exact objective
        exact_history = [{"time": float(h["time"]), "loss": float(h["loss"])} for h in md.history]
        exact_note = "after each accepted step"
    else:  # md_classic minimised another objective: exact only where it was evaluated
        exact_history = [{"time": 0.0, "loss": static["loss"]},
                         {"time": md_opt_s + float(md.timings.get("refinement", 0.0)), "loss": md_score["loss"]}]
        exact_note = "start and end only"
    md_score.update({
        "driver": driver,
        "driver_short": {"reference": "frozen-face-id L-BFGS",
                         "correspondence+render": "L-BFGS on matches, then on matches + render"}.get(
                             md.config.objective, "L-BFGS on feature matches"),
        "wall_time_s": float(md.timings.get("total", float("nan"))),
        "optimisation_s": md_opt_s,
        "objective_evaluations": int(md.n_evaluations),
        "iterations": iterations,
        "iterations_unit": iterations_unit,
        "ray_casts": int(md.n_casts),
        "loss_reported_by_fit": float(md.loss),
        "exact_history": exact_history,
        "exact_history_points": exact_note,
        "history": [{"time": float(h["time"]), "loss": float(h["loss"])} for h in md.history],
        "history_objective": minimised,
        "stages": md.stages,
        "fit_kwargs": {k: v for k, v in kw.items() if k not in COMPARE_DEFAULTS},
        "config": {**md.config.to_dict(), "presets": list(md.config.presets)},
    })
    torch_score = _score(problem, res.params, gt, gj)
    torch_score.update({
        "driver": f"MLP + Adam (published optimiser, layout {layout})",
        "driver_short": f"MLP + Adam, layout {layout}",
        "wall_time_s": problem.setup_seconds + torch_setup + res.seconds,
        "optimisation_s": res.seconds,
        "objective_evaluations": res.n_iterations,
        "iterations": res.n_iterations,
        "iterations_unit": "Adam steps (one window evaluation and ray cast each)",
        "ray_casts": res.n_casts,
        "final_window_loss": res.history[-1]["loss"] if res.history else None,
        # the evaluations, then the returned result (published: the last forward pass's
        # parameters, one Adam step before the last update, so not the last evaluation)
        "exact_history": [{"time": e["time"], "loss": e["loss"], "iteration": e["iteration"]}
                          for e in res.evaluations]
                         + [{"time": res.seconds, "loss": torch_score["loss"], "point": "result"}],
        "exact_history_points": (f"every {evaluate_every} Adam steps (untimed)" if evaluate_every
                                 else "end only") + " and the result",
        "history": [{"time": e["time"], "loss": e["loss"], "iteration": e["iteration"]}
                    for e in res.evaluations],
        "history_objective": "md_classic's exact reference objective (all frames, fresh casts)",
        "lr": lr, "seed": seed, "layout": layout, "dtype": str(dtype),
        "threads": res.threads,
    })
    static.update({"driver": "none (the first frame's pose held)", "iterations": 0,
                   "iterations_unit": "none"})
    rows = {"md_classic": md_score, "torch_reference": torch_score}
    if ext is not None:
        rows["external"] = score_external(problem, ext[0], ext[1], gt, gj)
    points = {"start": p_static, "md_classic": md.params, "torch": res.params}
    if ext is not None:
        points["external"] = ext[0]
    agree = agreement_report(obj, points) if check_agreement else None
    truth, truth_note = truth_row(problem, gt, gj)
    notes = [n for n in (gt_note, gj_note, truth_note) if n]
    report = {
        "case": {"n_frames": L, "n_channels": obj.n_channels, "feature_size": [obj.h, obj.w],
                 "n_vertices": int(problem.model.rest_vertices.shape[0]),
                 "n_faces": int(len(problem.faces)), "reference_frame": reference_frame,
                 "model": prob.config.model.name},
        **rows,
        "static": static,
        "machine": {"backend": prob.config.backend, "load_average_before": load_before,
                    "load_average_after": load_after, "cpu_count": os.cpu_count()},
        "note": ("losses are md_classic's exact reference objective over all frames at each result "
                 "(fresh casts); times exclude the untimed exact evaluations of the loss curves")
                + "".join(f"; {n}" for n in notes),
    }
    if truth is not None:
        report["ground_truth"] = truth
    if agree is not None:
        report["agreement"] = agree
    if out_json is not None:
        from md_classic.io.atomic import atomic_write_bytes

        atomic_write_bytes(out_json, json.dumps(report, indent=2, default=json_default).encode("utf-8"))
    if out_png is not None:
        write_loss_plot(out_png, report)
    return report


# ----------------------------------------------------------------------------- output

from ..io.outputs import json_default  # noqa: E402  (one JSON encoder for every report)


_TERMS = ("render", "depth", "smooth", "fidelity", "jacobian")


def format_table(report: dict) -> str:
    """The report as a plain-text side-by-side table."""
    cols = [("md_classic", report["md_classic"]), ("torch reference", report["torch_reference"])]
    if "external" in report:
        cols.append(("external run", report["external"]))
    cols.append(("static", report["static"]))
    if "ground_truth" in report:
        cols.append(("ground truth", report["ground_truth"]))

    def num(x, fmt):
        return "-" if x is None or (isinstance(x, float) and x != x) else format(x, fmt)

    rows = [("wall time (s)", [num(c.get("wall_time_s"), ".1f") for _, c in cols]),
            ("optimisation (s)", [num(c.get("optimisation_s"), ".1f") for _, c in cols]),
            ("objective evaluations", [num(c.get("objective_evaluations"), "d") for _, c in cols]),
            ("iterations (see units)", [num(c.get("iterations"), "d") for _, c in cols]),
            ("ray casts (frames)", [num(c.get("ray_casts"), "d") for _, c in cols]),
            ("loss (exact)", [num(c["loss"], ".5f") for _, c in cols])]
    for t in _TERMS:
        if t in report["static"]["terms"]:
            rows.append((f"  {t}", [num(c["terms"].get(t), ".5f") for _, c in cols]))
    rows.append(("mean fit error", [num(c["mean_fit_error"], ".4f") for _, c in cols]))
    if "pve" in report["static"]:
        rows.append(("PVE", [num(c["pve"], ".4f") for _, c in cols]))
        rows.append(("PVE / static", [num(c["pve_over_static"], ".3f") for _, c in cols]))
    if "mpjpe" in report["static"]:
        rows.append(("MPJPE", [num(c.get("mpjpe"), ".4f") for _, c in cols]))
        rows.append(("PA-MPJPE", [num(c.get("pa_mpjpe"), ".4f") for _, c in cols]))
    w0 = max(len(r[0]) for r in rows)
    lines = [" " * w0 + "".join(f"{name:>17}" for name, _ in cols)]
    lines += [f"{label:<{w0}}" + "".join(f"{v:>17}" for v in vals) for label, vals in rows]
    lines.append("loss (exact): md_classic's exact reference objective, all frames, fresh casts")
    for name, c in cols:
        if c.get("iterations_unit") and c.get("iterations_unit") != "none":
            lines.append(f"iterations, {name}: {c['iterations_unit']}")
    if "ground_truth" in report:
        lines.append(f"ground truth written as: {report['ground_truth']['parametrisation']}")
    fe = [(name, c["fit_error"]) for name, c in cols if name not in ("static", "ground truth")]
    lines.append("per-frame fit error:")
    for name, f in fe:
        lines.append(f"  {name:<16}" + " ".join(f"{x:.3f}" for x in f))
    m = report.get("machine")
    if m:
        lines.append(f"backend {m['backend']}, load average {m['load_average_before'][0]:.1f} -> "
                     f"{m['load_average_after'][0]:.1f}")
    return "\n".join(lines)


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not hi > lo:
        hi = lo + 1.0
    raw = (hi - lo) / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= 0.7 * raw), default=10 * mag)
    start = np.ceil(lo / step) * step
    return [float(x) for x in np.arange(start, hi + step * 1e-9, step)]


def plot_label(name: str, row: dict) -> str:
    """A loss curve's legend: who, which driver, which objective, which points."""
    driver = row.get("driver_short", row["driver"])
    return f"{name}: {driver}; exact ref. objective, {row['exact_history_points']}"


def loss_series(report: dict) -> list[tuple[str, list]]:
    """The plot's curves: (legend, [{time, loss}]) of md_classic's exact reference objective at
    each optimiser's evaluated iterates (rows md_classic and torch_reference; an external run
    has no times and is in the table only)."""
    return [(plot_label("md_classic", report["md_classic"]), report["md_classic"]["exact_history"]),
            (plot_label("torch", report["torch_reference"]), report["torch_reference"]["exact_history"])]


def write_loss_plot(path, report: dict, size=(1000, 560)) -> None:
    """md_classic's exact reference objective versus optimisation wall time, at each
    optimiser's iterates where it was evaluated (PNG, Pillow): ``exact_history`` of each row,
    labelled with the row's driver and where the points are; a curve with its start and end
    only is drawn dashed, as nothing between them was evaluated."""
    from PIL import Image, ImageDraw, ImageFont

    series = [(label, pts, colour) for (label, pts), colour in
              zip(loss_series(report), [(31, 119, 180), (214, 39, 40), (44, 160, 44)])]
    static = report["static"]["loss"]
    W, H = size
    left, right, top, bottom = 80, 20, 40, 60
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    xs = [h["time"] for _, hist, _ in series for h in hist] or [0.0, 1.0]
    ys = [h["loss"] for _, hist, _ in series for h in hist] + [static]
    x0, x1 = 0.0, max(max(xs), 1e-3) * 1.02
    y0, y1 = min(ys), max(ys)
    pad = 0.05 * (y1 - y0 or abs(y1) or 1.0)
    y0, y1 = y0 - pad, y1 + pad

    def X(x):
        return left + (x - x0) / (x1 - x0) * (W - left - right)

    def Y(y):
        return H - bottom - (y - y0) / (y1 - y0) * (H - top - bottom)

    for t in _nice_ticks(x0, x1):
        d.line([(X(t), top), (X(t), H - bottom)], fill=(235, 235, 235))
        d.text((X(t) - 10, H - bottom + 6), f"{t:g}", fill="black", font=font)
    for t in _nice_ticks(y0, y1):
        d.line([(left, Y(t)), (W - right, Y(t))], fill=(235, 235, 235))
        d.text((8, Y(t) - 6), f"{t:.4g}", fill="black", font=font)
    d.rectangle([left, top, W - right, H - bottom], outline="black")
    # static baseline, dashed
    ys_static = Y(static)
    for xa in range(left, W - right, 12):
        d.line([(xa, ys_static), (min(xa + 6, W - right), ys_static)], fill=(120, 120, 120))
    for name, hist, colour in series:
        pts = [(X(h["time"]), Y(h["loss"])) for h in hist]
        if len(pts) > 1 and "start and end only" in name:  # dotted: no path was evaluated
            (xa, ya), (xb, yb) = pts[0], pts[-1]
            n = max(2, int(np.hypot(xb - xa, yb - ya) // 8))
            for k in range(0, n, 2):
                d.line([(xa + (xb - xa) * k / n, ya + (yb - ya) * k / n),
                        (xa + (xb - xa) * (k + 1) / n, ya + (yb - ya) * (k + 1) / n)], fill=colour, width=2)
        elif len(pts) > 1:
            d.line(pts, fill=colour, width=2)
        for x, y in pts[-1:] if len(pts) > 40 else pts:
            d.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
    d.text((left, 6), "md_classic's exact reference objective (all frames, fresh casts) at each optimiser's "
           "iterates", fill="black", font=font)
    d.text((left, 20), "vs optimisation wall time (evaluations untimed)", fill="black", font=font)
    d.text(((W - left) // 2, H - 24), "seconds", fill="black", font=font)
    ly = top + 8
    entries = series + [("static first frame (exact reference objective)", None, (120, 120, 120))]
    lw = 40 + max(int(d.textlength(name, font=font)) for name, _, _ in entries)
    d.rectangle([W - right - lw - 8, ly - 4, W - right - 4, ly + len(entries) * 16 + 2], fill="white",
                outline=(200, 200, 200))
    for name, _, colour in entries:
        d.line([(W - right - lw, ly + 6), (W - right - lw + 25, ly + 6)], fill=colour, width=2)
        d.text((W - right - lw + 32, ly), name, fill="black", font=font)
        ly += 16
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    img.save(tmp, format="PNG")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- CLI

def add_compare_arguments(parser) -> None:
    """Arguments of ``md-classic compare``: fit's inputs and every fit option (generated from
    :class:`md_classic.config.FitConfig`; compare's default backend is open3d), plus the torch
    optimiser's settings."""
    from md_classic.config import add_arguments

    parser.add_argument("--mesh", required=True, help="mesh file (as for fit)")
    parser.add_argument("--camera", required=True, help="camera JSON (as for fit)")
    parser.add_argument("--features", required=True, help="feature video [L, A, h, w] (as for fit)")
    parser.add_argument("--out", required=True,
                        help="output directory (new, empty or an earlier md_classic output; replaced "
                           "atomically): compare.json and compare.png are written into it")
    parser.add_argument("--force", action="store_true", help="replace --out even if md_classic did not write it")
    parser.add_argument("--gt-vertices", default=None,
                        help="optional .npy [L, N, 3] ground-truth vertices (input coordinates) for PVE "
                             "and the ground-truth row")
    parser.add_argument("--gt-joints", default=None,
                        help="optional .npy [L, J, 3] ground-truth joints (input coordinates; rigs) for "
                             "MPJPE and PA-MPJPE")
    parser.add_argument("--torch-params", default=None,
                        help="optional .npz of an external torch MotionDreamer run's parameters (one "
                             "array [L, ...] per published group, e.g. jacobians, rot, transl, center "
                             "for NJF; docs/torch_reference.md), scored in the same table")
    parser.add_argument("--no-agreement", action="store_true",
                        help="skip the value/gradient agreement of the two implementations")
    add_arguments(parser)
    t = parser.add_argument_group("torch reference optimiser")
    t.add_argument("--iters", type=int, default=1001, help="Adam iterations (default 1001)")
    t.add_argument("--lr", type=float, default=5e-4, help="Adam learning rate (default 5e-4)")
    t.add_argument("--seed", type=int, default=0, help="MLP initialisation seed (default 0)")
    t.add_argument("--layout", default="published", choices=["published", "contiguous", "reference"],
                   help="MLP output slicing: the published code's offsets (published, default; "
                        "'reference' is an alias) or md_classic's corrected contiguous layout")
    t.add_argument("--dtype", default="float32", choices=["float32", "float64"], help="torch dtype")
    t.add_argument("--eval-every", type=int, default=25,
                   help="iterations between exact evaluations for the loss curve (untimed; 0: end only)")
    t.add_argument("--torch-time-limit", type=float, default=None, help="torch optimisation time limit (s)")
    t.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")


def _load_npy(path, what: str) -> np.ndarray:
    """A float array from a .npy file (no pickles); InputError naming the file otherwise."""
    try:
        a = np.load(path, allow_pickle=False, mmap_mode="r")
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot read {what} ({e})") from None
    if a.dtype.kind not in "fiu" or a.ndim != 3 or a.shape[-1] != 3:
        raise InputError(path, f"{what} must be a numeric [L, K, 3] array, got {a.dtype} {list(a.shape)}")
    return np.asarray(a, np.float64)


def run_compare(args) -> int:
    """Run ``md-classic compare`` from parsed arguments; prints the table. Returns 0."""
    from md_classic.config import FitConfig, from_cli
    from md_classic.io.atomic import atomic_output_dir
    from md_classic.io.output_dir import check_output_dir

    inputs = [x for x in (args.mesh, args.camera, args.features, args.gt_vertices,
                          getattr(args, "gt_joints", None), getattr(args, "torch_params", None)) if x]
    force = getattr(args, "force", False)
    check_output_dir(args.out, inputs=inputs, force=force)  # before the long runs

    cfg = from_cli(args, base=FitConfig.from_kwargs(backend=COMPARE_DEFAULTS["backend"]))
    gt = _load_npy(args.gt_vertices, "ground-truth vertices") if args.gt_vertices else None
    gj = _load_npy(args.gt_joints, "ground-truth joints") if getattr(args, "gt_joints", None) else None
    out = os.fspath(args.out)
    with atomic_output_dir(out, force=force, inputs=inputs) as tmp:
        report = compare(args.mesh, args.camera, args.features, cfg, gt_vertices=gt, iters=args.iters,
                         lr=args.lr, seed=args.seed, layout=args.layout, dtype=args.dtype,
                         evaluate_every=args.eval_every, torch_time_limit=args.torch_time_limit,
                         threads=args.threads, gt_joints=gj,
                         torch_params=getattr(args, "torch_params", None),
                         check_agreement=not getattr(args, "no_agreement", False),
                         out_json=os.path.join(tmp, "compare.json"),
                         out_png=os.path.join(tmp, "compare.png"))
    print(format_table(report))
    if "agreement" in report:
        print("value and gradient agreement, md_classic vs its torch twin (same face ids):")
        print(format_agreement_summary(report["agreement"]))
    print(f"md-classic compare: wrote {os.path.join(os.path.abspath(out), 'compare.json')} and compare.png")
    return 0
