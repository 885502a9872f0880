"""The torch reproduction against transcriptions of the published code's semantics.

Each test writes down what ``lukasuz/MotionDreamer`` (``scripts/base_mesh.py``, ``*_mesh.py``,
``render.py``) and its NJF submodule (``source_njf/PoissonSystem.py``) do, in their own terms
(their parameter shapes, their loops), and checks md_classic.reference against it, so that a
misreading shared by md_classic and its torch twin cannot pass. Skipped without torch.
"""
import types

import igl
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch not installed (validation extra): "
                                            "pip install torch==2.13.0")

from md_classic.core.camera import camera_from_pytorch3d  # noqa: E402
from md_classic.core.losses import LossWeights  # noqa: E402
from md_classic.objectives import unit_features  # noqa: E402
from md_classic.reference.published import (published_layout, published_njf_mesh,  # noqa: E402
                                            tangent_projections)
from md_classic.reference.torch_objective import (TorchObjective, published_camera,  # noqa: E402
                                                  torch_reproject)
from md_classic.reference.torch_optimizer import fit_reference  # noqa: E402
from helpers import tiny_njf_problem  # noqa: E402

from test_body_models import model_arrays  # noqa: E402  (synthetic official-layout arrays)


# ----------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def tiny():
    case, model, obj = tiny_njf_problem()
    return case, model, obj


def _body_model(kind, J, parents, E=0, seed=0):
    """An LBS model from a synthetic file in the official layout (as tests/test_body_models.py)."""
    from md_classic.io.body_models import BodyModelData
    from md_classic.models.build import lbs_from_body_model

    a = model_arrays(N=40, J=J, S=10 + E, parents=parents, seed=seed)
    exprdirs = a["shapedirs"][:, :, 10:] if E else None
    data = BodyModelData(v_template=a["v_template"], faces=a["f"].astype(np.int64), weights=a["weights"],
                         parents=np.array(parents), J_regressor=a["J_regressor"],
                         shapedirs=a["shapedirs"][:, :, :10], exprdirs=exprdirs, posedirs=a["posedirs"],
                         kind=kind, joint_names=tuple(f"j{i}" for i in range(J)))
    return lbs_from_body_model(data)


SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
SMAL_PARENTS = (-1,) + tuple(range(34))
FLAME_PARENTS = (-1, 0, 1, 1, 1)


# ----------------------------------------------------------------------------- NJF start pose

def _published_gt_jacobians(V, F):
    """PoissonSystem.py: igl.grad rows dimension-major (d*M + f), converted to face-major
    (3f + d); jacobians_from_vertices: (grad @ V).view(-1, 3, 3).transpose(2, 3)."""
    G = igl.grad(V, F).toarray()
    M = F.shape[0]
    conv = np.empty_like(G)
    for f in range(M):
        for d in range(3):
            conv[3 * f + d] = G[d * M + f]
    return torch.tensor(conv @ V).view(-1, 3, 3).transpose(1, 2).numpy()


def test_njf_start_jacobians_are_the_rest_gradients(tiny):
    case, model, _ = tiny
    lay = published_layout(model)
    J0 = lay.q_init[:9 * model.faces.shape[0]].reshape(-1, 3, 3)
    ref = _published_gt_jacobians(model.rest_vertices, model.faces)
    assert np.abs(J0 - ref).max() < 1e-12
    assert np.abs(J0 - tangent_projections(model.rest_vertices, model.faces)).max() < 1e-12
    assert np.all(np.linalg.matrix_rank(J0, tol=1e-9) == 2)  # I - n n^T, not the identity
    # the same vertices as identity Jacobians (the Poisson solve drops the normal part) ...
    V_pub = model.vertices(lay.to_model(lay.q_init[None]))[0]
    assert np.abs(V_pub - model.rest_vertices).max() < 1e-10
    # ... but the Jacobian regulariser charges it: (mean (nn^T)^2 + mean |nn^T|) / 2 > 0
    dj = J0.reshape(-1, 9) - np.eye(3).reshape(9)
    assert 0.5 * ((dj ** 2).mean() + np.abs(dj).mean()) / 2 > 0.01


