"""The md-classic command line: a full fit on generated files, and every bad input."""
import json
import os
import pickle
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from md_classic.cli import main
from md_classic.io.gltf import read_morph_glb
from md_classic.io.mesh import load_mesh
from md_classic.datasets.synthetic import make_case, save_case

FAST = ["--stages", "1", "--max-recasts", "2", "--quiet"]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("case")
    case = make_case(n_frames=6, feature_size=(22, 40), n_channels=8, noise=0.01, mesh_resolution=(12, 16))
    paths = save_case(case, d)
    return case, paths


def run(args):
    return main([str(a) for a in args])


def test_fit_writes_all_outputs(inputs, tmp_path, capsys):
    case, p = inputs
    out = tmp_path / "out"
    rc = run(["fit", "--mesh", p["mesh"], "--camera", p["camera"], "--features", p["features"],
              "--out", out, "--fps", "12"] + FAST)
    assert rc == 0
    assert "frames" in capsys.readouterr().out
    r = np.load(out / "result.npz")
    L, N = case.gt_frames.shape[:2]
    assert r["vertices"].shape == (L, N, 3) and r["vertices"].dtype == np.float32
    assert np.array_equal(r["faces"], case.faces)  # no preprocessing: input order kept
    assert r["fit_error"].shape == (L,) and r["params"].shape[0] == L
    objs = sorted(os.listdir(out / "frames"))
    assert objs == [f"frame_{l:03d}.obj" for l in range(L)]
    v5, f5 = load_mesh(out / "frames" / "frame_005.obj")
    assert np.allclose(v5, r["vertices"][5], atol=1e-5)
    frames, faces = read_morph_glb(out / "animation.glb")
    assert np.allclose(frames, r["vertices"], atol=1e-5) and np.array_equal(faces, r["faces"])
    from PIL import Image

    with Image.open(out / "preview.gif") as im:
        assert im.n_frames >= 2
    rep = json.loads((out / "report.json").read_text())
    assert rep["fps"] == 12 and rep["n_frames"] == L
    assert set(rep["loss_terms"]) >= {"render", "depth", "smooth", "fidelity", "jacobian"}
    assert rep["n_evaluations"] > 0 and "optimisation" in rep["timings_s"]
    assert rep["loss_history"][0]["loss"] >= rep["loss"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary directory left


def test_console_script_entry_point(inputs, tmp_path):
    case, p = inputs
    proc = subprocess.run([sys.executable, "-m", "md_classic", "fit", "--mesh", p["mesh"], "--camera",
                           p["camera"], "--features", str(tmp_path / "missing.npy"), "--out",
                           str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "missing.npy" in proc.stderr and "not found" in proc.stderr
    assert proc.stderr.count("\n") == 1  # one clear line, no traceback


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def _bad_features(kind, tmp_path, case):
    f = tmp_path / "features.npy"
    if kind == "missing":
        return tmp_path / "nope.npy", "not found"
    if kind == "corrupt":
        f.write_bytes(b"\x93NUMPY garbage that is not an array")
        return f, ""
    if kind == "rank":
        np.save(f, case.features[0])
        return f, "rank|shape|dimension"
    if kind == "layout":
        np.save(f, np.ascontiguousarray(case.features.transpose(0, 2, 3, 1)))
        return f, "layout|channels-last"
    if kind == "nan":
        x = case.features.copy()
        x[2, 0, 3, 4] = np.nan
        np.save(f, x)
        return f, "NaN|inf"
    if kind == "pickle":
        f = tmp_path / "features.pt"
        with zipfile.ZipFile(f, "w") as z:
            z.writestr("archive/data.pkl", pickle.dumps(_Evil(), protocol=2))
        return f, "refus"
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["missing", "corrupt", "rank", "layout", "nan", "pickle"])
def test_bad_features(inputs, tmp_path, capsys, kind, monkeypatch):
    case, p = inputs
    monkeypatch.chdir(tmp_path)
    feats, problem = _bad_features(kind, tmp_path, case)
    out = tmp_path / "out"
    rc = run(["fit", "--mesh", p["mesh"], "--camera", p["camera"], "--features", feats, "--out", out] + FAST)
    err = capsys.readouterr().err
    assert rc != 0
    assert str(feats) in err
    if problem:
        import re

        assert re.search(problem, err), err
    assert not out.exists()
    assert not (tmp_path / "PWNED").exists()


@pytest.mark.parametrize("kind", ["empty", "quads", "nan", "points"])
def test_bad_mesh(inputs, tmp_path, capsys, kind):
    case, p = inputs
    m = tmp_path / "mesh.obj"
    if kind == "empty":
        m.write_text("# nothing here\n")
    elif kind == "quads":
        m.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    elif kind == "nan":
        m.write_text("v 0 0 nan\nv 1 0 0\nv 1 1 0\nf 1 2 3\n")
    else:
        m.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\n")
    out = tmp_path / "out"
    rc = run(["fit", "--mesh", m, "--camera", p["camera"], "--features", p["features"], "--out", out] + FAST)
    err = capsys.readouterr().err
    assert rc != 0 and str(m) in err and not out.exists()


def test_camera_that_sees_nothing(inputs, tmp_path, capsys):
    case, p = inputs
    cam = json.loads(Path(p["camera"]).read_text())
    cam["t"] = [0.0, 0.0, -5.0]  # the mesh is behind the camera
    c = tmp_path / "behind.json"
    c.write_text(json.dumps(cam))
    out = tmp_path / "out"
    rc = run(["fit", "--mesh", p["mesh"], "--camera", c, "--features", p["features"], "--out", out] + FAST)
    err = capsys.readouterr().err
    assert rc != 0 and str(c) in err and "sees none" in err and not out.exists()


def test_failed_run_keeps_previous_output(inputs, tmp_path, capsys):
    """A failing run neither deletes nor half-overwrites an existing output directory."""
    case, p = inputs
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    rc = run(["fit", "--mesh", p["mesh"], "--camera", p["camera"], "--features", tmp_path / "x.npy",
              "--out", out] + FAST)
    assert rc != 0 and (out / "keep.txt").read_text() == "old"


DATA = Path(os.environ.get("MD_CLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.mark.skipif(not (DATA / "bunny" / "data.obj").exists(),
                    reason=f"shared data not found at {DATA} (set MD_CLASSIC_DATA)")
def test_bunny_end_to_end(tmp_path):
    """The torch repository's bunny with its params.json: synthetic features of a bend, CLI fit."""
    from md_classic.core.camera import load_camera
    from md_classic.io.mesh import normalize_like_reference
    from md_classic.datasets.synthetic import feature_field, render_feature_video

    V, F = load_mesh(DATA / "bunny" / "data.obj")
    Vn, scale, offset = normalize_like_reference(V)
    cam, normalise = load_camera(DATA / "bunny" / "params.json", image_size=(176, 320))
    assert normalise
    L = 4
    ang = np.linspace(0, 0.25, L)
    frames = []
    for a in ang:  # bend the top of the bunny sideways, more with height
        y = Vn[:, 1] - Vn[:, 1].min()
        t = a * y / y.max()
        c, s = np.cos(t), np.sin(t)
        x = Vn[:, 0] * c - y * s
        frames.append(np.stack([x, Vn[:, 0] * s + y * c + Vn[:, 1].min(), Vn[:, 2]], 1))
    frames = np.stack(frames)
    feats = render_feature_video(frames, F, feature_field(Vn, 8), cam, (22, 40), supersample=4)
    fpath = tmp_path / "features.npy"
    np.save(fpath, feats)
    out = tmp_path / "bunny_out"
    rc = run(["fit", "--mesh", DATA / "bunny" / "data.obj", "--camera", DATA / "bunny" / "params.json",
              "--image-size", "176x320", "--features", fpath, "--out", out] + FAST)
    assert rc == 0
    r = np.load(out / "result.npz")
    assert r["vertices"].shape[0] == L
    # outputs are back in the user's coordinates: frame 0 is the input mesh
    if r["vertices"].shape[1] == len(V):
        assert np.abs(r["vertices"][0] - V).max() < 1e-4 * np.abs(V).max()
    assert np.all(np.isfinite(r["fit_error"]))


def test_reference_frame_option(inputs, tmp_path):
    """--reference-frame pins that frame to the input mesh; features come from that frame."""
    case, p = inputs
    out = tmp_path / "out"
    rc = run(["fit", "--mesh", p["mesh"], "--camera", p["camera"], "--features", p["features"],
              "--out", out, "--reference-frame", "3", "--no-preview"] + FAST)
    assert rc == 0
    r = np.load(out / "result.npz")
    assert int(r["reference_frame"]) == 3
    assert np.abs(r["vertices"][3] - case.vertices).max() < 1e-5
    assert not (out / "preview.gif").exists()
    assert run(["fit", "--mesh", p["mesh"], "--camera", p["camera"], "--features", p["features"],
                "--out", tmp_path / "o2", "--reference-frame", "99"] + FAST) == 2


def test_demo_small(tmp_path):
    """The demo's pipeline (creature + rigged humanoid) at a tiny size."""
    import io

    from md_classic.datasets.demo import run_demo

    out = tmp_path / "demo"
    buf = io.StringIO()
    errs = run_demo(str(out), feature_size=(22, 40), n_frames=6, n_channels=8, progress=False, stream=buf)
    assert errs["ratio"] < 1.0
    for f in ["result.npz", "animation.glb", "preview.gif", "report.json", "inputs/mesh.obj",
              "rig/result.npz", "rig/animation.glb", "rig/inputs/character.glb", "demo_errors.json"]:
        assert (out / f).exists(), f
    assert "fit/static" in buf.getvalue()
    rig = json.loads((out / "demo_errors.json").read_text())["humanoid_walk_rig"]
    assert rig["ratio"] < 1.0


def test_demo_realistic_fits_features_made_like_real_ones(tmp_path):
    """``demo --realistic``: the same two cases with mirror-shared, drifting features; the
    written inputs are those features (not the unique ones), and the record says which."""
    import io

    from md_classic.datasets.demo import run_demo
    from md_classic.datasets.synthetic_rigs import make_rig_case

    size = dict(feature_size=(22, 40), n_frames=6, n_channels=8)
    out, buf = tmp_path / "demo", io.StringIO()
    errs = run_demo(str(out), progress=False, stream=buf, realistic=True, **size)
    assert "realistic features" in buf.getvalue() and np.isfinite(errs["ratio"])
    record = json.loads((out / "demo_errors.json").read_text())
    assert record["features"] == "realistic" and np.isfinite(record["humanoid_walk_rig"]["ratio"])
    written = np.load(out / "rig" / "inputs" / "features.npy")
    unique = make_rig_case("humanoid", "walk", n_frames=6, feature_size=(22, 40), n_channels=8, noise=0.02).features
    assert written.shape == unique.shape and not np.allclose(written, unique, atol=1e-3)
    from md_classic.cli import build_parser

    assert build_parser().parse_args(["demo", "--realistic"]).realistic
    assert not build_parser().parse_args(["demo"]).realistic
    # a failed verdict names the report.html the demo wrote for that fit (the rig's is in rig/)
    for named in re.findall(r"what to do: (\S+report\.html),", buf.getvalue()):
        assert os.path.isfile(named), named


def test_the_quality_warning_names_the_report_it_points_to():
    from md_classic.cli import quality_summary

    failed = {"ok": False, "risk": 0.4, "flagged": [2, 3], "frames": [{"flags": []}, {"flags": []},
                                                                     {"flags": ["b"]}, {"flags": ["a", "b"]}]}
    verdict, warning = quality_summary(failed, 4, report="/data/out/report.html")
    assert verdict == "quality FAILED (2 of 4 frames flagged, risk 0.40)"
    assert "frame(s) 2, 3 of 4 flagged (a; b)" in warning
    assert warning.endswith('/data/out/report.html, "What the flags mean"')
    assert quality_summary({"ok": True, "score": 0.9, "risk": 0.1}, 4) == ("quality ok (score 0.90, risk 0.10)", None)


def _fit_command(p):
    return ["fit", "--mesh", p["mesh"], "--camera", p["camera"], "--features", p["features"], "--no-preview", "--quiet"]


def _assert_rejected(command, out, capsys, message):
    """The fit exits 2 with ``message`` on stderr and writes no output directory."""
    capsys.readouterr()
    assert run(command + ["--out", out]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_njf_handle_and_match_channel_options(inputs, tmp_path, capsys):
    """--njf-handles sets the handle count the fit reports (0 = per-face Jacobians); a negative
    count is a clear input error; --match-channels reaches the matching."""
    case, p = inputs
    base = _fit_command(p)
    assert run(base + ["--out", tmp_path / "h", "--njf-handles", "6", "--match-channels", "4"]) == 0
    rep = json.loads((tmp_path / "h" / "report.json").read_text())
    assert rep["njf_handles"] == 6
    r = np.load(tmp_path / "h" / "result.npz")
    assert r["params"].shape[1] == 9 * len(case.faces) + 9  # always full NJF parameters
    assert run(base + ["--out", tmp_path / "f", "--njf-handles", "0"]) == 0
    assert "njf_handles" not in json.loads((tmp_path / "f" / "report.json").read_text())
    _assert_rejected(base + ["--njf-handles", "-1"], tmp_path / "bad", capsys, "njf_handles must be >= 0")


def test_fit_vertices_and_match_search_options(inputs, tmp_path, capsys):
    """--fit-vertices N fits over N farthest-point-sampled vertices (reported) and still poses
    the whole mesh; --match-search exact runs the full search; bad values are input errors."""
    case, p = inputs
    base = _fit_command(p)
    assert run(base + ["--out", tmp_path / "s", "--fit-vertices", "150", "--match-search", "exact"]) == 0
    rep = json.loads((tmp_path / "s" / "report.json").read_text())
    assert rep["fit_vertices"] == 150
    r = np.load(tmp_path / "s" / "result.npz")
    assert r["vertices"].shape[1] == len(case.vertices)
    _assert_rejected(base + ["--fit-vertices", "-3"], tmp_path / "bad", capsys, "fit_vertices must be >= 1")


def test_match_smoothing_option(inputs, tmp_path, capsys):
    """--match-smoothing SIGMA sets the coarse matching scale (reported; 0 = fine matches only);
    a negative value is an input error."""
    case, p = inputs
    base = _fit_command(p)
    for sigma in ("0", "1.0"):
        assert run(base + ["--out", tmp_path / sigma, "--match-smoothing", sigma]) == 0
        assert json.loads((tmp_path / sigma / "report.json").read_text())["match_smoothing"] == float(sigma)
    _assert_rejected(base + ["--match-smoothing", "-1"], tmp_path / "bad", capsys, "match_smoothing must be >= 0")


def test_match_noisy_share_option(inputs, tmp_path, capsys):
    """--match-noisy-share SHARE: the report says how much the two scales disagreed and whether
    the pairs were dropped (1 = never); a share outside [0, 1] or not a number is an input error."""
    case, p = inputs
    base = _fit_command(p)
    for share, noisy in (("1", False), ("0", True)):
        out = tmp_path / f"s{share}"
        assert run(base + ["--out", out, "--match-noisy-share", share]) == 0
        scales = json.loads((out / "report.json").read_text())["match_scales"]
        assert scales["noisy"] is (noisy and scales["disagreement"] > 0)
        assert 0.0 <= scales["disagreement"] <= 1.0
    _assert_rejected(base + ["--match-noisy-share", "1.5"], tmp_path / "bad", capsys, "match_noisy_share must be <= 1")
    _assert_rejected(base + ["--match-noisy-share", "nan"], tmp_path / "bad2", capsys, "match_noisy_share must be a finite")
