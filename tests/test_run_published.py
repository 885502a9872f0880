"""run_published: the published (torch) optimiser on pose-fitting benchmark cases.

Tiny cases from benchmarks/pose_fitting.py's own builders (4 frames, 22x40 features, 16
channels): one rig (skin model, joints) and one NJF case. Skipped without torch.
"""
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch not installed (validation extra): "
                                            "pip install torch==2.13.0")

from md_classic.reference.compare import run_published  # noqa: E402

from helpers import load_benchmark  # noqa: E402

ITERS = 4
TINY = {"fs": (22, 40), "channels": 16, "L": 4}


@pytest.fixture(scope="module")
def pf():
    return load_benchmark("pose_fitting")


@pytest.mark.parametrize("name", ["humanoid_walk", "creature_bend"])
def test_run_published_on_a_tiny_case(pf, name):
    case = pf.CASES[name](0.02, **TINY)
    assert case is not None
    gv, gj = case["gt_vertices"], case["gt_joints"]
    seen = {}

    def evaluate(c, vertices, joints):
        seen.update(vertices=vertices, joints=joints)
        return pf.evaluate(c, vertices, joints)

    m = run_published(case, iters=ITERS, evaluate=evaluate, threads=1)
    assert m is not None
    V, J = seen["vertices"], seen["joints"]
    assert V.shape == gv.shape and np.all(np.isfinite(V))
    if name == "humanoid_walk":
        assert gj is not None and J is not None and J.shape == gj.shape and np.all(np.isfinite(J))
        assert {"MPJPE", "PA_MPJPE", "Accel", "PVE"} <= set(m)
    else:
        assert J is None and {"PVE", "PA_PVE", "Accel"} <= set(m)
    for k, v in m.items():
        assert np.isfinite(v), k
    assert m["evaluations"] == ITERS
    assert m["seconds"] > m["optimisation_seconds"] > 0  # set-up and final evaluation included
    # md_classic's exact objective and the torch objective (float32) at the same final params
    assert m["reference_loss"] > 0
    assert m["reference_loss"] == pytest.approx(m["torch_loss"], rel=1e-4)
    # Back in the input's coordinates and vertex order: after a few tiny Adam steps the
    # reference frame is still the input pose (the fitting frame is scaled and shifted, so a
    # missing or wrong inverse map would be off by a sizeable fraction of the mesh).
    extent = float(np.ptp(gv[0], axis=0).max())
    assert np.abs(V[0] - gv[0]).max() < 0.02 * extent
    if J is not None:
        assert np.abs(J[0] - gj[0]).max() < 0.02 * extent
    # same seed, no evaluator: the same vertices and joints come back
    again = run_published(case, iters=ITERS, threads=1)
    np.testing.assert_array_equal(again["vertices"], V)
    if J is not None:
        np.testing.assert_array_equal(again["joints"], J)


def test_run_published_without_vertex_correspondence(pf):
    case = pf.CASES["creature_bend"](0.02, **TINY)
    case["gt_vertices"] = case["gt_vertices"][:, :-1]  # not the fitted mesh's vertex count
    assert run_published(case, iters=ITERS, evaluate=pf.evaluate, threads=1) is None
