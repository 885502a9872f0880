"""How well the quality flag "part of the object does not match the video" finds vanished parts.

The issue-14 dropout variant fades one limb's features into the background for a few frames
mid-clip. This script fits every (case, variant, noise, drift seed) once with the default fit
and judges two per-frame rules on the same fits, both computed from the fit's own report
(``report.json`` ``quality.frames``), so no fit runs twice:

* ``vanished`` (the default): the frame's ``vanished_share`` (matched vertices whose fitted
  cosine is below 0.5 and at least 0.3 below their own median over the clip) rises more than
  0.03 above its median over the clip;
* ``lost`` (before, commit 94271a0): the frame's ``lost_share`` (every matched vertex below
  0.5) rises more than 0.06 above its median.

Counted: dropout fits with a flag in the faded frames (found); flags on well-fitted frames
(the frame's error, MPJPE on the rigs and PVE on the NJF meshes, below ``--well-fitted`` of the
static first frame's in that frame; in a dropout fit, outside its faded frames: false alarms);
good fits (error ratio below 0.35, no dropout) with any flag.

    python benchmarks/quality_flags.py [--cases a,b] [--variants unique,realistic,coarse,dropout]
        [--noise 0.02,0.1] [--seeds 0,1] [--quick] [--out-dir DIR]

Writes benchmarks/results/quality_flags.json and docs/results/quality_flags.md (dated, with
the commit and the command); with ``--quick`` the page goes beside the JSON, not into docs/.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _report  # noqa: E402  (benchmarks/_report.py)
from md_classic.core.metrics import mpjpe, pve  # noqa: E402
from md_classic.io.atomic import atomic_write_text  # noqa: E402
from md_classic.matching.quality import MAX_VANISHED_RISE, rise_over_clip  # noqa: E402
import pose_fitting as pf  # noqa: E402

# rule name -> (report field, rise over the clip's median that flags a frame)
# (the default is the product's own threshold; 0.06 was the lost-share rule's, commit 94271a0)
RULES = {"vanished": ("vanished_share", MAX_VANISHED_RISE), "lost": ("lost_share", 0.06)}
GOOD_FIT = 0.35  # a fit with an error ratio below this counts as good


def rule_flags(frames: list[dict], field: str, rise: float, reference_frame: int = 0) -> list[int]:
    """Frames (indices) whose ``field`` exceeds its median over the other frames by ``rise``."""
    r = rise_over_clip([f[field] for f in frames], reference_frame)
    return [l for l in range(len(r)) if l != reference_frame and r[l] > rise]


def faded_frames(n_frames: int) -> list[int]:
    """The frames in which the dropout variant's part is (partly) faded."""
    from md_classic.datasets.synthetic import dropout_fade

    return [int(l) for l in np.flatnonzero(dropout_fade(n_frames, [0], 1)[:, 0] > 0)]


def fit_record(name: str, variant: str, noise: float, seed: int, quick: bool) -> dict | None:
    """One default fit: its error ratio, per-frame error ratios and the report's quality frames."""
    from md_classic.pipeline.fit import fit

    case = pf.build_case(name, noise, variant, seed=seed, quick=quick)
    if case is None:
        return None
    key = "MPJPE" if case["gt_joints"] is not None else "PVE"
    t = time.perf_counter()
    r = fit(case["mesh"], case["camera"], case["features"], model=case["model"], objective="correspondence",
            image_size=case.get("image_size"), progress=False)
    seconds = time.perf_counter() - t
    V = r.vertices.astype(np.float64)
    m = pf.evaluate(case, V, None if r.joints is None else r.joints.astype(np.float64))
    gv, gj = case["gt_vertices"], case["gt_joints"]
    if gj is not None and r.joints is not None:  # the rigs: joints, as the error ratio
        per, static = mpjpe(r.joints.astype(np.float64), gj), mpjpe(np.repeat(gj[:1], len(gj), 0), gj)
    else:
        per, static = pve(V, gv), pve(np.repeat(gv[:1], len(gv), 0), gv)
    frames = r.extra["quality"]["frames"]
    return {"case": name, "variant": variant, "noise": noise, "seed": seed, "metric": key,
            "ratio": m[key] / pf.static_metrics(case)[key], "seconds": seconds,
            "frame_ratio": [float(a / b) if b > 0 else None for a, b in zip(per, static)],
            "frames": [{k: f[k] for k in ("frame", "lost_share", "vanished_share")} | {"flags": f["flags"]}
                       for f in frames]}


def judge(records: list[dict], well_fitted: float) -> dict:
    """Per rule: found / dropout fits, false alarms (flags on well-fitted frames, outside the
    faded ones) and the fits they fall in, good fits flagged."""
    out = {}
    for rule, (field, rise) in RULES.items():
        found = dropout = alarms = good_flagged = good = 0
        alarm_fits = []
        for r in records:
            flags = rule_flags(r["frames"], field, rise)
            faded = set(faded_frames(len(r["frames"]))) if r["variant"] == "dropout" else set()
            if faded:
                dropout += 1
                found += bool(faded & set(flags))
            elif r["ratio"] < GOOD_FIT:
                good += 1
                good_flagged += bool(flags)
            bad = [l for l in flags if l not in faded and r["frame_ratio"][l] is not None
                   and r["frame_ratio"][l] < well_fitted]
            alarms += len(bad)
            if bad:
                alarm_fits.append(f"{r['case']} {r['variant']} n{r['noise']:g} s{r['seed']}: {bad}")
        out[rule] = {"found": found, "dropout_fits": dropout, "false_alarms": alarms,
                     "alarm_fits": alarm_fits, "good_fits_flagged": good_flagged, "good_fits": good}
    return out


