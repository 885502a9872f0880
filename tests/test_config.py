"""The options schema (md_classic.config.FitConfig): one source for the CLI and the API, its
presets, validation, warnings, the one time limit, and the terminal's report of a fit."""
import json
import pickle
import re
import warnings
from dataclasses import fields

import numpy as np
import pytest

from md_classic import config as C
from md_classic.cli import build_parser, main
from md_classic.config import FitConfig, OptionWarning
from md_classic.errors import InputError
from md_classic.core.losses import LossWeights
from md_classic.optim.optimize import OptimizeOptions, SmoothOptions
from md_classic.datasets.synthetic import make_case, save_case

INPUTS = ["--mesh", "m.obj", "--camera", "c.json", "--features", "f.npy", "--out", "o"]


def cli_config(*flags) -> FitConfig:
    """The resolved FitConfig the CLI builds for ``flags`` (no files are read)."""
    args = build_parser().parse_args(["fit", *INPUTS, *map(str, flags)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptionWarning)
        return C.from_cli(args).resolve()


def api_config(**kw) -> FitConfig:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptionWarning)
        return FitConfig.from_kwargs(**kw).resolve()


# the same options, as CLI flags and as fit() keywords
SAME = [
    ([], {}),
    (["--model", "skin"], {"model": "skin"}),
    (["--objective", "correspondence+render"], {"objective": "correspondence+render"}),
    (["--objective", "reference", "--stages", "2", "--max-recasts", "4", "--time-limit", "30"],
     {"objective": "reference", "options": OptimizeOptions(n_stages=2, max_recasts=4, time_limit=30)}),
    (["--model", "skin", "--weights", "smooth=0.2,depth=0.05"], {"model": "skin", "weights": {"smooth": 0.2, "depth": 0.05}}),
    (["--model", "skin", "--smooth-weight", "0.2", "--acceleration-weight", "0"],
     {"model": "skin", "smooth_weight": 0.2, "acceleration_weight": 0.0}),
    (["--isometry-weight", "0.1", "--match-weight", "2"], {"isometry_weight": 0.1, "match_weight": 2.0}),
    (["--schedule", "huber:40", "--time-limit", "12", "--ftol", "1e-9"],
     {"smooth_options": SmoothOptions(schedule=(("huber", 40),), time_limit=12, ftol=1e-9)}),
    (["--basis", "5", "--image-size", "352x640", "--reference-frame", "2", "--fit-vertices", "0",
      "--match-search", "exact", "--match-smoothing", "0", "--match-channels", "4", "--njf-handles", "8",
      "--match-noisy-share", "1", "--backend", "open3d", "--fps", "12", "--no-preview", "--quiet", "--strict"],
     {"n_basis": 5, "image_size": (352, 640), "reference_frame": 2, "fit_vertices": None,
      "match_search": "exact", "match_smoothing": 0.0, "match_channels": 4, "njf_handles": 8, "match_noisy_share": 1.0,
      "backend": "open3d", "fps": 12.0, "preview": False, "progress": False, "strict": True}),
    (["--model", "smpl", "--betas", "0.5,-1"], {"model": "smpl", "betas": np.array([0.5, -1.0])}),
]


@pytest.mark.parametrize("flags,kwargs", SAME)
def test_cli_and_api_build_the_same_resolved_config(flags, kwargs):
    a, b = cli_config(*flags), api_config(**kwargs)
    assert a == b
    assert a.to_dict() == b.to_dict()


def test_every_option_has_a_flag_and_a_keyword(capsys):
    """Every schema field is reachable from the CLI and from fit(); the table lists them all."""
    parser = build_parser()
    fit_parser = parser._subparsers._group_actions[0].choices["fit"]
    dests = {a.dest for a in fit_parser._actions}
    table = C.keyword_table()
    assert len(table) == sum(1 for _ in C.iter_options())  # keywords are unique
    for group, cls, f in C.iter_options():
        assert cls.key_of(f) in dests, f.name
        assert f.metadata["help"]
    md = C.options_markdown()
    assert main(["options"]) == 0  # md-classic options prints the same table
    assert capsys.readouterr().out.strip() == md
    for r in C.option_table():
        assert f"`{r['flag']}`" in md
    # the flags that could not be reached before the schema
    for flag in ("--match-weight", "--isometry-weight", "--acceleration-weight", "--schedule", "--ftol",
                 "--rtol", "--backtracks", "--refine-stages"):
        assert flag in md


def test_constants_agree_with_the_modules_that_use_them():
    from md_classic.matching.correspond import COARSE_SIGMA, NOISY_SHARE, ROBUST

    assert set(C.ROBUST_PENALTIES) == set(ROBUST)
    assert C.COARSE_SIGMA == COARSE_SIGMA
    assert C.NOISY_SHARE == NOISY_SHARE
    from md_classic.models.build import MODELS

    assert C.MODELS == MODELS


