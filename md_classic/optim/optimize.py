"""L-BFGS over the temporal basis with frozen face ids and re-casts (the optimiser driver).

With a hard rasteriser the objective is a staircase in the per-pixel face ids and the
barycentric-only gradient does not see the steps, so a line search on the exact objective
stalls within a few iterations (measured in REFERENCE.md). Instead each *inner* L-BFGS run
minimises the smooth surrogate with the face ids frozen at its start; between runs the meshes
are re-cast and the *exact* objective decides: the step is kept if the exact value went down,
otherwise it is halved towards the last accepted point a few times, then the stage ends.

The torch code's curriculum (the optimised frame window grows from the reference frame by
one frame at evenly spaced iterations) becomes a few stages of growing windows.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from .._blas_threads import limit_blas_threads
from ..core.basis import expand, expand_vjp
from ..objectives import CastingObjective, Objective
from ..progress import Progress

# The drivers' clock for time limits and history times, read at call time (tests replace it
# with a fake clock to check the limits without depending on the machine's speed).
clock = time.perf_counter


@dataclass
class OptimizeOptions:
    """Driver settings. ``n_stages``: curriculum stages (windows); ``inner_iterations``: L-BFGS
    iterations per frozen-face-id solve; ``max_recasts``: inner solves per stage;
    ``rtol``: a stage stops once a re-cast improves the exact window objective by less."""

    n_stages: int = 4
    inner_iterations: int = 15
    max_recasts: int = 6
    rtol: float = 1e-4
    backtracks: int = 2
    time_limit: float | None = None


@dataclass
class OptimizeResult:
    """Best coefficients found and the run's record (scipy.optimize.OptimizeResult-like)."""

    coeffs: np.ndarray
    params: np.ndarray
    fun: float
    terms: dict
    n_evaluations: int
    n_casts: int
    history: list = field(default_factory=list)
    stages: list = field(default_factory=list)
    interrupted: bool = False
    message: str = ""


def curriculum_windows(n_frames: int, reference_frame: int, n_stages: int) -> list[np.ndarray]:
    """Growing contiguous frame windows, the last covering all frames.

    As in the torch code the window first grows forward from the reference frame to the last
    frame, then backward to frame 0.
    """
    order = list(range(reference_frame + 1, n_frames)) + list(range(reference_frame - 1, -1, -1))
    n_stages = max(1, min(n_stages, len(order))) if order else 1
    out = []
    for s in range(1, n_stages + 1):
        k = int(round(len(order) * s / n_stages))
        idx = sorted([reference_frame] + order[:k])
        out.append(np.arange(idx[0], idx[-1] + 1))
    return out