def test_njf_objective_starts_from_the_tangent_jacobians(tiny):
    _, model, obj = tiny
    pub = TorchObjective.from_objective(obj)
    cor = TorchObjective.from_objective(obj, p_init="identity")
    np.testing.assert_allclose(pub.q_start, published_layout(model).q_init)
    np.testing.assert_allclose(cor.q_start, model.p_init)
    L = obj.n_frames
    vp, tp = pub.value(np.tile(pub.p_start, (L, 1)))
    vc, tc = cor.value(np.tile(cor.p_start, (L, 1)))
    assert tc["jacobian"] == 0.0 and tp["jacobian"] > 0.01
    assert abs(tp["render"] - tc["render"]) < 1e-9  # same vertices


# ----------------------------------------------------------------------------- MLP slicing

def _published_slices(zero_pose, req_grads, L):
    """fit_pose's implicit_override loop: which MLP output feeds each value of each group.

    Returns the list of per-group [L, *shape] tensors of output column numbers."""
    num_params = sum(p.numel() for p in zero_pose)
    param_pred = torch.arange(num_params, dtype=torch.float64).repeat(L, 1)  # value = column
    out, _cum = [], 0
    for param, req_grad in zip(zero_pose, req_grads):
        param = param.repeat(L, *[1] * (param.ndim - 1))
        if req_grad:
            out.append(param_pred[:, _cum:_cum + param.shape[1:].numel()].view(L, *param.shape[1:]))
            _cum += param.shape[1]
        else:
            out.append(None)
    return out, num_params


@pytest.mark.parametrize("layout", ["published", "contiguous"])
def test_njf_mlp_slicing(tiny, layout):
    _, model, _ = tiny
    M = model.faces.shape[0]
    lay = published_layout(model)
    cols, outs, n_out = lay.mlp_columns(layout)
    zero = [torch.zeros(1, M, 3, 3), torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 3)]
    ref, n_ref = _published_slices(zero, [True] * 4, 2)
    assert n_out == n_ref == 9 * M + 9
    got = np.full(lay.n_params, -1)
    got[cols] = outs
    want = np.concatenate([r[0].reshape(-1).numpy() for r in ref]).astype(int)
    if layout == "published":
        assert np.array_equal(got, want)
        assert got[9 * M:9 * M + 3].tolist() == [M, M + 1, M + 2]  # rot reads Jacobian outputs
    else:
        assert np.array_equal(got, np.arange(9 * M + 9)) and not np.array_equal(got, want)


def test_flame_mlp_slicing_skips_frozen_eyes():
    model = _body_model("flame", 5, FLAME_PARENTS, E=12)
    lay = published_layout(model, "flame")
    sizes = [3, 3, 3, 10, 3, 3, 3]
    zero = [torch.zeros(1, s) for s in sizes]
    req = [True, True, True, True, True, False, False]
    ref, n_ref = _published_slices(zero, req, 1)
    cols, outs, n_out = lay.mlp_columns("published")
    assert n_out == n_ref == 28
    got = dict(zip(cols.tolist(), outs.tolist()))
    want = np.concatenate([r[0].numpy() for r in ref if r is not None]).astype(int)
    opt_cols = np.concatenate([np.arange(g.start, g.start + g.size) for g in lay.groups if g.optimised])
    assert [got[c] for c in opt_cols] == want.tolist()
    assert not any(c in got for c in range(lay.group("leye_pose").start, lay.n_params))


# ----------------------------------------------------------------------------- groups