def test_presets_are_explicit_rules():
    njf, rig = api_config(), api_config(model="skin")
    assert njf.weights.correspondence_depth == njf.weights.depth == 0.01 and njf.weights.acceleration == 0
    assert njf.correspondence.njf_handles == C.DEFAULT_NJF_HANDLES
    assert rig.weights.correspondence_depth == C.RIG_CORRESPONDENCE_DEPTH_WEIGHT
    assert rig.weights.acceleration == C.RIG_ACCELERATION_WEIGHT
    assert any(p.startswith("weights.correspondence_depth=0.3") for p in rig.presets)
    # setting one weight keeps the other presets (before: any weights dropped the depth preset)
    assert api_config(model="skin", weights={"smooth": 0.2}).weights.correspondence_depth == 0.3
    # a complete LossWeights is what both objectives use, as before
    assert api_config(model="skin", weights=LossWeights(smooth=0.2)).weights.correspondence_depth == 0.01
    # the isometry prior acts on per-face Jacobians: handles off, by a recorded preset
    iso = api_config(isometry_weight=0.1)
    assert iso.correspondence.njf_handles == 0 and any("isometry" in p for p in iso.presets)
    # the refinement's stage count does not depend on whether other options were given
    assert cli_config("--objective", "correspondence+render").refinement.n_stages == 1
    assert api_config(objective="correspondence+render").refinement.n_stages == 1
    assert cli_config("--objective", "correspondence+render", "--refine-stages", "3").refinement.n_stages == 3
    # the basis size once the video's length is known
    assert api_config().resolve(n_frames=16, warn=False).model.n_basis == 8


@pytest.mark.parametrize("flags,message", [
    (["--basis", "0"], "n_basis must be >= 1"),
    (["--basis", "-5"], "n_basis must be >= 1"),
    (["--weights", "bogus=1"], "unknown loss weight(s) 'bogus'"),
    (["--weights", "depth=nan"], "depth_weight must be a finite number"),
    (["--weights", "render=-1"], "render_weight must be >= 0"),
    (["--smooth-weight", "inf"], "smooth_weight must be a finite number"),
    (["--stages", "0"], "stages must be >= 1"),
    (["--inner-iterations", "-3"], "inner_iterations must be >= 1"),
    (["--max-recasts", "0"], "max_recasts must be >= 1"),
    (["--fps", "0"], "fps must be > 0"),
    (["--fps", "nan"], "fps must be a finite number"),
    (["--time-limit", "-1"], "time_limit must be >= 0"),
    (["--schedule", "huber:0"], "iterations must be >= 1"),
    (["--schedule", "bogus:10"], "must be one of huber, geman_mcclure, l2"),
    (["--schedule", "huber"], "--schedule expects penalty:iterations pairs"),
    (["--image-size", "0x5"], "--image-size must be positive"),
    (["--betas", "1,x"], "--betas must be numbers"),
    (["--max-vertices", "3"], "max_vertices must be >= 4"),
])
def test_bad_options_are_one_input_error_line(flags, message, tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["fit", "--mesh", "m.obj", "--camera", "c.json", "--features", "f.npy", "--out", str(out),
               *flags])
    err = capsys.readouterr().err
    assert rc == 2 and message in err, err
    assert err.count("\n") == 1 and err.startswith("md-classic: error: ")
    assert not out.exists()


def test_bad_keywords_from_the_api():
    with pytest.raises(InputError, match="n_basis must be >= 1"):
        FitConfig.from_kwargs(n_basis=0)
    with pytest.raises(InputError, match="isometry_weight must be a finite number"):
        FitConfig.from_kwargs(isometry_weight=float("nan"))
    with pytest.raises(InputError, match="unknown loss weight"):
        FitConfig.from_kwargs(weights={"bogus": 1})
    with pytest.raises(TypeError, match="unexpected keyword argument 'stagez'"):
        FitConfig.from_kwargs(stagez=2)
    with pytest.raises(InputError, match="model must be one of"):
        FitConfig.from_kwargs(model="bogus")
    with pytest.raises(Exception):  # frozen
        FitConfig().objective = "reference"


def test_options_that_do_not_apply_warn():
    with pytest.warns(OptionWarning, match=r"schedule \(--schedule\), njf_handles \(--njf-handles\)"):
        FitConfig.from_kwargs(objective="reference", njf_handles=8, schedule="huber:10").resolve()
    with pytest.warns(OptionWarning, match="betas"):
        FitConfig.from_kwargs(betas=(1.0,)).resolve()
    with pytest.warns(OptionWarning, match="refine_stages"):
        FitConfig.from_kwargs(refine_stages=2).resolve()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        FitConfig.from_kwargs(objective="correspondence+render", refine_stages=2).resolve()
        FitConfig.from_kwargs(model="skin", acceleration_weight=0.1).resolve()
        # legacy options= in a correspondence fit (only its time limit applies): no warning
        FitConfig.from_kwargs(options=OptimizeOptions(time_limit=600)).resolve()