def minimize_frozen(objective: CastingObjective, basis: np.ndarray,
                    options: OptimizeOptions | None = None, progress: bool = True,
                    start: np.ndarray | None = None) -> OptimizeResult:
    """Minimise a ray-casting objective (the reference objective, the refinement) over basis
    coefficients [K, P] from ``start`` (zero)."""
    opt = options or OptimizeOptions()
    model = objective.model
    p_init = model.p_init.astype(np.float64)
    K, P = basis.shape[1], p_init.shape[0]
    L = objective.n_frames
    t0 = clock()
    windows = curriculum_windows(L, objective.reference_frame, opt.n_stages) if K else []
    bar = Progress(total=max(1, len(windows) * opt.max_recasts), enabled=progress)

    def params_of(c):
        return expand(basis, c, p_init)

    coeffs = np.zeros((K, P)) if start is None else np.array(start, dtype=np.float64)
    best_val, best_terms = objective.value(params_of(coeffs))
    best = coeffs.copy()
    cur_full = best_val  # the exact all-frames objective at the last accepted point
    history = [{"time": 0.0, "evaluations": objective.n_evaluations, "loss": best_val, "stage": 0}]
    stages = []
    interrupted = False
    message = "converged"
    done = 0
    try:
        for si, win in enumerate(windows, 1):
            cur = coeffs
            cur_val, _ = objective.value(params_of(cur), frames=win)
            stage_t = time.perf_counter()
            n_inner = 0
            for r in range(opt.max_recasts):
                if opt.time_limit is not None and clock() - t0 > opt.time_limit:
                    message = "time limit reached"
                    break
                casts = objective.cast(params_of(cur), win)

                def fun(x, casts=casts):
                    c = x.reshape(K, P)
                    v, g, _ = objective.value_and_grad(params_of(c), casts=casts, frames=win)
                    return v, expand_vjp(basis, g).ravel()

                res = minimize(fun, cur.ravel(), jac=True, method="L-BFGS-B",
                               options={"maxiter": opt.inner_iterations, "maxcor": 10})
                n_inner += 1
                cand = res.x.reshape(K, P)
                cand_val, _ = objective.value(params_of(cand), frames=win)
                step = cand - cur
                tries = 0
                while cand_val >= cur_val and tries < opt.backtracks:
                    step *= 0.5
                    cand = cur + step
                    cand_val, _ = objective.value(params_of(cand), frames=win)
                    tries += 1
                done += 1
                improved = cand_val < cur_val
                if improved:
                    rel = (cur_val - cand_val) / max(abs(cur_val), 1e-12)
                    cur, cur_val = cand, cand_val
                    coeffs = cur
                    full, terms = objective.value(params_of(cur))
                    cur_full = full
                    if full < best_val:
                        best_val, best_terms, best = full, terms, cur.copy()
                    history.append({"time": clock() - t0,
                                    "evaluations": objective.n_evaluations, "loss": full, "stage": si})
                # loss and best are both the all-frames objective (best <= loss); the window's
                # own value, which the stage minimises, is shown with the stage
                bar.update(done, stage=f"stage {si}/{len(windows)} frames {win[0]}-{win[-1]} "
                                       f"(window {cur_val:.5f})", loss=cur_full, best=best_val)
                if not improved or rel < opt.rtol:
                    break
            stages.append({"stage": si, "frames": [int(win[0]), int(win[-1])], "inner_solves": n_inner,
                           "window_loss": cur_val, "seconds": time.perf_counter() - stage_t})
            done = si * opt.max_recasts
            bar.update(done, stage=f"stage {si}/{len(windows)} done (window {cur_val:.5f})", loss=cur_full,
                       best=best_val, force=True)
            if message == "time limit reached":
                break
    except KeyboardInterrupt:
        interrupted = True
        message = "interrupted; best result so far kept"
    bar.close()
    return OptimizeResult(best, params_of(best), best_val, best_terms, objective.n_evaluations,
                          objective.n_casts, history, stages, interrupted, message)


@dataclass
class SmoothOptions:
    """Schedule of the correspondence fit: (robust penalty, L-BFGS iterations) in order."""

    schedule: tuple = (("huber", 150), ("geman_mcclure", 150))
    time_limit: float | None = None
    ftol: float | None = None  # L-BFGS-B's relative-decrease stop (None: scipy's default)


# BLAS threads per pool inside the correspondence fit's loop: its products are small, and the
# worker pools of numpy's and scipy's two OpenBLAS builds slowed each evaluation 1.7x on this
# 2-core machine (md_classic/_blas_threads.py; benchmarks/speed.py).
SMOOTH_BLAS_THREADS = 1


