"""The temporal acceleration prior (md_classic.core.losses.acceleration_loss) and its use in the
correspondence objective."""
import numpy as np
import pytest

from md_classic.matching.correspond import UnitFrames, match_vertices
from md_classic.models.base import ParamGroup
from md_classic.models.njf import NJFModel
from md_classic.objectives import CorrespondenceObjective, unit_features
from md_classic.core.reproject import reproject_reference
from md_classic.datasets.synthetic import make_case
from md_classic.core.losses import acceleration_loss, acceleration_loss_vjp
from md_classic.testing import check_vjp

GROUPS = [ParamGroup("a", 0, 3), ParamGroup("b", 3, 7), ParamGroup("c", 7, 8, fidelity=False)]


@pytest.mark.parametrize("groups", [GROUPS, GROUPS[1:2]])
def test_acceleration_loss_vjp(groups):
    p = np.random.default_rng(0).standard_normal((6, 8))
    err = check_vjp(lambda x: np.array(acceleration_loss(x, groups, 0.7)),
                    lambda x, g: acceleration_loss_vjp(x, groups, 0.7, float(g)), [p])
    assert err < 1e-7


def test_acceleration_loss_values():
    t = np.arange(7, dtype=float)[:, None]
    linear = np.hstack([0.3 * t + 1.0] * 8)  # constant velocity: no acceleration
    assert acceleration_loss(linear, GROUPS, 1.0) == pytest.approx(0.0, abs=1e-24)
    assert np.allclose(acceleration_loss_vjp(linear, GROUPS, 1.0), 0.0)
    p = np.zeros((5, 8))
    p[2, 3:7] = 1.0  # a spike in group "b": second differences 1, -2, 1
    # group "b": second differences 1, -2, 1 in each of its 4 entries, mean square 6 / 3 = 2;
    # groups "a" and "c" contribute 0; averaged over the 3 groups
    assert acceleration_loss(p, GROUPS, 2.0) == pytest.approx(2.0 * 2.0 / 3)
    assert acceleration_loss(p, GROUPS[:1], 2.0) == 0.0  # group "a" did not move
    g = acceleration_loss_vjp(p, GROUPS[1:2], 1.0)
    assert np.all(g[:, :3] == 0) and np.all(g[:, 7:] == 0)  # only the selected group
    assert g[2, 3] > 0  # descending lowers the spike
    assert acceleration_loss(p[:2], GROUPS, 1.0) == 0.0  # fewer than 3 frames


@pytest.fixture(scope="module")
def small_case():
    return make_case(n_frames=4, feature_size=(22, 40), n_channels=16, noise=0.0,
                     mesh_resolution=(8, 12))


def test_correspondence_objective_with_acceleration_gradient(small_case):
    c = small_case
    L, A, h, w = c.features.shape
    ref = reproject_reference(c.vertices, c.faces, unit_features(c.features[0]).reshape(h, w, A), c.camera)
    cam = c.camera.scaled((h, w))
    m = match_vertices(c.vertices, ref.visible_vertices, cam, UnitFrames(c.features), 0)
    model = NJFModel(c.vertices, c.faces)
    base = CorrespondenceObjective(model, cam, m, robust="l2")
    obj = CorrespondenceObjective(model, cam, m, robust="l2", acceleration_weight=3.0,
                                  acceleration_groups=("rotation", "translation"))
    rng = np.random.default_rng(1)
    P = model.p_init[None] + 0.01 * rng.standard_normal((L, model.n_params))
    v0, g0, t0 = base.value_and_grad(P)
    v1, g1, t1 = obj.value_and_grad(P)
    sel = [g for g in model.groups if g.name in ("rotation", "translation")]
    assert sel and "acceleration" in t1 and "acceleration" not in t0
    assert t1["acceleration"] == pytest.approx(acceleration_loss(P, sel, 3.0))
    assert v1 == pytest.approx(v0 + t1["acceleration"])
    assert np.allclose(g1 - g0, acceleration_loss_vjp(P, sel, 3.0), rtol=1e-9, atol=1e-14)
    err = check_vjp(lambda x: np.array(obj.value_and_grad(x, grad=False)[0]),
                    lambda x, g: float(g) * obj.value_and_grad(x)[1], [P])
    assert err < 1e-5


def test_rig_acceleration_groups_exist_in_the_rig_model():
    # the default prior names LBS parameter groups; a renamed group would silently disable it
    from md_classic.config import RIG_ACCELERATION_GROUPS, RIG_ACCELERATION_WEIGHT
    from md_classic.datasets.synthetic_rigs import make_humanoid

    names = {g.name for g in make_humanoid().to_model().groups}
    assert RIG_ACCELERATION_WEIGHT > 0
    assert set(RIG_ACCELERATION_GROUPS) <= names and "translation" not in RIG_ACCELERATION_GROUPS
