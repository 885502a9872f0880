"""Batch fitting on Dask distributed: ``md-classic batch MANIFEST --out DIR``.

A manifest lists jobs, each the inputs and options of one ``md-classic fit`` (the same flag
names, without ``--``; paths relative to the manifest). Every job runs the CLI's own fit path
(:func:`md_classic.cli.fit_and_save`: :func:`md_classic.fit` then ``FitResult.save``) in a Dask
worker and writes ``DIR/<job id>/`` exactly as ``fit --out DIR/<job id>`` does. The driver
collects one row per job into ``DIR/results.parquet`` and ``DIR/results.csv``.

Scheduling and the dashboard are Dask's: a :class:`distributed.LocalCluster` of single-threaded
worker processes (one BLAS thread each), or an existing cluster given by its scheduler address.
A job's worker dying (a crash, the OOM killer, ``kill -9``) makes the driver re-run the job once
a worker is free, at most ``retries`` more times, after which it is a ``failed`` row (the local
cluster lets Dask itself retry nothing; an existing cluster's ``allowed-failures`` applies first).

Resuming: each finished job leaves a record ``DIR/.md_classic_batch/jobs/<job id>.json`` holding
the hash of its inputs (file contents) and resolved options; a later run skips a job whose hash
matches a ``done`` or ``rejected`` record with its output folder present.

Dask and pyarrow are optional dependencies (``pip install 'md_classic[batch]'``), imported only
when a batch runs.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field

from .errors import InputError

STATUSES = ("done", "failed", "rejected", "skipped")
# Columns of results.parquet / results.csv, in order (see COLUMN_DOC).
COLUMNS = ("job_id", "line", "status", "error", "wall_s", "loss", "mean_fit_error", "quality",
           "quality_score", "quality_risk", "flagged_frames", "lookalike", "output", "inputs_hash")
COLUMN_DOC = {
    "job_id": "the job's id (its output folder's name)",
    "line": "the job's line in the manifest (1-based; CSV: the file line of the row)",
    "status": "done / failed / rejected (quality check failed, outputs written) / skipped (finished before)",
    "error": "failed: the one-line error; rejected: why",
    "wall_s": "seconds the fit and save took in the worker (skipped: those of the run that produced it)",
    "loss": "the fit's exact reference objective (report.json loss)",
    "mean_fit_error": "mean 1 - cos over frames (report.json mean_fit_error)",
    "quality": "ok / failed / not checked (report.json quality.ok)",
    "quality_score": "report.json quality.score (0..1, higher is better)",
    "quality_risk": "report.json quality.risk (0 is best: render error over the unmoved mesh's plus self-intersection)",
    "flagged_frames": "how many frames the quality signal flagged",
    "lookalike": "handled / not handled: whether distant parts looked alike and the look-alike handling ran "
                 "(report.json lookalike.applied; empty where the fit has no such record)",
    "output": "the job's output folder (absolute)",
    "inputs_hash": "sha256 of the input files' contents and the resolved options",
}
STATE_DIR = ".md_classic_batch"  # marks DIR as a batch folder; holds one record per finished job
RESERVED_IDS = {"results.csv", "results.parquet", STATE_DIR}
_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
# Options naming files, resolved against the manifest's folder. "view" holds (camera, features)
# pairs; "betas" is a file only when it ends in .npy (else comma-separated numbers).
PATH_OPTIONS = ("mesh", "camera", "features", "tracks")
BATCH_OWNED = ("out", "quiet", "progress")  # the batch sets these per job (flag names and dests)
# Tests only: "JOB_ID:MARKER[,JOB_ID:MARKER...]" makes the worker running JOB_ID exit at once
# (os._exit, as a crash or kill -9 would) while MARKER does not exist, after creating it: a worker
# that dies mid-job, once. An empty MARKER dies on every attempt.
TEST_EXIT_ENV = "MD_CLASSIC_BATCH_TEST_EXIT"


@dataclass
class Job:
    """One fit of a batch.

    id: output folder name under DIR; args: the parsed ``md-classic fit`` flags (paths absolute;
    ``out`` and ``quiet`` set by the batch); source: "manifest:line" for messages.
    """

    id: str
    args: argparse.Namespace
    line: int = 0
    source: str = ""
    files: dict = field(default_factory=dict)  # {option: absolute path} of every input file
    derived: bool = False  # the id was derived from the inputs (made unique on collisions)


# ----------------------------------------------------------------------------- manifest

def _fit_parser() -> argparse.ArgumentParser:
    """The ``md-classic fit`` sub-parser, with errors raised instead of exiting."""
    from .cli import build_parser

    top = build_parser()
    sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    fit = sub.choices["fit"]

    def error(message):
        raise ValueError(message)

    fit.error = error
    return fit


def _option_strings(parser) -> dict:
    """{name: argparse action} of the fit flags a manifest may set, by flag name ("no_preview"
    for ``--no-preview``) and by destination ("preview")."""
    out = {}
    for a in parser._actions:
        if a.dest in ("help", *BATCH_OWNED) or not a.option_strings:
            continue
        out.setdefault(a.dest, a)
        for o in a.option_strings:
            if o.startswith("--"):
                out[o[2:].replace("-", "_")] = a
    return out


def _truthy(value, key):
    if isinstance(value, bool):
        return value
    s = str(value).strip().lower()
    if s in ("1", "true", "yes", "y", "on"):
        return True
    if s in ("", "0", "false", "no", "n", "off"):
        return False
    raise ValueError(f"option {key!r} is a switch: expected true or false, got {value!r}")


def _argv(record: dict, actions: dict, from_csv: bool) -> list[str]:
    """The ``md-classic fit`` argument list of one manifest record (values as the flags take them)."""
    argv = []
    for key, value in record.items():
        dest = str(key).strip().lstrip("-").replace("-", "_")
        if dest == "id":
            continue
        if dest in BATCH_OWNED:
            raise ValueError(f"option {key!r} is set by the batch (each job writes DIR/<job id>)")
        if dest not in actions:
            raise ValueError(f"unknown option {key!r} (the flags of md-classic fit, without '--')")
        if value is None or (from_csv and value == ""):
            continue
        act = actions[dest]
        flag = act.option_strings[-1] if act.option_strings[-1].startswith("--") else act.option_strings[0]
        if act.nargs == 0:  # store_true switches
            if _truthy(value, key):
                argv.append(flag)
            continue
        if dest == "view":
            pairs = value
            if isinstance(value, str):  # CSV: "cam.json feats.npy; cam2.json feats2.npy"
                pairs = [p.split() for p in value.split(";") if p.strip()]
            elif pairs and isinstance(pairs[0], str):
                pairs = [pairs]
            for pair in pairs:
                if not isinstance(pair, (list, tuple)) or len(pair) != 2:
                    raise ValueError(f"option 'view' takes [camera, features] pairs, got {pair!r}")
                argv += [flag, str(pair[0]), str(pair[1])]
            continue
        if dest == "weights" and isinstance(value, dict):
            value = ",".join(f"{k}={v}" for k, v in value.items())
        if isinstance(value, (dict, list)):
            raise ValueError(f"option {key!r} takes one value, got {value!r}")
        argv += [flag, str(value).lower() if isinstance(value, bool) else str(value)]
    return argv


def _resolve(args: argparse.Namespace, base: str) -> dict:
    """Make the path options of ``args`` absolute (relative to ``base``) -> {name: path}."""
    files = {}

    def fix(p):
        return os.path.abspath(os.path.join(base, os.path.expanduser(p)))

    for name in PATH_OPTIONS:
        if getattr(args, name, None):
            setattr(args, name, fix(getattr(args, name)))
            files[name] = getattr(args, name)
    if getattr(args, "view", None):
        args.view = [[fix(c), fix(f)] for c, f in args.view]
        for i, (c, f) in enumerate(args.view):
            files[f"view{i}.camera"], files[f"view{i}.features"] = c, f
    betas = getattr(args, "betas", None)
    if isinstance(betas, str) and betas.endswith(".npy"):
        args.betas = fix(betas)
        files["betas"] = args.betas
    return files


def _derived_id(files: dict, base: str) -> str:
    """A job id from its features file: its path under the manifest folder, without extension."""
    p = files.get("features") or files.get("mesh") or "job"
    try:
        rel = os.path.relpath(p, base)
    except ValueError:
        rel = os.path.basename(p)
    if rel.startswith(".."):
        rel = os.path.basename(p)
    stem = os.path.splitext(rel)[0]
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", stem.replace(os.sep, "-")).strip("._-")[:100]
    return s if s and s not in RESERVED_IDS else f"job-{s}"


def make_job(record: dict, base: str, *, line: int = 0, source: str = "", parser=None,
             from_csv: bool = False) -> Job:
    """One manifest record -> a :class:`Job` (raises ValueError with the problem)."""
    if not isinstance(record, dict):
        raise ValueError(f"a job is an object of fit options, got {type(record).__name__}")
    parser = parser or _fit_parser()
    argv = _argv(record, _option_strings(parser), from_csv)
    args = parser.parse_args(argv + ["--out", "-", "--quiet"])
    files = _resolve(args, base)
    _resolved_options(args)  # the options' own checks (ranges, combinations), now
    jid = record.get("id")
    if jid is None or (from_csv and jid == ""):
        jid = _derived_id(files, base)
        derived = True
    else:
        jid = str(jid)
        derived = False
        if not _ID_RE.fullmatch(jid) or jid in RESERVED_IDS:
            raise ValueError(f"job id {jid!r} must be 1-128 of A-Z a-z 0-9 . _ - (not starting with . _ -) "
                             f"and not {', '.join(sorted(RESERVED_IDS))}")
    return Job(id=jid, args=args, line=line, source=source, files=files, derived=derived)


def read_manifest(path) -> list[Job]:
    """Read and validate a manifest (JSON lines, or CSV with a header row) -> [Job].

    Any problem raises one :class:`InputError` naming the manifest and the line.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "manifest not found" if not os.path.exists(path) else "manifest is not a file")
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            text = fh.read((64 << 20) + 1)
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read the manifest ({e})") from None
    if len(text) > 64 << 20:
        raise InputError(path, "manifest larger than 64 MB; split it")
    base = os.path.dirname(os.path.abspath(path))
    ext = os.path.splitext(path)[1].lower()
    is_csv = ext == ".csv" or (ext not in (".jsonl", ".ndjson", ".json") and not text.lstrip().startswith("{"))
    parser = _fit_parser()
    jobs = []
    if is_csv:
        reader = csv.DictReader(io.StringIO(text))
        try:
            header = reader.fieldnames
            if not header:
                raise InputError(path, "line 1: empty CSV manifest (expected a header row of fit options)")
            for row in reader:
                line = reader.line_num
                if None in row:
                    raise InputError(path, f"line {line}: more cells than header columns")
                if all((v or "").strip() == "" for v in row.values()):
                    continue
                row = {k.strip(): (v or "").strip() for k, v in row.items()}
                try:
                    jobs.append(make_job(row, base, line=line, source=f"{path}:{line}", parser=parser,
                                         from_csv=True))
                except ValueError as e:
                    raise InputError(path, f"line {line}: {e}") from None
        except csv.Error as e:
            raise InputError(path, f"line {reader.line_num}: bad CSV ({e})") from None
    else:
        for line, raw in enumerate(text.splitlines(), 1):
            if not raw.strip():
                continue
            try:
                record = json.loads(raw)
            except (json.JSONDecodeError, RecursionError) as e:
                raise InputError(path, f"line {line}: not a JSON object ({getattr(e, 'msg', e)})") from None
            try:
                jobs.append(make_job(record, base, line=line, source=f"{path}:{line}", parser=parser))
            except ValueError as e:
                raise InputError(path, f"line {line}: {e}") from None
    if not jobs:
        raise InputError(path, "no jobs in the manifest")
    try:
        _dedupe_ids(jobs)
    except ValueError as e:
        raise InputError(path, str(e)) from None
    return jobs


