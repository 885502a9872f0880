"""md-classic batch on a real two-worker Dask LocalCluster (processes, 127.0.0.1): the results
table, a corrupt input, a fit the quality signal rejects, resuming, a worker that dies mid-job,
Ctrl-C; and the manifest's validation (no cluster)."""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("distributed", reason="md-classic batch needs dask[distributed] (pip install '.[batch]')")
pytest.importorskip("pyarrow", reason="md-classic batch needs pyarrow (pip install '.[batch]')")

from md_classic import batch  # noqa: E402
from md_classic.cli import main  # noqa: E402
from md_classic.errors import InputError  # noqa: E402
from md_classic.datasets.synthetic import feature_field, make_case, render_feature_video, save_case  # noqa: E402

FAST = {"stages": 1, "max_recasts": 2}  # the correspondence default ignores these; kept cheap anyway


def _tiny(seed=0, amplitude=1.0):
    return make_case(n_frames=6, feature_size=(22, 40), n_channels=8, noise=0.01,
                     mesh_resolution=(12, 16), seed=seed, amplitude=amplitude)


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """Folders a/ b/ (clean cases), r/ (frames 2 and 4 show another object), c/ (corrupt features)."""
    root = tmp_path_factory.mktemp("assets")
    a = _tiny(0)
    save_case(a, root / "a")
    save_case(_tiny(1, amplitude=0.8), root / "b")
    # another object's features in two frames: the matches there fail, the fit cannot explain
    # them, and the quality signal flags the frames (the verdict is computed, not set)
    other = render_feature_video(a.gt_frames, a.faces, feature_field(a.vertices, 8, seed=7), a.camera,
                                 a.feature_size, supersample=4)
    feats = a.features.copy()
    feats[[2, 4]] = other[[2, 4]]
    save_case(a, root / "r")
    np.save(root / "r" / "features.npy", feats)
    save_case(a, root / "c")
    (root / "c" / "features.npy").write_bytes(b"\x93NUMPY\x01\x00this is not a feature video")
    return root


def _job(folder, **kw):
    return {"mesh": f"{folder}/mesh.obj", "camera": f"{folder}/camera.json",
            "features": f"{folder}/features.npy", **FAST, **kw}


JOBS = [
    _job("a", id="good_a"),
    _job("b", id="good_b", no_preview=True),
    _job("c", id="corrupt", no_preview=True),
    _job("r", id="rejected", no_preview=True),
    _job("a", id="crash", basis=3, no_preview=True),  # its worker dies on the first attempt, then it succeeds
    _job("b", id="doomed", basis=2, no_preview=True),  # its worker dies on every attempt
]


def _read_csv(path):
    with open(path, newline="") as fh:
        return {r["job_id"]: r for r in csv.DictReader(fh)}


@pytest.fixture(scope="module")
def runs(assets, tmp_path_factory):
    """First run through the Python API on a two-worker cluster, second through the CLI
    (``--scheduler``: the same cluster, as an existing one)."""
    import contextlib
    import io

    import pyarrow.parquet as pq
    from distributed import Client

    from md_classic._blas_threads import blas_thread_counts

    work = tmp_path_factory.mktemp("batch")
    manifest = assets / "jobs.jsonl"
    manifest.write_text("".join(json.dumps(j) + "\n" for j in JOBS))
    out = work / "out"
    marker = work / "crash.marker"
    hook = {batch.TEST_EXIT_ENV: f"crash:{marker},doomed:"}
    # a shell that asks for two BLAS threads: the workers still get one each, and this
    # process keeps its own value
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OPENBLAS_NUM_THREADS", "2")
        with batch.local_cluster(2, retries=1, dashboard_address=None, env=hook) as cluster, \
                Client(cluster) as client:
            driver_env = os.environ.get("OPENBLAS_NUM_THREADS")
            workers_env = client.run(os.getenv, "OPENBLAS_NUM_THREADS")  # os.getenv runs in the worker
            workers_trim = client.run(os.getenv, "MALLOC_TRIM_THRESHOLD_")
            workers_blas = client.run(blas_thread_counts)
            hosts = list(client.scheduler_info()["workers"])
            rows1 = batch.run(str(manifest), out, client=client, progress=False)
            table1 = _read_csv(out / "results.csv")
            parquet1 = pq.read_table(out / "results.parquet").to_pylist()
            mtimes = {j: os.stat(out / j / "report.json").st_mtime_ns for j in ("good_a", "rejected", "crash")}
            # the same jobs but "doomed" as CSV, in another order, good_b with another option
            csv_manifest = assets / "jobs.csv"
            cols = ["id", "mesh", "camera", "features", "stages", "max_recasts", "basis", "no_preview"]
            with open(csv_manifest, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=cols)
                w.writeheader()
                for j in reversed(JOBS[:-1]):
                    j = {**j, "basis": 4} if j["id"] == "good_b" else j
                    w.writerow({c: j.get(c, "") for c in cols})
            stdout, stderr = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
                rc2 = main(["batch", str(csv_manifest), "--out", str(out), "--scheduler", cluster.scheduler_address])
    return {"out": out, "rows1": rows1, "table1": table1, "parquet1": parquet1, "marker": marker,
            "driver_env": driver_env, "workers_env": workers_env, "workers_trim": workers_trim, "workers_blas": workers_blas, "hosts": hosts, "mtimes": mtimes,
            "rc2": rc2, "stdout2": stdout.getvalue(), "stderr2": stderr.getvalue(),
            "table2": _read_csv(out / "results.csv")}


