"""Posing cost per evaluation: forward (vertices) plus VJP of the models the correspondence fit
evaluates, on the benchmark's meshes, one BLAS thread (as inside the fit, SMOOTH_BLAS_THREADS).

For the handle-field NJF model it times the fused product (``HandleNJFModel.vertices``, what
the fit runs) against the composition it replaces (the Poisson part, then ``rigid_transform``:
``JacobianFieldModel.vertices``) on the same parameters. Each cell is the median of several
repeats of 20 evaluations at distinct parameters (so no cached forward pass is reused across
them); compare the ratio within one run, the machine may be shared.

    python benchmarks/posing.py [--cases tube_bend,bunny_bend,creature_bend] [--frames 16]

Prints a table, writes benchmarks/results/posing.json and docs/results/posing.md.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _report  # noqa: E402
from md_classic._blas_threads import limit_blas_threads  # noqa: E402
from md_classic.io.atomic import atomic_write_text  # noqa: E402


def per_evaluation_ms(forward, vjp, params: list, g: np.ndarray, repeats: int = 7) -> float:
    """Median over ``repeats`` of the mean milliseconds of forward(p) then vjp(p, g) over
    ``params`` (a list of [L, P] arrays)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for p in params:
            forward(p)
            vjp(p, g)
        times.append((time.perf_counter() - t) / len(params) * 1e3)
    return statistics.median(times)


def handle_rows(case_names, frames: int, n_handles: int) -> list[dict]:
    import pose_fitting as pf
    from md_classic.models.njf import JacobianFieldModel, NJFModel
    from md_classic.models.njf_handles import HandleNJFModel

    rows = []
    for name in case_names:
        case = pf.build_case(name, 0.02, "unique")
        if case is None:
            print(f"{name}: skipped (data or module not available)", flush=True)
            continue
        # the mesh as fitted (the ground truth's first frame and faces: the bunny's case names a file)
        V, F = np.asarray(case["gt_vertices"][0], np.float64), np.asarray(case["faces"])
        model = HandleNJFModel(NJFModel(V, F), n_handles)
        rng = np.random.default_rng(0)
        params = [model.p_init + 0.05 * rng.standard_normal((frames, model.n_params)) for _ in range(20)]
        g = rng.standard_normal((frames, len(V), 3))
        diff = np.abs(model.vertices(params[0]) - JacobianFieldModel.vertices(model, params[0])).max()
        with limit_blas_threads(1):
            fused = per_evaluation_ms(model.vertices, model.vertices_vjp, params, g)
            composed = per_evaluation_ms(lambda p: JacobianFieldModel.vertices(model, p),
                                         lambda p, gg: JacobianFieldModel.vertices_vjp(model, p, gg), params, g)
        rows.append({"case": name, "vertices": int(len(V)), "handles": int(model.n_handles), "frames": frames,
                     "fused_ms": fused, "composed_ms": composed, "max_vertex_difference": float(diff)})
        print(f"{name:15s} {len(V):6d} vertices {model.n_handles:4d} handles  fused {fused:6.2f} ms  "
              f"composed {composed:6.2f} ms  ratio {composed / fused:4.2f}  (max vertex difference {diff:.1e})",
              flush=True)
    return rows


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="tube_bend,bunny_bend,creature_bend", help="NJF benchmark cases")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--handles", type=int, default=None, help="handle fields (default: the NJF preset's)")
    args = ap.parse_args(argv)
    from md_classic.config import DEFAULT_NJF_HANDLES

    rows = handle_rows(args.cases.split(","), args.frames, args.handles or DEFAULT_NJF_HANDLES)
    out = Path(__file__).resolve().parent / "results"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "posing.json", json.dumps(rows, indent=2))
    body = _report.markdown_table(
        ["case", "vertices", "handles", "frames", "fused: ms per evaluation + VJP", "composed: ms", "composed / fused",
         "max vertex difference"],
        [[r["case"], r["vertices"], r["handles"], r["frames"], f"{r['fused_ms']:.2f}", f"{r['composed_ms']:.2f}",
          f"{r['composed_ms'] / r['fused_ms']:.2f}", f"{r['max_vertex_difference']:.1e}"] for r in rows])
    page = _report.write_markdown("posing", body, title="Posing cost per evaluation (handle-field NJF)",
                                  note="Fused: `HandleNJFModel.vertices` / `vertices_vjp`, one product with "
                                       "[Z | rest | 1] each; composed: the Poisson part, then `rigid_transform` "
                                       "(`JacobianFieldModel.vertices`). One BLAS thread, median of 7 repeats of "
                                       "20 evaluations.")
    print(f"wrote {out / 'posing.json'} and {page}")
    return rows


if __name__ == "__main__":
    main()