def test_smpl_groups_scale_and_a_pose():
    model = _body_model("smpl", 24, SMPL_PARENTS)
    lay = published_layout(model, "smpl")
    assert [(g.name, g.size, g.optimised) for g in lay.groups] == [
        ("body_pose", 69, True), ("global_orient", 3, True), ("transl", 3, True), ("scale", 1, True)]
    # smpl_mesh.py: body_pose[0, 16*3+2] = 1.2, body_pose[0, 15*3+2] = -1.2; scale = [[1.]]
    bp = np.zeros(69)
    bp[16 * 3 + 2], bp[15 * 3 + 2] = 1.2, -1.2
    np.testing.assert_array_equal(lay.q_init[:69], bp)
    assert lay.q_init[-1] == 1.0 and not lay.q_init[69:75].any()
    # the A-pose rotates the shoulders (md_classic joints 16, 17) about z
    p = lay.to_model(lay.q_init[None])[0]
    o = p[model.group("body_pose").slice].reshape(23, 3)
    assert o[15].tolist() == [0, 0, -1.2] and o[16].tolist() == [0, 0, 1.2]
    # transl: 0.1 transl in native units = md_classic's 0.1 tr / scale
    q = lay.q_init[None].copy()
    q[0, 72] = 0.3
    V = model.vertices(lay.to_model(q))[0] - model.vertices(lay.to_model(lay.q_init[None]))[0]
    np.testing.assert_allclose(model.to_asset_units(V + model.offset), 0.03 * np.array([1, 0, 0])[None]
                               + 0 * V, atol=1e-12)
    np.testing.assert_allclose(lay.from_model(lay.to_model(q)), q, atol=1e-12)


def test_smal_groups():
    model = _body_model("smal", 35, SMAL_PARENTS)
    lay = published_layout(model, "smal")
    assert [(g.name, g.size, g.optimised) for g in lay.groups] == [("theta", 105, True), ("trans", 3, True)]
    q = np.zeros((1, lay.n_params))
    q[0, :3] = [0.1, 0.2, 0.3]  # theta's first joint is the root
    q[0, 3:6] = [0.4, 0.5, 0.6]
    p = lay.to_model(q)[0]
    assert p[model.group("global_orient").slice].tolist() == [0.1, 0.2, 0.3]
    assert p[model.group("body_pose").slice][:3].tolist() == [0.4, 0.5, 0.6]


def test_flame_groups_eyes_frozen():
    model = _body_model("flame", 5, FLAME_PARENTS, E=12)
    lay = published_layout(model, "flame")
    assert [(g.name, g.size, g.optimised) for g in lay.groups] == [
        ("global_orient", 3, True), ("neck_pose", 3, True), ("transl", 3, True), ("expression", 10, True),
        ("jaw_pose", 3, True), ("leye_pose", 3, False), ("reye_pose", 3, False)]
    p = lay.to_model(np.arange(lay.n_params, dtype=float)[None] + 1)[0]
    ex = p[model.group("expression").slice]
    assert ex[:10].tolist() == list(range(10, 20)) and not ex[10:].any()  # only 10 coefficients


def _published_regularisers(params, req_grads, njf, w):
    """fit_pose's temporal smoothness and fidelity (weights w = [render, smooth, fid, depth, jac])."""
    num_optim_params = len([r for r in req_grads if r])
    smooth = 0
    for i in range(len(params)):
        if not req_grads[i]:
            continue
        smooth += (params[i][1:] - params[i][:-1]).abs().mean()
    smooth = w[1] * smooth / num_optim_params
    fid, jac = 0, 0
    if njf:
        diff = params[0] - torch.eye(3, 3, dtype=params[0].dtype)
        jac = w[4] * ((diff).pow(2).mean() + (diff).abs().mean()) / 2
    for i in range(len(params)):
        if not req_grads[i] or (njf and i == 0):
            continue
        fid += (params[i]).abs().mean()
    fid = w[2] * fid / (num_optim_params - 1)
    return float(smooth), float(fid), float(jac)


