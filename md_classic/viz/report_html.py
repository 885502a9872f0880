"""The run's previews (preview.gif, optional preview.mp4) and report.html, a one-page report.

report.html is self-contained: inline CSS, the preview GIF and a still as base64 data URIs,
the loss as an inline SVG, no external request and no script (it opens from a mail attachment
or an archive the same). It shows the previews, the loss per accepted step coloured by stage,
the stages, the per-frame match statistics and quality flags, timings, the resolved config
and the versions of the packages that ran the fit. Everything is read from report.json's
dict, so the page and the JSON never disagree.
"""
from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import platform
import sys

import numpy as np

from ..io.atomic import atomic_write_bytes
from ..matching.quality import FLAG_HELP

PACKAGES = ("md_classic", "numpy", "scipy", "embreex", "trimesh", "libigl", "pillow", "open3d",
            "imageio-ffmpeg")
_STAGE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                  "#7f7f7f", "#bcbd22", "#17becf")


def write_previews(out_dir: str, result, fps: float) -> tuple[dict, np.ndarray]:
    """Write preview.gif (and preview.mp4 when imageio-ffmpeg is installed) for a FitResult into
    ``out_dir``. Returns (the record kept in report.json: {"gif": name, "mp4": name or None,
    "mp4_skipped": reason or None, "frames": L, "still_frame": l}, that still frame's image
    uint8 [h, w, 3] for report.html)."""
    from .preview import mp4_encoder, preview_frames, write_preview_gif, write_preview_mp4

    images, _ = preview_frames(result.fit_vertices, result.faces, result.camera,
                               feature_colours=getattr(result, "feature_colours", None),
                               quality=result.quality, reference_frame=result.reference_frame)
    write_preview_gif(os.path.join(out_dir, "preview.gif"), None, None, None, fps=fps, images=images)
    record = {"gif": "preview.gif", "mp4": None, "mp4_skipped": mp4_encoder(), "frames": len(images)}
    if record["mp4_skipped"] is None:
        write_preview_mp4(os.path.join(out_dir, "preview.mp4"), images, fps)
        record["mp4"] = "preview.mp4"
    # the still of the report: the frame the fit trusts least (else the last one)
    flagged = (result.quality or {}).get("flagged") or []
    record["still_frame"] = int(flagged[0]) if flagged else len(images) - 1
    return record, images[record["still_frame"]]


def versions() -> dict:
    """{package: version or None} of the packages that ran the fit, plus Python and platform."""
    from importlib import metadata

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


# ------------------------------------------------------------------------------ HTML pieces

def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(x) -> str:
    """A table cell's text: floats to 4 significant digits, None as a dash."""
    if x is None:
        return "&ndash;"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        if not math.isfinite(x):
            return _e(x)
        return _e(f"{x:.4g}")
    if isinstance(x, (list, tuple)) and all(not isinstance(v, (dict, list)) for v in x):
        return _e(", ".join(str(v) for v in x)) if x else "&ndash;"
    if isinstance(x, (dict, list)):
        return f"<code>{_e(json.dumps(x, default=str))}</code>"
    return _e(x)


def _table(rows: list[dict], columns: list[str] | None = None, table_id: str | None = None,
           row_class=None) -> str:
    if not rows:
        return "<p class='muted'>none</p>"
    if columns is None:
        columns = []
        for r in rows:
            columns += [k for k in r if k not in columns]
    tid = f" id='{_e(table_id)}'" if table_id else ""
    head = "".join(f"<th>{_e(c)}</th>" for c in columns)
    body = []
    for r in rows:
        cls = row_class(r) if row_class else ""
        cells = "".join(f"<td>{_fmt(r.get(c))}</td>" for c in columns)
        body.append(f"<tr class='{cls}'>{cells}</tr>" if cls else f"<tr>{cells}</tr>")
    return f"<table{tid}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _flatten(d, prefix="") -> list[tuple[str, object]]:
    out = []
    for k, v in (d or {}).items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and v:
            out += _flatten(v, key)
        else:
            out.append((key, v))
    return out


