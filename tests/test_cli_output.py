"""``--out`` on the command line (issue 13): md_classic never deletes a user's folder, the
output target is checked before any work, writing problems are one line, and SIGTERM/Ctrl-C
keep the best result with truthful messages."""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from md_classic.cli import main
from md_classic.errors import InputError
from md_classic.io.atomic import atomic_output_dir
from md_classic.io.output_dir import MARKER
from md_classic.datasets.synthetic import make_case, save_case
from helpers import unwritable_dir

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--quiet", "--no-preview"]  # (the default fit has no stage options to shorten)
SMALL = dict(n_frames=6, feature_size=(22, 40), n_channels=8, noise=0.01, mesh_resolution=(12, 16))


@pytest.fixture(scope="module")
def case_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    case = make_case(**SMALL)
    return case, save_case(case, d)


def fit_args(p, out, *extra):
    return ["fit", "--mesh", p["mesh"], "--camera", p["camera"], "--features", p["features"],
            "--out", out, *FAST, *extra]


def run(args):
    return main([str(a) for a in args])


def tree(d):
    """Every path below ``d`` with file contents, to prove nothing changed."""
    d = Path(d)
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def one_error_line(err, *words):
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("md-classic: error: "), err
    for w in words:
        assert w in lines[0], err


def previous_output(final):
    with atomic_output_dir(final) as tmp:
        (tmp / "old.txt").write_text("old")


# ----------------------------------------------------------------------------- critical: data loss


def test_out_naming_the_input_folder_deletes_nothing(tmp_path, capsys):
    """issue 13: copying the inputs into proj/ and running with --out proj deleted them all."""
    proj = tmp_path / "proj"
    p = save_case(make_case(**SMALL), proj)
    before = tree(proj)
    for extra in ([], ["--force"]):
        assert run(fit_args(p, proj, *extra)) == 2
        one_error_line(capsys.readouterr().err, str(proj), "holds the input file")
        assert tree(proj) == before


def test_out_naming_a_user_folder_refused_before_any_work(case_files, tmp_path, capsys):
    """A folder md_classic did not write is refused up front (the missing features file is
    never looked at); --force replaces it."""
    case, p = case_files
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.jpg").write_bytes(b"\xff\xd8 precious")
    missing = dict(p, features=str(tmp_path / "missing.npy"))
    assert run(fit_args(missing, user)) == 2
    one_error_line(capsys.readouterr().err, str(user), "not written by md_classic", "--force")
    assert tree(user) == {"holiday.jpg": b"\xff\xd8 precious"}
    assert run(fit_args(p, user, "--force")) == 0
    assert (user / MARKER).exists() and (user / "result.npz").exists() and not (user / "holiday.jpg").exists()
    assert run(fit_args(p, user)) == 0  # now an md_classic output: replaced without --force
    (user / "frames" / "my_notes.txt").write_text("notes")  # the user adds a file: theirs now
    capsys.readouterr()
    assert run(fit_args(p, user)) == 2
    one_error_line(capsys.readouterr().err, "holds files md_classic did not write (frames/my_notes.txt)")
    assert (user / "frames" / "my_notes.txt").read_text() == "notes"


@pytest.mark.parametrize("where", ["cwd", "home"])
def test_force_never_replaces_the_current_or_home_directory(case_files, tmp_path, monkeypatch, capsys, where):
    case, p = case_files
    d = tmp_path / "here"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    if where == "cwd":
        monkeypatch.chdir(d)
        target = "."
    else:
        monkeypatch.setenv("HOME", str(d))
        target = str(d)
    assert run(fit_args(p, target, "--force")) == 2
    one_error_line(capsys.readouterr().err, "never replaces")
    assert tree(d) == {"notes.txt": b"mine"}


def test_demo_refuses_a_user_folder(tmp_path, capsys):
    user = tmp_path / "docs"
    user.mkdir()
    (user / "thesis.tex").write_text("x")
    assert main(["demo", "--out", str(user), "--quiet"]) == 2
    one_error_line(capsys.readouterr().err, "not written by md_classic")
    assert tree(user) == {"thesis.tex": b"x"}
    assert main(["demo", "--realistic", "--out", str(user), "--quiet"]) == 2  # the same check first
    one_error_line(capsys.readouterr().err, "not written by md_classic")
    assert tree(user) == {"thesis.tex": b"x"}


def test_compare_refuses_a_user_folder(case_files, tmp_path, capsys):
    case, p = case_files
    user = tmp_path / "docs"
    user.mkdir()
    (user / "compare.json").write_text("the user's own")
    assert main(["compare", "--mesh", p["mesh"], "--camera", p["camera"], "--features", p["features"],
                 "--out", str(user), "--quiet"]) == 2
    one_error_line(capsys.readouterr().err, "not written by md_classic")
    assert tree(user) == {"compare.json": b"the user's own"}


@pytest.fixture(scope="module")
def fitted(case_files):
    from md_classic import fit

    case, p = case_files
    return fit(p["mesh"], p["camera"], p["features"], time_limit=None,
               progress=False)


