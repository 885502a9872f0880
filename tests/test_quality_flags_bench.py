"""benchmarks/quality_flags.py: the rules it judges, its counting, and one quick run end to end."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import quality_flags as qf  # noqa: E402


def _frames(values, field="vanished_share"):
    return [{"frame": l, "lost_share": v, "vanished_share": v, "flags": []} for l, v in enumerate(values)]


def test_a_rule_flags_frames_that_rise_above_the_clips_median_and_never_the_reference():
    f = _frames([0.9, 0.0, 0.01, 0.05, 0.0, 0.02])
    assert qf.rule_flags(f, "vanished_share", 0.03) == [3]
    assert qf.rule_flags(f, "vanished_share", 0.06) == []
    assert qf.rule_flags(_frames([0.5]), "vanished_share", 0.03) == []


def test_faded_frames_are_the_dropout_variants():
    assert qf.faded_frames(16) == [5, 6, 7, 8, 9]


def test_judge_counts_found_dropouts_false_alarms_and_flagged_good_fits():
    quiet = [0.0] * 16
    faded = [0.0] * 16
    faded[6:9] = [0.1, 0.1, 0.1]
    alarm = [0.0] * 16
    alarm[12] = 0.1
    recs = [
        {"case": "a", "variant": "dropout", "noise": 0.02, "seed": 0, "ratio": 0.3,
         "frame_ratio": [0.0] + [0.2] * 15, "frames": _frames(faded)},   # found; its faded flags are no alarm
        {"case": "b", "variant": "dropout", "noise": 0.02, "seed": 0, "ratio": 0.3,
         "frame_ratio": [0.0] + [0.2] * 15, "frames": _frames(quiet)},   # missed
        {"case": "c", "variant": "realistic", "noise": 0.02, "seed": 0, "ratio": 0.2,
         "frame_ratio": [0.0] + [0.2] * 15, "frames": _frames(alarm)},   # a good fit flagged in a good frame
        {"case": "d", "variant": "realistic", "noise": 0.02, "seed": 0, "ratio": 0.8,
         "frame_ratio": [0.0] + [0.9] * 15, "frames": _frames(alarm)},   # a bad frame: flag, no alarm
    ]
    s = qf.judge(recs, well_fitted=0.4)["vanished"]
    assert (s["found"], s["dropout_fits"]) == (1, 2)
    assert s["false_alarms"] == 1 and s["alarm_fits"] == ["c realistic n0.02 s0: [12]"]
    assert (s["good_fits_flagged"], s["good_fits"]) == (1, 1)


def test_a_quick_run_writes_its_page_and_json(tmp_path):
    summary = qf.main(["--quick", "--cases", "humanoid_walk", "--variants", "dropout", "--noise", "0.02",
                       "--seeds", "0", "--out-dir", str(tmp_path)])
    assert summary["vanished"]["dropout_fits"] == 1
    page = (tmp_path / "quality_flags.md").read_text()
    assert page.startswith("# benchmarks/quality_flags.py") and "| `vanished` (default) |" in page
    data = json.loads((tmp_path / "quality_flags.json").read_text())
    assert len(data["records"]) == 1 and data["records"][0]["variant"] == "dropout"


def test_a_run_does_not_overwrite_a_file_it_did_not_write(tmp_path):
    import pytest

    theirs = tmp_path / "quality_flags.md"
    theirs.write_text("my notes\n")
    with pytest.raises(SystemExit, match="not written by quality_flags.py"):
        qf.main(["--quick", "--cases", "humanoid_walk", "--variants", "dropout", "--noise", "0.02",
                 "--seeds", "0", "--out-dir", str(tmp_path)])
    assert theirs.read_text() == "my notes\n"
    assert not (tmp_path / "quality_flags.json").exists()


def test_a_quick_run_never_writes_the_docs_page(tmp_path):
    import _report

    assert qf.output_dirs(str(tmp_path), quick=True) == (tmp_path, tmp_path)
    js, md = qf.output_dirs(None, quick=True)
    assert md == js and md != _report.DOCS_RESULTS
    assert qf.output_dirs(None, quick=False)[1] == _report.DOCS_RESULTS


def test_ctrl_c_judges_the_fits_so_far(tmp_path, monkeypatch):
    real, calls = qf.fit_record, []

    def fit_record(*a, **k):
        calls.append(a)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(qf, "fit_record", fit_record)
    summary = qf.main(["--quick", "--cases", "humanoid_walk", "--variants", "unique,dropout", "--noise", "0.02",
                       "--seeds", "0", "--out-dir", str(tmp_path)])
    assert summary["vanished"]["dropout_fits"] == 0  # the dropout fit never ran
    assert (tmp_path / "quality_flags.md").read_text().count("**Interrupted**: only the 1 fits") == 1
    assert len(json.loads((tmp_path / "quality_flags.json").read_text())["records"]) == 1