def loss_svg(history: list[dict], width: int = 640, height: int = 240) -> str:
    """An inline SVG of the objective after each accepted step (``loss_history``: dicts with
    "loss" and "stage"), one colour per stage, log scale when the loss spans more than 10x."""
    pts = [(i, float(h["loss"]), h.get("stage", 0)) for i, h in enumerate(history or [])
           if isinstance(h, dict) and isinstance(h.get("loss"), (int, float)) and math.isfinite(h["loss"])]
    if not pts:
        return "<p class='muted'>no loss history</p>"
    ys = np.array([p[1] for p in pts])
    log = bool(ys.min() > 0 and ys.max() / ys.min() > 10.0)
    ty = np.log10(ys) if log else ys
    lo, hi = float(ty.min()), float(ty.max())
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-3), hi + 0.5 * max(abs(hi), 1e-3)
    ml, mr, mt, mb = 64, 12, 12, 34
    evals = [h.get("evaluations") for h in history if isinstance(h, dict) and isinstance(h.get("loss"), (int, float))
             and math.isfinite(h["loss"])]
    by_evals = all(isinstance(e, (int, float)) for e in evals) and evals == sorted(evals) and evals[-1] > evals[0]
    xs = [float(e) for e in evals] if by_evals else [float(i) for i in range(len(pts))]
    x_lo, x_span = xs[0], max(xs[-1] - xs[0], 1.0)

    def X(i):
        return ml + (width - ml - mr) * (xs[i] - x_lo) / x_span

    def Y(v):
        return mt + (height - mt - mb) * (1.0 - (v - lo) / (hi - lo))

    parts = [f"<svg id='loss-plot' xmlns='http://www.w3.org/2000/svg' width='{width}' height='{height}' "
             f"viewBox='0 0 {width} {height}' role='img' aria-label='loss per accepted step'>",
             f"<rect x='{ml}' y='{mt}' width='{width - ml - mr}' height='{height - mt - mb}' "
             "fill='#fafbfc' stroke='#ccc'/>"]
    for k in range(5):  # y ticks
        v = lo + (hi - lo) * k / 4
        label = f"{10 ** v:.3g}" if log else f"{v:.3g}"
        parts.append(f"<line x1='{ml}' x2='{width - mr}' y1='{Y(v):.1f}' y2='{Y(v):.1f}' stroke='#eee'/>"
                     f"<text x='{ml - 4}' y='{Y(v) + 4:.1f}' text-anchor='end' font-size='11'>{label}</text>")
    x_name = "objective evaluations" if by_evals else "accepted step"
    parts.append(f"<text x='{(ml + width - mr) / 2}' y='{height - 6}' text-anchor='middle' font-size='11'>"
                 f"{x_name} (colour: stage){' &#8212; log scale' if log else ''}</text>")
    for i in {0, len(pts) - 1}:  # x ticks at both ends
        parts.append(f"<text x='{X(i):.1f}' y='{height - mb + 14}' text-anchor='middle' font-size='11'>"
                     f"{xs[i]:g}</text>")
    stages = []
    for s in [p[2] for p in pts]:
        if s not in stages:
            stages.append(s)
    # one polyline per stage, each starting at the previous stage's last point (no gaps)
    for si, s in enumerate(stages):
        idx = [i for i, p in enumerate(pts) if p[2] == s]
        if idx and idx[0] > 0:
            idx = [idx[0] - 1] + idx
        colour = _STAGE_COLOURS[si % len(_STAGE_COLOURS)]
        coords = " ".join(f"{X(i):.1f},{Y(ty[i]):.1f}" for i in idx)
        parts.append(f"<polyline class='stage' data-stage='{_e(s)}' fill='none' stroke='{colour}' "
                     f"stroke-width='2' points='{coords}'/>")
        for i in idx if len(pts) <= 60 else idx[-1:]:  # a marker per step (per stage when many)
            if pts[i][2] == s:
                parts.append(f"<circle cx='{X(i):.1f}' cy='{Y(ty[i]):.1f}' r='3' fill='{colour}'>"
                             f"<title>stage {_e(s)}, step {i}: {pts[i][1]:.6g}</title></circle>")
    parts.append("</svg>")
    legend = " ".join(f"<span class='chip' style='background:{_STAGE_COLOURS[i % len(_STAGE_COLOURS)]}'>"
                      f"</span>stage {_e(s)}" for i, s in enumerate(stages))
    return "".join(parts) + f"<div class='legend'>{legend}</div>"