def test_fit_result_save_rules(fitted, case_files, tmp_path):
    """FitResult.save: a user's folder is refused (InputError), force replaces it, but never
    the folder holding the fit's inputs."""
    case, p = case_files
    user = tmp_path / "mine"
    user.mkdir()
    (user / "a.txt").write_text("a")
    with pytest.raises(InputError, match="not written by md_classic"):
        fitted.save(user)
    assert tree(user) == {"a.txt": b"a"}
    fitted.save(user, force=True, preview=False)
    assert (user / "result.npz").exists()
    inputs_dir = Path(p["mesh"]).parent
    before = tree(inputs_dir)
    with pytest.raises(InputError, match="holds the input file"):
        fitted.save(inputs_dir, force=True)
    with pytest.raises(InputError, match="--fps"):
        fitted.save(tmp_path / "new", fps=0)
    assert tree(inputs_dir) == before and not (tmp_path / "new").exists()


# ----------------------------------------------------------------------------- checks before any work


@pytest.mark.parametrize("fps", ["0", "-2", "nan", "inf"])
def test_bad_fps_refused_before_any_work(case_files, tmp_path, capsys, fps):
    """issue 13: --fps 0 or nan failed only after the whole fit, with a traceback."""
    case, p = case_files
    missing = dict(p, features=str(tmp_path / "missing.npy"))
    assert run(fit_args(missing, tmp_path / "out", "--fps", fps)) == 2
    one_error_line(capsys.readouterr().err, "--fps")
    assert not (tmp_path / "out").exists()




@pytest.mark.parametrize("kind", ["dot", "empty", "below_file", "name_too_long", "unwritable",
                                  "mount_point", "dangling_link", "full_disk"])
def test_bad_output_target_refused_before_any_work(case_files, tmp_path, monkeypatch, capsys, kind):
    """issue 13: these surfaced only after the whole fit, as tracebacks. Each is one line,
    exit 2, before the inputs are read (the features file given does not even exist)."""
    case, p = case_files
    missing = dict(p, features=str(tmp_path / "missing.npy"))
    word = {"dot": "current directory", "empty": "empty", "below_file": "not a folder",
            "name_too_long": "256 bytes", "unwritable": "cannot write", "mount_point": "mount point",
            "dangling_link": "does not exist", "full_disk": "MB free"}[kind]
    if kind == "dot":
        work = tmp_path / "work"
        previous_output(work)  # even an md_classic output is not replaced when it is "."
        monkeypatch.chdir(work)
        out = "."
    elif kind == "empty":
        out = ""
    elif kind == "below_file":
        (tmp_path / "file.txt").write_text("x")
        out = tmp_path / "file.txt" / "out"
    elif kind == "name_too_long":
        out = tmp_path / ("a" * 256)
    elif kind == "unwritable":
        out = unwritable_dir(tmp_path) / "out"
    elif kind == "mount_point":
        out = tmp_path / "mnt"
        out.mkdir()
        real = os.path.ismount
        monkeypatch.setattr(os.path, "ismount", lambda q: os.fspath(q) == str(out) or real(q))
    elif kind == "dangling_link":
        out = tmp_path / "link"
        out.symlink_to(tmp_path / "gone")
    else:
        from md_classic.io import output_dir as od

        monkeypatch.setattr(od.shutil, "disk_usage", lambda q: shutil._ntuple_diskusage(10**9, 10**9, 4096))
        out = tmp_path / "out"
    try:
        assert run(fit_args(missing, out)) == 2
    finally:
        if kind == "unwritable":
            (tmp_path / "ro").chmod(0o755)
    one_error_line(capsys.readouterr().err, word)


def test_long_output_name_works(case_files, tmp_path):
    """A valid 245-character name: the temporary sibling's name used to exceed 255 bytes."""
    case, p = case_files
    out = tmp_path / ("x" * 245)
    assert run(fit_args(p, out)) == 0
    assert run(fit_args(p, out)) == 0
    assert (out / "result.npz").exists() and sorted(os.listdir(tmp_path)) == [out.name]


def test_symlinked_out_replaces_its_target_and_keeps_the_link(case_files, tmp_path):
    case, p = case_files
    real = tmp_path / "runs" / "today"
    previous_output(real)
    link = tmp_path / "latest"
    link.symlink_to(real)
    assert run(fit_args(p, link)) == 0
    assert link.is_symlink() and (link / "result.npz").exists() and not (real / "old.txt").exists()
    assert sorted(os.listdir(tmp_path)) == ["latest", "runs"] and os.listdir(tmp_path / "runs") == ["today"]