def _few_blas_threads(fn):
    """Run ``fn`` with SMOOTH_BLAS_THREADS threads per BLAS pool (read at call time)."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with limit_blas_threads(SMOOTH_BLAS_THREADS):
            return fn(*args, **kwargs)
    return run


@_few_blas_threads
def minimize_smooth(objective: Objective, basis: np.ndarray, options: SmoothOptions | None = None,
                    progress: bool = True, start: np.ndarray | None = None,
                    go_on=None) -> OptimizeResult:
    """L-BFGS-B over basis coefficients [K, P] of a smooth objective (no ray casting inside).

    Each stage of ``options.schedule`` evaluates the objective with its robust penalty
    (``value_and_grad(..., robust=)``: Huber first, then a redescending penalty); each stage
    starts from the previous one's result. The objective itself is not modified.
    go_on: optional ``go_on(stage, params [L, P]) -> bool``, asked after every stage but the
    last (stage counts from 1); False ends the fit there (message ``stopped after stage N``).
    """
    opt = options or SmoothOptions()
    model = objective.model
    p_init = model.p_init.astype(np.float64)
    K, P = basis.shape[1], p_init.shape[0]
    t0 = clock()
    total = sum(it for _, it in opt.schedule)
    bar = Progress(total=total, enabled=progress)
    coeffs = np.zeros((K, P)) if start is None else start.copy()
    history, stages = [], []
    state = {"done": 0, "best": None, "best_val": np.inf, "stage": ""}
    final = None  # (value, terms) at ``coeffs`` once a stage has evaluated it
    robust = None  # the current stage's penalty (None before the first: the objective's own)
    interrupted, message = False, "converged"

    class _TimeUp(Exception):
        pass

    def fun(x):
        v, g, _ = objective.value_and_grad(expand(basis, x.reshape(K, P), p_init), robust=robust)
        state["last"] = v
        if v < state["best_val"]:  # the best point evaluated in this stage (kept on Ctrl-C)
            state["best_val"], state["best"] = v, x.copy()
        return v, expand_vjp(basis, g).ravel()

    def callback(xk):
        state["done"] += 1
        bar.update(state["done"], stage=state["stage"], loss=state.get("last"))
        if opt.time_limit is not None and clock() - t0 > opt.time_limit:
            raise _TimeUp

    try:
        for si, (stage_robust, iters) in enumerate(opt.schedule, 1):
            if K == 0:
                break
            robust = stage_robust  # read by fun()
            state["stage"] = f"matches {si}/{len(opt.schedule)} ({robust})"
            st = time.perf_counter()
            ev0 = objective.n_evaluations
            state["best_val"], state["best"] = np.inf, None
            try:
                res = minimize(fun, coeffs.ravel(), jac=True, method="L-BFGS-B", callback=callback,
                               options={"maxiter": iters, "maxcor": 20,
                                        **({} if opt.ftol is None else {"ftol": opt.ftol})})
                coeffs = res.x.reshape(K, P)
            except _TimeUp:
                coeffs = state["best"].reshape(K, P)
                message = "time limit reached"
            v, _, terms = objective.value_and_grad(expand(basis, coeffs, p_init), robust=robust, grad=False)
            final = (v, terms)
            history.append({"time": clock() - t0, "evaluations": objective.n_evaluations,
                            "loss": v, "stage": robust})
            stages.append({"stage": state["stage"], "robust": robust, "loss": v, "terms": terms,
                           "evaluations": objective.n_evaluations - ev0, "seconds": time.perf_counter() - st})
            state["done"] = sum(it for _, it in opt.schedule[:si])
            bar.update(state["done"], stage=state["stage"] + " done", loss=v, force=True)
            if message == "time limit reached":
                break
            if go_on is not None and si < len(opt.schedule) and not go_on(si, expand(basis, coeffs, p_init)):
                message = f"stopped after stage {si}"
                break
    except KeyboardInterrupt:
        interrupted, message = True, "interrupted; best result so far kept"
        if state["best"] is not None:
            coeffs = state["best"].reshape(K, P)
        final = None
    bar.close()
    params = expand(basis, coeffs, p_init)
    if final is None:
        final = objective.value_and_grad(params, robust=robust, grad=False)[::2]
    v, terms = final
    return OptimizeResult(coeffs, params, v, terms, objective.n_evaluations, 0, history, stages,
                          interrupted, message)
