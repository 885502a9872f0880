"""Pose-fitting benchmark: how much of a known motion each fitter recovers from perfect features.

Ground-truth motions (CesiumMan's walk clip, procedural rigs, procedural NJF bends) are rendered
as "perfect" feature videos (per-vertex feature field, 8x supersampled and average-pooled,
plus noise) and fitted from frame 0. Rows: the static first frame, (``--torch``) the published
optimiser re-implemented in torch (md_classic.reference.compare.run_published), md_classic on
the exact reference objective, the paper's RGB baseline (a rendered colour video fitted with an
MSE render loss by the same reference-objective driver) and md_classic's default fit (the
correspondence objective). Columns: MPJPE (rigs) or PVE (NJF) as a fraction of the static
baseline's, PA-MPJPE, PVE, Accel error, wall time.

    python benchmarks/pose_fitting.py [--cases a,b] [--noise 0.02,0.1] [--torch] [--quick]

``--quick``: smaller cases (8 frames, 44x80 features, 32 channels) for a smoke run; not the
README's numbers.

Prints a table and writes benchmarks/results/pose_fitting.json. One run, one machine (shared
and noisy): compare rows within a run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from md_classic.core.camera import Camera, camera_from_pytorch3d  # noqa: E402
from md_classic.core.metrics import accel_error, mpjpe, pa_mpjpe, pve  # noqa: E402
from md_classic.datasets.synthetic import (background_field, feature_field, realistic_video,  # noqa: E402
                                           render_feature_video)

DATA = Path(os.environ.get("MD_CLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def _camera_at(center, dist, size, elev=10.0, azim=30.0):
    c0 = camera_from_pytorch3d(dist, elev, azim, image_size=size)
    return Camera(c0.K, c0.R, c0.t - c0.R @ np.asarray(center), c0.image_size)


def _video(V, faces, rest, cam, fs, channels, noise, seed=0, realism=None, sym_rest=None, labels=None,
           dropout_visible=None):
    """The case's feature video; with ``realism`` (:class:`md_classic.datasets.synthetic.Realism`) mirror
    sharing across ``sym_rest``'s (default ``rest``'s) symmetry plane, drift and dropout (of a part
    among ``dropout_visible``'s vertices where given: a second view's video fades the first's part)."""
    bg = background_field(fs, channels, seed=seed + 1)
    base = feature_field(rest, channels, seed=seed)
    if realism is None or realism.unique or not (realism.share or realism.drift or realism.dropout):
        return render_feature_video(V, faces, base, cam, fs, supersample=8, noise=noise, background=bg, seed=seed)
    return realistic_video(V, faces, base, rest, cam, fs, realism, bg, noise=noise, seed=seed, labels=labels,
                           symmetry_vertices=sym_rest, dropout_visible=dropout_visible)


def _seen_first(realism, frames, faces, cam, fs):
    """[N] bool, the vertices the first camera sees in frame 0 where ``realism`` drops a part out
    (a second view fades the same part), else None."""
    if realism is None or not realism.dropout:
        return None
    from md_classic.datasets.synthetic import first_frame_visible

    return first_frame_visible(frames, faces, cam, fs)


_SCRATCH = None  # this process's scratch folder (tempfile.TemporaryDirectory), removed at exit


def _scratch_dir() -> str:
    """A new empty folder for one case's files (a rig's glb, the bunny's camera), inside one
    scratch folder per process that is removed when the process exits: a run builds up to ~100
    cases, and each used to leave its own temporary folder behind."""
    global _SCRATCH
    import tempfile

    if _SCRATCH is None:
        _SCRATCH = tempfile.TemporaryDirectory(prefix="md_classic_pose_fitting_")
    return tempfile.mkdtemp(dir=_SCRATCH.name)


def _v2f(realism):
    return 8 if realism is None else int(realism.video_to_feature)


def rgb_video(case, fs=None, noise=0.02, seed=0):
    """The paper's RGB baseline input: a smooth colour field in [0, 1], rendered, not normalised
    (at the case's feature size unless ``fs`` is given)."""
    fs = tuple(case["features"].shape[-2:]) if fs is None else fs
    V = case["gt_vertices"]
    colours = 0.5 + 0.5 * feature_field(V[0], 3, seed=seed + 11)
    bg = 0.5 + 0.5 * background_field(fs, 3, seed=seed + 12)
    cam = case["camera"]
    if isinstance(cam, (str, os.PathLike)):
        from md_classic.core.camera import load_camera

        cam, normalise = load_camera(cam, case.get("image_size"))
        if normalise:  # params.json: the video is of the normalised mesh
            from md_classic.io.mesh import normalize_like_reference

            _, s, o = normalize_like_reference(V[0])
            V = V * s + o
    return render_feature_video(V, case["faces"], colours, cam, fs, supersample=8, noise=noise,
                                background=bg, seed=seed, normalize=False)


SECOND_VIEW_AZIMUTH = 90.0  # --views: the second camera, this many degrees further around


def case_cesium_walk(noise, fs=(88, 160), channels=64, L=16, view2=False, realism=None):
    from md_classic.models.gltf_skin import load_gltf_skin, posed_at, sample_animation
    from md_classic.datasets.synthetic import apply_turn, limb_labels

    path = DATA / "cesium_man" / "CesiumMan.glb"
    if not path.exists():
        return None
    asset = load_gltf_skin(path)
    clip = asset.animations[0]
    times = np.linspace(clip.start, clip.end, L)
    model = asset.to_model()
    params = sample_animation(asset, 0, times)
    V = model.to_asset_units(model.vertices(params))
    J = model.joints(params)
    if realism is not None and realism.turn:
        V, J = apply_turn(V, J)
    centre = (V[0].min(0) + V[0].max(0)) / 2
    v2f = _v2f(realism)
    cam = _camera_at(centre, 2.6, (fs[0] * v2f, fs[1] * v2f))
    labels = limb_labels(asset.parents, asset.skin_joints, asset.skin_weights)
    # mirror vertices from the stored (symmetric) rest pose, not the clip's first frame
    case = {"mesh": posed_at(asset, 0, times[0]), "model": "skin", "camera": cam,
            "features": _video(V, model.faces, V[0], cam, fs, channels, noise, realism=realism,
                               sym_rest=asset.rest_vertices(), labels=labels),
            "gt_vertices": V, "gt_joints": J, "faces": model.faces, "mesh_file": (str(path), float(times[0]))}
    if view2:
        cam2 = _camera_at(centre, 2.6, (fs[0] * v2f, fs[1] * v2f), azim=30.0 + SECOND_VIEW_AZIMUTH)
        case["views"] = [(cam2, _video(V, model.faces, V[0], cam2, fs, channels, noise, realism=realism,
                                       sym_rest=asset.rest_vertices(), labels=labels,
                                       dropout_visible=_seen_first(realism, V, model.faces, cam, fs)))]
    return case


def case_rig(kind, motion):
    def build(noise, fs=(88, 160), channels=64, L=16, view2=False, realism=None):
        try:
            from md_classic.datasets.synthetic_rigs import make_rig_case
        except ImportError:
            return None
        c = make_rig_case(kind, motion, n_frames=L, feature_size=fs, n_channels=channels, noise=noise,
                          realism=realism)
        views = None
        if view2:  # the same motion and features from a camera further around
            az = {"humanoid": 30.0, "quadruped": 55.0}[kind] + SECOND_VIEW_AZIMUTH
            c2 = make_rig_case(kind, motion, n_frames=L, feature_size=fs, n_channels=channels, noise=noise,
                               azimuth_deg=az, realism=realism,
                               dropout_visible=_seen_first(realism, c.gt_vertices, c.model.faces, c.camera, fs))
            views = [(c2.camera, c2.features)]
        from md_classic.models.gltf_skin import load_gltf_skin
        from md_classic.datasets.synthetic_rigs import write_rig_glb

        glb = os.path.join(_scratch_dir(), "rig.glb")
        write_rig_glb(glb, c.rig)
        asset = load_gltf_skin(glb)
        # mesh_file: (glTF path, clip time to pose it at or None), for fitting with another checkout
        case = {"mesh": asset, "model": "skin", "camera": c.camera, "features": c.features,
                "gt_vertices": c.gt_vertices, "gt_joints": c.gt_joints, "faces": c.model.faces,
                "mesh_file": (glb, None)}
        if views:
            case["views"] = views
        return case
    return build


def case_creature_bend(noise, fs=(88, 160), channels=64, L=16, view2=False, realism=None):
    from md_classic.datasets.synthetic import make_case

    c = make_case(n_frames=L, feature_size=fs, n_channels=channels, noise=noise, realism=realism)
    return {"mesh": (c.vertices, c.faces), "model": "njf", "camera": c.camera, "features": c.features,
            "gt_vertices": c.gt_frames, "gt_joints": None, "faces": c.faces}


def case_tube_bend(noise, fs=(88, 160), channels=64, L=16, view2=False, realism=None):
    """A procedural tube (capped cylinder, 4.1k vertices) bending sideways and towards the
    camera, more with height, and twisting a little: a non-rigid NJF case with no rig."""
    import trimesh

    m = trimesh.creation.capsule(height=1.6, radius=0.22, count=(64, 64))
    V0 = np.asarray(m.vertices) @ np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).T  # axis along +y
    V0[:, 1] -= V0[:, 1].min()
    F = np.asarray(m.faces)
    y = V0[:, 1] / V0[:, 1].max()
    frames = []
    for a in 0.6 * np.sin(np.linspace(0, np.pi, L)):
        t, tw = a * y, 0.5 * a * y  # bend angle and twist grow along the tube
        xr = V0[:, 0] * np.cos(tw) - V0[:, 2] * np.sin(tw)
        zr = V0[:, 0] * np.sin(tw) + V0[:, 2] * np.cos(tw)
        r = V0[:, 1]
        frames.append(np.stack([xr * np.cos(t) - r * np.sin(t), xr * np.sin(t) + r * np.cos(t),
                                zr + 0.3 * a * r], 1))
    frames = np.stack(frames)
    if realism is not None and realism.turn:
        from md_classic.datasets.synthetic import apply_turn

        frames, _ = apply_turn(frames)
    centre = (V0.min(0) + V0.max(0)) / 2
    v2f = _v2f(realism)
    cam = _camera_at(centre, 4.0, (fs[0] * v2f, fs[1] * v2f))
    case = {"mesh": (V0, F), "model": "njf", "camera": cam,
            "features": _video(frames, F, V0, cam, fs, channels, noise, realism=realism),
            "gt_vertices": frames, "gt_joints": None, "faces": F}
    if view2:
        cam2 = _camera_at(centre, 4.0, (fs[0] * v2f, fs[1] * v2f), azim=30.0 + SECOND_VIEW_AZIMUTH)
        case["views"] = [(cam2, _video(frames, F, V0, cam2, fs, channels, noise, realism=realism,
                                       dropout_visible=_seen_first(realism, frames, F, cam, fs)))]
    return case