def _dedupe_ids(jobs: list[Job]) -> None:
    """Derived ids that collide get a suffix from the options; explicit duplicates are an error."""
    seen = {}
    counts = {}
    for j in jobs:
        counts[j.id] = counts.get(j.id, 0) + 1
    for j in jobs:
        if j.derived and counts[j.id] > 1:
            j.id = f"{j.id}-{hashlib.sha256(repr(sorted(vars(j.args).items())).encode()).hexdigest()[:8]}"
    for j in jobs:
        if j.id in seen:
            where = f"line {j.line}: " if j.line else ""
            raise ValueError(f"{where}job id {j.id!r} repeats line {seen[j.id]}'s "
                             f"(give each job a distinct \"id\")")
        seen[j.id] = j.line


def jobs_from_records(records, base_dir=None) -> list[Job]:
    """Python API: a list of dicts (fit options, paths relative to ``base_dir``, default the
    current folder) or :class:`Job` objects -> validated jobs."""
    base = os.path.abspath(base_dir or os.getcwd())
    parser = _fit_parser()
    jobs = []
    for i, r in enumerate(records):
        if isinstance(r, Job):
            jobs.append(r)
            continue
        try:
            jobs.append(make_job(r, base, line=i + 1, source=f"job {i}", parser=parser))
        except ValueError as e:
            raise InputError(None, f"job {i}: {e}") from None
    try:
        _dedupe_ids(jobs)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    return jobs


