"""md_classic's fit vs the published torch optimiser on one case (demo creature or CesiumMan).

The demo case (md_classic.datasets.synthetic.make_case(n_frames=16, feature_size=(88, 160),
n_channels=64, noise=0.02): the procedural creature, 1538 vertices, a known sway) is fitted
by both; both results are scored with md_classic's exact objective. The torch side runs twice:
the faithful reproduction of the published code (``--layout published``: its parameter list
and start pose, the shared MLP outputs, the result one Adam step before the last update) and
md_classic's corrected variant (md_classic's groups, identity start, contiguous outputs, the
final parameters). Prints the tables and writes benchmarks/results/vs_torch.json and
vs_torch.png (exact objective vs wall time, faithful run).

    python benchmarks/vs_torch.py [--case creature|cesium_walk] [--iters 1001] [--threads 1]

``--case cesium_walk`` uses benchmarks/pose_fitting.py's CesiumMan walk (skin model, 16
frames, 88x160, 64 channels, noise 0.02; needs ../shared/data).

Torch runs with one intra-op thread by default: on a shared 2-core machine two OpenMP
threads contend with other processes and run several times slower (one run, one machine;
the JSON records the load average before and after).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from md_classic.reference.compare import json_default, compare, format_table  # noqa: E402
from md_classic.datasets.synthetic import make_case  # noqa: E402


def ground_truth_objective(inputs) -> dict | None:
    """The exact reference objective of the true motion (NJF: NJFModel.params_from_vertices of
    the ground-truth vertices in the fitting frame), or None if the fitted mesh differs."""
    from md_classic.pipeline.fit import setup_problem

    prob = setup_problem(inputs["mesh"], inputs["camera"], inputs["features"], model="njf")
    model = prob.built.model
    gt = np.asarray(inputs["gt_vertices"], np.float64) * prob.built.scale + prob.built.offset
    if gt.shape[1:] != np.shape(model.rest_vertices):
        return None  # the mesh was cleaned or decimated for fitting
    loss, terms = prob.objective.value(model.params_from_vertices(gt))
    return {"loss": float(loss), "terms": {k: float(v) for k, v in terms.items()}}


def corrected_variant(inputs, report, args) -> dict:
    """md_classic's corrected variant of the published optimiser on the same problem, scored
    like the other rows (md_classic's exact objective, PVE), plus the published-semantics
    objective (torch, its own groups and reprojection) at its result."""
    import torch

    from md_classic.datasets.demo import motion_errors
    from md_classic.reference.compare import build_problem
    from md_classic.reference.torch_objective import TorchObjective
    from md_classic.reference.torch_optimizer import fit_reference

    problem = build_problem(inputs["mesh"], inputs["camera"], inputs["features"], model=inputs["model"])
    obj = problem.objective
    t0 = time.perf_counter()
    tobj = TorchObjective.from_objective(obj, dtype=torch.float32, full_image=False,
                                         semantics="md_classic", p_init="identity")
    setup = time.perf_counter() - t0
    res = fit_reference(tobj, iters=args.iters, lr=args.lr, seed=args.seed, layout="contiguous",
                        result="final", threads=args.threads)
    value, terms = obj.value(res.params)
    row = {"variant": "corrected (md_classic groups, identity start, contiguous, final step)",
           "loss": float(value), "terms": {k: float(v) for k, v in terms.items()},
           "optimisation_s": res.seconds, "wall_time_s": problem.setup_seconds + setup + res.seconds,
           "iterations": res.n_iterations, "ray_casts": res.n_casts, "threads": res.threads}
    kept = problem.kept_vertex_index
    gt = inputs.get("gt_vertices")
    n_fit = problem.model.rest_vertices.shape[0]
    if gt is not None and kept is not None and len(kept) == n_fit:
        V = problem.to_input(problem.model.vertices(res.params))
        errs = motion_errors(V, np.asarray(gt, np.float64)[:, kept])
        row.update(pve=errs["fit"], pve_over_static=errs["ratio"])
    # the published objective (torch, its own groups and reprojection) at both torch results
    pub = TorchObjective.from_objective(obj, dtype=torch.float64, full_image=False)
    row["published_objective"] = float(pub.value(res.params)[0])
    return row


def variant_table(report: dict, markdown: bool = False) -> str:
    """The two torch runs side by side (md_classic's exact objective, PVE, time)."""
    rows = []
    for key in ("torch_reference", "torch_corrected"):
        r = report.get(key)
        if not r:
            continue
        pve = r.get("pve")
        rows.append([r.get("variant", key), f"{r['loss']:.5f}",
                     "-" if pve is None else f"{pve:.4f}",
                     "-" if r.get("pve_over_static") is None else f"{r['pve_over_static']:.3f}",
                     f"{r['optimisation_s']:.1f}"])
    header = ["torch run", "exact objective", "PVE", "PVE/static", "optimisation s"]
    if markdown:
        import _report  # benchmarks/_report.py

        return _report.markdown_table(header, rows)
    return "\n".join(["  ".join(f"{c:>14}" if i else f"{c:<70}" for i, c in enumerate(r))
                      for r in [header] + rows])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=1001, help="torch Adam iterations (default 1001)")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--eval-every", type=int, default=25)
    ap.add_argument("--layout", default="published", choices=["published", "contiguous", "reference"],
                    help="MLP output layout of the faithful run (default: published)")
    ap.add_argument("--no-variant", action="store_true", help="skip the corrected-variant torch run")
    ap.add_argument("--case", default="creature", choices=["creature", "cesium_walk"])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args(argv)

    t = time.perf_counter()
    if args.case == "creature":
        case = make_case(n_frames=16, feature_size=(88, 160), n_channels=64, noise=0.02)
        inputs = dict(mesh=(case.vertices, case.faces), camera=case.camera, features=case.features,
                      gt_vertices=case.gt_frames, model="njf")
        label = "make_case(n_frames=16, feature_size=(88, 160), n_channels=64, noise=0.02)"
    else:
        import importlib.util

        spec = importlib.util.spec_from_file_location("pf", os.path.join(os.path.dirname(__file__), "pose_fitting.py"))
        pf = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(pf)
        c = pf.case_cesium_walk(0.02)
        if c is None:
            sys.exit("CesiumMan not found (../shared/data or MD_CLASSIC_DATA)")
        inputs = dict(mesh=c["mesh"], camera=c["camera"], features=c["features"],
                      gt_vertices=c["gt_vertices"], model="skin")
        label = "pose_fitting.case_cesium_walk(noise=0.02)"
    t_case = time.perf_counter() - t
    load_before = os.getloadavg()
    report = compare(inputs["mesh"], inputs["camera"], inputs["features"], model=inputs["model"],
                     gt_vertices=inputs["gt_vertices"], iters=args.iters, lr=args.lr, seed=args.seed,
                     layout=args.layout, threads=args.threads, evaluate_every=args.eval_every,
                     progress=False)
    report["torch_reference"]["variant"] = "faithful (published semantics)"
    if not args.no_variant:
        report["torch_corrected"] = corrected_variant(inputs, report, args)
    if inputs["model"] == "njf":
        report["ground_truth_objective"] = ground_truth_objective(inputs)
    report["benchmark"] = {"case": label, "case_seconds": t_case,
                           "load_average_before": list(load_before),
                           "load_average_after": list(os.getloadavg()),
                           "cpu_count": os.cpu_count()}
    os.makedirs(args.out, exist_ok=True)
    stem = "vs_torch" if args.case == "creature" else f"vs_torch_{args.case}"
    with open(os.path.join(args.out, stem + ".json"), "w", encoding="utf-8") as fh:
        json.dump(report, fh, indent=2, default=json_default)
    from md_classic.reference.compare import write_loss_plot

    write_loss_plot(os.path.join(args.out, stem + ".png"), report)
    print(format_table(report))
    print(variant_table(report))
    gt = report.get("ground_truth_objective")
    if gt:
        terms = ", ".join(f"{k} {v:.5f}" for k, v in gt["terms"].items())
        print(f"ground truth (the true motion as exact NJF parameters): exact objective {gt['loss']:.5f} ({terms})")
    print(f"(torch: {args.iters} iterations, lr {args.lr}, {args.threads} thread(s); load average "
          f"{load_before[0]:.1f} -> {os.getloadavg()[0]:.1f})")
    import _report  # benchmarks/_report.py

    body = "```text\n" + format_table(report) + "\n```\n\n" + variant_table(report, markdown=True)
    if gt:
        body += (f"\n\nThe true motion as exact NJF parameters: exact objective {gt['loss']:.5f} "
                 f"({', '.join(f'{k} {v:.5f}' for k, v in gt['terms'].items())}).")
    note = (f"Case `{label}`. torch: {args.iters} iterations, lr {args.lr}, {args.threads} thread(s); "
            f"load average {load_before[0]:.1f} before the runs.")
    print(f"wrote {_report.write_markdown(stem, body, title=f'benchmarks/vs_torch.py --case {args.case}', note=note)}")
    return report


if __name__ == "__main__":
    main()