def case_bunny_bend(noise, fs=(88, 160), channels=64, L=16, view2=False, realism=None):
    from md_classic.core.camera import load_camera
    from md_classic.io.mesh import load_mesh, normalize_like_reference

    obj = DATA / "bunny" / "data.obj"
    if not obj.exists():
        return None
    V, F = load_mesh(obj)
    Vn, scale, offset = normalize_like_reference(V)
    v2f = _v2f(realism)
    cam, _ = load_camera(DATA / "bunny" / "params.json", image_size=(fs[0] * v2f, fs[1] * v2f))
    # bend the upper body sideways and towards the camera, more with height
    y = Vn[:, 1] - Vn[:, 1].min()
    frames = []
    for a in 0.35 * np.sin(np.linspace(0, np.pi, L)):
        t = a * y / y.max()
        x = Vn[:, 0] * np.cos(t) - y * np.sin(t)
        yy = Vn[:, 0] * np.sin(t) + y * np.cos(t) + Vn[:, 1].min()
        frames.append(np.stack([x, yy, Vn[:, 2] + 0.1 * a * y], 1))
    frames = np.stack(frames)
    if realism is not None and realism.turn:
        from md_classic.datasets.synthetic import apply_turn

        frames, _ = apply_turn(frames)
    feats = _video(frames, F, Vn, cam, fs, channels, noise, realism=realism)
    gt = (frames - offset) / scale  # back to the OBJ's units
    cam_path = os.path.join(_scratch_dir(), "params.json")
    with open(DATA / "bunny" / "params.json") as fh:
        params = json.load(fh)
    with open(cam_path, "w") as fh:
        json.dump(params, fh)
    return {"mesh": str(obj), "model": "njf", "camera": cam_path, "image_size": (fs[0] * v2f, fs[1] * v2f),
            "features": feats, "gt_vertices": gt, "gt_joints": None, "faces": F}


