"""report.html: written beside report.json by every save, self-contained, and rendered by a real
browser (Debian's headless Chromium) with no console error and the expected elements."""
import json
import os
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser

import numpy as np
import pytest

import md_classic
from md_classic.optim.optimize import SmoothOptions
from md_classic.viz.report_html import loss_svg, render_report_html
from md_classic.datasets.synthetic import feature_field, make_case, render_feature_video

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="headless Chromium not installed (Debian: apt-get install -y chromium; "
                             "`make test` tries to install it)")
SWAPPED = 5  # the frame whose features come from another object's video: the quality check flags it


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    case = make_case(n_frames=8, feature_size=(22, 40), n_channels=16, noise=0.01, mesh_resolution=(12, 16))
    other = render_feature_video(case.gt_frames, case.faces, feature_field(case.vertices, 16, seed=7),
                                 case.camera, case.feature_size, supersample=4)
    feats = case.features.copy()
    feats[SWAPPED] = other[SWAPPED]
    result = md_classic.fit((case.vertices, case.faces), case.camera, feats, progress=False,
                            smooth_options=SmoothOptions(schedule=(("huber", 30), ("geman_mcclure", 30))))
    out = tmp_path_factory.mktemp("fit") / "out"
    result.save(out)
    return result, out


def _chromium(url, user_dir, *extra, timeout=120):
    """(stdout, console lines [(message, source)]) of headless Chromium loading ``url``."""
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={user_dir}", "--enable-logging=stderr", "--v=0",
           "--virtual-time-budget=5000", *extra, url]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    console = re.findall(r':CONSOLE[^\]]*\] "(.*)", source: (\S*)', r.stderr)
    return r.stdout, console


class _Elements(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags = []  # (tag, attrs dict)

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def _parse(text):
    p = _Elements()
    p.feed(text)
    return p.tags


def test_save_writes_report_html_beside_report_json(fitted):
    result, out = fitted
    rep = json.loads((out / "report.json").read_text())
    assert "report.html" in rep["files"] and (out / "report.html").is_file()
    pv = rep["previews"]
    assert pv["gif"] == "preview.gif" and pv["frames"] == result.vertices.shape[0]
    assert (pv["mp4"] == "preview.mp4") == (pv["mp4_skipped"] is None)
    assert (out / "preview.mp4").exists() == (pv["mp4"] is not None)
    assert sorted(rep["files"]) == sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir())
    assert SWAPPED in rep["quality"]["flagged"]  # the fixture's corrupted frame is flagged
    page = (out / "report.html").read_text(encoding="utf-8")
    assert f"<td>quality risk (0 is best)</td><td>{rep['quality']['risk']:.4g}</td>" in page
    assert pv["still_frame"] == rep["quality"]["flagged"][0]


def test_report_html_is_self_contained(fitted):
    _, out = fitted
    text = (out / "report.html").read_text(encoding="utf-8")
    tags = _parse(text)
    assert not any(t == "script" for t, _ in tags)  # no script at all
    for tag, attrs in tags:
        for key in ("src", "href", "data", "poster"):
            v = attrs.get(key)
            if v is None:
                continue
            # images inline; the only link is to the MP4 beside the page, followed only on a click
            assert v.startswith("data:") or (tag == "a" and v == "preview.mp4"), (tag, key, v[:80])
    assert "url(" not in text.split("<body")[0]  # no CSS fetch either
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text)


