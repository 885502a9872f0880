"""Small generated scenes shared by the tests (no external data)."""
from __future__ import annotations

import numpy as np

from md_classic.core.camera import Camera
from md_classic.models.base import AnimationModel, ParamGroup


def load_benchmark(name: str):
    """The module ``benchmarks/<name>.py`` (benchmarks are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"{name}_bench", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def icosphere(subdivisions: int = 2, radius: float = 0.5):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def front_camera(size=(24, 32), dist=2.0, f_scale=1.2) -> Camera:
    """OpenCV camera at (0, 0, -dist) looking along +z at the origin."""
    H, W = size
    f = f_scale * min(H, W)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return Camera(K, np.eye(3), np.array([0.0, 0.0, dist]), (H, W))


class OffsetModel(AnimationModel):
    """Per-vertex offsets plus a translation: the simplest model with two parameter groups."""

    name = "offsets"

    def __init__(self, vertices, faces):
        self.rest_vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        n = self.rest_vertices.size
        self.p_init = np.zeros(n + 3)
        self.groups = [ParamGroup("offsets", 0, n, fidelity=True), ParamGroup("translation", n, n + 3)]

    def vertices(self, params):
        N = len(self.rest_vertices)
        return self.rest_vertices + params[:, :-3].reshape(-1, N, 3) + params[:, None, -3:]

    def vertices_vjp(self, params, g):
        return np.concatenate([g.reshape(len(g), -1), g.sum(axis=1)], axis=1)


def render_simple(reference, faces, vertices, camera):
    """The simple render path: ray-cast the rendered faces, interpolate, composite the background.

    Returns (image [h, w, A], FaceBuffer) for posed vertices [N, 3] at ``camera``'s resolution.
    """
    from md_classic.core.raycast import cast_face_buffer
    from md_classic.core.render import render_features

    sub = faces[reference.render_faces]
    buf = cast_face_buffer(vertices, sub, camera)
    img = render_features(reference.vertex_features, sub, buf.face_id, buf.bary.astype(np.float64),
                          reference.background)
    return img, buf


def tiny_njf_problem():
    """(case, NJFModel, ReferenceObjective) of a 4-frame 22x40 synthetic creature: the small
    NJF problem the torch tests share."""
    from md_classic.datasets.synthetic import make_case
    from md_classic.core.reproject import reproject_reference
    from md_classic.models.njf import NJFModel
    from md_classic.objectives import ReferenceObjective, unit_features

    case = make_case(n_frames=4, feature_size=(22, 40), n_channels=16, supersample=4,
                     mesh_resolution=(12, 16))
    L, A, h, w = case.features.shape
    model = NJFModel(case.vertices, case.faces)
    ref = reproject_reference(case.vertices, case.faces,
                              unit_features(case.features[0]).reshape(h, w, A), case.camera)
    return case, model, ReferenceObjective(model, case.camera.scaled((h, w)), case.features, ref)


def unwritable_dir(tmp_path):
    """A folder this process cannot create entries in (chmod, or /sys when running as root)."""
    import os
    from pathlib import Path

    import pytest

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        os.mkdir(ro / "probe")
    except OSError:
        return ro
    os.rmdir(ro / "probe")
    try:
        os.mkdir("/sys/md_classic_probe")
    except OSError:
        return Path("/sys")
    os.rmdir("/sys/md_classic_probe")
    pytest.skip("no unwritable folder available to this user (root, writable /sys)")


def interrupt_smooth_fit_after(monkeypatch, n_evaluations: int) -> None:
    """Ctrl-C inside the smooth L-BFGS: scipy's minimize, as md_classic.optim.optimize calls it,
    raises KeyboardInterrupt at the ``n_evaluations``-th objective evaluation of each solve."""
    import md_classic.optim.optimize as opt

    real = opt.minimize

    def interrupted(fun, x0, **kw):
        count = {"k": 0}

        def f(x):
            count["k"] += 1
            if count["k"] == n_evaluations:
                raise KeyboardInterrupt
            return fun(x)

        return real(f, x0, **kw)

    monkeypatch.setattr(opt, "minimize", interrupted)