QUICK = {"fs": (44, 80), "channels": 32, "L": 8}  # --quick case size

CASES = {
    "cesium_walk": case_cesium_walk,
    "humanoid_walk": case_rig("humanoid", "walk"),
    "humanoid_jump": case_rig("humanoid", "jump"),
    "humanoid_wave": case_rig("humanoid", "wave"),
    "quadruped_walk": case_rig("quadruped", "walk"),
    "creature_bend": case_creature_bend,
    "tube_bend": case_tube_bend,
    "bunny_bend": case_bunny_bend,
}


def evaluate(case, vertices, joints):
    """Per-frame metrics -> {name: mean, name_std: std over frames} (frame 0 is the pinned one)."""
    gv, gj = case["gt_vertices"], case["gt_joints"]
    per = {"PVE": pve(vertices, gv)[1:]}
    if gj is not None and joints is not None:
        per.update(MPJPE=mpjpe(joints, gj)[1:], PA_MPJPE=pa_mpjpe(joints, gj)[1:], Accel=accel_error(joints, gj))
    else:
        per.update(PA_PVE=pa_mpjpe(vertices, gv)[1:], Accel=accel_error(vertices, gv))
    out = {}
    for k, v in per.items():
        out[k], out[k + "_std"] = float(np.mean(v)), float(np.std(v))
    return out


def static_metrics(case) -> dict:
    """:func:`evaluate` of the static first frame held for the whole clip (the ratios' baseline)."""
    L = len(case["gt_vertices"])
    static_v = np.repeat(case["gt_vertices"][:1], L, 0)
    static_j = None if case["gt_joints"] is None else np.repeat(case["gt_joints"][:1], L, 0)
    return evaluate(case, static_v, static_j)


