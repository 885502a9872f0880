"""Wall time of the default fit against another commit's, on the same benchmark inputs.

Issue 14's time target compares the default fit with the one of the day the issue was filed
(commit 66ac9c6, main before the realistic-features work). This script checks that commit (or
any other) out into a temporary git worktree, builds each benchmark case once with this
checkout's generator, and fits it with both checkouts' ``fit()`` in alternating child
processes (``--repeats`` times each; the fastest run of each is reported, so a busy moment of
the shared machine does not count against one side). The fit errors of both are printed too, so
that a faster fit that got worse shows.

    python benchmarks/time_vs_commit.py [--commit 66ac9c6] [--cases a,b] [--variants unique,realistic]
        [--repeats 2]

Prints a table, writes benchmarks/results/time_vs_commit.json and docs/results/time_vs_commit.md.
The worktree is removed at the end. Cases: every benchmark case whose inputs can be handed to
another checkout as files (the NJF cases, CesiumMan and the procedural rigs: all of them).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BASELINE = "66ac9c6"  # main before issue 14 (realistic features) was worked on


def _child(root: str, npz: str, out: str) -> None:
    """In a fresh process: fit the saved inputs with the md_classic of checkout ``root``; print
    {"seconds"} and save the vertices (and joints) to ``out``."""
    sys.path.insert(0, root)
    # an editable install of this checkout would still serve md_classic's subpackages that the
    # other checkout lacks: drop its import hook, so that only ``root`` is imported
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
    try:
        from md_classic.core.camera import Camera
    except ImportError:  # the layout before the core/pipeline packages
        from md_classic.camera import Camera
    try:
        from md_classic.pipeline.fit import fit
    except ImportError:
        from md_classic.fit import fit
    d = np.load(npz, allow_pickle=False)
    if "mesh_glb" in d:
        from md_classic.models.gltf_skin import load_gltf_skin, posed_at

        mesh = load_gltf_skin(str(d["mesh_glb"]))
        if "mesh_time" in d:
            mesh = posed_at(mesh, 0, float(d["mesh_time"]))
    elif "mesh_path" in d:
        mesh = str(d["mesh_path"])
    else:
        mesh = (d["V"], d["F"])
    cam = (str(d["camera_path"]) if "camera_path" in d else
           Camera(d["K"], d["R"], d["t"], tuple(int(x) for x in d["size"])))
    image_size = tuple(int(x) for x in d["image_size"]) if "image_size" in d else None
    t = time.perf_counter()
    r = fit(mesh, cam, d["features"], model=str(d["model"]), objective="correspondence", image_size=image_size,
            progress=False)
    seconds = time.perf_counter() - t
    np.savez(out, vertices=r.vertices, **({} if r.joints is None else {"joints": r.joints}))
    print(json.dumps({"seconds": seconds}))


def save_inputs(case: dict, path: str) -> None:
    """The fit's inputs of a benchmark case as one .npz (arrays and file paths, no pickles)."""
    cam = case["camera"]
    rec = {"features": case["features"], "model": case["model"]}
    if isinstance(cam, (str, os.PathLike)):
        rec["camera_path"] = str(cam)
    else:
        rec.update(K=cam.K, R=cam.R, t=cam.t, size=np.array(cam.image_size))
    if case.get("image_size"):
        rec["image_size"] = np.array(case["image_size"])
    if "mesh_file" in case:
        glb, when = case["mesh_file"]
        rec["mesh_glb"] = glb
        if when is not None:
            rec["mesh_time"] = when
    elif isinstance(case["mesh"], (str, os.PathLike)):
        rec["mesh_path"] = str(case["mesh"])
    else:
        rec["V"], rec["F"] = case["mesh"][0], case["mesh"][1]
    np.savez(path, **rec)


def _error(pf, case, out_npz: str) -> float:
    """MPJPE (rigs) or PVE (NJF) over the static first frame's, of a child's saved result."""
    r = np.load(out_npz)
    key = "MPJPE" if case["gt_joints"] is not None else "PVE"
    m = pf.evaluate(case, r["vertices"].astype(np.float64),
                    r["joints"].astype(np.float64) if "joints" in r else None)
    return m[key] / pf.static_metrics(case)[key]


def _interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM like Ctrl-C: the worktree is removed on the way out


