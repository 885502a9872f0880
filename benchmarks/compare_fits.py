"""Compare two configurations of the fit over cases, feature variants and drift seeds.

A change to the default fit moves single benchmark cases by 5-30% in either direction
(docs/issue14_realistic_features.md): one fit per case cannot tell a better default from the
fit's sensitivity to its inputs. This script fits every (case, variant, seed) with both
configurations and summarises the pairs: the geometric mean of the error ratios (B over A),
how many fits each configuration wins, and the per-case means, so that a change is judged over
many inputs.

    python benchmarks/compare_fits.py --b '{"lookalike": "off"}' [--a '{}'] [--labels default,off]
        [--cases a,b] [--variants realistic,dropout] [--seeds 0,1,2] [--quick] [--name NAME]

A and B are ``fit()`` keywords as JSON (A defaults to the default fit). The error of a fit is
MPJPE (rigs) or PVE (NJF) over the static first frame's (``pose_fitting.evaluate``); the seed
is the drift field's (``Realism.seed``; unique features have none and run once). Writes
benchmarks/results/compare_NAME.json and docs/results/compare_NAME.md (dated, with the commit
and the command). Wall times are one run each on a shared machine: compare within a run.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _report  # noqa: E402  (benchmarks/_report.py)
from md_classic.io.atomic import atomic_write_text  # noqa: E402
import pose_fitting as pf  # noqa: E402

# Two ratios within this relative difference count as a tie.
TIE = 0.01


def fit_ratio(case, kw: dict) -> tuple[float, float]:
    """(error over the static first frame's, wall seconds) of ``fit(**kw)`` on a benchmark case."""
    key = "MPJPE" if case["gt_joints"] is not None else "PVE"
    static = pf.static_metrics(case)[key]
    m = pf.run_md(case, "correspondence", **kw)
    return m[key] / static, m["seconds"]


def summarise(records: list[dict], tie: float = TIE) -> dict:
    """Summary of paired fits: records with ``case``, ``ratio_a``, ``ratio_b`` (errors over the
    static frame's, > 0) and optionally ``seconds_a``, ``seconds_b``.

    Returns {n, gmean_b_over_a (geometric mean of ratio_b / ratio_a: below 1 = B better),
    b_wins, a_wins, ties (a pair is a tie within ``tie`` relative difference), worst_b and
    best_b (the records where B lost and gained most), per_case {case: {n, gmean_b_over_a}},
    time_b_over_a (geometric mean of the wall-time ratios, None without times)}.
    """
    if not records:
        raise ValueError("no fits to summarise")
    logs = np.array([math.log(r["ratio_b"] / r["ratio_a"]) for r in records])
    lim = math.log1p(tie)
    out = {"n": len(records), "gmean_b_over_a": float(np.exp(logs.mean())),
           "b_wins": int((logs < -lim).sum()), "a_wins": int((logs > lim).sum()),
           "ties": int((np.abs(logs) <= lim).sum()),
           "worst_b": records[int(np.argmax(logs))], "best_b": records[int(np.argmin(logs))]}
    per = {}
    for r, lg in zip(records, logs):
        per.setdefault(r["case"], []).append(lg)
    out["per_case"] = {c: {"n": len(v), "gmean_b_over_a": float(np.exp(np.mean(v)))} for c, v in per.items()}
    if all(r.get("seconds_a") and r.get("seconds_b") for r in records):
        out["time_b_over_a"] = float(np.exp(np.mean([math.log(r["seconds_b"] / r["seconds_a"]) for r in records])))
    else:
        out["time_b_over_a"] = None
    return out


def _extreme(what: str, r: dict, sign: int) -> str:
    """'what: case variant seed (a -> b).' where B differs from A in the direction ``sign``
    (+1: a loss, -1: a gain), else 'what: none.'"""
    if sign * (r["ratio_b"] - r["ratio_a"]) <= 0:
        return f"{what}: none."
    return f"{what}: {r['case']} {r['variant']} seed {r['seed']} ({r['ratio_a']:.3f} -> {r['ratio_b']:.3f})."


def markdown(records: list[dict], summary: dict, labels: tuple[str, str], kw: tuple[dict, dict]) -> str:
    """The page: what A and B are, the summary, the per-case means and every pair."""
    a, b = labels
    s = summary
    lines = [f"A = `{a}`: `fit(**{json.dumps(kw[0])})`; B = `{b}`: `fit(**{json.dumps(kw[1])})`.", "",
             f"Over {s['n']} fits: B's error over A's, geometric mean **{s['gmean_b_over_a']:.3f}** "
             f"(below 1: B better); B better on {s['b_wins']}, A better on {s['a_wins']}, "
             f"{s['ties']} within {100 * TIE:.0f}%. " + _extreme("Largest loss of B", s["worst_b"], 1) + " "
             + _extreme("Largest gain of B", s["best_b"], -1)
             + ("" if s["time_b_over_a"] is None else
                f" Wall time B over A, geometric mean {s['time_b_over_a']:.2f}."), ""]
    lines += ["| case | fits | B over A (geometric mean) |", "|---|---|---|"]
    lines += [f"| {c} | {v['n']} | {v['gmean_b_over_a']:.3f} |" for c, v in s["per_case"].items()]
    lines += ["", f"| case | variant | seed | {a} | {b} | B / A | time {a} / {b} |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['variant']} | {r['seed']} | {r['ratio_a']:.3f} | {r['ratio_b']:.3f} | "
              f"{r['ratio_b'] / r['ratio_a']:.3f} | {r['seconds_a']:.1f} / {r['seconds_b']:.1f} s |" for r in records]
    return "\n".join(lines)


def _run_pairs(records: list, names, variants, seeds, kw, args, t0) -> None:
    """Fit A and B on every (case, variant, seed), appending one record per pair to ``records``
    and printing it (so that an interrupted run keeps the pairs already fitted)."""
    missing = set()  # cases whose data or module is not available
    for name, variant, seed in ((n, v, s) for n in names for v in variants
                                for s in (seeds if v != "unique" else [0])):
        if name in missing:
            continue
        case = pf.build_case(name, args.noise, variant, share=args.share, drift=args.drift, seed=seed,
                             quick=args.quick)
        if case is None:
            print(f"{name}: skipped (data or module not available)", flush=True)
            missing.add(name)
            continue
        (ra, sa), (rb, sb) = fit_ratio(case, kw[0]), fit_ratio(case, kw[1])
        records.append({"case": name, "variant": variant, "seed": seed, "ratio_a": ra, "ratio_b": rb,
                        "seconds_a": sa, "seconds_b": sb})
        print(f"{name:15s} {variant:9s} {seed:4d}  {ra:10.3f} {rb:10.3f} {rb / ra:6.3f}   "
              f"({sa:.1f} / {sb:.1f} s; {time.perf_counter() - t0:.0f} s so far)", flush=True)


def _ours_or_absent(path: Path) -> bool:
    """Whether ``path`` may be (over)written: absent, or a page or JSON this script wrote."""
    return _report.ours_or_absent(path, "benchmarks/compare_fits.py: ", b'{\n  "a": ')


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--a", default="{}", help="fit() keywords of configuration A, JSON (default: the default fit)")
    ap.add_argument("--b", required=True, help="fit() keywords of configuration B, JSON")
    ap.add_argument("--labels", default="A,B", help="names of A and B in the tables (default A,B)")
    ap.add_argument("--cases", default=",".join(pf.CASES), help="benchmark cases (default all)")
    ap.add_argument("--variants", default="realistic",
                    help=f"feature variants, comma-separated of {', '.join(pf.VARIANTS)} (default realistic)")
    ap.add_argument("--seeds", default="0,1,2", help="drift seeds of the non-unique variants (default 0,1,2)")
    ap.add_argument("--noise", type=float, default=0.02, help="feature noise (default 0.02)")
    ap.add_argument("--share", type=float, default=1.0, help="mirror sharing of the non-unique variants (default 1)")
    ap.add_argument("--drift", type=float, default=0.3, help="feature drift of the non-unique variants (default 0.3)")
    ap.add_argument("--quick", action="store_true", help="the quick case size (8 frames, 44x80, 32 channels)")
    ap.add_argument("--name", default="compare", help="output name: benchmarks/results/compare_NAME.json, "
                                                      "docs/results/compare_NAME.md (default compare)")
    ap.add_argument("--out-dir", default=None, help="write both files here instead")
    args = ap.parse_args(argv)
    try:
        kw = (json.loads(args.a), json.loads(args.b))
    except json.JSONDecodeError as e:
        sys.exit(f"--a / --b must be JSON objects of fit() keywords: {e}")
    if not all(isinstance(k, dict) for k in kw):
        sys.exit("--a / --b must be JSON objects of fit() keywords")
    if not re.fullmatch(r"[A-Za-z0-9_-]+", args.name):
        sys.exit(f"--name must be letters, digits, '_' or '-' (it names files), got {args.name!r}")
    out_dir = Path(args.out_dir) if args.out_dir else Path(__file__).resolve().parent / "results"
    json_path = out_dir / f"compare_{args.name}.json"
    md_path = (Path(args.out_dir) if args.out_dir else _report.DOCS_RESULTS) / f"compare_{args.name}.md"
    for path in (json_path, md_path):
        if not _ours_or_absent(path):
            sys.exit(f"{path}: exists and was not written by compare_fits.py; not overwriting it "
                     f"(choose another --name or --out-dir)")
    labels = tuple(args.labels.split(","))
    if len(labels) != 2:
        sys.exit("--labels needs two names, comma-separated")
    variants = args.variants.split(",")
    pf.check_names(variants=variants)
    seeds = [int(x) for x in args.seeds.split(",")]
    records = []
    t0 = time.perf_counter()
    print(f"{'case':15s} {'variant':9s} seed  {labels[0]:>10s} {labels[1]:>10s}   B/A", flush=True)
    names = args.cases.split(",")
    pf.check_names(cases=names)
    try:
        _run_pairs(records, names, variants, seeds, kw, args, t0)
        interrupted = False
    except KeyboardInterrupt:  # keep the pairs fitted so far
        print(f"\ninterrupted: summarising the {len(records)} pairs fitted so far", flush=True)
        if not records:
            sys.exit(1)
        interrupted = True
    summary = summarise(records)
    body = markdown(records, summary, labels, kw)
    if interrupted:
        body = "**Interrupted**: only the pairs below were fitted.\n\n" + body
    print("\n" + body.split("\n\n")[2 if interrupted else 1])
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(json_path, json.dumps({"a": kw[0], "b": kw[1], "labels": labels, "records": records,
                                             "summary": summary}, indent=2))
    page = _report.write_markdown(f"compare_{args.name}", body, title=f"benchmarks/compare_fits.py: {args.name}",
                                  out_dir=args.out_dir)
    print(f"wrote {json_path} and {page}")
    return summary


if __name__ == "__main__":
    main()