def run_md(case, objective, rgb=None, **kw):
    from md_classic.pipeline.fit import fit

    t = time.perf_counter()
    if rgb is not None:
        kw["render_loss"] = "mse"
    r = fit(case["mesh"], case["camera"], case["features"] if rgb is None else rgb, model=case["model"],
            objective=objective, image_size=case.get("image_size"), progress=False, **kw)
    dt = time.perf_counter() - t
    if r.vertices.shape != case["gt_vertices"].shape:
        return None
    m = evaluate(case, r.vertices.astype(np.float64), None if r.joints is None else r.joints.astype(np.float64))
    m.update(seconds=dt, evaluations=r.n_evaluations, reference_loss=r.loss)
    q = r.extra.get("quality") or {}
    m.update(quality_score=q.get("score"), quality_risk=q.get("risk"), quality_flagged=q.get("flagged"),
             quality_reasons=sorted({f for fr in q.get("frames", []) for f in fr["flags"]}))
    return m


def perfect_tracks(case, supersample: int = 4) -> dict:
    """The tracks a perfect point tracker would give (``fit(tracks=...)``): every vertex's true
    projection in every frame, weight 1 where the camera sees it (a vertex of a face that some
    ray hits first, cast at ``supersample`` x the feature resolution), 0 where it is hidden."""
    from md_classic.core.camera import load_camera, project
    from md_classic.io.mesh import normalize_like_reference
    from md_classic.core.raycast import cast_face_ids, visibility_from_face_ids

    cam, F = case["camera"], np.asarray(case["faces"], np.int64)
    gt = case["gt_vertices"]
    if not isinstance(cam, Camera):  # a params.json camera looks at the normalised mesh
        cam, _ = load_camera(cam, image_size=case["image_size"])
        _, scale, offset = normalize_like_reference(gt[0])
        gt = scale * gt + offset
    L, A, h, w = case["features"].shape
    cast_cam = cam.scaled((supersample * h, supersample * w))
    uv = np.stack([project(v, cam)[0] for v in gt])
    weight = np.zeros(gt.shape[:2])
    for l, v in enumerate(gt):
        weight[l] = visibility_from_face_ids(cast_face_ids(v, F, cast_cam, "embreex"), F, len(v))[1]
    return {"vertices": np.arange(gt.shape[1]), "uv": uv, "weight": weight}


def run_torch(case, iters, threads=None):
    from md_classic.reference.compare import run_published

    return run_published(case, iters=iters, evaluate=evaluate, threads=threads)


# (row, README column): the table's column order
TABLE_ROWS = (("torch_published", "published optimiser (torch)"), ("md_reference", "reference objective"),
              ("rgb_mse", "RGB (MSE)"), ("md_per_face", "correspondence, per-face NJF"),
              ("md_default", "default (correspondence)"), ("md_match_pca", "default, PCA matching"),
              ("md_two_views", "default, two views"), ("md_perfect_tracks", "perfect 2-D tracks (bound)"))


def markdown_table(results) -> str:
    """README table: one line per (case, noise): the static baseline's error, each row's ratio over
    static ("—": not run), default / published (the default's ratio over the published
    optimiser's), the default's details and the times of the default and the published optimiser.
    Columns of rows that no case has are left out."""
    by = {}
    for r in results:
        by.setdefault((r["case"], r["noise"]), {})[r["row"]] = r
    present = {r["row"] for r in results}
    table_rows = [(name, label) for name, label in TABLE_ROWS if name in present or name == "md_default"]
    lines = ["| case | noise | static error | " + " | ".join(label for _, label in table_rows)
             + " | default / published | default: metric / PA / Accel (mean +- std) | time: default / published |",
             "|---|---|---|" + "---|" * len(table_rows) + "---|---|---|"]
    for (case, noise), rows in by.items():
        d = rows.get("md_default")
        if d is None:
            continue
        pa = "PA_MPJPE" if "PA_MPJPE" in d else "PA_PVE"
        key = d["metric"]

        def ratio(name):
            return f"{rows[name]['ratio']:.3f}" if rows.get(name) else "—"

        cells = [f"**{ratio(name)}**" if name == "md_default" else ratio(name) for name, _ in table_rows]
        t = rows.get("torch_published")
        vs = f"{d['ratio'] / t['ratio']:.2f}" if t and t["ratio"] > 0 else "—"
        st = rows.get("static")
        static = f"{key} {st[key]:.4f}" if st else "—"
        t_time = f"{t['seconds']:.1f} s" if t else "—"
        lines.append(f"| {case} | {noise} | {static} | " + " | ".join(cells) + f" | {vs} | "
                     f"{key} {d[key]:.4f}+-{d[key + '_std']:.4f} / {d[pa]:.4f}+-{d[pa + '_std']:.4f} / "
                     f"{d['Accel']:.4f}+-{d['Accel_std']:.4f} | {d['seconds']:.1f} s / {t_time} |")
    return "\n".join(lines)


VARIANTS = ("unique", "realistic", "coarse", "dropout", "turn")