def markdown(summary: dict, records: list[dict], well_fitted: float) -> str:
    rows = []
    for rule, s in summary.items():
        field, rise = RULES[rule]
        rows.append([f"`{rule}`" + (" (default)" if rule == "vanished" else ""), f"`{field}` rise > {rise:g}",
                     f"{s['found']}/{s['dropout_fits']}", f"{s['false_alarms']} in {len(s['alarm_fits'])} fits",
                     f"{s['good_fits_flagged']}/{s['good_fits']}"])
    table = _report.markdown_table(["rule", "flags a frame when", "dropout fits flagged in their faded frames",
                                    f"flags on well-fitted frames (frame error < {well_fitted:g} of static)",
                                    f"good fits (ratio < {GOOD_FIT:g}, no dropout) flagged"], rows)
    fits = len(records)
    lines = [f"{fits} default fits (cases x variants x noise x drift seeds; one fit each, both rules "
             "judged on the same fits).", "", table, ""]
    for rule, s in summary.items():
        lines.append(f"False alarms of `{rule}`: " + ("; ".join(s["alarm_fits"]) or "none") + ".")
        lines.append("")
    return "\n".join(lines)


TITLE = "benchmarks/quality_flags.py: the vanished-part flag"


def output_dirs(out_dir: str | None, quick: bool) -> tuple[Path, Path]:
    """(folder of the JSON, folder of the page): ``out_dir`` for both when given; else
    benchmarks/results/ and docs/results/, or benchmarks/results/ for both with ``quick``
    (the docs page is the full run's)."""
    if out_dir:
        return Path(out_dir), Path(out_dir)
    results = Path(__file__).resolve().parent / "results"
    return results, (results if quick else _report.DOCS_RESULTS)


def _ours_or_absent(path: Path) -> bool:
    """Whether ``path`` may be (over)written: absent, or a page or JSON this script wrote."""
    return _report.ours_or_absent(path, TITLE, b'{\n "summary": ')


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(pf.CASES))
    ap.add_argument("--variants", default="unique,realistic,coarse,dropout",
                    help=f"comma-separated of {', '.join(pf.VARIANTS)} (default unique,realistic,coarse,dropout)")
    ap.add_argument("--noise", default="0.02,0.1")
    ap.add_argument("--seeds", default="0,1", help="drift seeds (unique features run once)")
    ap.add_argument("--well-fitted", type=float, default=0.4,
                    help="a frame is well fitted below this per-frame error (MPJPE or PVE) over the static pose's "
                         "(default 0.4)")
    ap.add_argument("--quick", action="store_true", help="the quick case size (8 frames, 44x80, 32 channels)")
    ap.add_argument("--out-dir", default=None, help="write both files here instead")
    args = ap.parse_args(argv)
    pf.check_names(args.cases.split(","), args.variants.split(","))
    out_dir, md_dir = output_dirs(args.out_dir, args.quick)
    json_path, md_path = out_dir / "quality_flags.json", md_dir / "quality_flags.md"
    for path in (json_path, md_path):
        if not _ours_or_absent(path):
            sys.exit(f"{path}: exists and was not written by quality_flags.py; not overwriting it (choose another --out-dir)")
    records, skipped = [], set()
    jobs = [(name, noise, variant, seed) for name in args.cases.split(",")
            for noise in (float(x) for x in args.noise.split(",")) for variant in args.variants.split(",")
            for seed in ([0] if variant == "unique" else [int(s) for s in args.seeds.split(",")])]
    interrupted = False
    try:
        for i, (name, noise, variant, seed) in enumerate(jobs):
            if name in skipped:
                continue
            rec = fit_record(name, variant, noise, seed, args.quick)
            if rec is None:
                print(f"{name}: skipped (data not available)", flush=True)
                skipped.add(name)
                continue
            records.append(rec)
            fl = {rule: rule_flags(rec["frames"], *RULES[rule]) for rule in RULES}
            print(f"[{i + 1}/{len(jobs)}] {name:15s} {variant:9s} noise {noise:<5g} seed {seed}  "
                  f"ratio {rec['ratio']:.3f}  " + "  ".join(f"{k}: {v}" for k, v in fl.items()), flush=True)
    except KeyboardInterrupt:  # keep the fits so far
        print(f"\ninterrupted: judging the {len(records)} fits so far", flush=True)
        if not records:
            sys.exit(1)
        interrupted = True
    summary = judge(records, args.well_fitted)
    body = markdown(summary, records, args.well_fitted)
    if interrupted:
        body = f"**Interrupted**: only the {len(records)} fits below were run.\n\n" + body
    print("\n" + body)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(json_path, json.dumps({"summary": summary, "records": records}, indent=1))
    page = _report.write_markdown("quality_flags", body, title=TITLE, out_dir=md_dir)
    print(f"wrote {json_path} and {page}")
    return summary


if __name__ == "__main__":
    main()