def _png_data_uri(img: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


_CSS = """
body{font:14px/1.45 system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0;color:#1d232a;background:#f4f5f7}
main{max-width:1100px;margin:0 auto;padding:16px 20px 40px}
h1{font-size:22px;margin:8px 0 4px}h2{font-size:17px;margin:24px 0 8px;border-bottom:1px solid #dde;padding-bottom:3px}
section{background:#fff;border:1px solid #e1e4e8;border-radius:6px;padding:10px 14px;margin:12px 0}
table{border-collapse:collapse;font-size:12.5px;font-variant-numeric:tabular-nums}
th,td{border:1px solid #e1e4e8;padding:3px 7px;text-align:left;vertical-align:top}
th{background:#f0f2f5}tr.flagged td{background:#fdecec}tr.reference td{background:#eef6ee}
.badge{display:inline-block;padding:2px 8px;border-radius:10px;color:#fff;font-weight:600}
.ok{background:#2a8a3e}.bad{background:#c62828}.muted{color:#6a737d}
.summary td:first-child{font-weight:600}.previews img{max-width:100%;image-rendering:auto;border:1px solid #ddd}
.legend{font-size:12px;margin-top:4px}.chip{display:inline-block;width:10px;height:10px;margin:0 4px 0 10px;border-radius:2px}
code{font-size:11.5px;word-break:break-all}.scroll{overflow-x:auto}
"""


def _lookalike_text(record) -> str | None:
    """One line on the look-alike handling of a correspondence fit (report.json ``lookalike``):
    whether it ran, why, and what it kept; None where the fit has no such record."""
    if not isinstance(record, dict):
        return None
    share = record.get("lookalike_share")
    why = (f"{100 * share:.0f}% of the reference vertices have a distant look-alike"
           if isinstance(share, (int, float)) else f"--lookalike {record.get('mode')}")
    if not record.get("applied"):
        return f"not handled ({why})"
    parts = [f"handled ({why})"]
    if isinstance(record.get("dropped_share"), (int, float)):
        parts.append(f"the first fit dropped {100 * record['dropped_share']:.0f}% of the matches")
    kept = record.get("kept")
    if kept:
        parts.append("kept: the re-fit" if kept == "refit" else "kept: the first fit, continued")
    return "; ".join(parts)


def render_report_html(report: dict, gif: bytes | None = None, still: np.ndarray | None = None,
                       version_info: dict | None = None) -> str:
    """The report page for ``report`` (report.json's dict); ``gif``: preview.gif's bytes;
    ``still``: one preview frame (uint8 [h, w, 3]) shown as a PNG."""
    q = report.get("quality") or {}
    flagged = set(q.get("flagged") or [])
    L = int(report.get("n_frames") or 0)
    ref = report.get("reference_frame")
    ok = bool(q.get("ok", not flagged))
    verdict = (f"<span id='verdict' class='badge {'ok' if ok else 'bad'}'>"
               f"{'ok' if ok else 'flagged: frames ' + ', '.join(str(f) for f in sorted(flagged))}</span>")
    summary = [("model", report.get("model")), ("objective", report.get("objective")),
               ("frames", L), ("vertices / faces", f"{report.get('n_vertices')} / {report.get('n_faces')}"),
               ("reference frame", ref), ("loss", report.get("loss")),
               ("mean fit error (1 - cos)", report.get("mean_fit_error")),
               ("quality score (0..1, higher is better)", q.get("score")),
               ("quality risk (0 is best)", q.get("risk")),
               ("render error over the unmoved mesh's", q.get("relative_render_error")), ("fps", report.get("fps")),
               ("message", report.get("message")), ("interrupted", report.get("interrupted"))]
    if report.get("views"):
        summary.insert(3, ("views (cameras)", report.get("views")))
    lookalike = _lookalike_text(report.get("lookalike"))
    if lookalike is not None:
        summary.insert(-2, ("look-alike parts", lookalike))
    summary_html = "<table class='summary'>" + "".join(
        f"<tr><td>{_e(k)}</td><td>{_fmt(v)}</td></tr>" for k, v in summary) + "</table>"

    pv = report.get("previews") or {}
    prev = []
    if gif is not None:
        prev.append("<p>Left to right: the feature video in PCA colours (the reference frame's top 3 "
                    "principal directions, fixed over the clip) with the fitted mesh's outline; the "
                    "fitted mesh from the fitting camera; the fitted mesh from the side.</p>")
        prev.append("<img id='preview-gif' alt='animated preview of the fit' src='data:image/gif;base64,"
                    + base64.b64encode(gif).decode("ascii") + "'>")
    if still is not None:
        prev.append(f"<p>Frame {_e(pv.get('still_frame'))} (the first flagged frame, else the last):</p>"
                    f"<img id='preview-still' alt='one preview frame' src='{_png_data_uri(still)}'>")
    if pv.get("mp4"):
        prev.append(f"<p><a href='{_e(pv['mp4'])}'>{_e(pv['mp4'])}</a> (beside this file)</p>")
    elif pv.get("mp4_skipped"):
        prev.append(f"<p class='muted'>No MP4: {_e(pv['mp4_skipped'])}</p>")
    if not prev:
        prev.append("<p class='muted'>previews were not written (--no-preview)</p>")

    fe = report.get("fit_error") or []
    ms = {r.get("frame"): r for r in (report.get("match_stats") or []) if isinstance(r, dict)}
    qf = {r.get("frame"): r for r in (q.get("frames") or []) if isinstance(r, dict)}
    rows = []
    for l in range(L):
        m, r = ms.get(l, {}), qf.get(l, {})
        rows.append({"frame": l, "fit error (1 - cos)": fe[l] if l < len(fe) else None,
                     "match inlier share": m.get("inlier_share"), "match median cos": m.get("median_cos"),
                     "match median fb px": m.get("median_fb_px"),
                     "fitted residual px": r.get("median_residual_px"), "rendered cos": r.get("cosine"),
                     "unmoved mesh's cos": r.get("static_cosine"),
                     "flags": "; ".join(r.get("flags") or []) or ("reference" if l == ref else "ok")})
    frames_html = _table(rows, table_id="frames", row_class=lambda r: "flagged" if r["frame"] in flagged
                         else ("reference" if r["frame"] == ref else ""))
    reasons = sorted({f for r in qf.values() for f in (r.get("flags") or [])})
    flag_help_html = ""
    if reasons:  # what each reason in this report means (matching.quality.FLAG_HELP)
        flag_help_html = "<h3>What the flags mean</h3>" + _table(
            [{"flag": f, **dict(zip(("when", "usual cause", "what to do"), FLAG_HELP.get(f, ("", "", ""))))}
             for f in reasons], table_id="flag-help")

    stages_html = _table([s for s in (report.get("stages") or []) if isinstance(s, dict)], table_id="stages")
    timings = report.get("timings_s") or {}
    timings_html = _table([{"step": k, "seconds": v} for k, v in timings.items()], table_id="timings")
    cfg = report.get("config")
    config_html = ("<p class='muted'>no config recorded</p>" if cfg is None else
                   _table([{"option": k, "value": v} for k, v in _flatten(cfg)], table_id="config"))
    terms_html = _table([{"term": k, "value": v} for k, v in (report.get("loss_terms") or {}).items()],
                        table_id="loss-terms")
    vi = version_info if version_info is not None else versions()
    versions_html = _table([{"package": k, "version": v} for k, v in vi.items()], table_id="versions")
    pre = report.get("preprocessing") or []
    pre_html = "<ul>" + "".join(f"<li>{_e(p)}</li>" for p in pre) + "</ul>" if pre else ""

    title = f"md_classic fit: {report.get('model', '')}, {L} frames"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}</title>