def run(args) -> list[dict]:
    import signal

    sys.path.insert(0, str(HERE))
    import pose_fitting as pf

    signal.signal(signal.SIGTERM, _interrupt)

    rows = []
    with tempfile.TemporaryDirectory(prefix="md_classic_time_vs_commit_") as tmp:
        tree = os.path.join(tmp, "checkout")
        made = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--force", "--", tree,
                               args.commit], capture_output=True, text=True)
        if made.returncode:
            last = (made.stderr.strip().splitlines() or ["git worktree add failed"])[-1]
            sys.exit(f"--commit {args.commit}: cannot check it out ({last})")
        try:
            sides = (("commit", tree), ("now", str(ROOT)))
            for name in args.cases.split(","):
                for variant in args.variants.split(","):
                    case = pf.build_case(name, args.noise, variant)
                    if case is None:
                        print(f"{name}: skipped (data or module not available)", flush=True)
                        break
                    npz = os.path.join(tmp, "inputs.npz")
                    save_inputs(case, npz)
                    best, err = {}, {}
                    for _ in range(args.repeats):
                        for side, root in sides:
                            out = os.path.join(tmp, f"{side}.npz")
                            p = subprocess.run([sys.executable, __file__, "--child", root, npz, out],
                                               capture_output=True, text=True)
                            if p.returncode:
                                raise RuntimeError(f"{side} fit of {name} {variant} failed:\n{p.stderr[-2000:]}")
                            sec = json.loads(p.stdout.strip().splitlines()[-1])["seconds"]
                            best[side] = min(best.get(side, math.inf), sec)
                            err[side] = _error(pf, case, out)
                    row = {"case": name, "variant": variant, "seconds_commit": best["commit"],
                           "seconds_now": best["now"], "now_over_commit": best["now"] / best["commit"],
                           "error_commit": err["commit"], "error_now": err["now"]}
                    rows.append(row)
                    print(f"{name:15s} {variant:9s} {args.commit}: {row['seconds_commit']:5.1f} s  now: "
                          f"{row['seconds_now']:5.1f} s  now/then {row['now_over_commit']:4.2f}   error "
                          f"{row['error_commit']:.3f} -> {row['error_now']:.3f}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", tree], capture_output=True)
    return rows


def main(argv=None) -> list[dict]:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(*sys.argv[2:5])
        return []
    sys.path.insert(0, str(HERE))
    import pose_fitting as pf

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--commit", default=BASELINE, help=f"the commit to compare with (default {BASELINE})")
    ap.add_argument("--cases", default=",".join(pf.CASES))
    ap.add_argument("--variants", default="unique,realistic",
                    help=f"comma-separated of {', '.join(pf.VARIANTS)} or 'all' (default unique,realistic)")
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--repeats", type=int, default=2, help="runs of each side per case; the fastest counts")
    args = ap.parse_args(argv)
    if args.variants == "all":
        args.variants = ",".join(pf.VARIANTS)
    pf.check_names(args.cases.split(","), args.variants.split(","))
    try:
        rows = run(args)
    except KeyboardInterrupt:
        sys.exit("interrupted (the temporary worktree is removed; nothing written)")
    if not rows:
        sys.exit("no case could be fitted")
    import _report
    from md_classic.io.atomic import atomic_write_text

    gmean = float(np.exp(np.mean([math.log(r["now_over_commit"]) for r in rows])))
    worst = max(rows, key=lambda r: r["now_over_commit"])
    out = HERE / "results"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "time_vs_commit.json", json.dumps({"commit": args.commit, "rows": rows,
                                                               "gmean_now_over_commit": gmean}, indent=2))
    body = _report.markdown_table(
        ["case", "variant", f"wall s at {args.commit}", "wall s now", "now / then", f"error at {args.commit}",
         "error now"],
        [[r["case"], r["variant"], f"{r['seconds_commit']:.1f}", f"{r['seconds_now']:.1f}",
          f"{r['now_over_commit']:.2f}", f"{r['error_commit']:.3f}", f"{r['error_now']:.3f}"] for r in rows])
    summary = (f"Over {len(rows)} fits: now over then, geometric mean **{gmean:.2f}**; the largest "
               f"{worst['now_over_commit']:.2f} ({worst['case']} {worst['variant']}).")
    print("\n" + summary)
    page = _report.write_markdown(
        "time_vs_commit", summary + "\n\n" + body, title=f"Default fit: wall time now against commit {args.commit}",
        note=f"The fastest of {args.repeats} runs per side, the sides alternating, on inputs built once by this "
             "checkout's generator; error = MPJPE (rigs) or PVE (NJF) over the static first frame's.")
    print(f"wrote {out / 'time_vs_commit.json'} and {page}")
    return rows


if __name__ == "__main__":
    main()
