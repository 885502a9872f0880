"""Speed and memory of whole default fits on standard synthetic workloads (issue #6 baseline).

Workloads (data built here, 16 frames, 88x160 features):
  rig   the procedural humanoid rig (3.5k vertices, 19 joints; SMPL has 6.9k / 24), default fit
  njf   an 8000-vertex NJF mesh (decimated sphere with a bump field), default fit
at 64 and 640 channels. For each: whole-fit wall time and stage timings, objective evaluations,
time per evaluation, the "unavoidable work" of one evaluation (ray casts of all frames plus one
pass over the foreground features at full channel count) and the evaluation's ratio to it, and
peak resident memory of the process (each workload runs in a fresh subprocess).

    python benchmarks/speed.py [--workloads rig,njf] [--channels 64,640]

Prints a table, writes benchmarks/results/speed.json. One run on one (shared, noisy) machine.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def build(workload, channels, L=16, fs=(88, 160)):
    from md_classic.synthetic import background_field, feature_field, render_feature_video

    if workload == "rig":
        import tempfile

        from md_classic.models.gltf_skin import load_gltf_skin
        from md_classic.synthetic_rigs import make_rig_case, write_rig_glb

        c = make_rig_case("humanoid", "walk", n_frames=L, feature_size=fs, n_channels=channels)
        d = tempfile.mkdtemp()
        write_rig_glb(os.path.join(d, "rig.glb"), c.rig)
        return dict(mesh=load_gltf_skin(os.path.join(d, "rig.glb")), model="skin", camera=c.camera,
                    features=c.features, n_vertices=len(c.rig.vertices))
    import trimesh

    from md_classic.camera import camera_from_pytorch3d
    from md_classic.models.prepare import prepare_mesh

    m = trimesh.creation.icosphere(subdivisions=6, radius=0.5)
    V = np.asarray(m.vertices) * (1 + 0.1 * np.sin(5 * np.asarray(m.vertices)[:, :1]))
    p = prepare_mesh(V, np.asarray(m.faces), max_vertices=8000)
    V, F = p.vertices, p.faces
    cam = camera_from_pytorch3d(2.0, 10.0, 20.0, image_size=(fs[0] * 8, fs[1] * 8))
    ang = 0.3 * np.sin(np.linspace(0, np.pi, L))
    frames = np.stack([V @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]).T
                       * (1 + 0.2 * a * V[:, 1:2]) for a in ang])
    feats = render_feature_video(frames, F, feature_field(V, channels), cam, fs, supersample=8, noise=0.02,
                                 background=background_field(fs, channels, seed=1))
    return dict(mesh=(V, F), model="njf", camera=cam, features=feats, n_vertices=len(V))


def unavoidable(case):
    """Ray casts of all frames + one pass over the foreground features at full channel count."""
    from md_classic.camera import Camera  # noqa: F401
    from md_classic.fit import fit  # noqa: F401
    from md_classic.raycast import cast_face_ids

    feats = case["features"]
    L, A, h, w = feats.shape
    if case["model"] == "njf":
        V, F = case["mesh"]
        cam = case["camera"].scaled((h, w))
    else:
        model = case["mesh"].to_model()
        V, F = model.to_asset_units(model.rest_vertices), model.faces
        cam = case["camera"].scaled((h, w))
    t = time.perf_counter()
    total = 0.0
    for l in range(L):
        ids = cast_face_ids(V, F, cam).ravel()
        fg = np.flatnonzero(ids >= 0)
        x = np.asarray(feats[l]).reshape(A, -1)[:, fg]
        total += float(np.einsum("af,af->", x, x))
    return time.perf_counter() - t


def run_one(workload, channels):
    from md_classic.fit import fit

    t = time.perf_counter()
    case = build(workload, channels)
    t_build = time.perf_counter() - t
    t_unavoidable = min(unavoidable(case) for _ in range(3))
    t = time.perf_counter()
    r = fit(case["mesh"], case["camera"], case["features"], model=case["model"], progress=False)
    wall = time.perf_counter() - t
    opt = r.timings.get("optimisation", float("nan"))
    per_eval = opt / max(r.n_evaluations, 1)
    return {"workload": workload, "channels": channels, "n_vertices": case["n_vertices"],
            "objective": r.extra.get("objective"), "fit_s": wall, "timings_s": r.timings,
            "evaluations": r.n_evaluations, "s_per_evaluation": per_eval,
            "unavoidable_s": t_unavoidable, "eval_over_unavoidable": per_eval / t_unavoidable,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "build_s": t_build}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workloads", default="rig,njf")
    ap.add_argument("--channels", default="64,640")
    ap.add_argument("--one", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "speed.json"))
    args = ap.parse_args(argv)
    if args.one:  # child process: one workload, JSON on stdout
        print(json.dumps(run_one(args.one[0], int(args.one[1]))))
        return
    rows = []
    for wl in args.workloads.split(","):
        for ch in (int(c) for c in args.channels.split(",")):
            out = subprocess.run([sys.executable, __file__, "--one", wl, str(ch)], capture_output=True,
                                 text=True, check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(row)
            t = row["timings_s"]
            print(f"{wl:>4} {ch:>4} ch {row['n_vertices']:>5} verts  fit {row['fit_s']:6.1f} s "
                  f"(matching {t.get('matching', 0):5.1f}, optimisation {t.get('optimisation', 0):5.1f})  "
                  f"{row['evaluations']:>4} evals  {1e3 * row['s_per_evaluation']:6.1f} ms/eval  "
                  f"unavoidable {1e3 * row['unavoidable_s']:6.1f} ms  ratio {row['eval_over_unavoidable']:5.2f}  "
                  f"peak {row['peak_rss_mb']:6.0f} MB", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(rows, fh, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