def check_names(cases=(), variants=()) -> None:
    """Exit naming the first of ``cases`` not in CASES or of ``variants`` not in VARIANTS (the
    scripts that take --cases / --variants check them before fitting anything)."""
    for v in variants:
        if v not in VARIANTS:
            sys.exit(f"unknown variant {v!r} ({', '.join(VARIANTS)})")
    for c in cases:
        if c not in CASES:
            sys.exit(f"unknown case {c!r} ({', '.join(CASES)})")


def variant_realism(name: str, share: float, drift: float, seed: int = 0):
    """The :class:`md_classic.datasets.synthetic.Realism` of a benchmark variant: ``unique`` (the
    generator's unique features), ``realistic`` (mirror sharing ``share`` and drift ``drift``),
    and realistic plus ``coarse`` (features at 1/16 of the video resolution: half the feature
    size at the same video size), ``dropout`` (a limb fades out for a few frames) or ``turn``
    (the body turns 180 degrees over 3 frames mid-clip); ``seed``: the drift field's seed."""
    from md_classic.datasets.synthetic import Realism

    if name == "unique":
        return None
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r} ({', '.join(VARIANTS)})")
    return Realism(share=share, drift=drift, dropout=name == "dropout", turn=name == "turn",
                   video_to_feature=16 if name == "coarse" else 8, seed=int(seed))


