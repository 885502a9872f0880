"""FLAME-style expression blend shapes on top of LBS: VJP and a FLAME-format file."""
import numpy as np

from md_classic.models.build import lbs_from_body_model
from md_classic.models.lbs import ExpressionLBSModel
from md_classic.testing import check_vjp


def _tiny(rng, E=4):
    N, J = 30, 3
    V = rng.standard_normal((N, 3))
    F = np.array([[i, i + 1, i + 2] for i in range(N - 2)])
    parents = np.array([-1, 0, 1])
    T0 = np.tile(np.eye(4), (J, 1, 1))
    T0[1:, :3, 3] = [0.0, 0.5, 0.0]
    B = np.tile(np.eye(4), (J, 1, 1))
    B[:, :3, 3] = -np.array([[0, 0, 0], [0, 0.5, 0], [0, 1.0, 0]])
    sj = rng.integers(0, J, (N, 2))
    sw = rng.dirichlet([1, 1], N)
    posedirs = 0.01 * rng.standard_normal((N, 3, 9 * (J - 1)))
    return ExpressionLBSModel(V, F, parents, T0, B, sj, sw, posedirs=posedirs,
                              exprdirs=0.1 * rng.standard_normal((N, 3, E)), scale=0.7, offset=(0.1, 0, 0))


def test_expression_model_vjp_and_layout():
    rng = np.random.default_rng(0)
    m = _tiny(rng)
    assert [g.name for g in m.groups] == ["body_pose", "global_orient", "translation", "expression"]
    p = 0.3 * rng.standard_normal((3, m.n_params))
    err = check_vjp(lambda x: m.vertices(x), lambda x, g: m.vertices_vjp(x, g), [p])
    assert err < 1e-5
    # expressions move vertices linearly, scaled by 5, before skinning
    q = np.zeros((1, m.n_params))
    q[0, m.group("expression").slice] = [1, 0, 0, 0]
    d = m.vertices(q)[0] - m.rest_vertices
    assert np.allclose(d, m.scale * 5.0 * m.exprdirs[:, :, 0], atol=1e-12)


def test_flame_file_gets_expression_group(tmp_path):
    from md_classic.io.body_models import load_body_model

    rng = np.random.default_rng(1)
    N, J = 40, 5
    V = rng.standard_normal((N, 3))
    F = np.array([[i, i + 1, i + 2] for i in range(N - 2)])
    W = rng.dirichlet(np.ones(J), N)
    kt = np.stack([[4294967295, 0, 1, 1, 1], np.arange(J)]).astype(np.int64)
    Jr = np.full((J, N), 1.0 / N)
    np.savez(tmp_path / "flame.npz", v_template=V, f=F, weights=W, kintree_table=kt, J_regressor=Jr,
             shapedirs=rng.standard_normal((N, 3, 310)) * 0.01, posedirs=np.zeros((N, 3, 36)))
    data = load_body_model(tmp_path / "flame.npz", "flame", flame_shape_components=300)
    m = lbs_from_body_model(data)
    assert isinstance(m, ExpressionLBSModel) and m.group("expression").size == 10
