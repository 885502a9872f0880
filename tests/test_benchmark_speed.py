"""benchmarks/speed.py's measuring and plotting helpers (no fits: those are the benchmark)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _plot  # noqa: E402
import speed  # noqa: E402


def test_log_ticks_and_slope():
    assert _plot.log_ticks(0.9, 110) == [1, 2, 5, 10, 20, 50, 100]
    narrow = _plot.log_ticks(148, 274)  # much less than a decade: round linear steps
    assert len(narrow) >= 3 and all(148 <= t <= 274 for t in narrow)
    xs = [1, 2, 4, 8]
    assert _plot.slope(xs, [3 * x ** 2 for x in xs]) == pytest.approx(2.0)
    assert np.isnan(_plot.slope([1], [1]))


@pytest.mark.skipif(speed._rss_anon_kb() is None, reason="needs /proc/self/status (Linux)")
def test_anon_peak_sees_a_transient_allocation():
    with speed.AnonPeak(interval=0.005) as before:
        pass
    with speed.AnonPeak(interval=0.005) as peak:
        x = np.ones(200 * 2**20 // 8)  # 200 MB, touched
        time.sleep(0.05)
        del x
    assert peak.peak_kb - before.peak_kb > 150 * 1024 and peak.n_samples >= 3


def _row(axis, value, **kw):
    base = dict(workload="smpl", n_vertices=6890, n_faces=13776, n_joints=24, frames=16, fs=[88, 160],
                channels=64, fit_s=30.0, s_per_evaluation=0.1, peak_rss_mb=900.0, peak_private_mb=780.0,
                private_before_fit_mb=45.0)
    return {**base, **kw, "axis": axis, "value": value}


def test_private_ratio_and_plot(tmp_path):
    frames = [_row("frames", L, frames=L, fit_s=2.0 * L, s_per_evaluation=0.006 * L,
                   peak_private_mb=700 + 10 * L, peak_rss_mb=800 + 12 * L) for L in (8, 16, 128)]
    res = [_row("resolution", [h, w], fs=[h, w], s_per_evaluation=0.1 * h / 88) for h, w in ((44, 80), (88, 160))]
    bad = {**_row("resolution", [176, 320], fs=[176, 320]), "error": "out of memory"}
    result = {"settings": {"center": {"n_vertices": 6890, "frames": 16, "fs": [88, 160], "channels": 64},
                           "vertex_model": "rig", "quick": True, "features": "float16 .npy"},
              "axes": {"frames": frames, "resolution": res + [bad]}}
    r = speed.private_ratio(result["axes"])
    assert (r["frames_hi"], r["frames_lo"]) == (128, 16)
    assert r["ratio"] == pytest.approx((700 + 1280) / (700 + 160))
    result["private_ratio"] = r
    path = tmp_path / "scaling.png"
    speed.write_scaling_plot(path, result)
    img = Image.open(path)
    assert img.size[0] == 2 * 420 and img.size[1] > 600
    pixels = {tuple(p) for p in np.asarray(img.convert("RGB")).reshape(-1, 3).tolist()}
    assert all(c in pixels for c in _plot.COLOURS[:4])  # both time and both memory series drawn


@pytest.mark.skipif(speed._rss_anon_kb() is None, reason="needs /proc/self/status (Linux)")
def test_anon_peak_samples_another_process():
    import subprocess

    code = "import numpy as np, time; x = np.ones(200 * 2**20 // 8); time.sleep(0.4)"
    proc = subprocess.Popen([sys.executable, "-c", code])
    with speed.AnonPeak(interval=0.01, pid=proc.pid) as peak:
        proc.wait()
    assert peak.peak_kb is not None and peak.peak_kb > 150 * 1024