def test_cluster_is_local_processes_with_one_blas_thread(runs):
    assert len(runs["hosts"]) == 2 and all(h.startswith("tcp://127.0.0.1:") for h in runs["hosts"])
    assert set(runs["workers_env"].values()) == {"1"} and runs["driver_env"] == "2"
    # not Dask's default MALLOC_TRIM_THRESHOLD_ (it makes every fit slower, docs/batch.md)
    assert set(runs["workers_trim"].values()) == {os.environ.get("MALLOC_TRIM_THRESHOLD_")}
    assert all(set(c) <= {1} for c in runs["workers_blas"].values())


def test_first_run_table(runs):
    t, out = runs["table1"], runs["out"]
    assert list(t) == [j["id"] for j in JOBS]  # one row per job, manifest order
    assert {k: r["status"] for k, r in t.items()} == {
        "good_a": "done", "good_b": "done", "corrupt": "failed", "rejected": "rejected",
        "crash": "done", "doomed": "failed"}
    for jid in ("good_a", "good_b", "crash", "rejected"):
        r = t[jid]
        rep = json.loads((out / jid / "report.json").read_text())
        assert float(r["loss"]) == pytest.approx(rep["loss"]) and np.isfinite(float(r["loss"]))
        assert float(r["mean_fit_error"]) == pytest.approx(rep["mean_fit_error"])
        assert float(r["quality_risk"]) == pytest.approx(rep["quality"]["risk"]) and float(r["quality_risk"]) >= 0
        assert float(r["wall_s"]) > 0 and r["output"] == str(out / jid)
        assert len(r["inputs_hash"]) == 64 and r["line"] == str([j["id"] for j in JOBS].index(jid) + 1)
        assert r["lookalike"] == ("handled" if rep["lookalike"]["applied"] else "not handled")
    for jid in ("good_a", "good_b", "crash"):
        assert t[jid]["quality"] == "ok" and t[jid]["error"] == ""
    assert (out / "good_a" / "preview.gif").is_file() and not (out / "good_b" / "preview.gif").exists()
    # the quality signal's own verdict: frames 2 and 4 flagged, outputs still written
    rej = t["rejected"]
    rep = json.loads((out / "rejected" / "report.json").read_text())
    assert rej["quality"] == "failed" and not rep["quality"]["ok"]
    assert {2, 4} <= set(rep["quality"]["flagged"]) and int(rej["flagged_frames"]) == len(rep["quality"]["flagged"])
    assert "quality check failed" in rej["error"]
    # the corrupt input: the fit's own one-line message naming the file, nothing written
    bad = t["corrupt"]["error"]
    assert os.path.join("c", "features.npy") in bad
    assert "\n" not in bad and not (out / "corrupt").exists()
    # the job whose worker died on every attempt: failed after the retries, nothing written
    assert "worker died" in t["doomed"]["error"] and not (out / "doomed").exists()
    # the job whose worker died once: the marker proves the first attempt died
    assert runs["marker"].exists()
    # results.parquet holds the same rows as results.csv, with typed columns
    pq_rows = {r["job_id"]: r for r in runs["parquet1"]}
    assert list(pq_rows) == list(t)
    for jid, r in pq_rows.items():
        assert r["status"] == t[jid]["status"]
        assert (r["loss"] is None) == (t[jid]["loss"] == "")
    assert isinstance(pq_rows["good_a"]["loss"], float) and isinstance(pq_rows["good_a"]["flagged_frames"], int)
    assert [r["status"] for r in runs["rows1"]] == [t[j["id"]]["status"] for j in JOBS]