# ----------------------------------------------------------------------------- one job (worker side)

def _file_digest(path: str) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except OSError as e:  # the fit reports the file's problem itself
        return f"unreadable: {type(e).__name__}"
    return h.hexdigest()


def _resolved_options(args) -> dict:
    """The fit's resolved options (FitConfig with presets and defaults filled in) as a dict.

    Raises ValueError for an invalid option (InputError is one); warnings about options that
    do not apply are the fit's business, not the manifest's.
    """
    import dataclasses
    import warnings

    from .config import from_cli

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return dataclasses.asdict(from_cli(args))


def job_hash(job: Job) -> str:
    """sha256 over the input files' contents, the resolved fit options and the other fit flags
    (not the paths)."""
    from . import __version__

    flags = {k: v for k, v in sorted(vars(job.args).items())
             if k not in BATCH_OWNED and k not in PATH_OPTIONS and k not in ("view", "command")}
    if "betas" in job.files:
        flags.pop("betas", None)
    opts = {"config": _resolved_options(job.args), "flags": flags}
    record = {"md_classic": __version__, "options": opts,
              "files": {k: _file_digest(p) for k, p in sorted(job.files.items())}}
    return hashlib.sha256(json.dumps(record, sort_keys=True, default=repr).encode()).hexdigest()