@needs_chromium
def test_report_renders_in_headless_chromium(fitted, tmp_path):
    result, out = fitted
    L = result.vertices.shape[0]
    url = (out / "report.html").resolve().as_uri()
    dom, console = _chromium(url, tmp_path / "profile", "--dump-dom")
    assert console == [], console
    tags = _parse(dom)
    ids = {a.get("id"): (t, a) for t, a in tags if a.get("id")}
    for need in ("summary", "previews", "preview-gif", "preview-still", "loss-plot", "frames", "stages",
                 "timings", "config", "versions", "verdict"):
        assert need in ids, need
    assert ids["preview-gif"][1]["src"].startswith("data:image/gif;base64,")
    assert sum(t == "polyline" for t, _ in tags) >= 1
    # the per-frame table: one row per frame, the flagged frame marked, the reference frame too
    m = re.search(r"<table id=\"frames\">.*?<tbody>(.*?)</tbody>", dom, re.S)
    rows = re.findall(r"<tr(?: class=\"(\w*)\")?>", m.group(1))
    assert len(rows) == L
    assert rows[SWAPPED] == "flagged" and rows[result.reference_frame] == "reference"
    assert "rendered features disagree" in dom or "few feature matches" in dom or "motion does not" in dom
    # the resolved config and the timings are the report's
    rep = json.loads((out / "report.json").read_text())
    cfg = re.search(r"<table id=\"config\">(.*?)</table>", dom, re.S).group(1)
    assert "model.name" in cfg and rep["config"]["model"]["name"] in cfg
    assert all(k in dom for k in rep["timings_s"])

    # a page that loads it in a frame checks in the browser that every image decoded
    wrapper = tmp_path / "wrap.html"
    wrapper.write_text(f"""<!DOCTYPE html><html><head><meta charset="utf-8"></head><body>
<iframe id="f" src="{url}" style="width:1200px;height:900px"></iframe><script>
document.getElementById("f").addEventListener("load", function () {{
  var d = this.contentDocument, imgs = Array.from(d.images);
  console.log("CHECK " + JSON.stringify({{images: imgs.length,
    decoded: imgs.filter(function (i) {{ return i.complete && i.naturalWidth > 0; }}).length,
    width: imgs.map(function (i) {{ return i.naturalWidth; }})}}));
}});</script></body></html>""")
    _, console = _chromium(wrapper.as_uri(), tmp_path / "profile2", "--allow-file-access-from-files",
                           "--dump-dom")
    checks = [json.loads(msg[len("CHECK "):]) for msg, src in console if msg.startswith("CHECK ")]
    assert [c for c in console if not c[0].startswith("CHECK ")] == []
    assert len(checks) == 1 and checks[0]["images"] == 2 and checks[0]["decoded"] == 2, checks
    assert checks[0]["width"][0] > 200, checks  # the GIF: its three panels side by side


@needs_chromium
def test_the_console_check_catches_errors(tmp_path):
    """The check above is not vacuous: a page with a script error and a console.error fails it."""
    page = tmp_path / "bad.html"
    page.write_text('<!DOCTYPE html><html><body><p>x</p><script>console.error("boom");'
                    'notAFunction();</script></body></html>')
    _, console = _chromium(page.as_uri(), tmp_path / "profile", "--dump-dom")
    msgs = [m for m, _ in console]
    assert any("boom" in m for m in msgs) and any("notAFunction" in m for m in msgs)


def test_report_without_previews_and_without_mp4_encoder(fitted, tmp_path, monkeypatch):
    """--no-preview: report.html still written, saying so; no imageio-ffmpeg: the MP4 is skipped
    and report.json says why."""
    result, _ = fitted
    out = result.save(tmp_path / "np", preview=False)
    rep = json.loads((tmp_path / "np" / "report.json").read_text())
    assert rep["previews"] is None and "report.html" in rep["files"] and "preview.gif" not in rep["files"]
    assert "previews were not written" in (tmp_path / "np" / "report.html").read_text()
    assert out == os.fspath(tmp_path / "np")

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import raises ImportError
    result.save(tmp_path / "nomp4")
    rep = json.loads((tmp_path / "nomp4" / "report.json").read_text())
    assert rep["previews"]["mp4"] is None and "imageio-ffmpeg" in rep["previews"]["mp4_skipped"]
    assert not (tmp_path / "nomp4" / "preview.mp4").exists() and "preview.mp4" not in rep["files"]
    assert (tmp_path / "nomp4" / "preview.gif").is_file()
    assert "No MP4" in (tmp_path / "nomp4" / "report.html").read_text()