@pytest.mark.parametrize("kind", ["njf", "smpl", "smal", "flame"])
def test_regularisers_match_fit_pose(tiny, kind):
    if kind == "njf":
        model = tiny[1]
    else:
        model = {"smpl": lambda: _body_model("smpl", 24, SMPL_PARENTS),
                 "smal": lambda: _body_model("smal", 35, SMAL_PARENTS),
                 "flame": lambda: _body_model("flame", 5, FLAME_PARENTS, E=12)}[kind]()
    lay = published_layout(model, kind)
    rng = np.random.default_rng(5)
    L = 3
    q = torch.tensor(lay.q_init + 0.1 * rng.standard_normal((L, lay.n_params)))
    wts = LossWeights()
    fake = types.SimpleNamespace(weights=wts, layout=lay)
    got = TorchObjective._published_regularisers(fake, q)
    shapes = {"njf": lambda g: (L, -1, 3, 3) if g.jacobian else (L, g.size)}.get(kind, lambda g: (L, g.size))
    params = [q[:, g.slice].reshape(shapes(g)) for g in lay.groups]
    w = [wts.render, wts.smooth, wts.fidelity, wts.depth, wts.jacobian]
    smooth, fid, jac = _published_regularisers(params, [g.optimised for g in lay.groups], kind == "njf", w)
    assert abs(float(got["smooth"]) - smooth) < 1e-12 * max(smooth, 1)
    assert abs(float(got["fidelity"]) - fid) < 1e-12 * max(fid, 1)
    assert abs(float(got.get("jacobian", 0.0)) - jac) < 1e-12
    if kind == "smpl":  # |scale| ~ 1 is a third of the fidelity normaliser's sum
        assert float(got["fidelity"]) > wts.fidelity * 1.0 / 3 * 0.8


# ----------------------------------------------------------------------------- camera

def _published_T(dist, elev, azim, y_offset):
    """render.py sample_circular_cams: T = T + torch.tensor(y_offset)[None] (broadcast)."""
    _, T = __import__("md_classic.core.camera", fromlist=["x"]).look_at_view_transform(dist, elev, azim)
    return torch.tensor(T)[None] + torch.tensor(y_offset, dtype=torch.float64)[None]


@pytest.mark.parametrize("y_offset", [0.1, [0.0, 0.25, 0.0], [0.02, -0.1, 0.3]])
def test_camera_y_offset_broadcasts(y_offset):
    cam = published_camera(2.1, 20.0, 40.0, y_offset, (72, 128))
    T = _published_T(2.1, 20.0, 40.0, y_offset)[0].numpy()
    np.testing.assert_allclose(cam.t, np.diag([-1.0, -1.0, 1.0]) @ T, atol=1e-12)
    if np.ndim(y_offset):  # a list: md_classic's camera agrees
        ref = camera_from_pytorch3d(2.1, 20.0, 40.0, y_offset, (72, 128))
        for a, b in ((cam.K, ref.K), (cam.R, ref.R), (cam.t, ref.t)):
            np.testing.assert_allclose(a, b, atol=1e-12)
    else:  # a scalar moves all three components
        np.testing.assert_allclose(T - _published_T(2.1, 20.0, 40.0, [0, 0, 0])[0].numpy(), [0.1] * 3)


# ----------------------------------------------------------------------------- NJF mesh

