"""``md-classic``: the command-line layer over :func:`md_classic.fit` (``fit``, ``demo``)."""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

from . import interrupt
from .errors import InputError


EXIT_INPUT_ERROR = 2  # a bad input or option: one line on stderr, nothing written
EXIT_QUALITY = 3  # --strict: the fit's quality check failed (the outputs are still written)
EXIT_INTERRUPTED = 130  # Ctrl-C: the best result so far is written when one existed


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .config import add_arguments

    p = argparse.ArgumentParser(prog="md-classic", description=(
        "Animate a static mesh from a video diffusion model's feature video, on CPU."))
    p.add_argument("--version", action="version", version=f"md-classic {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit", help="fit an animation to a feature video")
    f.add_argument("--mesh", required=True, help="mesh file (.obj keeps vertex order; .ply/.off/.stl/.glb)")
    f.add_argument("--camera", required=True,
                   help="camera JSON: torch params.json (dist, elev, azim_offset, y_offset) or "
                        '{"convention": "opencv", K, R, t, image_size}')
    f.add_argument("--features", required=True,
                   help="feature video [L, A, h, w]: .npy, .npz (key features), .safetensors or torch .pt")
    f.add_argument("--view", nargs=2, action="append", metavar=("CAMERA", "FEATURES"), default=None,
                   help="a further view of the same motion (its camera JSON and feature video; "
                        "repeatable; correspondence objective): pins down motion along the first "
                        "camera's axis")
    f.add_argument("--tracks", default=None, metavar="TRACKS.npz",
                   help="2-D point tracks of mesh vertices (vertices [n], uv [L, n, 2] in video pixels, "
                        "optional weight [L, n]; e.g. from a point tracker) used instead of matching the features")
    f.add_argument("--out", required=True, help="output directory: new, empty or an earlier md_classic "
                   "output (replaced atomically; anything else is refused)")
    f.add_argument("--force", action="store_true", help="replace --out even if md_classic did not write it "
                   "(never a folder holding an input, the current or home directory)")
    # every option of the fit: one entry each in md_classic/config.py's FitConfig
    add_arguments(f)

    from .reference.compare import add_compare_arguments

    add_compare_arguments(sub.add_parser(
        "compare", help="md_classic vs the torch reference optimiser on one case (needs torch)"))

    from .batch import add_batch_arguments

    add_batch_arguments(sub.add_parser(  # sets args.run
        "batch", help="fit every job of a manifest on a local or existing Dask cluster"))
    from .pipeline_cli import add_pipeline_arguments

    add_pipeline_arguments(sub)  # prepare, features, texture (each sets args.run)
    sub.add_parser("options", help="print every fit option (flag, fit() keyword, default) as a markdown table")

    d = sub.add_parser("demo", help="run the built-in synthetic example (no input files)")
    d.add_argument("--out", default="md_classic_demo", help="output directory (default ./md_classic_demo)")
    d.add_argument("--force", action="store_true", help="replace --out even if md_classic did not write it")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.add_argument("--realistic", action="store_true",
                   help="features made the way real video-model features fail: mirror-image vertices share "
                        "one feature, every feature drifts over the clip")
    return p


def quality_summary(quality: dict, n_frames: int, report: str = "report.html") -> tuple[str, str | None]:
    """(the summary's verdict, a warning line or None) of a fit's quality record; report: the
    path of the fit's report.html, which the warning points to for what the flags mean."""
    if not quality:
        return "quality not checked", None
    risk = quality.get("risk")
    risk = "" if risk is None else f", risk {risk:.2f}"
    if quality.get("ok"):
        return f"quality ok (score {quality.get('score', float('nan')):.2f}{risk})", None
    flagged = quality.get("flagged", [])
    reasons = sorted({r for fr in quality.get("frames", []) for r in fr.get("flags", [])})
    shown = ", ".join(str(x) for x in flagged[:12]) + (", ..." if len(flagged) > 12 else "")
    return (f"quality FAILED ({len(flagged)} of {n_frames} frames flagged{risk})",
            f"quality check failed: frame(s) {shown} of {n_frames} flagged ({'; '.join(reasons)}); "
            f"what each reason means and what to do: {report}, \"What the flags mean\"")


def _input_files(args) -> list:
    """The files a fit reads (their folders are never replaced by --out)."""
    views = [x for v in args.view or [] for x in v]
    betas = getattr(args, "betas", None)
    betas = [betas] if isinstance(betas, str) and betas.endswith(".npy") else []
    return [p for p in [args.mesh, args.camera, args.features, args.tracks, *views, *betas] if p]


def fit_and_save(args):
    """The fit subcommand's work on parsed ``fit`` flags: check the output folder,
    :func:`md_classic.fit`, then ``result.save(args.out)`` -> (FitResult, FitConfig).
    ``md-classic batch`` runs each of its jobs through it."""
    from .config import from_cli
    from .io.output_dir import check_fps, check_output_dir

    cfg = from_cli(args)
    check_fps(cfg.output.fps)  # the output target is checked before anything heavy loads
    check_output_dir(args.out, inputs=_input_files(args), force=args.force)
    from .pipeline.fit import fit

    cfg = from_cli(args)
    result = fit(args.mesh, args.camera, args.features, cfg,
                 views=[tuple(v) for v in args.view or []], tracks=args.tracks)
    out = cfg.output
    result.save(args.out, fps=out.fps, preview=out.preview, force=args.force)
    return result, cfg


def _run_fit(args, t_wall0: float) -> int:
    result, cfg = fit_and_save(args)
    out = cfg.output
    verdict, warning = quality_summary(result.quality, len(result.vertices),
                                       report=os.path.join(os.path.abspath(args.out), "report.html"))
    wall = time.perf_counter() - t_wall0
    print(f"md-classic: {len(result.vertices)} frames, loss {result.loss:.5f} "
          f"(render {result.terms.get('render', float('nan')):.5f}), mean fit error "
          f"{float(result.fit_error.mean()):.4f}, {verdict}, {wall:.1f} s -> {os.path.abspath(args.out)}")
    if result.interrupted or interrupt.received():
        what = "wrote the best result so far" if result.interrupted else "the result was written in full"
        print(f"md-classic: {interrupt.name()}; {what}", file=sys.stderr)
        return interrupt.exit_code()
    if warning is not None:
        print(f"md-classic: warning: {warning}", file=sys.stderr)
        if out.strict:
            return EXIT_QUALITY
    return 0


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings as one line (md-classic: warning: ...), not Python's file:line form."""
    print(f"md-classic: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    t_wall0 = time.perf_counter()
    # SIGTERM is handled like Ctrl-C (best result kept; exit 143 vs 130), installed before the
    # heavy imports so that an interrupt during start-up is one line too (md_classic.interrupt).
    with interrupt.cli_signals(), warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            args = build_parser().parse_args(argv)
            if getattr(args, "run", None) is not None:
                return args.run(args)
            if args.command == "fit":
                return _run_fit(args, t_wall0)
            if args.command == "compare":
                from .reference.compare import run_compare

                return run_compare(args)
            if args.command == "options":
                from .config import options_markdown

                print(options_markdown())
                return 0
            if args.command == "demo":
                from .datasets.demo import run_demo

                run_demo(args.out, progress=not args.quiet, force=args.force, realistic=args.realistic)
                return interrupt.exit_code(0)
        except InputError as e:
            print(f"md-classic: error: {e}", file=sys.stderr)
            return EXIT_INPUT_ERROR
        except KeyboardInterrupt:
            print(interrupt.message(), file=sys.stderr)
            return interrupt.exit_code()
    return 1


if __name__ == "__main__":
    sys.exit(main())