def _write_json_atomic(path: str, obj) -> None:
    d = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=d)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1, default=str)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _record_path(out: str, job_id: str) -> str:
    return os.path.join(out, STATE_DIR, "jobs", f"{job_id}.json")


def _previous(out: str, job: Job, digest: str):
    """The finished row of a run with the same inputs and options, or None."""
    rec = _read_record(out, job.id)
    if (rec is None or rec.get("inputs_hash") != digest
            or rec.get("status") not in ("done", "rejected")
            or not os.path.isfile(os.path.join(out, job.id, "report.json"))):
        return None
    return rec


def _read_record(out: str, job_id: str):
    try:
        with open(_record_path(out, job_id), encoding="utf-8") as fh:
            rec = json.load(fh)
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _recorded_in_run(out: str, job_id: str, run_id: str):
    """The row a worker recorded for ``job_id`` during the run ``run_id``, or None."""
    rec = _read_record(out, job_id)
    if rec is None or rec.get("run_id") != run_id:
        return None
    return {c: rec.get(c) for c in COLUMNS}


def _number(x) -> float | None:
    """x as a float when it is a number (a report or record edited by hand may hold anything), else None."""
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def verdict(report: dict, reject_flagged: bool = True, min_quality_score: float | None = None,
            max_risk: float | None = None):
    """(status, reason or None, quality column) of a saved fit's report.

    ``rejected`` when the quality signal flagged frames (``reject_flagged``), its score is
    below ``min_quality_score`` or its risk above ``max_risk`` (a missing or NaN value fails
    the test); otherwise ``done``.
    """
    q = report.get("quality") or {}
    if not q:
        return "done", None, "not checked"
    column = "ok" if q.get("ok") else "failed"
    score, risk = (_number(q.get(k)) for k in ("score", "risk"))
    if reject_flagged and not q.get("ok"):
        flagged = q.get("flagged", [])
        return "rejected", f"quality check failed: {len(flagged)} frame(s) flagged {flagged[:12]}", column
    if min_quality_score is not None and (score is None or score < min_quality_score):
        shown = "missing" if score is None else f"{score:.3f}"
        return "rejected", f"quality score {shown} below {min_quality_score}", column
    if max_risk is not None and not (risk is not None and risk <= max_risk):  # NaN fails too
        shown = "missing" if risk is None else f"{risk:.3f}"
        return "rejected", f"quality risk {shown} above {max_risk}", column
    return "done", None, column


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


_malloc_fixed = False


def _malloc_for_numpy() -> None:
    """Undo Dask's default ``MALLOC_TRIM_THRESHOLD_=65536`` in this worker (glibc only).

    Setting that variable turns off glibc's adaptive mmap threshold: every numpy temporary above
    128 KB is then a fresh mmap, and memory given back at 64 KB is faulted in again. On a fit of a
    770-vertex creature it cost 50x the page faults, +60% CPU and 1.6x the wall time
    (benchmarks/batch.py, docs/batch.md). Fixed thresholds as large as the adaptive ones' ceiling
    restore the speed; the worker keeps at most 64 MB of freed heap.
    """
    global _malloc_fixed
    if _malloc_fixed:
        return
    _malloc_fixed = True
    value = os.environ.get("MALLOC_TRIM_THRESHOLD_", "")
    if not value.isdigit() or int(value) >= (32 << 20) or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc malloc.h
        libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)
        libc.mallopt(M_TRIM_THRESHOLD, 64 << 20)
    except (OSError, AttributeError):
        pass