def test_second_run_skips_finished_jobs(runs):
    t1, t2, out = runs["table1"], runs["table2"], runs["out"]
    assert runs["rc2"] == 4, runs["stderr2"]  # "corrupt" still fails
    assert {k: r["status"] for k, r in t2.items()} == {
        "crash": "skipped", "rejected": "skipped", "corrupt": "failed",
        "good_b": "done",  # another option value: another hash, fitted again
        "good_a": "skipped"}
    assert list(t2) == [j["id"] for j in reversed(JOBS[:-1])]
    for jid in ("good_a", "rejected", "crash"):  # not rewritten; the earlier numbers kept
        assert os.stat(out / jid / "report.json").st_mtime_ns == runs["mtimes"][jid]
        for col in ("loss", "quality", "inputs_hash", "output", "wall_s"):
            assert t2[jid][col] == t1[jid][col]
    assert t2["rejected"]["error"] == "rejected: " + t1["rejected"]["error"] and t2["good_a"]["error"] == ""
    assert t2["good_b"]["inputs_hash"] != t1["good_b"]["inputs_hash"]
    assert t2["corrupt"]["error"] == t1["corrupt"]["error"]
    assert "corrupt failed:" in runs["stderr2"] and "features.npy" in runs["stderr2"]
    assert "5 jobs: 1 done, 1 failed, 0 rejected, 3 skipped" in runs["stdout2"]
    # the accepted fits, highest risk first (the rejected one is not listed)
    accepted = sorted(("good_a", "good_b", "crash"), key=lambda j: -float(t2[j]["quality_risk"]))
    listed = ", ".join(f"{j} {float(t2[j]['quality_risk']):.2f}" for j in accepted)
    assert f"highest quality risk (review first): {listed}\n" in runs["stdout2"]
    assert "local Dask cluster" not in runs["stderr2"]  # an existing cluster: none started


def test_ctrl_c_writes_the_table_of_finished_jobs(assets, tmp_path):
    """SIGINT to the whole process group (what Ctrl-C does): exit 130, finished jobs in the table."""
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("".join(json.dumps(_job(str(assets / "a"), id=f"j{i}", basis=2 + i, no_preview=True)) + "\n"
                                for i in range(5)))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "md_classic", "batch", str(manifest), "--out", str(out),
                             "--workers", "1", "--dashboard-address", "127.0.0.1:0"],
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    jobs_dir = out / batch.STATE_DIR / "jobs"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not (jobs_dir.is_dir() and any(jobs_dir.iterdir())):
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert "local Dask cluster of 1 workers" in err
    table = _read_csv(out / "results.csv")
    assert 1 <= len(table) < 5 and all(r["status"] == "done" for r in table.values())
    for jid in table:
        assert (out / jid / "report.json").is_file()


# ----------------------------------------------------------------------------- no cluster

def _write(path, lines):
    path.write_text("".join((json.dumps(x) if not isinstance(x, str) else x) + "\n" for x in lines))
    return path


