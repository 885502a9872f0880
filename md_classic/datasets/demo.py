"""The built-in example: a procedural creature, a known bend, a synthetic feature video, a fit.

No external files: :func:`md_classic.datasets.synthetic.make_case` builds the mesh, the ground-truth
motion and a "perfect" feature video (a smooth per-vertex feature field rendered at 8x the
feature resolution and average-pooled, like 1/8-resolution U-Net features, plus noise).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np


def motion_errors(vertices: np.ndarray, gt_frames: np.ndarray) -> dict:
    """Mean per-vertex distance of a fit and of the static first frame to the ground truth.

    vertices, gt_frames: [L, N, 3]. Also reports both relative to the mesh's bounding-box
    diagonal and the fit's error as a fraction of the static one.
    """
    fit = float(np.linalg.norm(vertices - gt_frames, axis=-1).mean())
    static = float(np.linalg.norm(gt_frames[:1] - gt_frames, axis=-1).mean())
    diag = float(np.linalg.norm(gt_frames[0].max(0) - gt_frames[0].min(0)))
    return {"fit": fit, "static": static, "ratio": fit / static if static > 0 else float("nan"),
            "fit_over_diagonal": fit / diag, "static_over_diagonal": static / diag}


def run_rig_demo(feature_size, n_frames, n_channels, noise, progress, stream, realism=None, out_dir="rig"):
    """A procedural rigged humanoid walking: fit its skeleton, compare joints with the truth;
    out_dir: where the caller writes its outputs (named in the quality verdict)."""
    import tempfile

    from ..pipeline.fit import fit
    from ..core.metrics import mpjpe
    from ..models.gltf_skin import load_gltf_skin
    from .synthetic_rigs import make_rig_case, save_rig_case, write_rig_glb

    case = make_rig_case("humanoid", "walk", n_frames=n_frames, feature_size=tuple(feature_size),
                         n_channels=n_channels, noise=noise, realism=realism)
    with tempfile.TemporaryDirectory() as d:
        write_rig_glb(os.path.join(d, "character.glb"), case.rig)
        asset = load_gltf_skin(os.path.join(d, "character.glb"))
    print(f"demo: procedural rigged humanoid ({len(case.rig.vertices)} vertices, "
          f"{case.rig.n_joints} joints) walking", file=stream)
    result = fit(asset, case.camera, case.features, model="skin", progress=progress)
    L = n_frames
    gj = case.gt_joints
    fit_e = float(mpjpe(result.joints.astype(np.float64), gj).mean())
    static = float(mpjpe(np.repeat(gj[:1], L, 0), gj).mean())
    errs = {"mpjpe_fit_m": fit_e, "mpjpe_static_m": static, "ratio": fit_e / static}
    print(f"demo: rig fit in {result.timings['total']:.1f} s; MPJPE fit {100 * fit_e:.1f} cm  static "
          f"first frame {100 * static:.1f} cm  (fit/static = {fit_e / static:.2f}); {_verdict(result, out_dir)}",
          file=stream)
    return result, errs, lambda path: save_rig_case(case, path)


def _verdict(result, out_dir: str) -> str:
    """The fit's quality verdict as ``md-classic fit`` prints it (:func:`md_classic.cli.quality_summary`),
    with the flagged frames and their reasons where it failed; out_dir: where its report.html
    will be written."""
    from ..cli import quality_summary

    verdict, warning = quality_summary(result.quality, len(result.vertices),
                                       report=os.path.join(os.path.abspath(out_dir), "report.html"))
    return verdict if warning is None else f"{verdict}: {warning}"


# --realistic: features made the way real video-model features fail (issue 14's realistic variant)
REALISTIC_SHARE, REALISTIC_DRIFT = 1.0, 0.3


def run_demo(out_dir: str = "md_classic_demo", feature_size=(88, 160), n_frames: int = 16,
             n_channels: int = 64, noise: float = 0.02, progress: bool = True, fps: float = 16.0,
             stream=sys.stdout, force: bool = False, realistic: bool = False) -> dict:
    """Build the synthetic case, fit it, print the comparison and write the outputs.

    ``out_dir`` is checked first: it must be new, empty or an earlier md_classic output
    (``force``: any folder but the current or home directory; InputError otherwise).
    ``realistic``: both videos' features are made the way real video-model features fail
    (mirror-image vertices share one feature, every feature drifts by 30% of its length over
    the clip: :class:`~md_classic.datasets.synthetic.Realism`) instead of telling every vertex
    apart.
    """
    from ..io.output_dir import check_fps, check_output_dir

    check_fps(fps)
    check_output_dir(out_dir, force=force)
    from ..pipeline.fit import fit
    from .synthetic import Realism, make_case, save_case

    realism = Realism(share=REALISTIC_SHARE, drift=REALISTIC_DRIFT) if realistic else None
    t0 = time.perf_counter()
    case = make_case(n_frames=n_frames, feature_size=tuple(feature_size), n_channels=n_channels,
                     noise=noise, realism=realism)
    if realistic:
        print("demo: realistic features: mirror-image vertices share one feature and every feature "
              f"drifts by {100 * REALISTIC_DRIFT:.0f}% of its length over the clip", file=stream)
    t_case = time.perf_counter() - t0
    print(f"demo: procedural creature ({len(case.vertices)} vertices, {len(case.faces)} faces), "
          f"{n_frames} frames of {n_channels}-channel features at {feature_size[0]}x{feature_size[1]} "
          f"(built in {t_case:.1f} s)", file=stream)
    result = fit((case.vertices, case.faces), case.camera, case.features, progress=progress)
    errs = motion_errors(result.vertices.astype(np.float64), case.gt_frames)
    print(f"demo: fit in {result.timings['total']:.1f} s, {result.n_evaluations} objective evaluations",
          file=stream)
    print(f"demo: mean per-vertex error  fit {errs['fit']:.4f}  static first frame {errs['static']:.4f}  "
          f"(fit/static = {errs['ratio']:.2f}; mesh height 1.0); {_verdict(result, out_dir)}", file=stream)

    rig_result, rig_errs, rig_inputs = run_rig_demo(feature_size, n_frames, n_channels, noise, progress, stream,
                                                    realism, out_dir=os.path.join(out_dir, "rig"))

    def extra(tmp):
        import json

        save_case(case, os.path.join(tmp, "inputs"))
        rig_result.save(os.path.join(tmp, "rig"), fps=fps)
        rig_inputs(os.path.join(tmp, "rig", "inputs"))
        with open(os.path.join(tmp, "demo_errors.json"), "w") as fh:
            json.dump({"features": "realistic" if realistic else "unique", "creature_njf": errs,
                       "humanoid_walk_rig": rig_errs}, fh, indent=2)

    result.save(out_dir, fps=fps, extra=extra, force=force)
    print(f"demo: wrote {os.path.abspath(out_dir)}/ (result.npz, frames/, animation.glb, "
          f"preview.gif, report.json, report.html, inputs/; the rigged character in rig/)", file=stream)
    errs["seconds"] = time.perf_counter() - t0
    return errs