def test_loss_plot_follows_the_history():
    hist = [{"loss": 1.0, "stage": 1}, {"loss": 0.5, "stage": 1}, {"loss": 0.05, "stage": 2},
            {"loss": 0.01, "stage": 2}]
    svg = loss_svg(hist)
    lines = re.findall(r"<polyline class='stage' data-stage='(\d)'[^>]*points='([^']*)'", svg)
    assert [s for s, _ in lines] == ["1", "2"]
    ys = [float(p.split(",")[1]) for _, pts in lines for p in pts.split()]
    # stage 2 starts where stage 1 ended; a falling loss goes down the plot (SVG y grows down)
    assert ys == sorted(ys) and len(ys) == 5
    assert "log scale" in svg  # 100x range
    assert "no loss history" in loss_svg([])
    # with the drivers' evaluation counts, x is the number of evaluations
    svg = loss_svg([{"loss": 1.0, "stage": 1, "evaluations": 10}, {"loss": 0.9, "stage": 1, "evaluations": 20},
                    {"loss": 0.8, "stage": 1, "evaluations": 110}])
    xs = [float(p.split(",")[0]) for p in re.search(r"points='([^']*)'", svg).group(1).split()]
    assert np.isclose((xs[2] - xs[1]) / (xs[1] - xs[0]), 9.0, rtol=1e-2) and "objective evaluations" in svg
    # hostile text in the report is escaped, not markup
    page = render_report_html({"model": "<script>alert(1)</script>", "n_frames": 0, "loss_history": hist},
                              version_info={"x": "1"})
    assert "<script>" not in page and "&lt;script&gt;" in page


def test_report_says_what_the_look_alike_handling_did(fitted):
    """The summary has one line on the look-alike handling (report.json ``lookalike``) and the
    camera count of a several-view fit; a fit without such a record shows neither."""
    _, out = fitted
    rep = json.loads((out / "report.json").read_text())
    rec = {"mode": "auto", "lookalike_share": 0.468, "applied": True, "dropped_share": 0.4365, "kept": "refit"}
    page = render_report_html(dict(rep, lookalike=rec, views=2))
    assert ("<td>look-alike parts</td><td>handled (47% of the reference vertices have a distant look-alike); "
            "the first fit dropped 44% of the matches; kept: the re-fit</td>") in page
    assert "<td>views (cameras)</td><td>2</td>" in page
    turned = render_report_html(dict(rep, lookalike=dict(rec, kept="tracked")))
    assert "kept: the first fit, continued" in turned
    off = render_report_html(dict(rep, lookalike={"mode": "auto", "lookalike_share": 0.02, "applied": False}))
    assert "<td>look-alike parts</td><td>not handled (2% of the reference vertices" in off
    plain = render_report_html(dict(rep, lookalike=None, views=None))
    assert "look-alike parts" not in plain and "views (cameras)" not in plain


def test_report_explains_the_flags_it_shows(fitted):
    """Below the per-frame table, each reason that flags a frame of this fit is explained
    (matching.quality.FLAG_HELP: when, usual cause, what to do); a fit without flags has no
    such table, and a reason the code does not know is listed without text."""
    import html

    from md_classic.matching.quality import FLAG_HELP

    _, out = fitted
    rep = json.loads((out / "report.json").read_text())
    page = render_report_html(rep)
    shown = sorted({f for r in rep["quality"]["frames"] for f in r["flags"]})
    assert shown, "the fixture has a flagged frame"
    m = re.search(r"<table id='flag-help'>.*?<tbody>(.*?)</tbody>", page, re.S)
    assert m, "no flag table"
    body = m.group(1)
    assert body.count("<tr>") == len(shown)
    for reason in shown:
        when, cause, todo = FLAG_HELP[reason]
        assert html.escape(reason, quote=True) in body and html.escape(todo, quote=True) in body
    clean = dict(rep, quality=dict(rep["quality"], flagged=[], ok=True,
                                   frames=[dict(f, flags=[]) for f in rep["quality"]["frames"]]))
    assert "flag-help" not in render_report_html(clean)
    odd = dict(rep, quality=dict(rep["quality"], frames=[dict(f, flags=["from a newer version"])
                                                          for f in rep["quality"]["frames"]]))
    assert "<td>from a newer version</td>" in render_report_html(odd)