@pytest.mark.parametrize("bad, problem", [
    ("{not json", "not a JSON object"),
    ('["a list"]', "a job is an object"),
    ({"mesh": "m.obj", "camera": "c.json"}, "--features"),
    ({**_job("a"), "stagez": 2}, "unknown option 'stagez'"),
    ({**_job("a"), "stages": "many"}, "invalid int value"),
    ({**_job("a"), "model": "dragon"}, "invalid choice"),
    ({**_job("a"), "out": "elsewhere"}, "set by the batch"),
    ({**_job("a"), "no_preview": "maybe"}, "is a switch"),
    ({**_job("a"), "id": "../escape"}, "job id"),
    ({**_job("a"), "id": "results.csv"}, "job id"),
    ({**_job("a"), "id": "first"}, "repeats line 1"),
])
def test_manifest_errors_name_the_file_and_line(tmp_path, capsys, bad, problem):
    m = _write(tmp_path / "jobs.jsonl", [{**_job("a"), "id": "first"}, "", bad])
    with pytest.raises(InputError) as e:
        batch.read_manifest(m)
    msg = str(e.value)
    assert msg.startswith(f"{m}: line 3: ") and problem in msg and "\n" not in msg
    out = tmp_path / "out"
    assert main(["batch", str(m), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("md-classic: error: ") and err.count("\n") == 1 and "line 3" in err
    assert not out.exists()  # validated before anything is written


@pytest.mark.parametrize("flag", [["--max-risk", "nan"], ["--max-risk", "-1"], ["--max-risk", "inf"],
                                  ["--min-quality-score", "nan"]])
def test_bad_rejection_thresholds_exit_2_before_anything_runs(tmp_path, capsys, flag):
    m = _write(tmp_path / "jobs.jsonl", [_job("a")])
    out = tmp_path / "out"
    assert main(["batch", str(m), "--out", str(out), *flag]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and flag[0] in err and "Traceback" not in err
    assert not out.exists()


def test_csv_manifest_paths_views_and_switches(tmp_path):
    (tmp_path / "sub").mkdir()
    m = tmp_path / "sub" / "jobs.csv"
    m.write_text("mesh,camera,features,view,no_preview,weights,id\n"
                 "x/m.obj,x/c.json,x/f.npy,x/c2.json x/f2.npy; x/c3.json x/f3.npy,true,render=5,\n"
                 ",,,,,,\n"
                 "/abs/m.obj,c.json,y/f.npy,,0,,named\n")
    j1, j2 = batch.read_manifest(m)
    base = str(tmp_path / "sub")
    assert j1.args.mesh == os.path.join(base, "x", "m.obj") and j1.args.features == os.path.join(base, "x", "f.npy")
    assert j1.args.view == [[os.path.join(base, "x", "c2.json"), os.path.join(base, "x", "f2.npy")],
                            [os.path.join(base, "x", "c3.json"), os.path.join(base, "x", "f3.npy")]]
    assert j1.args.preview is False and j1.args.weights is not None
    assert j1.id == "x-f" and j1.line == 2 and j2.line == 4  # derived id: the features' path
    assert j2.id == "named" and j2.args.mesh == "/abs/m.obj" and getattr(j2.args, "preview", True) is True
    m2 = tmp_path / "two.csv"
    m2.write_text("mesh,camera,features\nm.obj,c.json,f.npy\nm.obj,c.json,f.npy,extra\n")
    with pytest.raises(InputError, match=r"two.csv: line 3: more cells"):
        batch.read_manifest(m2)


def test_derived_ids_are_distinct(tmp_path):
    m = _write(tmp_path / "jobs.jsonl", [_job("a"), _job("a", basis=3), _job("b")])
    ids = [j.id for j in batch.read_manifest(m)]
    assert len(set(ids)) == 3 and ids[2] == "b-features" and all(i.startswith("a-features-") for i in ids[:2])


def test_hash_follows_file_contents_and_options(assets, tmp_path):
    shutil.copytree(assets / "a", tmp_path / "a")
    jobs = batch.jobs_from_records([_job(str(assets / "a")), _job(str(tmp_path / "a")),
                                    _job(str(tmp_path / "a"), basis=3)])
    h = [batch.job_hash(j) for j in jobs]
    assert h[0] == h[1]  # same contents elsewhere: the same result
    assert h[2] != h[1]
    np.save(tmp_path / "a" / "features.npy", np.load(tmp_path / "a" / "features.npy") * 0.5)
    assert batch.job_hash(jobs[1]) != h[0]


def test_out_folder_of_the_user_is_refused(assets, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not an md-classic batch folder"):
        batch.run([_job(str(assets / "a"))], mine)
    assert os.listdir(mine) == ["notes.txt"] and (mine / "notes.txt").read_text() == "keep me"


def test_max_risk_rejects_a_fit_and_keeps_its_outputs(assets, tmp_path):
    """run_job (one Dask task's work, here in this process) with --max-risk below the fit's risk."""
    job = batch.jobs_from_records([_job("a", id="risky", no_preview=True)], assets)[0]
    out = tmp_path / "out"
    batch._prepare_out(str(out))  # what run() does before its first job
    row = batch.run_job(job, str(out), max_risk=0.0)
    rep = json.loads((out / "risky" / "report.json").read_text())
    assert row["status"] == "rejected" and row["quality"] == "ok"
    assert row["error"] == f"quality risk {rep['quality']['risk']:.3f} above 0.0"
    assert row["quality_risk"] == pytest.approx(rep["quality"]["risk"])


def test_verdict_rule():
    ok = {"quality": {"ok": True, "score": 0.2, "flagged": []}}
    bad = {"quality": {"ok": False, "score": 0.9, "flagged": [3]}}
    assert batch.verdict(ok)[0] == "done"
    assert batch.verdict(ok, min_quality_score=0.3)[0] == "rejected"
    assert batch.verdict(bad)[:2] == ("rejected", "quality check failed: 1 frame(s) flagged [3]")
    assert batch.verdict(bad, reject_flagged=False) == ("done", None, "failed")
    assert batch.verdict({}) == ("done", None, "not checked")
    risky = {"quality": {"ok": True, "score": 0.9, "flagged": [], "risk": 0.8}}
    assert batch.verdict(risky, max_risk=0.9) == ("done", None, "ok")
    assert batch.verdict(risky, max_risk=0.5) == ("rejected", "quality risk 0.800 above 0.5", "ok")
    assert batch.verdict(ok, max_risk=0.5)[:2] == ("rejected", "quality risk missing above 0.5")
    nan = {"quality": {"ok": True, "score": 0.9, "flagged": [], "risk": float("nan")}}
    assert batch.verdict(nan, max_risk=0.5)[0] == "rejected"
    # a report edited by hand: a value that is no number counts as missing, no exception
    odd = {"quality": {"ok": True, "score": "high", "flagged": [], "risk": [1]}}
    assert batch.verdict(odd, min_quality_score=0.3)[:2] == ("rejected", "quality score missing below 0.3")
    assert batch.verdict(odd, max_risk=0.5)[:2] == ("rejected", "quality risk missing above 0.5")
    rows = [{"job_id": "a", "status": "done", "quality_risk": 0.2}, {"job_id": "b", "status": "done", "quality_risk": "x"},
            {"job_id": "c", "status": "skipped", "error": None, "quality_risk": 0.7},
            {"job_id": "d", "status": "rejected", "quality_risk": 0.9}]
    assert [r["job_id"] for r in batch.riskiest_jobs(rows)] == ["c", "a"]


def test_lookalike_column_reads_the_report_record():
    from md_classic.batch import _lookalike_column

    assert _lookalike_column({"mode": "auto", "lookalike_share": 0.47, "applied": True}) == "handled"
    assert _lookalike_column({"mode": "auto", "lookalike_share": 0.02, "applied": False}) == "not handled"
    assert _lookalike_column(None) is None


def test_summary_names_the_jobs_with_look_alike_parts(tmp_path):
    from md_classic.batch import COLUMNS, summary_lines

    def row(jid, status, lookalike, risk):
        return dict({c: None for c in COLUMNS}, job_id=jid, status=status, lookalike=lookalike, quality_risk=risk)

    rows = [row("a", "done", "handled", 0.4), row("b", "done", "not handled", 0.1),
            row("c", "rejected", "handled", 0.9), row("d", "failed", None, None)]
    lines = summary_lines(rows, str(tmp_path))
    assert lines[0].startswith("md-classic batch: 4 jobs: 2 done, 1 failed, 1 rejected, 0 skipped")
    assert "md-classic batch: 2 of 4 jobs had look-alike parts (column lookalike): a, c" in lines
    assert not any("look-alike" in x for x in summary_lines(rows[1:2], str(tmp_path)))