def _published_init_njf(vertices, faces):
    """init_njf: open3d cluster_connected_triangles, prune_mesh of the largest, / max()."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    clusters, n_tri, _ = mesh.cluster_connected_triangles()
    if len(n_tri) <= 1:
        return vertices, faces
    keep = np.where(np.array(clusters) == np.argmax(n_tri))[0]
    v_map, new_v, new_f = [None] * len(vertices), [], []
    for fi in keep:
        for v in faces[fi]:
            if v_map[v] is None:
                v_map[v] = len(new_v)
                new_v.append(vertices[v])
        new_f.append([v_map[v] for v in faces[fi]])
    new_v = np.array(new_v)
    return new_v / new_v.max(), np.array(new_f)


def test_njf_mesh_preparation(tiny):
    case = tiny[0]
    V, F = np.asarray(case.vertices, np.float64), np.asarray(case.faces, np.int64)
    # two more components: a small far triangle pair and a single triangle
    extra_v = np.array([[2, 2, 2], [2.1, 2, 2], [2, 2.1, 2], [2.1, 2.1, 2], [-3, 0, 0], [-3, .1, 0], [-3, 0, .1]])
    V2 = np.concatenate([V - V.mean(0), extra_v])
    n = len(V)
    F2 = np.concatenate([F[: len(F) // 2], [[n, n + 1, n + 2], [n + 1, n + 3, n + 2], [n + 4, n + 5, n + 6]],
                         F[len(F) // 2:]])
    got_v, got_f = published_njf_mesh(V2, F2)
    ref_v, ref_f = _published_init_njf(V2, F2)
    assert np.array_equal(got_f, ref_f)
    np.testing.assert_allclose(got_v, ref_v, atol=1e-12)
    assert abs(got_v.max() - 1.0) < 1e-12
    same_v, same_f = published_njf_mesh(V, F)  # one component: untouched
    assert np.array_equal(same_v, V) and np.array_equal(same_f, F)


# ----------------------------------------------------------------------------- reprojection

def test_torch_reprojection_matches_md_classic(tiny):
    case, model, obj = tiny
    L, A, h, w = case.features.shape
    ref = obj.reference
    mine = torch_reproject(case.vertices, case.faces, unit_features(case.features[0]).reshape(h, w, A),
                           case.camera, (h, w))
    assert np.array_equal(mine.visible_vertices, ref.visible_vertices)
    assert np.array_equal(mine.render_faces, ref.render_faces)
    assert np.array_equal(mine.footprint, ref.footprint)
    assert np.abs(mine.vertex_features - ref.vertex_features).max() < 1e-5
    assert np.abs(mine.background - ref.background).max() < 1e-5
    tobj = TorchObjective.from_objective(obj)  # published: reprojects itself
    assert tobj.reprojected and tobj.reference is not obj.reference


# ----------------------------------------------------------------------------- optimiser

def test_result_is_one_step_before_the_last_update(tiny):
    from md_classic.reference.torch_optimizer import curriculum_schedule

    _, _, obj = tiny
    L = obj.n_frames
    assert np.array_equal(curriculum_schedule(L, 4)[:3], curriculum_schedule(L, 3))  # same windows
    tobj = TorchObjective.from_objective(obj, full_image=False)
    a = fit_reference(tobj, iters=4, seed=3)                     # published: forward of iter 3
    b = fit_reference(tobj, iters=3, seed=3, result="final")     # after the update of iter 2
    np.testing.assert_allclose(a.params, b.params, rtol=0, atol=1e-12)
    assert np.abs(a.final_params - a.params).max() > 0
    assert a.layout == "published" and a.published_params.shape == (obj.n_frames, tobj.layout.n_params)


def test_published_optimiser_shares_jacobian_outputs(tiny):
    """With the published layout the rotation moves with Jacobian entries it shares outputs with."""
    _, model, obj = tiny
    M = model.faces.shape[0]
    tobj = TorchObjective.from_objective(obj, full_image=False)
    r = fit_reference(tobj, iters=1, seed=0, result="final")
    q = r.published_params
    q0 = tobj.q_start
    d = q - q0  # 0.01 * MLP output per value
    # rotation value k reads output M + k, which also feeds Jacobian entry M + k
    np.testing.assert_allclose(d[:, 9 * M:9 * M + 3], d[:, M:M + 3], atol=1e-15)
    c = fit_reference(TorchObjective.from_objective(obj, full_image=False), iters=1, seed=0,
                      result="final", layout="contiguous").published_params - q0
    assert np.abs(c[:, 9 * M:9 * M + 3] - c[:, M:M + 3]).max() > 0


def test_fit_error_counts_all_faces(tiny):
    _, model, obj = tiny
    tobj = TorchObjective.from_objective(obj)
    L = obj.n_frames
    p = np.tile(tobj.p_start, (L, 1))
    got = tobj.fit_errors(p)
    # transcription: render ALL faces, mask = covered pixels, mean of 1 - cos over the mask
    from md_classic.core.raycast import cast_face_ids, ray_barycentrics

    V = model.vertices(p)
    hw = obj.h * obj.w
    for l in range(L):
        ids = cast_face_ids(V[l], model.faces, tobj.camera).ravel()
        pix = np.flatnonzero(ids >= 0)
        tri = model.faces[ids[pix]]
        lam = ray_barycentrics(obj.origin, obj.dirs[pix], V[l][tri])
        feat = np.einsum("fk,fka->fa", lam, tobj.reference.vertex_features[tri].astype(np.float64))
        tgt = tobj.targets[l].numpy()[pix]
        cos = (feat * tgt).sum(1) / np.maximum(np.linalg.norm(feat, axis=1), 1e-8) / np.maximum(
            np.linalg.norm(tgt, axis=1), 1e-8)
        assert abs(got[l] - (1 - cos).mean()) < 1e-6
        assert len(pix) < hw
    n_hidden = model.faces.shape[0] - len(tobj.render_faces)
    assert n_hidden > 0  # the case has faces that the fit does not render, and they count


def test_njf_gradient_operator_is_the_submodule_s(tiny):
    """NJFTorchPose builds its own operator; (G V) gives the published gt_jacobians."""
    from md_classic.reference.torch_objective import NJFTorchPose, njf_gradient_operator

    _, model, _ = tiny
    G = njf_gradient_operator(model.rest_vertices, model.faces)
    J = (G @ model.rest_vertices).reshape(-1, 3, 3).transpose(0, 2, 1)
    assert np.abs(J - _published_gt_jacobians(model.rest_vertices, model.faces)).max() < 1e-12
    pose = NJFTorchPose(model)
    q0 = published_layout(model).q_init
    V = pose(torch.tensor(q0[None])).numpy()[0]
    assert np.abs(V - model.rest_vertices).max() < 1e-10


# ----------------------------------------------------------------------------- agreement

def test_agreement_table_and_a_wrong_gradient_block(tiny):
    from md_classic.reference.agreement import agreement, format_agreement

    _, model, obj = tiny
    rng = np.random.default_rng(2)
    L = obj.n_frames
    p = np.tile(model.p_init, (L, 1)) + 0.01 * rng.standard_normal((L, model.n_params))
    rep = agreement(obj, {"start": np.tile(model.p_init, (L, 1)), "random": p})
    assert set(rep["worst"]) == {"render", "depth", "smooth", "fidelity", "jacobian"}
    assert max(rep["worst"].values()) < 1e-5
    notes = [r for r in rep["rows"] if "note" in r]
    assert all(r["point"] == "start" and r["term"] == "depth" for r in notes)
    assert "random" in format_agreement(rep)

    class Skewed:  # md_classic's objective with the rotation block of its gradient 0.1% off
        def __init__(self, inner):
            self.inner, self.model = inner, inner.model

        weights = property(lambda s: s.inner.weights, lambda s, w: setattr(s.inner, "weights", w))

        def cast(self, *a):
            return self.inner.cast(*a)

        def value_and_grad(self, params, **kw):
            v, g, t = self.inner.value_and_grad(params, **kw)
            if g is not None:
                g = g.copy()
                g[:, model.group("rotation").slice] *= 1.001
            return v, g, t

    bad = agreement(Skewed(obj), {"random": p}, TorchObjective.from_objective(obj, semantics="md_classic"))
    by = {(r["term"], r["group"]): r["rel_diff"] for r in bad["rows"]}
    assert by[("render", "rotation")] > 1e-5 and by[("render", "jacobians")] < 1e-6
