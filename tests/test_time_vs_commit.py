"""benchmarks/time_vs_commit.py hands a benchmark case to another checkout as files: its child
process, pointed at this checkout, must fit exactly what a direct fit() fits (the inputs
round-tripped through one .npz of arrays and paths: a rig's glTF and a camera, NJF arrays)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["humanoid_walk", "creature_bend"])
def test_the_child_fits_what_fit_fits(name, tmp_path):
    from md_classic.pipeline.fit import fit

    pf = load_benchmark("pose_fitting")
    tvc = load_benchmark("time_vs_commit")
    case = pf.CASES[name](0.02, **pf.QUICK)
    npz, out = tmp_path / "inputs.npz", tmp_path / "out.npz"
    tvc.save_inputs(case, str(npz))
    with np.load(npz, allow_pickle=False) as d:  # arrays and paths only: no object members
        assert all(d[k].dtype != object for k in d.files)
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "time_vs_commit.py"), "--child", str(ROOT),
                        str(npz), str(out)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1])["seconds"] > 0
    r = fit(case["mesh"], case["camera"], case["features"], model=case["model"], objective="correspondence",
            image_size=case.get("image_size"), progress=False)
    with np.load(out) as child:
        np.testing.assert_array_equal(child["vertices"], r.vertices)
        assert ("joints" in child.files) == (r.joints is not None)