def test_legacy_keywords_map_onto_the_config():
    c = FitConfig.from_kwargs(objective="correspondence+render", options=OptimizeOptions(n_stages=2, time_limit=9),
                              smooth_options=SmoothOptions(schedule=(("huber", 5),), time_limit=20))
    assert c.reference.n_stages == 2 and c.refinement.n_stages == 2  # as before: options drove the refinement
    assert c.time_limit == 9 and c.correspondence.schedule == (("huber", 5),)
    assert FitConfig.from_kwargs(objective=None, match_smoothing=None) == FitConfig()


def test_config_is_recorded_and_round_trips():
    c = api_config(model="skin", stages=3)
    d = c.to_dict()
    assert d["model"]["name"] == "skin" and d["reference"]["n_stages"] == 3
    json.dumps(d)
    again = FitConfig(**{k: v for k, v in d.items() if k not in ("presets",)})
    assert again.replace(presets=c.presets) == c


# ----------------------------------------------------------------------------- fits through the CLI

@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("case")
    case = make_case(n_frames=6, feature_size=(22, 40), n_channels=8, noise=0.01, mesh_resolution=(12, 16))
    return case, save_case(case, d)


def _fit_args(p, out, *flags):
    return ["fit", "--mesh", str(p["mesh"]), "--camera", str(p["camera"]), "--features", str(p["features"]),
            "--out", str(out), "--no-preview", *map(str, flags)]


