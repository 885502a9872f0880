"""benchmarks/compare_fits.py: the paired summary, and one quick comparison end to end."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compare_fits  # noqa: E402


def _rec(case, a, b, seed=0, sa=1.0, sb=2.0):
    return {"case": case, "variant": "realistic", "seed": seed, "ratio_a": a, "ratio_b": b,
            "seconds_a": sa, "seconds_b": sb}


def test_summary_counts_and_geometric_mean():
    recs = [_rec("x", 0.5, 0.25), _rec("x", 0.4, 0.8, seed=1), _rec("y", 0.3, 0.3015), _rec("y", 0.2, 0.1)]
    s = compare_fits.summarise(recs)
    # ratios b/a: 0.5, 2, 1.005, 0.5 -> geometric mean (0.5 * 2 * 1.005 * 0.5) ** 0.25
    assert s["gmean_b_over_a"] == pytest.approx((0.5 * 2 * 1.005 * 0.5) ** 0.25)
    assert (s["b_wins"], s["a_wins"], s["ties"], s["n"]) == (2, 1, 1, 4)
    assert s["worst_b"]["seed"] == 1 and s["worst_b"]["case"] == "x"
    assert s["per_case"]["x"]["gmean_b_over_a"] == pytest.approx(1.0)
    assert s["per_case"]["y"]["n"] == 2
    assert s["time_b_over_a"] == pytest.approx(2.0)
    page = compare_fits.markdown(recs, s, ("A", "B"), ({}, {"lookalike": "off"}))
    assert "B better on 2, A better on 1, 1 within 1%" in page
    assert "Largest loss of B: x realistic seed 1 (0.400 -> 0.800)" in page


def test_summary_without_a_difference_names_no_extreme():
    recs = [_rec("x", 0.5, 0.5, sa=0, sb=0)]
    s = compare_fits.summarise(recs)
    assert s["gmean_b_over_a"] == pytest.approx(1.0) and s["ties"] == 1 and s["time_b_over_a"] is None
    page = compare_fits.markdown(recs, s, ("A", "B"), ({}, {}))
    assert "Largest loss of B: none. Largest gain of B: none." in page
    with pytest.raises(ValueError):
        compare_fits.summarise([])


def test_quick_comparison_writes_its_pages(tmp_path):
    # the procedural creature needs no data; quick size, one seed: two fits of ~1 s each
    s = compare_fits.main(["--b", json.dumps({"n_basis": 3}), "--labels", "default,basis3", "--cases",
                           "creature_bend", "--variants", "unique,realistic", "--seeds", "0", "--quick",
                           "--out-dir", str(tmp_path), "--name", "t"])
    data = json.loads((tmp_path / "compare_t.json").read_text())
    assert [(r["variant"], r["seed"]) for r in data["records"]] == [("unique", 0), ("realistic", 0)]
    assert all(0 < r["ratio_a"] < 2 and 0 < r["ratio_b"] < 2 for r in data["records"])
    logs = [math.log(r["ratio_b"] / r["ratio_a"]) for r in data["records"]]
    assert s["gmean_b_over_a"] == pytest.approx(math.exp(sum(logs) / 2))
    page = (tmp_path / "compare_t.md").read_text()
    assert "basis3" in page and "| creature_bend | realistic | 0 |" in page


def test_bad_arguments_exit_with_a_message():
    with pytest.raises(SystemExit, match="JSON"):
        compare_fits.main(["--b", "{not json"])
    with pytest.raises(SystemExit, match="unknown variant"):
        compare_fits.main(["--b", "{}", "--variants", "sideways"])


def test_interrupt_keeps_the_pairs_fitted_so_far(tmp_path, monkeypatch):
    calls = []

    def fake_ratio(case, kw):
        calls.append(kw)
        if len(calls) > 2:  # the second pair's first fit is interrupted
            raise KeyboardInterrupt
        return (0.5, 1.0) if not kw else (0.25, 2.0)

    monkeypatch.setattr(compare_fits, "fit_ratio", fake_ratio)
    monkeypatch.setattr(compare_fits.pf, "build_case", lambda *a, **k: {"fake": True})
    s = compare_fits.main(["--b", '{"n_basis": 3}', "--cases", "creature_bend", "--variants", "realistic",
                           "--seeds", "0,1", "--out-dir", str(tmp_path), "--name", "i"])
    assert s["n"] == 1 and s["gmean_b_over_a"] == pytest.approx(0.5)
    page = (tmp_path / "compare_i.md").read_text()
    assert "**Interrupted**" in page and "| creature_bend | realistic | 0 |" in page
    assert "| creature_bend | realistic | 1 |" not in page


def test_cases_without_data_are_skipped(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(compare_fits.pf, "build_case",
                        lambda name, *a, **k: None if name == "bunny_bend" else {"fake": True})
    monkeypatch.setattr(compare_fits, "fit_ratio", lambda case, kw: (0.4, 1.0))
    s = compare_fits.main(["--b", "{}", "--cases", "bunny_bend,creature_bend", "--seeds", "0,1",
                           "--out-dir", str(tmp_path)])
    assert s["n"] == 2 and set(s["per_case"]) == {"creature_bend"}
    assert capsys.readouterr().out.count("bunny_bend: skipped") == 1


def test_never_overwrites_a_file_it_did_not_write(tmp_path, monkeypatch):
    monkeypatch.setattr(compare_fits.pf, "build_case", lambda *a, **k: {"fake": True})
    monkeypatch.setattr(compare_fits, "fit_ratio", lambda case, kw: (0.4, 1.0))
    args = ["--b", "{}", "--cases", "creature_bend", "--seeds", "0", "--out-dir", str(tmp_path), "--name", "n"]
    compare_fits.main(args)
    compare_fits.main(args)  # its own files: rewritten
    for name in ("compare_n.md", "compare_n.json"):
        mine = tmp_path / name
        mine.write_text("a user's notes\n")
        with pytest.raises(SystemExit, match="not written by compare_fits"):
            compare_fits.main(args)
        assert mine.read_text() == "a user's notes\n"
        mine.unlink()
    (tmp_path / "compare_n.json").mkdir()  # not a file at all
    with pytest.raises(SystemExit, match="not written by compare_fits"):
        compare_fits.main(args)


@pytest.mark.parametrize("name", ["../escape", "a/b", "", "x.md"])
def test_name_cannot_leave_the_output_folder(tmp_path, name):
    with pytest.raises(SystemExit, match="--name"):
        compare_fits.main(["--b", "{}", "--out-dir", str(tmp_path), "--name", name])
    assert list(tmp_path.iterdir()) == []