def test_write_failing_at_the_end_is_one_line_and_keeps_the_old_output(case_files, tmp_path, monkeypatch,
                                                                          capsys):
    case, p = case_files
    out = tmp_path / "out"
    previous_output(out)
    import md_classic.io.outputs as outputs

    def full_disk(path, *a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(outputs, "save_obj", full_disk)
    assert run(fit_args(p, out)) == 2
    one_error_line(capsys.readouterr().err, str(out), "No space left")
    assert tree(out) == {MARKER: (out / MARKER).read_bytes(), "old.txt": b"old"}
    assert os.listdir(tmp_path) == ["out"]


# ----------------------------------------------------------------------------- signals


def _watchdog(proc, seconds=600):
    t = threading.Timer(seconds, proc.kill)
    t.daemon = True
    t.start()
    return t


@pytest.fixture(scope="module")
def slow_case(tmp_path_factory):
    """Inputs for a fit that runs for minutes (the reference objective, many re-casts)."""
    d = tmp_path_factory.mktemp("slow")
    return save_case(make_case(n_frames=8, feature_size=(22, 40), n_channels=8, noise=0.01,
                               mesh_resolution=(12, 16)), d)


SLOW = ["--objective", "reference", "--stages", "8", "--max-recasts", "50", "--inner-iterations", "100",
        "--no-preview"]


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_mid_fit_keeps_the_best_result(slow_case, tmp_path, sig, code):
    """SIGTERM (docker stop, timeout) behaves like Ctrl-C: the optimisation stops, the best
    result so far is written, exit 128 + signal (issue 13: SIGTERM lost the fit)."""
    p, out = slow_case, tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "md_classic", "fit", "--mesh", p["mesh"], "--camera",
                             p["camera"], "--features", p["features"], "--out", str(out), *SLOW],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watchdog = _watchdog(proc)
    try:
        for line in proc.stderr:  # wait until the optimisation runs (its first progress line)
            if "stage" in line:
                break
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, stderr
    assert "Traceback" not in stderr and "wrote the best result so far" in stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] is True and (out / "result.npz").exists() and (out / MARKER).exists()


_SAVE_INTERRUPTED = textwrap.dedent("""
    import os, signal, sys
    import md_classic.io.outputs as outputs
    from md_classic.cli import main
    real, calls, at = outputs.save_obj, [], [int(x) for x in sys.argv[1].split(",")]
    def save_obj(*a, **k):  # Ctrl-C while the output is being written
        calls.append(1)
        if len(calls) in at:
            os.kill(os.getpid(), signal.SIGINT)
        return real(*a, **k)
    outputs.save_obj = save_obj
    sys.exit(main(sys.argv[2:]))
""")


@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_during_the_save_is_reported_truthfully(case_files, tmp_path, presses):
    """One Ctrl-C while writing: the folder is completed; a second abandons it and says so,
    the previous output intact (issue 13: "interrupted before any result existed")."""
    case, p = case_files
    out = tmp_path / "out"
    previous_output(out)
    at = "2" if presses == 1 else "2,3"
    proc = subprocess.run([sys.executable, "-c", _SAVE_INTERRUPTED, at, *map(str, fit_args(p, out))],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 130, proc.stderr
    assert "before any result existed" not in proc.stderr and "Traceback" not in proc.stderr
    if presses == 1:
        assert "finishing writing" in proc.stderr and "written in full" in proc.stderr
        assert len(os.listdir(out / "frames")) == SMALL["n_frames"] and (out / "report.json").exists()
    else:
        assert f"interrupted while writing {out}; nothing written" in proc.stderr
        assert sorted(os.listdir(out)) == [MARKER, "old.txt"]
    assert os.listdir(tmp_path) == ["out"]


_STARTUP_INTERRUPTED = textwrap.dedent("""
    import os, runpy, signal, sys
    module, signum = sys.argv[1], int(sys.argv[2])
    class Interrupt:  # the signal arrives while ``module`` is being imported
        def find_spec(self, name, path=None, target=None):
            if name == module:
                sys.meta_path.remove(self)
                os.kill(os.getpid(), signum)
            return None
    sys.meta_path.insert(0, Interrupt())
    sys.argv = ["md-classic"] + sys.argv[3:]
    runpy.run_module("md_classic", run_name="__main__")
""")


@pytest.mark.parametrize("module, sig, code", [("numpy", signal.SIGINT, 130),
                                               ("scipy.optimize", signal.SIGTERM, 143)])
def test_interrupt_during_start_up_is_one_line(case_files, tmp_path, module, sig, code):
    case, p = case_files
    proc = subprocess.run([sys.executable, "-c", _STARTUP_INTERRUPTED, module, str(int(sig)),
                           *map(str, fit_args(p, tmp_path / "out"))],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "before a result was ready; nothing written" in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()


def test_save_checks_the_estimated_output_size_before_writing(fitted, tmp_path, monkeypatch):
    """Just before writing, the outputs' estimated size is checked against the free space."""
    import md_classic.io.outputs as outputs

    need = outputs.estimate_output_bytes(fitted)
    L, N = fitted.vertices.shape[:2]
    assert need > L * N * 30  # at least the OBJ text of every frame
    previous_output(tmp_path / "out")
    from md_classic.io import output_dir as od

    monkeypatch.setattr(od.shutil, "disk_usage", lambda q: shutil._ntuple_diskusage(10**12, 10**12, need - 1))
    with pytest.raises(InputError, match="MB free"):
        fitted.save(tmp_path / "out")
    assert sorted(os.listdir(tmp_path / "out")) == [MARKER, "old.txt"] and os.listdir(tmp_path) == ["out"]