class FakeClock:
    """One second per reading: time limits are checked without depending on the machine."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 1.0
        return self.t


def test_time_limit_bounds_the_default_fit(inputs, tmp_path, monkeypatch, capsys):
    import md_classic.optim.optimize as optimize

    case, p = inputs
    assert main(_fit_args(p, tmp_path / "free", "--quiet")) == 0
    free = json.loads((tmp_path / "free" / "report.json").read_text())
    monkeypatch.setattr(optimize, "clock", FakeClock())
    assert main(_fit_args(p, tmp_path / "limited", "--quiet", "--time-limit", "5")) == 0
    rep = json.loads((tmp_path / "limited" / "report.json").read_text())
    assert rep["schema_version"] == C.REPORT_SCHEMA_VERSION and rep["config"]["time_limit"] == 5
    assert rep["message"] == "time limit reached"
    assert [s["robust"] for s in rep["stages"]] == ["huber"]  # the second penalty never started
    # 5 fake seconds = a handful of L-BFGS iterations, against hundreds without the limit
    assert rep["n_evaluations"] <= 20 < free["n_evaluations"] / 5
    assert free["message"] == "converged"
    # the schedule's two stages (after the occlusion probe's, when its look-alike test runs it)
    assert len([s for s in free["stages"] if not s["stage"].startswith("occlusion probe")]) == 2


def test_time_limit_is_one_budget_for_correspondence_and_refinement(inputs, monkeypatch):
    import md_classic.optim.optimize as optimize
    from md_classic.pipeline.fit import fit

    case, _ = inputs
    monkeypatch.setattr(optimize, "clock", FakeClock())
    r = fit((case.vertices, case.faces), case.camera, case.features, objective="correspondence+render",
            time_limit=5, progress=False)
    assert r.message == "time limit reached"
    # the budget was spent by the correspondence fit: the refinement stopped before its first solve
    assert r.stages and all(s.get("inner_solves", 0) == 0 for s in r.stages)
    assert r.config.refinement.n_stages == 1


def test_report_schema_and_typed_result(inputs, tmp_path):
    from md_classic.pipeline.fit import CorrespondenceRecord, fit

    case, _ = inputs
    r = fit((case.vertices, case.faces), case.camera, case.features, progress=False, schedule="huber:20")
    for f in fields(r):
        assert not callable(getattr(r, f.name)), f.name  # no function stored in the result
    pickle.loads(pickle.dumps(r))
    assert isinstance(r.correspondence, CorrespondenceRecord) and r.objective == "correspondence"
    rep = r.report()
    assert rep["schema_version"] == C.REPORT_SCHEMA_VERSION
    assert rep["correspondence"]["loss"] == rep["correspondence_loss"] == r.extra["correspondence_loss"]
    assert rep["config"]["correspondence"]["schedule"] == [["huber", 20]]
    assert any("njf_handles" in s for s in rep["config"]["presets"])
    for key in ("objective", "match_stats", "quality", "correspondence_terms", "njf_handles"):
        assert key in rep
    json.dumps(rep, default=float)


def test_rig_result_pickles_and_writes_its_skeleton(tmp_path):
    from md_classic.pipeline.fit import fit
    from md_classic.io.gltf_skin_export import write_skinned_glb  # noqa: F401 (export available)
    from md_classic.datasets.synthetic_rigs import make_rig_case, write_rig_glb

    c = make_rig_case("humanoid", "walk", n_frames=4, feature_size=(22, 40), n_channels=8, noise=0.0)
    write_rig_glb(tmp_path / "rig.glb", c.rig)
    r = fit(tmp_path / "rig.glb", c.camera, c.features, model="skin", progress=False, schedule="huber:5")
    assert r.export is not None and r.export.kind == "skin"
    again = pickle.loads(pickle.dumps(r))
    again.save(tmp_path / "out", preview=False)
    assert (tmp_path / "out" / "animation.glb").stat().st_size > 0


def test_summary_prints_the_quality_verdict_and_strict_fails(inputs, tmp_path, capsys):
    case, p = inputs
    assert main(_fit_args(p, tmp_path / "ok", "--quiet")) == 0
    out = capsys.readouterr()
    assert "quality ok" in out.out and "warning" not in out.err
    risk = json.loads((tmp_path / "ok" / "report.json").read_text())["quality"]["risk"]
    assert f"risk {risk:.2f})" in out.out
    # a video with two frames of another object's features fails the quality check
    rng = np.random.default_rng(0)
    feats = case.features.copy()
    feats[[2, 4]] = rng.standard_normal(feats[[2, 4]].shape).astype(feats.dtype)
    bad = dict(p, features=tmp_path / "bad.npy")
    np.save(bad["features"], feats)
    assert main(_fit_args(bad, tmp_path / "bad", "--quiet")) == 0
    out = capsys.readouterr()
    assert "quality FAILED" in out.out
    bad_risk = json.loads((tmp_path / "bad" / "report.json").read_text())["quality"]["risk"]
    assert f"flagged, risk {bad_risk:.2f})" in out.out and bad_risk > risk
    assert re.search(r"md-classic: warning: quality check failed: frame\(s\) .*2.* flagged", out.err), out.err
    # it points to the table of flag reasons in this fit's own report, which exists
    report = tmp_path / "bad" / "report.html"
    assert f'{report}, "What the flags mean"' in out.err and "What the flags mean" in report.read_text()
    assert main(_fit_args(bad, tmp_path / "strict", "--quiet", "--strict")) == 3
    assert (tmp_path / "strict" / "report.json").exists()  # written all the same


def test_decimation_and_option_warnings_are_said_on_the_terminal(inputs, tmp_path, capsys):
    case, p = inputs
    n = len(case.vertices)
    rc = main(_fit_args(p, tmp_path / "d", "--max-vertices", n // 2, "--schedule", "huber:5",
                        "--stages", "2"))
    assert rc == 0
    err = capsys.readouterr().err
    assert re.search(rf"md-classic: decimated from {n} to \d+ vertices", err), err
    assert "md-classic: warning: options that do not apply" in err and "stages (--stages)" in err


def test_reference_progress_best_is_never_above_the_loss(inputs, capsys):
    from md_classic.pipeline.fit import fit

    case, _ = inputs
    fit((case.vertices, case.faces), case.camera, case.features, objective="reference", stages=2,
        max_recasts=2, inner_iterations=5, progress=True)
    lines = [l for l in capsys.readouterr().err.splitlines() if "best" in l]
    assert lines
    for line in lines:
        loss = float(re.search(r"\| loss ([\d.]+)", line).group(1))
        best = float(re.search(r"\| best ([\d.]+)", line).group(1))
        assert best <= loss, line


def test_version(capsys):
    from md_classic import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and __version__ in capsys.readouterr().out


def test_setup_progress_starts_at_once_on_a_terminal(inputs, monkeypatch):
    """On a terminal, setup says what it does from its first step (loading), then the model,
    the reprojection and the matching; in a pipe it stays quiet (errors keep to one line)."""
    import io
    import sys

    from md_classic.pipeline.fit import setup

    class Tty(io.StringIO):
        def isatty(self):
            return True

    case, _ = inputs
    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    setup((case.vertices, case.faces), case.camera, case.features, progress=True)
    lines = tty.getvalue().splitlines()
    assert lines[0] == "md-classic: loading inputs"
    text = "\n".join(lines)
    for word in ("building the njf model", "reprojecting reference frame 0", "matching"):
        assert word in text, text
    pipe = io.StringIO()
    monkeypatch.setattr(sys, "stderr", pipe)
    setup((case.vertices, case.faces), case.camera, case.features, progress=True)
    assert pipe.getvalue() == ""