def build_case(name: str, noise: float, variant: str = "unique", *, share: float = 1.0, drift: float = 0.3,
               seed: int = 0, quick: bool = False, channels: int = 64, views: bool = False):
    """The benchmark case ``name`` (a dict, see CASES) of a variant (``variant_realism``), at the
    full or the quick size; the coarse variant keeps the video size and halves the features.
    None when its data or module is not available."""
    size = dict(QUICK) if quick else {"channels": channels}
    realism = variant_realism(variant, share, drift, seed)
    if realism is not None and realism.video_to_feature == 16:  # same video, half the features
        fs0 = size.get("fs", (88, 160))
        size["fs"] = (fs0[0] // 2, fs0[1] // 2)
    return CASES[name](noise, view2=views, realism=realism, **size)


REALISM_ROWS = (("md_before", "default, --lookalike off"), ("md_default", "default"),
                ("md_ambiguity", "ambiguity candidates (opt-in)"),
                ("md_reference", "reference objective"), ("torch_published", "published (torch)"),
                ("md_two_views", "default, two views"))


def realism_table(results) -> str:
    """Markdown: one line per (case, variant other than unique), the unique-feature row's ratios
    (default / reference / published) beside the variant's, and the variant's default over the
    published optimiser's and over the reference objective's."""
    by = {}
    for r in results:
        by.setdefault((r["case"], r.get("variant", "unique")), {})[r["row"]] = r

    def ratio(rows, name):
        return f"{rows[name]['ratio']:.3f}" if rows and rows.get(name) else "—"

    present = {r["row"] for r in results}
    cols = [(n, lab) for n, lab in REALISM_ROWS if n in present or n == "md_default"]  # rows some case has
    labels = " | ".join(f"unique: {lab}" for _, lab in cols)
    vlabels = " | ".join(f"variant: {lab}" for _, lab in cols)
    lines = [f"| case | variant | {labels} | {vlabels} | variant default / published | variant default / reference "
             "| quality risk | time: " + " / ".join(lab for _, lab in cols) + " |",
             "|---|---|" + "---|" * (2 * len(cols)) + "---|---|---|---|"]
    cases = list(dict.fromkeys(c for c, _ in by))
    variants = [v for v in VARIANTS if v != "unique" and any(vv == v for _, vv in by)]
    if not variants:
        variants = ["unique"]
    for case in cases:
        u = by.get((case, "unique"))
        for v in variants:
            rows = by.get((case, v))
            if rows is None:
                continue
            d, t, ref = rows.get("md_default"), rows.get("torch_published"), rows.get("md_reference")
            vs_t = f"{d['ratio'] / t['ratio']:.2f}" if d and t and t["ratio"] > 0 else "—"
            vs_r = f"{d['ratio'] / ref['ratio']:.2f}" if d and ref and ref["ratio"] > 0 else "—"
            q = f"{d['quality_risk']:.2f}" if d and d.get("quality_risk") is not None else "—"
            times = " / ".join(f"{rows[n]['seconds']:.1f}" if rows.get(n) else "—" for n, _ in cols)
            lines.append(f"| {case} | {v} | " + " | ".join(ratio(u, n) for n, _ in cols) + " | "
                         + " | ".join(ratio(rows, n) for n, _ in cols)
                         + f" | {vs_t} | {vs_r} | {q} | {times} s |")
    return "\n".join(lines)


def _spearman(x, y) -> float:
    """Spearman rank correlation of two equal-length sequences (average ranks for ties)."""
    from scipy.stats import spearmanr

    if len(x) < 3:
        return float("nan")
    return float(spearmanr(x, y).correlation)


def quality_verdict(results) -> str:
    """How well the fits' quality risk (md_classic.matching.quality, no ground truth) ranks them by their
    true error: Spearman correlation between ``quality_risk`` and the MPJPE/PVE ratio over every
    fit row that has one (positive = riskier fits are worse), and which variants' fits were
    flagged."""
    # md_correspondence is md_default under its objective's name (the same fit): counted once
    rows = [r for r in results if r.get("quality_risk") is not None and np.isfinite(r.get("ratio", np.nan))
            and r["row"] != "md_correspondence"]
    if not rows:
        return "quality signal: no fit with a quality record"
    rho = _spearman([r["quality_risk"] for r in rows], [r["ratio"] for r in rows])
    rho_s = _spearman([-r["quality_score"] for r in rows], [r["ratio"] for r in rows])
    lines = [f"quality signal over {len(rows)} fits: Spearman(risk, error ratio) = {rho:+.2f} "
             f"(the match-only score of before issue 14: {rho_s:+.2f}); "
             + ("ranks fits usefully" if rho >= 0.5 else "weak ranking" if rho > 0.2 else "does not rank fits")]
    by_var = {}
    for r in rows:
        by_var.setdefault(r.get("variant", "unique"), []).append(r)
    for v, rs in by_var.items():
        flagged = sum(1 for r in rs if r.get("quality_flagged"))
        reasons = sorted({x for r in rs for x in r.get("quality_reasons", [])})
        lines.append(f"  {v}: {flagged}/{len(rs)} fits flagged" + (f" ({'; '.join(reasons)})" if reasons else ""))
    return "\n".join(lines)


def results_from_log(path) -> list[dict]:
    """The rows a (possibly stopped) run printed: [{case, noise, variant, row, metric, ratio,
    <metric>, seconds}] parsed from its terminal output (no quality records)."""
    import re

    pat = re.compile(r"^\s*(\S+) noise (\S+)\s+(\S+)\s+(\S+): (\S+)/static (\S+)\s+\S+ (\S+)\+-.*?(\S+) s$")
    out = []
    with open(path) as fh:
        for line in fh:
            m = pat.match(line.rstrip())
            if m:
                case, noise, variant, row, metric, ratio, val, sec = m.groups()
                out.append({"case": case, "noise": float(noise), "variant": variant, "row": row, "metric": metric,
                            "ratio": float(ratio), metric: float(val), "seconds": float(sec)})
    return out


def readme_table(results) -> str:
    """The README's table: per case, the realistic rows (mirror sharing + drift) first, then the
    unique-feature rows, for the default fit, the reference objective and the published
    optimiser (MPJPE or PVE over the static first frame's)."""
    by = {}
    for r in results:
        by.setdefault((r["case"], r.get("variant", "unique")), {})[r["row"]] = r["ratio"]
    rows = ("md_default", "md_reference", "torch_published")

    def cell(case, variant):
        got = by.get((case, variant), {})
        return " | ".join(f"{got[k]:.2f}" if k in got else "—" for k in rows)

    lines = ["| case | realistic: default | realistic: `--objective reference` | realistic: published (torch) "
             "| unique: default | unique: `--objective reference` | unique: published (torch) |",
             "|---|---|---|---|---|---|---|"]
    for case in dict.fromkeys(c for c, _ in by):
        lines.append(f"| {case} | {cell(case, 'realistic')} | {cell(case, 'unique')} |")
    return "\n".join(lines)


def _key(r):
    return r["case"], r["noise"], r.get("variant", "unique"), r["row"]


def write_realism_docs(results, stem: str, how: str, share: float, drift: float, verdict_rows=None,
                       json_too: bool = True) -> None:
    """docs/<stem>.{json,md}: the rows, their realistic-features table and the quality verdict
    (over ``verdict_rows``, default all), dated, with the commit and ``how`` (the command or
    commands behind the rows)."""
    import datetime

    import _report  # benchmarks/_report.py

    docs = Path(__file__).resolve().parents[1] / "docs"
    commit = _report.git_commit()  # before writing: the files written here are not the code measured
    if json_too:
        with open(docs / f"{stem}.json", "w") as fh:
            json.dump(results, fh, indent=2)
    with open(docs / f"{stem}.md", "w") as fh:
        fh.write(f"# Pose fitting on realistic features\n\n{datetime.date.today().isoformat()}, commit "
                 f"{commit}, {how}\n\nMPJPE (rigs) or PVE (NJF) over the static first frame's; unique = the "
                 f"generator's unique features; realistic = mirror sharing {share}, drift {drift}; coarse, "
                 f"dropout, turn = realistic plus that.\n\n{realism_table(results)}\n\n```\n"
                 f"{quality_verdict(results if verdict_rows is None else verdict_rows)}\n```\n")
    print(f"wrote {docs / stem}.md")


def merge_runs(paths, share: float, drift: float) -> list[dict]:
    """The rows of several results JSONs (later files replace earlier rows with the same key),
    printed as the realistic-features table and written to docs/realistic_features.{json,md}."""
    merged = {}
    for p in paths:
        with open(p) as fh:
            for r in json.load(fh):
                merged[_key(r)] = r
    results = list(merged.values())
    with open(paths[-1]) as fh:
        last = json.load(fh)  # the quality verdict: over the newest run's fits only (one code version)
    print(realism_table(results))
    print(quality_verdict(last))
    write_realism_docs(results, "realistic_features",
                       "rows merged by `python benchmarks/pose_fitting.py --merge " + ",".join(
                           os.path.basename(p) for p in paths) + "` from the runs' JSON files "
                       "(fit errors are deterministic; times come from different runs; the quality verdict "
                       f"is over the fits of the last file, {os.path.basename(paths[-1])})", share, drift,
                       verdict_rows=last)
    return results


def fit_case_rows(name: str, noise: float, variant: str, args, default_kw: dict, realism_mode: bool):
    """Every requested row (static, published, reference, default, ...) of one case: its result
    records (printed as they come), or None when the case's data or module is missing."""
    case = build_case(name, noise, variant, share=args.share, drift=args.drift, quick=args.quick,
                      channels=args.channels, views=args.views)
    if case is None:
        print(f"{name}: skipped (data or module not available)", flush=True)
        return None
    rows = {"static": dict(static_metrics(case), seconds=0.0)}
    want = set((args.rows or ("reference,default" if realism_mode else "reference,rgb,per_face,default")).split(","))
    if args.torch:  # the published optimiser (torch reference)
        rows["torch_published"] = run_torch(case, args.torch_iters, args.torch_threads)
    if "reference" in want:
        rows["md_reference"] = run_md(case, "reference")
    if "rgb" in want and not args.no_rgb:  # the RGB baseline: MSE on a rendered colour video
        rows["rgb_mse"] = run_md(case, "reference", rgb=rgb_video(case, noise=noise))
    if "per_face" in want and case["model"] == "njf":  # correspondence, free per-face Jacobians
        rows["md_per_face"] = run_md(case, "correspondence", njf_handles=0)
    if "default" in want:
        rows["md_correspondence"] = run_md(case, "correspondence", **default_kw)
        rows["md_default"] = rows["md_correspondence"]  # the default objective
    if args.ambiguity_row:
        rows["md_ambiguity"] = run_md(case, "correspondence", **{**default_kw, "ambiguity": args.ambiguity_row})
    if args.before_kw:
        rows["md_before"] = run_md(case, "correspondence", **json.loads(args.before_kw))
    if args.match_channels:
        rows["md_match_pca"] = run_md(case, "correspondence", match_channels=args.match_channels)
    if args.perfect_tracks:
        rows["md_perfect_tracks"] = run_md(case, "correspondence", tracks=perfect_tracks(case))
    if args.views and case.get("views"):
        rows["md_two_views"] = run_md(case, "correspondence", views=case["views"])
    key = "MPJPE" if case["gt_joints"] is not None else "PVE"
    base = rows["static"][key]
    out = []
    for rname, m in rows.items():
        if m is None:
            continue
        m["ratio"] = m[key] / base if base > 0 else float("nan")
        m = dict(m)
        out.append({"case": name, "noise": noise, "variant": variant, "row": rname, "metric": key,
                    "quick": bool(args.quick), **m})
        pa = "PA_MPJPE" if "PA_MPJPE" in m else "PA_PVE"
        print(f"{name:>15} noise {noise:<5} {variant:>9} {rname:>18}: {key}/static {m['ratio']:.3f}  "
              f"{key} {m[key]:.4f}+-{m[key + '_std']:.4f}  PA {m[pa]:.4f}+-{m[pa + '_std']:.4f}  "
              f"Accel {m['Accel']:.4f}+-{m['Accel_std']:.4f}  {m['seconds']:6.1f} s", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--noise", default="0.02,0.1")
    ap.add_argument("--torch", action="store_true", help="also run the published optimiser (torch)")
    ap.add_argument("--no-rgb", action="store_true", help="skip the RGB (MSE) baseline row")
    ap.add_argument("--torch-iters", type=int, default=1001, help="published optimiser iterations (default 1001)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch threads (default 1: fastest on a shared 2-core machine, as vs_torch.py)")
    ap.add_argument("--channels", type=int, default=64, help="feature channels of the cases (default 64)")
    ap.add_argument("--match-channels", type=int, default=None,
                    help="also run the default fit with this channel compression of the matching (row md_match_pca)")
    ap.add_argument("--views", action="store_true",
                    help="also fit with a second camera 90 degrees further around (row md_two_views; "
                         "CesiumMan, the rigs and the tube); its video has the same --variants (the same "
                         "sharing and drift, the same part dropped out, the same turn); with --variants the "
                         "docs page is docs/realistic_features_two_views.{json,md}")
    ap.add_argument("--perfect-tracks", action="store_true",
                    help="also fit the default objective to perfect 2-D tracks (true projections of every vertex "
                         "the camera sees; row md_perfect_tracks): what any single-view matching can reach")
    ap.add_argument("--quick", action="store_true",
                    help="smaller cases (8 frames, 44x80 features, 32 channels): a smoke run, not the README's numbers")
    ap.add_argument("--out", default=None, help="results JSON (default benchmarks/results/pose_fitting.json, "
                                                "pose_fitting_quick.json with --quick)")
    ap.add_argument("--markdown", default=None, help="print the README table of an existing results JSON")
    ap.add_argument("--from-log", default=None, help="print the realistic-features table of a run's terminal output")
    ap.add_argument("--rows", default=None,
                    help="only these rows: comma-separated of reference,rgb,per_face,default "
                         "(torch with --torch; static always)")
    ap.add_argument("--variants", default="unique",
                    help="feature variants, comma-separated of " + ",".join(VARIANTS) + " or 'all' "
                         "(default unique: the generator's unique features). Anything else also writes "
                         "docs/realistic_features.{json,md} (dated, with the commit) unless --out is given")
    ap.add_argument("--share", type=float, default=1.0, help="mirror sharing of the realistic variants (default 1)")
    ap.add_argument("--drift", type=float, default=0.3, help="feature drift of the realistic variants (default 0.3)")
    ap.add_argument("--default-kw", default=None,
                    help="extra keyword arguments of the default fit as JSON (e.g. '{\"match_search\": \"exact\"}')")
    ap.add_argument("--before-kw", default=None,
                    help="also run the default fit with these keyword arguments (JSON) as row md_before, e.g. "
                         "'{\"lookalike\": \"off\"}' for the fit without its look-alike handling")
    ap.add_argument("--ambiguity-row", default=None,
                    help="also run the default fit with fit(ambiguity=THIS) (candidates, tracked, parts) as row "
                         "md_ambiguity (md_classic.optim.ambiguity)")
    ap.add_argument("--readme-table", default=None, help="print the README's table of a realistic-features JSON")
    ap.add_argument("--merge", default=None,
                    help="comma-separated results JSONs of earlier runs (later ones replace the same case, noise, "
                         "variant and row): print their realistic-features table and the quality verdict, and "
                         "write docs/realistic_features.{json,md}")
    ap.add_argument("--update", action="store_true",
                    help="merge into the existing --out JSON, replacing the rows run now")
    args = ap.parse_args(argv)
    if args.from_log:
        res = results_from_log(args.from_log)
        print(realism_table(res))
        return res
    if args.readme_table:
        with open(args.readme_table) as fh:
            print(readme_table(json.load(fh)))
        return None
    if args.merge:
        return merge_runs(args.merge.split(","), args.share, args.drift)
    if args.markdown:
        with open(args.markdown) as fh:
            print(markdown_table(json.load(fh)))
        return None
    variants = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
    realism_mode = variants != ["unique"]
    docs_out = None
    if args.out is None and realism_mode:
        docs_out = Path(__file__).resolve().parents[1] / "docs" / (
            "realistic_features" + ("_two_views" if args.views else "") + ("_quick" if args.quick else ""))
        args.out = str(docs_out) + ".json"
    if args.out is None:
        args.out = str(Path(__file__).parent / "results" / ("pose_fitting_quick.json" if args.quick else "pose_fitting.json"))
    default_kw = json.loads(args.default_kw) if args.default_kw else {}
    if args.torch:
        try:
            import torch  # noqa: F401
        except ImportError:
            sys.exit("--torch needs torch: pip install torch==2.13.0 (or: pip install -e '.[torch]')")
    results = []
    for name, noise, variant in ((n, float(x), v) for n in args.cases.split(",")
                                 for x in args.noise.split(",") for v in variants):
        records = fit_case_rows(name, noise, variant, args, default_kw, realism_mode)
        if records is None:
            continue
        results.extend(records)
        partial = args.out + ".partial"  # the rows so far, kept if a long run is stopped
        os.makedirs(os.path.dirname(os.path.abspath(partial)), exist_ok=True)
        with open(partial, "w") as fh:
            json.dump(results, fh, indent=2)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    if args.update and os.path.exists(args.out):
        with open(args.out) as fh:
            old = json.load(fh)
        def key3(r):
            return r["case"], r["noise"], r.get("variant", "unique"), r["row"]

        new_keys = {key3(r) for r in results}
        results = [r for r in old if key3(r) not in new_keys] + results
    with open(args.out, "w") as fh:
        json.dump(results, fh, indent=2)
    if os.path.exists(args.out + ".partial"):
        os.remove(args.out + ".partial")
    print(f"wrote {args.out}")
    if realism_mode:
        print(realism_table(results))
        print(quality_verdict(results))
        if docs_out is not None:  # its JSON is args.out, written above
            command = f"`python benchmarks/pose_fitting.py {' '.join(argv or sys.argv[1:])}`"
            write_realism_docs(results, docs_out.name, command, args.share, args.drift, json_too=False)
    else:
        table = markdown_table(results)
        print(table)
        if not args.quick:
            import _report  # benchmarks/_report.py

            name = Path(args.out).stem
            print(f"wrote {_report.write_markdown(name, table, title=f'benchmarks/pose_fitting.py: {name}')}")
    return results


if __name__ == "__main__":
    main()