def run_job(job: Job, out: str, reject_flagged: bool = True, min_quality_score: float | None = None,
            run_id: str = "", max_risk: float | None = None) -> dict:
    """Run one job in this process (what each Dask task does) -> its results-table row.

    Bad inputs and errors become a ``failed`` row; a result finished by an earlier run a
    ``skipped`` row. run_id: this batch run's token (Dask re-runs a finished task whose result
    died with its worker before the driver fetched it: that finds its own record, not a skip).
    """
    for entry in filter(None, os.environ.get(TEST_EXIT_ENV, "").split(",")):
        jid, _, marker = entry.partition(":")
        if jid == job.id and not (marker and os.path.exists(marker)):
            if marker:
                open(marker, "w").close()
            os._exit(70)
    out_dir = os.path.join(out, job.id)
    row = {c: None for c in COLUMNS}
    row.update(job_id=job.id, line=job.line, output=out_dir)
    digest = job_hash(job)
    row["inputs_hash"] = digest
    prev = _previous(out, job, digest)
    if prev is not None:
        row.update({k: prev.get(k) for k in COLUMNS if k not in ("job_id", "line", "output")})
        if not (run_id and prev.get("run_id") == run_id):
            # not fitted again; the error column says whether today's rule rejects it
            try:
                with open(os.path.join(out_dir, "report.json"), encoding="utf-8") as fh:
                    status, reason, _ = verdict(json.load(fh), reject_flagged, min_quality_score, max_risk)
            except (OSError, ValueError):
                status, reason = prev["status"], prev.get("error")
            row.update(status="skipped", error=f"rejected: {reason}" if status == "rejected" else None)
        return row
    args = argparse.Namespace(**vars(job.args))
    args.out = out_dir
    from .cli import fit_and_save

    _malloc_for_numpy()
    t0 = time.perf_counter()
    try:
        result = fit_and_save(args)[0]
    except InputError as e:
        row.update(status="failed", error=_one_line(e), wall_s=time.perf_counter() - t0)
        return row
    except Exception as e:  # one bad asset never stops the batch: a row with the error line
        row.update(status="failed", error=f"{type(e).__name__}: {_one_line(e)}",
                   wall_s=time.perf_counter() - t0)
        return row
    row["wall_s"] = time.perf_counter() - t0
    report = result.report()
    q = getattr(result, "quality", None) or report.get("quality") or {}
    report["quality"] = q
    row.update(loss=float(report["loss"]), mean_fit_error=float(report["mean_fit_error"]),
               quality_score=None if q.get("score") is None else float(q["score"]),
               quality_risk=None if q.get("risk") is None else float(q["risk"]),
               flagged_frames=len(q.get("flagged", [])) if q else None,
               lookalike=_lookalike_column(report.get("lookalike")))
    if result.interrupted:
        row.update(status="failed", error="the fit was interrupted (best result so far written)",
                   quality=("ok" if q.get("ok") else "failed") if q else "not checked")
        return row
    status, reason, column = verdict(report, reject_flagged, min_quality_score, max_risk)
    row.update(status=status, error=reason, quality=column)
    _write_json_atomic(_record_path(out, job.id), {**row, "run_id": run_id})
    return row


def _lookalike_column(record) -> str | None:
    """The ``lookalike`` column of a fit's report.json ``lookalike`` record."""
    if not isinstance(record, dict):
        return None
    return "handled" if record.get("applied") else "not handled"


# ----------------------------------------------------------------------------- the batch (driver side)

def _prepare_out(out: str) -> str:
    out = os.path.abspath(out)
    state = os.path.join(out, STATE_DIR)
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(out, "--out names a file; give a folder for the batch")
    if os.path.isdir(out) and os.listdir(out) and not os.path.isdir(state):
        raise InputError(out, f"exists and is not an md-classic batch folder (no {STATE_DIR}/ inside); "
                              "choose a new or empty folder")
    os.makedirs(os.path.join(state, "jobs"), exist_ok=True)
    return out