<link rel="icon" href="data:,">
<style>{_CSS}</style></head>
<body><main>
<h1>{_e(title)} {verdict}</h1>
<section id="summary"><h2>Summary</h2>{summary_html}{pre_html}</section>
<section id="previews" class="previews"><h2>Previews</h2>{''.join(prev)}</section>
<section id="loss"><h2>Loss per stage</h2>{loss_svg(report.get('loss_history') or [])}
<h3>Stages</h3><div class="scroll">{stages_html}</div><h3>Final loss terms</h3>{terms_html}</section>
<section id="per-frame"><h2>Per-frame matches and quality</h2><div class="scroll">{frames_html}</div>{flag_help_html}</section>
<section id="timings-section"><h2>Timings (s)</h2>{timings_html}</section>
<section id="config-section"><h2>Resolved config</h2>{config_html}</section>
<section id="versions-section"><h2>Versions</h2>{versions_html}</section>
</main></body></html>
"""


def write_report_html(out_dir: str, report: dict, still: np.ndarray | None = None) -> None:
    """Write ``out_dir``/report.html from ``report`` (report.json's dict), the preview.gif
    already in ``out_dir`` and ``still`` (:func:`write_previews`)."""
    gif_path = os.path.join(out_dir, "preview.gif")
    gif = None
    if (report.get("previews") or {}).get("gif") and os.path.isfile(gif_path):
        with open(gif_path, "rb") as fh:
            gif = fh.read()
    page = render_report_html(report, gif=gif, still=still)
    atomic_write_bytes(os.path.join(out_dir, "report.html"), page.encode("utf-8"))