def write_table(rows: list[dict], out: str) -> tuple[str, str]:
    """Write ``results.parquet`` and ``results.csv`` in ``out`` atomically -> their paths."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"line": pa.int64(), "wall_s": pa.float64(), "loss": pa.float64(),
             "mean_fit_error": pa.float64(), "quality_score": pa.float64(), "quality_risk": pa.float64(),
             "flagged_frames": pa.int64()}
    schema = pa.schema([(c, types.get(c, pa.string())) for c in COLUMNS])
    table = pa.Table.from_pydict({c: [r.get(c) for r in rows] for c in COLUMNS}, schema=schema)
    paths = os.path.join(out, "results.parquet"), os.path.join(out, "results.csv")
    tmp = [os.path.join(out, f".tmp-{os.getpid()}-{os.path.basename(p)}") for p in paths]
    try:
        pq.write_table(table, tmp[0])
        with open(tmp[1], "w", encoding="utf-8", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=COLUMNS)
            w.writeheader()
            for r in rows:
                w.writerow({c: "" if r.get(c) is None else r[c] for c in COLUMNS})
        for t, p in zip(tmp, paths):
            os.replace(t, p)
    finally:
        for t in tmp:
            if os.path.exists(t):
                os.unlink(t)
    return paths


def _import_dask():
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as e:
        raise InputError(None, f"md-classic batch needs Dask distributed and pyarrow ({e.name} is missing): "
                               "pip install 'md_classic[batch]'") from None


WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def local_cluster(n_workers: int | None = None, retries: int = 2, dashboard_address: str | None = "127.0.0.1:8787",
                  env: dict | None = None):
    """A LocalCluster on 127.0.0.1: ``n_workers`` (default one per core) single-threaded worker
    processes, one BLAS thread each. retries: kept for callers; the re-runs are :func:`run`'s.
    env: further environment variables of the workers (kept when a worker is restarted)."""
    import dask
    from distributed import LocalCluster

    n = int(n_workers or os.cpu_count() or 1)
    # BLAS reads these when it loads, before the worker runs anything: set them before the spawn.
    # Not Dask's MALLOC_TRIM_THRESHOLD_ (see _malloc_for_numpy): it made each fit 1.6x slower.
    pre = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **WORKER_ENV}
    pre.pop("MALLOC_TRIM_THRESHOLD_", None)
    # no failures allowed by Dask: run() re-runs a job whose worker died, ``retries`` times
    settings = {"distributed.scheduler.allowed-failures": 0,
                "distributed.nanny.pre-spawn-environ": pre,
                # the dashboard's profiler samples every worker's stack: every 100 ms, not 10 ms
                # (an idle worker's CPU use fell from 2.9% to 1.9% of a core without it)
                "distributed.worker.profile.interval": "100ms"}
    extra = {} if dashboard_address else {"scheduler_kwargs": {"dashboard": False}}
    # Dask lets this process's own values of pre-spawn-environ's variables win over the config
    # (a shell with OPENBLAS_NUM_THREADS=2 gave every worker two BLAS threads): the nannies read
    # them once, when created, so set them here for that moment and restore them after.
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        with dask.config.set(settings):
            return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                dashboard_address=dashboard_address or "127.0.0.1:0",
                                env={**WORKER_ENV, **(env or {})}, **extra)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _warm_up() -> None:
    """Import the fit's modules once per worker, so that no job's wall time includes them."""
    from . import cli  # noqa: F401
    from .pipeline import fit  # noqa: F401


def _sigint_plugin():
    """A worker plugin making local workers ignore SIGINT: Ctrl-C in the terminal reaches the
    whole process group, and the driver alone should handle it (cancel, write the table, close
    the cluster) rather than each fit stopping early and saving a partial best result."""
    from distributed import WorkerPlugin

    class IgnoreInterrupt(WorkerPlugin):
        def setup(self, worker):
            import signal
            import threading

            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreInterrupt()


def _dashboard(client) -> str:
    import importlib.util

    if importlib.util.find_spec("bokeh") is None:
        return "dashboard off (pip install bokeh)"
    return f"dashboard {client.dashboard_link}"


def _killed_row(job: Job, out: str, exc: BaseException) -> dict:
    row = {c: None for c in COLUMNS}
    name = type(exc).__name__
    msg = (f"its worker died on every attempt ({_one_line(exc)})" if name == "KilledWorker"
           else f"{name}: {_one_line(exc)}")
    row.update(job_id=job.id, line=job.line, status="failed", error=msg, output=os.path.join(out, job.id))
    return row


class _Tally:
    def __init__(self, total: int, enabled: bool):
        from .progress import Progress

        self.counts = dict.fromkeys(STATUSES, 0)
        self.bar = Progress(total, enabled=enabled)
        self.t0 = time.perf_counter()

    def add(self, status: str) -> None:
        self.counts[status] += 1
        n = sum(self.counts.values())
        ran = n - self.counts["skipped"]
        minutes = (time.perf_counter() - self.t0) / 60
        rate = f"{ran / minutes:.1f} jobs/min" if minutes > 0 and ran else "-- jobs/min"
        c = self.counts
        self.bar.update(n, stage=f"{n}/{self.bar.total} jobs: {c['done']} done, {c['failed']} failed, "
                                 f"{c['rejected']} rejected, {c['skipped']} skipped | {rate}",
                        force=n == self.bar.total)


def run(jobs, out, client=None, *, workers: int | None = None, scheduler: str | None = None,
        retries: int = 2, reject_flagged: bool = True, min_quality_score: float | None = None,
        max_risk: float | None = None, progress: bool = True, dashboard_address: str | None = "127.0.0.1:8787", base_dir=None,
        log=None) -> list[dict]:
    """Fit every job on Dask and write ``out/<job id>/`` plus ``out/results.{parquet,csv}``.

    jobs: a manifest path, or a list of dicts of ``md-classic fit`` options (paths relative to
    ``base_dir``, default the current folder; optional ``"id"``) or :class:`Job` objects;
    client: a :class:`distributed.Client` to use (else ``scheduler``'s address, else a new
    LocalCluster of ``workers`` processes); retries: re-runs of a job whose worker died (by the
    driver, once the cluster has a free worker; an existing cluster's own ``allowed-failures``
    applies before that); reject_flagged /
    min_quality_score / max_risk: the rejection rule (:func:`verdict`). Returns the rows in job order.
    Ctrl-C (KeyboardInterrupt) cancels the rest, writes the table of the finished jobs and re-raises.
    """
    log = log or sys.stderr
    # the rejection rule, before anything is read or written (NaN would reject every fit)
    if max_risk is not None and not (math.isfinite(max_risk) and max_risk >= 0):
        raise InputError(None, f"--max-risk must be a number >= 0, got {max_risk}")
    if min_quality_score is not None and not math.isfinite(min_quality_score):
        raise InputError(None, f"--min-quality-score must be a number, got {min_quality_score}")
    if isinstance(jobs, (str, os.PathLike)):
        jobs = read_manifest(jobs)
    else:
        jobs = jobs_from_records(list(jobs), base_dir)
    if not jobs:
        raise InputError(None, "no jobs to run")
    _import_dask()
    out = _prepare_out(os.fspath(out))
    from distributed import Client, as_completed

    cluster = own_client = None
    try:
        if client is None:
            if scheduler:
                try:
                    client = own_client = Client(scheduler, timeout="30s")
                except (OSError, TimeoutError, ValueError) as e:
                    raise InputError(None, f"cannot reach the Dask scheduler {scheduler} ({_one_line(e)})") from None
            else:
                cluster = local_cluster(workers, retries, dashboard_address)
                client = own_client = Client(cluster)
                client.register_plugin(_sigint_plugin(), name="md-classic-ignore-sigint")
                print(f"md-classic batch: local Dask cluster of {len(cluster.workers)} workers, "
                      f"{_dashboard(client)}", file=log)
        client.run(_warm_up)
        run_id = os.urandom(8).hex()
        rows = {}
        tally = _Tally(len(jobs), progress)
        by_key, futures, in_flight, attempts, retry_queue = {}, [], set(), {}, []
        pending = iter(jobs)
        done = as_completed()

        def submit_next() -> bool:
            j = retry_queue.pop(0) if retry_queue else next(pending, None)
            if j is None:
                return False
            n = attempts.get(j.id, 0)
            attempts[j.id] = n + 1
            f = client.submit(run_job, j, out, reject_flagged, min_quality_score, run_id, max_risk, pure=False,
                              key=("md-classic-job", run_id, j.id, n))
            by_key[f.key] = j
            futures.append(f)
            in_flight.add(f.key)
            done.add(f)
            return True

        def fill() -> None:
            # As many jobs in flight as the cluster has live threads (asked again each time):
            # a worker then holds only the job it runs, so when it dies only that job is hit.
            # The driver, not Dask, re-runs a job whose worker died (the local cluster allows
            # no failures): Dask's own retry would put it at once on the surviving worker beside
            # the job running there, and a second death would then count against both.
            slots = max(1, sum(client.nthreads().values()))
            while len(in_flight) < slots and submit_next():
                pass

        try:
            fill()
            for f in done:
                j = by_key[f.key]
                in_flight.discard(f.key)
                try:
                    row = f.result()
                except Exception as e:  # KilledWorker (its worker died), or a lost connection
                    if type(e).__name__ == "KilledWorker" and attempts[j.id] <= retries:
                        retry_queue.append(j)
                        f.release()
                        fill()
                        continue
                    row = _killed_row(j, out, e)
                rows[j.id] = row
                tally.add(row["status"])
                f.release()
                fill()
        except KeyboardInterrupt:
            client.cancel(futures)
            for j in jobs:  # finished and recorded while the driver was not looking
                if j.id not in rows:
                    rec = _recorded_in_run(out, j.id, run_id)
                    if rec is not None:
                        rows[j.id] = rec
            ordered = [rows[j.id] for j in jobs if j.id in rows]
            write_table(ordered, out)
            tally.bar.close()
            import logging

            # the cancelled tasks' workers are closed (killed if still busy): expected, not news
            for name in ("distributed", "distributed.nanny", "distributed.worker"):
                logging.getLogger(name).setLevel(logging.ERROR)
            print(f"md-classic batch: interrupted; {len(ordered)} of {len(jobs)} jobs finished, "
                  f"table in {os.path.join(out, 'results.csv')}", file=log)
            raise
        tally.bar.close()
        ordered = [rows[j.id] for j in jobs]
        write_table(ordered, out)
        return ordered
    finally:
        if own_client is not None:
            own_client.close()
        if cluster is not None:
            cluster.close()


# ----------------------------------------------------------------------------- CLI

def add_batch_arguments(p: argparse.ArgumentParser) -> None:
    """The ``md-classic batch`` flags."""
    p.add_argument("manifest", help="jobs: JSON lines or CSV; each job the options of md-classic fit "
                                    "(mesh, camera, features, ...; paths relative to the manifest; optional id)")
    p.add_argument("--out", required=True, help="batch folder: DIR/<job id>/ per job, results.parquet, results.csv")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None,
                   help="local cluster: worker processes (default one per core, one BLAS thread each)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="submit to an existing Dask cluster, e.g. tcp://host:8786 (workers must see the "
                        "same paths and have md_classic installed)")
    p.add_argument("--retries", type=int, default=2,
                   help="local cluster: re-runs of a job whose worker died (crash, OOM kill) before it is "
                        "failed (default 2)")
    p.add_argument("--min-quality-score", type=float, default=None, metavar="S",
                   help="also reject fits whose quality score (0..1) is below S (default: off)")
    p.add_argument("--max-risk", type=float, default=None, metavar="R",
                   help="also reject fits whose quality risk is above R (0 is best; 1: the fit renders the "
                        "video no better than the unmoved mesh; default: off)")
    p.add_argument("--keep-flagged", action="store_true",
                   help="do not reject fits whose quality check flagged frames (default: rejected)")
    p.add_argument("--dashboard-address", default="127.0.0.1:8787",
                   help="local cluster's dashboard (default 127.0.0.1:8787; needs bokeh)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run_batch)


def summary_lines(rows: list[dict], out: str) -> list[str]:
    """The batch's closing lines on stdout: the status counts, the jobs whose features had
    look-alike parts (the fits most worth a look for swapped limbs) and the riskiest jobs."""
    c = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    lines = [f"md-classic batch: {len(rows)} jobs: {c['done']} done, {c['failed']} failed, "
             f"{c['rejected']} rejected, {c['skipped']} skipped -> {os.path.join(os.path.abspath(out), 'results.csv')}"]
    handled = [r["job_id"] for r in rows if r.get("lookalike") == "handled"]
    if handled:
        shown = ", ".join(handled[:8]) + (", ..." if len(handled) > 8 else "")
        lines.append(f"md-classic batch: {len(handled)} of {len(rows)} jobs had look-alike parts "
                     f"(column lookalike): {shown}")
    riskiest = riskiest_jobs(rows)
    if riskiest:
        lines.append("md-classic batch: highest quality risk (review first): "
                     + ", ".join(f"{r['job_id']} {r['quality_risk']:.2f}" for r in riskiest))
    return lines


def run_batch(args) -> int:
    """``md-classic batch``: 0 when no job failed, 4 when some did, 130 on Ctrl-C (2: bad manifest)."""
    if args.workers is not None and args.workers < 1:
        raise InputError(None, f"--workers must be >= 1, got {args.workers}")
    if args.retries < 0:
        raise InputError(None, f"--retries must be >= 0, got {args.retries}")
    try:
        rows = run(args.manifest, args.out, workers=args.workers, scheduler=args.scheduler,
                   retries=args.retries, reject_flagged=not args.keep_flagged,
                   min_quality_score=args.min_quality_score, max_risk=args.max_risk, progress=not args.quiet,
                   dashboard_address=args.dashboard_address)
    except KeyboardInterrupt:
        from . import interrupt

        return interrupt.exit_code()
    for line in summary_lines(rows, args.out):
        print(line)
    for r in rows:
        if r["status"] == "failed":
            print(f"md-classic batch: {r['job_id']} failed: {r['error']}", file=sys.stderr)
    return 4 if any(r["status"] == "failed" for r in rows) else 0


def riskiest_jobs(rows: list[dict], n: int = 5) -> list[dict]:
    """The ``n`` rows with the highest finite ``quality_risk`` among the accepted jobs (done,
    or skipped and not rejected by today's rule), highest first: the fits to look at first."""
    kept = [r for r in rows if (r.get("status") == "done" or (r.get("status") == "skipped" and not r.get("error")))
            and _number(r.get("quality_risk")) is not None and math.isfinite(r["quality_risk"])]
    return sorted(kept, key=lambda r: -r["quality_risk"])[:n]
