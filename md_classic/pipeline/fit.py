"""``md_classic.pipeline.fit`` (behind ``md_classic.fit``): mesh + camera + feature video in,
animated mesh out.

This is the driver around the functional core, in named stages: :func:`setup` loads and checks
the inputs, puts the mesh in the fitting frame (the torch code's normalisation for
``params.json`` cameras), builds the animation model, reprojects the reference frame's features
and matches the vertices into the frames (:func:`match`); :func:`solve` runs the chosen
objective (:func:`_run_correspondence` or :func:`_run_reference`) and finalises
(:func:`_finalise`) a :class:`FitResult` whose :meth:`FitResult.save` writes every output
atomically. :func:`fit` is the two. Every option comes from one
:class:`~md_classic.config.FitConfig`.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..core.basis import cosine_basis
from ..core.camera import Camera, load_camera
from ..errors import InputError
from ..core.losses import LossWeights
from ..matching.correspond import UnitFrames, match_two_scales, matches_from_tracks
from ..io.tracks import load_tracks
from ..objectives import CorrespondenceObjective, ReferenceObjective, RefinementObjective, unit_features
from ..optim.optimize import SmoothOptions, minimize_frozen, minimize_smooth
from ..matching.quality import frame_quality, plausibility
from ..core.reproject import reproject_reference

from ..config import REPORT_SCHEMA_VERSION, RIG_ACCELERATION_GROUPS, FitConfig, MatchingConfig, OptionWarning
from ..models.build import fitting_frame_camera


@dataclass
class CorrespondenceRecord:
    """The correspondence fit's record: loss / terms at its result (the correspondence
    objective), n_handles: NJF handle fields fitted (None: the model's own parameters),
    n_fit_vertices: vertices of the match and depth terms (None: all)."""

    loss: float
    terms: dict
    n_handles: int | None = None
    n_fit_vertices: int | None = None
    ambiguity: dict | None = None  # experimental candidate matching (issue 14): mode, alternative_share
    # look-alike parts (issue 14): mode, lookalike_share, applied, switched_share, dropped_share
    lookalike: dict | None = None


@dataclass
class FitResult:
    """The fitted animation and a record of the fit.

    vertices: [L, N, 3] float32 in the input mesh's coordinates; faces: [M, 3] of the mesh
    actually fitted (the input's faces, in input vertex order, when no preprocessing happened);
    params: [L, P] per-frame model parameters (fitting frame); fit_error: [L] mean 1 - cos on
    each frame's rendered foreground; loss / terms: the exact reference objective at the result
    (all frames, whichever objective was minimised); fit_vertices: [L, N, 3] in the fitting frame,
    seen by ``camera`` (video resolution). history: exact objective after each accepted step;
    timings: seconds per stage. objective: the objective minimised; config: the resolved
    :class:`~md_classic.config.FitConfig` (``config.presets``: the presets applied);
    match_stats: per-frame match statistics; quality: the fit-quality verdict
    (:func:`md_classic.matching.quality.frame_quality` and ``plausibility``: ``ok``, ``flagged``,
    ``score``, ``risk``, ``relative_render_error``, ``frames``);
    correspondence: the correspondence fit's record (None for the reference objective);
    refinement_terms: the refinement's terms (``correspondence+render``); tracks: {points,
    used_share} of user tracks (None: feature matches); view_match_stats: match statistics of
    each further view; export: how animation.glb is written for rigs (data, see
    :class:`~md_classic.models.build.GlbExport`; None: morph targets). ``report()`` is
    report.json (docs/report.md).
    """

    vertices: np.ndarray
    faces: np.ndarray
    params: np.ndarray
    fit_error: np.ndarray
    loss: float
    terms: dict
    fit_vertices: np.ndarray
    camera: Camera
    model: str
    reference_frame: int
    n_evaluations: int
    n_casts: int
    history: list = field(default_factory=list)
    stages: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    preprocessing: list = field(default_factory=list)
    normalization: dict = field(default_factory=dict)
    interrupted: bool = False
    message: str = ""
    param_groups: list = field(default_factory=list)
    joints: np.ndarray | None = None
    joint_names: list | None = None
    objective: str = "correspondence"
    config: FitConfig | None = None
    match_stats: list = field(default_factory=list)
    # two-scale matching: {disagreement, noisy} (md_classic.matching.correspond.match_two_scales);
    # None with supplied tracks
    match_scales: dict | None = None
    quality: dict = field(default_factory=dict)
    correspondence: CorrespondenceRecord | None = None
    refinement_terms: dict | None = None
    tracks: dict | None = None
    view_match_stats: list = field(default_factory=list)
    export: object = None
    # the input mesh the outputs animate (NJF on a mesh file; md_classic.io.look.OutputMesh)
    output_mesh: object = None
    input_files: list = field(default_factory=list)  # paths fitted; save() never replaces their folders
    # [L, h, w, 3] uint8: the feature video in PCA colours (md_classic.viz.preview.feature_pca_colours),
    # drawn under the fitted mesh by the preview; None when not computed
    feature_colours: np.ndarray | None = None

    @property
    def glb_writer(self):
        """write(path, params [L, P], fps) of :attr:`export` (None: morph targets)."""
        return None if self.export is None else self.export.write

    @property
    def extra(self) -> dict:
        """The flat record of the fit before the typed fields (kept for compatibility): the
        keys report.json keeps at its top level (docs/report.md)."""
        out = {"objective": self.objective}
        cfg = self.config
        if self.tracks is not None:
            out["tracks"] = dict(self.tracks)
        elif cfg is not None:
            out["match_smoothing"] = float(cfg.matching.smoothing)
        if self.match_scales is not None:
            out["match_scales"] = dict(self.match_scales)
        if self.view_match_stats:
            out["views"] = 1 + len(self.view_match_stats)
            out["view_match_stats"] = self.view_match_stats
        if cfg is not None and cfg.matching.channels:
            out["match_channels"] = int(cfg.matching.channels)
        c = self.correspondence
        if c is not None:
            if c.n_handles is not None:
                out["njf_handles"] = c.n_handles
            if c.n_fit_vertices is not None:
                out["fit_vertices"] = c.n_fit_vertices
            if cfg is not None:
                if cfg.weights.acceleration:
                    out["acceleration_weight"] = float(cfg.weights.acceleration)
                out["correspondence_weights"] = asdict(cfg.weights.loss_weights(correspondence=True))
            out["correspondence_loss"] = c.loss
            out["correspondence_terms"] = c.terms
            if c.ambiguity is not None:
                out["ambiguity"] = c.ambiguity
            if c.lookalike is not None:
                out["lookalike"] = c.lookalike
        if self.refinement_terms is not None:
            out["refinement_terms"] = self.refinement_terms
        out["match_stats"] = self.match_stats
        out["quality"] = self.quality
        return out

    def report(self) -> dict:
        """The JSON-serialisable summary written as ``report.json`` (schema: docs/report.md)."""
        c = self.correspondence
        return {
            "schema_version": REPORT_SCHEMA_VERSION,
            "model": self.model,
            "reference_frame": self.reference_frame,
            "n_frames": int(self.vertices.shape[0]),
            "n_vertices": int(self.vertices.shape[1]),
            "n_faces": int(len(self.faces)),
            "loss": self.loss,
            "loss_terms": self.terms,
            "fit_error": [float(x) for x in self.fit_error],
            "mean_fit_error": float(np.nanmean(self.fit_error)),
            "n_evaluations": self.n_evaluations,
            "n_ray_casts": self.n_casts,
            "timings_s": self.timings,
            "stages": self.stages,
            "loss_history": self.history,
            "preprocessing": self.preprocessing,
            "joint_names": self.joint_names,
            "normalization": self.normalization,
            "param_groups": self.param_groups,
            "interrupted": self.interrupted,
            "message": self.message,
            **self.extra,
            "output_mesh": None if self.output_mesh is None else self.output_mesh.summary(),
            "correspondence": None if c is None else asdict(c),
            "refinement": None if self.refinement_terms is None else {"terms": self.refinement_terms},
            "config": None if self.config is None else {**self.config.to_dict(),
                                                         "presets": list(self.config.presets)},
        }

    def save(self, out_dir, fps: float | None = None, preview: bool | None = None, extra=None,
             force: bool = False) -> str:
        """Write result.npz, frames/*.obj, animation.glb, preview.gif and report.json.

        Everything is written into a temporary sibling directory that replaces ``out_dir`` in
        one step when complete. ``out_dir`` must be new, empty or an earlier md_classic output;
        ``force`` replaces any other folder except one holding an input file
        (``input_files``), the current or home directory or ``/`` (InputError otherwise,
        before anything is written). ``extra(tmp_dir)`` may add files. fps / preview: default the config's
        ``output.fps`` / ``output.preview`` (16, True). Returns ``out_dir``.
        """
        from ..io.outputs import write_outputs

        out = self.config.output if self.config is not None else None
        if fps is None:
            fps = out.fps if out is not None else 16.0
        if preview is None:
            preview = out.preview if out is not None else True
        return write_outputs(self, out_dir, fps=fps, preview=preview, extra=extra, force=force)


def _load_inputs(mesh, camera, features, image_size, load_mesh_file=True):
    if not load_mesh_file:
        V, F, mesh_name = None, None, os.fspath(mesh) if isinstance(mesh, (str, os.PathLike)) else None
    elif isinstance(mesh, (str, os.PathLike)):
        from ..io.mesh import load_mesh

        V, F = load_mesh(mesh)
        mesh_name = os.fspath(mesh)
    else:
        V, F = (np.asarray(a) for a in mesh)
        mesh_name = None
        if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
            raise InputError(None, f"mesh vertices must be [N, 3] with N > 0, got {list(V.shape)}")
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
            raise InputError(None, f"mesh faces must be [M, 3] triangles with M > 0, got {list(F.shape)}")
        if not np.all(np.isfinite(V)):
            raise InputError(None, "mesh vertices contain NaN or inf")
        if F.min() < 0 or F.max() >= len(V):
            raise InputError(None, "mesh face indices out of range")
    if isinstance(camera, (str, os.PathLike)):
        cam, normalise = load_camera(camera, image_size)
        camera_name = os.fspath(camera)
    elif isinstance(camera, Camera):
        cam, normalise, camera_name = camera, False, None
    else:
        raise TypeError("camera must be a path to a camera JSON file or a md_classic.core.camera.Camera")
    if isinstance(features, (str, os.PathLike)):
        from ..io.features import load_features

        feats = load_features(features)
        features_name = os.fspath(features)
    else:
        feats = np.asarray(features)
        features_name = None
        if feats.ndim != 4:
            raise InputError(None, f"features must be [L, A, h, w], got shape {list(feats.shape)}")
        if feats.dtype.kind != "f" or not _all_finite(feats):
            raise InputError(None, "features must be finite floats")
    _check_layout(feats, cam, features_name, camera_name)
    if V is None:
        return None, None, mesh_name, cam, normalise, camera_name, feats, features_name
    return (np.asarray(V, np.float64), np.asarray(F, np.int64), mesh_name, cam, normalise,
            camera_name, feats, features_name)


def _all_finite(x: np.ndarray) -> bool:
    """np.isfinite(x).all() without an x-sized boolean temporary: NaN and inf propagate into a
    float64 sum (which cannot overflow for float16/32 data); only if it is not finite (or the
    data are float64) is the elementwise check run."""
    if x.dtype.itemsize < 8 and np.isfinite(np.add.reduce(x.reshape(-1), dtype=np.float64)):
        return True
    return bool(all(np.isfinite(f).all() for f in x))


def _build_model(model, mesh, V_in, F_in, camera, normalise, max_vertices, betas, skin_index=None):
    from ..models import build

    if model == "njf":
        return build.build_njf(V_in, F_in, camera, normalise, max_vertices)
    if model == "skin":
        return build.build_skin(mesh, camera, normalise, skin_index=skin_index)
    return build.build_body_model(mesh, model, camera, normalise, betas)


# The dtype of the posing products during the fit (AnimationModel.posing_dtype): an LBS rig's
# dense skinning products and the handle-NJF model's [Z | rest | 1] products. They are the
# largest kernels of an evaluation, and in float32 the pair runs 2.4-2.9x faster than in
# float64 at 3k-7k vertices (one BLAS thread). Vertex positions then carry ~1e-7 relative
# rounding (about 1e-5 feature pixels), far below any match's error; the loss, the joint
# transforms and the gradients' 3x3 algebra stay float64.
FIT_POSING_DTYPE = np.float32

MAX_VIDEO_PER_FEATURE = 64  # largest ratio of the camera's image side to the feature map's


def _check_layout(feats: np.ndarray, cam: Camera, features_name, camera_name=None) -> None:
    """The feature maps must cover the camera's image: same aspect ratio as the video, and
    at most MAX_VIDEO_PER_FEATURE times their size per side."""
    L, A, h, w = feats.shape
    H, W = cam.image_size
    if abs((h / w) / (H / W) - 1.0) > 0.02:
        hint = ""
        if abs((feats.shape[1] / feats.shape[2]) / (H / W) - 1.0) <= 0.02:
            hint = ("; it looks channels-last [L, h, w, A]: transpose it to [L, A, h, w] "
                    "(numpy: features.transpose(0, 3, 1, 2))")
        raise InputError(features_name, f"feature layout {list(feats.shape)} does not match the camera: "
                                        f"maps of {h}x{w} for a {H}x{W} video (different aspect ratio); "
                                        f"expected [L, A, h, w]{hint}")
    # Reprojection works at the video resolution, so its memory grows with H x W: bound it by
    # what the feature maps can carry.
    if H > MAX_VIDEO_PER_FEATURE * h or W > MAX_VIDEO_PER_FEATURE * w:
        raise InputError(camera_name, f"camera image size {H}x{W} is more than "
                                      f"{MAX_VIDEO_PER_FEATURE}x the {h}x{w} feature maps per side; "
                                      f"give the video's real resolution")


@dataclass
class FitProblem:
    """Everything :func:`fit` sets up before optimising (:func:`setup`; for tools such as
    ``compare``).

    built: the :class:`~md_classic.models.build.BuiltModel`; objective: the exact
    ReferenceObjective; reference: the reprojected reference features; camera: the camera at
    feature resolution (fitting frame); features: [L, A, h, w]; timings: setup seconds.
    config: the resolved :class:`~md_classic.config.FitConfig`; matches: the first view's
    :class:`~md_classic.matching.correspond.Matches` (:func:`setup` only; None from
    :func:`setup_problem`); views: the further views (:class:`ExtraView`); tracks: {points,
    used_share} when user tracks replaced the feature matching.
    """

    built: object
    objective: ReferenceObjective
    reference: object
    camera: Camera
    features: np.ndarray
    reference_frame: int
    normalization: dict
    timings: dict
    normalise: bool = False  # the camera is a params.json one (it looks at the normalised mesh)
    # [N_in] the fitted vertex of each input-mesh vertex, -1 if preprocessing dropped it; None
    # after decimation (fitted vertices are then new points)
    fitted_index: np.ndarray | None = None
    config: FitConfig | None = None
    matches: object = None
    views: list = field(default_factory=list)
    tracks: dict | None = None
    # look-alike parts (:func:`_lookalike_mode`, set by :func:`match`; None: not looked at)
    lookalike: dict | None = None
    t_start: float = 0.0  # perf_counter() when setup began (the fit's total time)
    output_mesh: object = None  # md_classic.io.look.OutputMesh: the input mesh the outputs animate


def _say(cfg: FitConfig, message: str, always: bool = False) -> None:
    """A setup progress line on stderr (with progress on): the first appears at once, so a slow
    load, decimation or matching is not a silent wait. Shown on a terminal only (a log or a
    pipe keeps an input error to its one line), except ``always`` lines (what was done to the
    user's mesh, e.g. its decimation), which are shown whenever progress is on."""
    if cfg.output.progress and (always or getattr(sys.stderr, "isatty", lambda: False)()):
        print(f"md-classic: {message}", file=sys.stderr, flush=True)


def _reproject_view(model, feats, reference_frame, cam_video, backend, camera_name, render_loss="cosine"):
    """The :class:`~md_classic.core.reproject.ReferenceFeatures` of one view (its reference frame
    of feats [L, A, h, w] seen by cam_video, the camera at video resolution in the fitting
    frame); an input error naming the camera if it sees none of the mesh."""
    L, A, h, w = feats.shape
    if render_loss == "mse":  # RGB baseline: raw colours, no per-pixel normalisation
        ref_map = np.asarray(feats[reference_frame], np.float32).reshape(A, -1).T.reshape(h, w, A)
    else:
        ref_map = unit_features(feats[reference_frame]).reshape(h, w, A)
    reference = reproject_reference(np.asarray(model.rest_vertices, np.float64),
                                    np.asarray(model.faces, np.int64), ref_map, cam_video, backend)
    if not reference.visible_vertices.any():
        raise InputError(camera_name, "the camera sees none of the mesh (no pixel of the "
                                      f"{cam_video.image_size[0]}x{cam_video.image_size[1]} image hits it)")
    return reference


@dataclass
class ExtraView:
    """A further view of the motion (:func:`fit` ``views``): its camera at feature resolution in
    the fitting frame, its reprojected reference features and its matches."""

    camera: Camera
    reference: object
    matches: object
    camera_name: str | None
    features_name: str | None


def _two_scale_options(mc: MatchingConfig) -> dict:
    """The keywords of :func:`~md_classic.matching.correspond.match_two_scales` that the matching
    options set (every view is matched the same way)."""
    return {"sigma": mc.smoothing, "channels": mc.channels, "search": mc.search, "noisy_share": mc.noisy_share}


def setup_view(prob: FitProblem, camera, features, *, image_size=None, backend: str = "embreex",
               matching: MatchingConfig | None = None) -> ExtraView:
    """Load and check a further view (camera, features) of the problem's motion, reproject its
    reference frame and match the vertices it sees into its frames (``matching``: the options,
    default the schema's)."""
    _, _, _, cam_video, normalise, camera_name, feats, features_name = \
        _load_inputs(None, camera, features, image_size, load_mesh_file=False)
    if normalise != prob.normalise:
        raise InputError(camera_name, "every view's camera must use the same convention as the first "
                                      "(all params.json, or all opencv/Camera objects)")
    L, A, h, w = feats.shape
    if L != prob.features.shape[0]:
        raise InputError(features_name, f"this view's video has {L} frames, the first view's "
                                        f"{prob.features.shape[0]}: views must show the same frames")
    built, ref_frame = prob.built, prob.reference_frame
    cam_video = fitting_frame_camera(cam_video, normalise, built.scale, built.offset)
    reference = _reproject_view(built.model, feats, ref_frame, cam_video, backend, camera_name)
    cam_feat = cam_video.scaled((h, w))
    matches = match_two_scales(built.model.rest_vertices, reference.visible_vertices, cam_feat, UnitFrames(feats),
                               ref_frame, **_two_scale_options(matching or MatchingConfig()))
    return ExtraView(cam_feat, reference, matches, camera_name, features_name)


def load_problem(mesh, camera, features, cfg: FitConfig) -> FitProblem:
    """Load and check the inputs, build the model in its fitting frame, reproject the reference
    frame and build the exact reference objective; cfg: resolved but for the basis size (filled
    here from the video's length)."""
    t_start = time.perf_counter()
    m = cfg.model
    _say(cfg, "loading inputs")
    V_in, F_in, mesh_name, cam_video, normalise, camera_name, feats, features_name = \
        _load_inputs(mesh, camera, features, m.image_size, load_mesh_file=(m.name == "njf"))
    L, A, h, w = feats.shape
    if m.reference_frame is None:  # md-classic features records DynamiCrafter's detected frame
        from ..io.features import reference_frame_from_metadata

        detected = reference_frame_from_metadata(features)
        m = replace(m, reference_frame=0 if detected is None else int(detected))
        cfg = replace(cfg, model=m)
    if not 0 <= m.reference_frame < L:
        raise InputError(features_name, f"reference frame {m.reference_frame} is outside the video's "
                                        f"frames 0..{L - 1}")
    if L < 2:
        raise InputError(features_name, "the feature video has a single frame; nothing to animate")
    cfg = cfg.resolve(n_frames=L, warn=False)

    timings = {}
    t = time.perf_counter()
    n_in = "" if V_in is None else f" ({len(V_in)} vertices)"
    _say(cfg, f"{L} frames of {A}-channel features at {h}x{w}; building the {m.name} model{n_in}")
    betas = None if m.betas is None else np.asarray(m.betas, np.float64)
    built = _build_model(m.name, mesh, V_in, F_in, cam_video, normalise, m.max_vertices, betas, m.skin_index)
    for note in built.notes:  # e.g. "decimated from 40962 to 7841 vertices ..."
        _say(cfg, note, always=True)
    anim, scale, offset, cam_video = built.model, built.scale, built.offset, built.camera
    anim.posing_dtype = FIT_POSING_DTYPE  # the handle-NJF model built on it inherits it
    normalization = {"scale": float(scale), "offset": np.asarray(offset).tolist(),
                     "note": "fitting frame = input * scale + offset"}
    timings["model_setup"] = time.perf_counter() - t

    t = time.perf_counter()
    _say(cfg, f"reprojecting reference frame {m.reference_frame} onto {len(anim.rest_vertices)} vertices")
    reference = _reproject_view(anim, feats, m.reference_frame, cam_video, cfg.backend, camera_name,
                                cfg.render_loss)
    if len(reference.render_faces) == 0:
        raise InputError(camera_name, "the camera sees too little of the mesh: no face has all "
                                      "three vertices visible")
    cam_feat = cam_video.scaled((h, w))
    ref_obj = ReferenceObjective(anim, cam_feat, feats, reference, m.reference_frame, cfg.weights.loss_weights(),
                                 cfg.backend, render_loss=cfg.render_loss)
    timings["reprojection"] = time.perf_counter() - t

    n_fitted = len(anim.rest_vertices)
    if m.name != "njf":  # rigs pose the file's vertices as they are
        fitted_index = np.arange(n_fitted)
    elif built.kept_vertex_index is None:
        fitted_index = None
    else:
        fitted_index = np.full(len(V_in), -1, np.int64)
        fitted_index[built.kept_vertex_index] = np.arange(n_fitted)
    output = None
    if m.name == "njf" and mesh_name is not None:
        output = _output_mesh(mesh_name, V_in, F_in, built)
    return FitProblem(built, ref_obj, reference, cam_feat, feats, m.reference_frame, normalization, timings,
                      normalise=bool(normalise), fitted_index=fitted_index, config=cfg, t_start=t_start,
                      output_mesh=output)


def _output_mesh(mesh_name, V_in, F_in, built):
    """The input mesh's look and the map from the fitted mesh back to it (None: the outputs are
    the fitted mesh as it is, which is the input without UVs or materials)."""
    from ..io.look import output_mesh, read_mesh_look

    look = read_mesh_look(mesh_name, V_in, F_in)
    rest = (np.asarray(built.model.rest_vertices, np.float64) - built.offset) / built.scale
    out = output_mesh(V_in, F_in, rest, built.faces, built.kept_vertex_index, look)
    return None if (out.mode == "identity" and look is None) else out


def setup_problem(mesh, camera, features, *, model: str = "njf", reference_frame: int = 0,
                  image_size=None, weights: LossWeights | None = None, max_vertices: int = 8000,
                  backend: str = "open3d", betas=None, render_loss: str = "cosine") -> FitProblem:
    """Load and check the inputs, build the model in its fitting frame, reproject the reference
    frame and build the exact reference objective (arguments as :func:`fit`; no matching:
    :func:`setup` does that too)."""
    cfg = FitConfig.from_kwargs(model=model, reference_frame=reference_frame, image_size=image_size,
                                weights=weights, max_vertices=max_vertices, backend=backend, betas=betas,
                                render_loss=render_loss, progress=False)
    return load_problem(mesh, camera, features, cfg.resolve(warn=False))


def tracks_matches(prob: FitProblem, tracks):
    """The :class:`~md_classic.matching.correspond.Matches` of user-supplied 2-D tracks (a .npz path or a
    mapping, :mod:`md_classic.io.tracks`) for the problem's fitted model; an input error naming
    the file when the tracks do not fit the mesh or video, or when the mesh was decimated (its
    vertices are then new points that no track can name)."""
    name = os.fspath(tracks) if isinstance(tracks, (str, os.PathLike)) else None
    if prob.fitted_index is None:
        raise InputError(name, "tracks name input-mesh vertices, but the mesh was decimated for fitting "
                               "(raise max_vertices / --max-vertices above its vertex count)")
    tr = load_tracks(tracks, prob.features.shape[0], len(prob.fitted_index))
    matches = matches_from_tracks(tr, prob.fitted_index, prob.built.camera.image_size, prob.camera,
                                  prob.built.model.rest_vertices, prob.reference_frame)
    if not (matches.weight > 0).any():
        raise InputError(name, "no track point outside the reference frame names a vertex the fit keeps")
    return matches


# ----------------------------------------------------------------------------- the fit's stages

def setup(mesh, camera, features, config: FitConfig | None = None, *, views=None, tracks=None,
          **overrides) -> FitProblem:
    """The first half of :func:`fit`: check the options, load the inputs, build the model,
    reproject the reference frame and match the vertices into the frames (feature matching,
    or the user's ``tracks``; each further view's too). Returns the :class:`FitProblem` that
    :func:`solve` optimises. Arguments as :func:`fit`."""
    cfg = FitConfig.from_kwargs(config, **overrides).resolve()
    views = list(views or [])
    if any(not isinstance(v, (tuple, list)) or len(v) != 2 for v in views):
        raise InputError(None, "views must be a list of (camera, features) pairs")
    if tracks is not None and not cfg.objective.startswith("correspondence"):
        raise InputError(None, f"tracks are fitted by the correspondence objectives only, not {cfg.objective!r}")
    if views and cfg.objective != "correspondence":
        raise InputError(None, f"several views are fitted by the correspondence objective only, "
                               f"not {cfg.objective!r}")
    if tracks is not None and cfg.matching != MatchingConfig():
        import warnings

        warnings.warn("the matching options (match_search, match_smoothing, match_channels, match_noisy_share) "
                      "are ignored: the tracks replace the feature matching", OptionWarning, stacklevel=2)
    prob = load_problem(mesh, camera, features, cfg)
    match(prob, views=views, tracks=tracks)
    return prob


def match(prob: FitProblem, *, views=(), tracks=None) -> FitProblem:
    """Stage "match": the first view's matches (they serve the correspondence fit and, for every
    fit, the quality signal) and each further view's, into ``prob`` (returned)."""
    cfg, mc = prob.config, prob.config.matching
    t = time.perf_counter()
    L = prob.features.shape[0]
    if tracks is not None:  # the user's correspondences replace the feature matching
        _say(cfg, "reading the tracks")
        prob.matches = tracks_matches(prob, tracks)
        prob.tracks = {"points": int(len(prob.matches.vertices)),
                       "used_share": float((prob.matches.weight > 0).mean())}
    else:
        from ..matching.lookalike import CANDIDATE_RADIUS, track_candidates

        correspondence = cfg.objective.startswith("correspondence")
        experimental = cfg.correspondence.ambiguity != "off" and correspondence
        prob.lookalike = _lookalike_mode(prob) if correspondence and not experimental else None
        tracked = prob.lookalike is not None and prob.lookalike["applied"]
        alternatives = {}
        if experimental:
            from ..optim.ambiguity import ALT_RADIUS  # second candidates at least this far from the first

            alternatives = {"alternatives": ALT_RADIUS}
        elif tracked:
            alternatives = {"alternatives": CANDIDATE_RADIUS}
        _say(cfg, f"matching {int(prob.reference.visible_vertices.sum())} visible vertices into {L} frames "
                  f"({mc.search} search)")
        prob.matches = match_two_scales(np.asarray(prob.built.model.rest_vertices, np.float64),
                                        prob.reference.visible_vertices, prob.camera,
                                        UnitFrames(prob.features, prob.objective.pixel_norms), prob.reference_frame,
                                        **_two_scale_options(mc), **alternatives)
        scales = prob.matches.scales
        if scales is not None and scales["noisy"]:
            _say(cfg, f"the features look noisy: the fine and the coarse matches disagree on "
                      f"{100 * scales['disagreement']:.0f}% of the pairs both found; those pairs are dropped")
        if tracked:
            share = prob.lookalike["lookalike_share"]
            _say(cfg, ("distant parts look alike" if share is None else
                       f"{100 * share:.0f}% of the reference vertices have a distant look-alike")
                 + ": ambiguous matches follow each vertex's motion; a first fit then finds which vertices "
                   "each frame shows"
                 + ("" if views else " (a second view of the same motion, --view, resolves most of this)"))
            prob.matches, prob.lookalike["switched_share"] = track_candidates(prob.matches, prob.reference_frame)
    if views:
        _say(cfg, f"matching the vertices each further view sees ({len(views)} view{'s' if len(views) > 1 else ''})")
    prob.views = [setup_view(prob, c, f, image_size=cfg.model.image_size, backend=cfg.backend, matching=mc)
                  for c, f in views]
    prob.timings["matching"] = time.perf_counter() - t
    return prob


def _remaining(deadline):
    """Seconds left before ``deadline`` (optimize.clock() time; None: no limit)."""
    from ..optim import optimize

    return None if deadline is None else max(0.0, deadline - optimize.clock())


def _correspondence_objective(prob: FitProblem, model, matches, corr_weights, views, kind=CorrespondenceObjective):
    """The correspondence objective of the fit's weights over ``matches`` (first view) and
    ``views`` (further (camera, matches) pairs) for ``model`` (the rig, NJF handles or a vertex
    subset); ``kind``: the class (the experimental candidate objective takes the same arguments)."""
    w = prob.config.weights
    return kind(model, prob.camera, matches, corr_weights, match_weight=w.match, isometry_weight=w.isometry,
                acceleration_weight=w.acceleration, acceleration_groups=RIG_ACCELERATION_GROUPS, views=views)


def _run_correspondence(prob: FitProblem, basis, deadline):
    """Stage "correspondence": the smooth correspondence fit (and with
    ``correspondence+render`` its refinement on the reference objective). Returns
    (OptimizeResult in the model's own parameters, CorrespondenceRecord, refinement terms)."""
    cfg, w, cc = prob.config, prob.config.weights, prob.config.correspondence
    anim, matches, timings = prob.built.model, prob.matches, prob.timings
    V_fit = np.asarray(anim.rest_vertices, np.float64)
    t = time.perf_counter()
    fit_model, n_handles, n_sub = anim, None, None
    if cfg.model.name == "njf" and cc.njf_handles:  # resolved: 0 with the isometry prior
        from ..models.njf_handles import HandleNJFModel

        fit_model = HandleNJFModel(anim, cc.njf_handles)
        n_handles = fit_model.n_handles
        timings["handles"] = time.perf_counter() - t
        t = time.perf_counter()
    corr_weights = w.loss_weights(correspondence=True)
    obj_model, obj_matches = fit_model, matches
    view_pairs = [(v.camera, v.matches) for v in prob.views]
    if cc.fit_vertices is not None and cc.fit_vertices < len(V_fit):  # resolved: None with isometry
        from ..models.njf_handles import farthest_point_sampling

        rows = np.sort(farthest_point_sampling(V_fit, cc.fit_vertices))
        obj_model, obj_matches = fit_model.vertex_subset(rows), matches.subset(rows)
        view_pairs = [(c, m.subset(rows)) for c, m in view_pairs]
        n_sub = int(len(rows))
    smooth_options = SmoothOptions(schedule=cc.schedule, ftol=cc.ftol, time_limit=_remaining(deadline))
    ambiguity = lookalike = None
    if cc.ambiguity == "off":
        corr = _correspondence_objective(prob, obj_model, obj_matches, corr_weights, view_pairs)
        lookalike = prob.lookalike
        if lookalike is not None and lookalike["applied"]:
            res = _lookalike_fit(prob, corr, fit_model, obj_model, obj_matches, view_pairs, corr_weights, basis,
                                 rows if n_sub is not None else None, smooth_options, deadline)
        else:
            res = minimize_smooth(corr, basis, smooth_options, progress=cfg.output.progress)
    else:  # experimental (issue 14): second candidate matches where the features are ambiguous
        from ..optim import ambiguity as amb

        corr = _correspondence_objective(prob, obj_model, obj_matches, corr_weights, view_pairs,
                                         kind=amb.CandidateCorrespondenceObjective)
        res = amb.minimize(corr, basis, prob.reference_frame, smooth_options, progress=cfg.output.progress,
                           reference=prob.objective, to_reference=getattr(fit_model, "full_params", None),
                           method=cc.ambiguity)
        ambiguity = {"mode": cc.ambiguity, "alternative_share": float(
            corr._has_alt.sum() / max((corr.matches.weight > 0).sum(), 1))}
    if fit_model is not anim:  # back to the full per-face NJF parameters
        res.params = fit_model.full_params(res.params)
        res.coeffs = fit_model.full_deviation(res.coeffs)
    timings["optimisation"] = time.perf_counter() - t
    record = CorrespondenceRecord(res.fun, res.terms, n_handles, n_sub, ambiguity, lookalike)
    refinement_terms = None
    if cfg.objective == "correspondence+render" and not res.interrupted:
        t = time.perf_counter()
        if fit_model is not anim:  # the refinement's match term acts on per-face NJF
            corr = CorrespondenceObjective(anim, prob.camera, matches, corr_weights, match_weight=w.match)
        # the smooth fit's last penalty on rigs (the attribute the drivers used to mutate);
        # None on NJF: corr's own (a freshly built objective). Kept so the numbers stay the same.
        smooth_robust = res.stages[-1]["robust"] if res.stages and fit_model is anim else None
        refine = RefinementObjective(prob.objective, corr, robust=smooth_robust)
        res = minimize_frozen(refine, basis, cfg.refinement.options(_remaining(deadline)),
                              progress=cfg.output.progress, start=res.coeffs)
        timings["refinement"] = time.perf_counter() - t
        refinement_terms = res.terms
    return res, record, refinement_terms


# the occlusion probe: the schedule's first stage, at most this many L-BFGS iterations (a rough
# pose is enough to tell which vertices each frame hides; CesiumMan realistic: probe of 60
# iterations 0.664 of static, of the whole schedule 0.677)
OCCLUSION_PROBE_ITERATIONS = 60


def _lookalike_mode(prob: FitProblem) -> dict:
    """Whether the correspondence fit handles look-alike parts: {mode, lookalike_share,
    applied} (auto: when :func:`~md_classic.matching.lookalike.lookalike_share` of the reference
    frame reaches LOOKALIKE_SHARE; the share is None unless auto computed it)."""
    from ..matching.lookalike import LOOKALIKE_SHARE, lookalike_share

    mode = prob.config.correspondence.lookalike
    share = None
    if mode == "auto":
        share = lookalike_share(prob.reference.vertex_features, prob.reference.visible_vertices,
                                prob.built.model.rest_vertices)
    applied = mode == "on" or (share is not None and share >= LOOKALIKE_SHARE)
    return {"mode": mode, "lookalike_share": share, "applied": bool(applied)}


def _occlusion_probe(prob: FitProblem, corr, fit_model, obj_model, obj_matches, view_pairs, corr_weights, basis,
                     rows, smooth_options):
    """A short fit, then the correspondence objective without the matches of the vertices its
    pose shows in no feature pixel (in every view: :func:`~md_classic.matching.lookalike.drop_hidden`
    with the view's camera at feature resolution). Returns (the probe's OptimizeResult, the new
    objective, share of the first view's weighted matches dropped). rows: the fitted vertex
    subset (None: all).

    Why a fit and not the reference pose: a limb that moved is hidden where it now is, not
    where it was. Why the full schedule again from the rest pose afterwards, not from the
    probe: where half of a limb's matches sat on its look-alike, the probe put the limb between
    the two places, and a fit started there stays (CesiumMan realistic: 0.750 of static from
    the probe, 0.664 from the rest pose). Why feature resolution: at the video resolution the
    gain is gone (0.741; md_classic.matching.lookalike).
    """
    from ..matching.lookalike import drop_hidden

    cfg = prob.config
    robust, iters = smooth_options.schedule[0]
    probe_options = replace(smooth_options, schedule=((robust, min(int(iters), OCCLUSION_PROBE_ITERATIONS)),))
    probe = minimize_smooth(corr, basis, probe_options, progress=cfg.output.progress)
    if probe.interrupted or probe.message == "time limit reached":
        return probe, corr, 0.0
    try:
        V = fit_model.vertices(probe.params)  # [L, N, 3] the whole mesh, fitting frame
        faces = np.asarray(prob.built.model.faces, np.int64)
        matches, dropped = drop_hidden(obj_matches, V, faces, prob.camera, cfg.backend, rows)
        views = [(c, drop_hidden(m, V, faces, c, cfg.backend, rows)[0]) for c, m in view_pairs]
    except KeyboardInterrupt:  # between the two fits: keep the probe's result
        probe.interrupted, probe.message = True, "interrupted; best result so far kept"
        return probe, corr, 0.0
    return probe, _correspondence_objective(prob, obj_model, matches, corr_weights, views), dropped


def _render_objective(prob: FitProblem, fit_model, params: np.ndarray) -> float:
    """The exact reference (render) objective of a fit in ``fit_model``'s parameters [L, P]."""
    to_full = getattr(fit_model, "full_params", None)
    return float(prob.objective.value(to_full(params) if to_full is not None else params)[0])


def _lookalike_fit(prob: FitProblem, corr, fit_model, obj_model, obj_matches, view_pairs, corr_weights, basis,
                   rows, smooth_options, deadline):
    """The correspondence fit where distant parts look alike (``prob.lookalike`` applied; the
    matches are already tracked, :func:`match`): the occlusion probe, the re-fit without the
    matches of the vertices the probe's pose shows in no feature pixel, and a check of the
    re-fit against the probe on the exact render objective. Where the probe scores better (its
    pose, not the look-alikes, was wrong: an abrupt turn, fast parts at coarse resolution), the
    re-fit is discarded and the probe continues on all the tracked matches; where the re-fit
    renders REFIT_GIVE_UP_RATIO times worse than the probe after its first stage, it is
    discarded there (:func:`_checked_refit`). Where the clip's far frames keep fewer than
    TURNED_KEPT_RATIO of the near frames' matches (:func:`~md_classic.matching.lookalike.late_kept_ratio`:
    the object turned), the re-fit is not run and the probe continues straight away. Returns
    the OptimizeResult; ``prob.lookalike`` records late_kept_ratio, dropped_share, the render
    objectives (probe, refit_first_stage, refit; those that were computed) and which fit was
    kept.

    Measured (MPJPE or PVE / static, full size; docs/issue14_realistic_features.md): the re-fit
    alone turned the coarse tube from 0.30 into 0.68 and the turning quadruped from 0.42 into
    0.66; with the check 0.30 and 0.43, while CesiumMan (0.625) and the other realistic cases
    keep the re-fit. The check costs three evaluations of the render objective; the fallback a
    whole fit, only where it is taken.
    """
    from ..matching.lookalike import TURNED_KEPT_RATIO, late_kept_ratio

    cfg, record = prob.config, prob.lookalike
    progress = cfg.output.progress
    record["late_kept_ratio"] = late_kept_ratio(obj_matches.weight, prob.reference_frame)
    probe, refit_obj, record["dropped_share"] = _occlusion_probe(
        prob, corr, fit_model, obj_model, obj_matches, view_pairs, corr_weights, basis, rows, smooth_options)
    if probe.interrupted or probe.message == "time limit reached":
        return probe  # its best point is the best result so far

    def continue_probe(discarded):
        """The probe continued on all the tracked matches (the whole schedule from its point);
        discarded: the _chained entries of the fits run in between and dropped."""
        cont = minimize_smooth(corr, basis, replace(smooth_options, time_limit=_remaining(deadline)),
                               progress=progress, start=probe.coeffs)
        record["kept"] = "tracked"
        # cont's objective is the probe's: its evaluation count includes the probe's already
        return _chained(cont, [("occlusion probe: ", probe, False)] + discarded, "tracked fit: ")

    if record["late_kept_ratio"] < TURNED_KEPT_RATIO:
        # The far frames show surface the reference frame does not (the object turned): the
        # check below would discard the re-fit, or keep one that renders little better (over
        # the benchmark's 14 turned look-alike fits, drift seeds 0-1, the probe continued
        # without it gave errors 1.004x the default's, geometric mean, 0.93-1.10x each), and
        # the re-fit is a whole second fit.
        _say(cfg, f"the late frames keep {record['late_kept_ratio']:.2f} of the early frames' matches "
                  "(the object turns?): continuing the probe without a re-fit")
        return continue_probe([])
    _say(cfg, f"first fit done: {100 * record['dropped_share']:.0f}% of the matches are of vertices its pose "
              "shows in no feature pixel; fitting again from the rest pose without them")
    try:
        record["render_objective"] = {"probe": _render_objective(prob, fit_model, probe.params)}
    except KeyboardInterrupt:  # between two fits: keep the probe's result
        probe.interrupted, probe.message = True, "interrupted; best result so far kept"
        return probe
    refit, verdict = _checked_refit(prob, refit_obj, fit_model, basis, smooth_options, deadline)
    record["kept"] = "refit"
    if verdict != "kept":
        _say(cfg, "the re-fit without unseen vertices' matches renders worse than the probe"
                  + (" already after its first stage" if verdict == "given up" else "") + ": continuing the probe")
        return continue_probe([("re-fit (discarded): ", refit, True)])
    _say(cfg, "the re-fit renders the video better than the first fit: kept")
    return _chained(refit, [("occlusion probe: ", probe, True)], "")


# The re-fit stops after its first stage (Huber) when it renders this many times worse than
# the probe: its later stages then do not catch up. Measured over the 84 look-alike fits of the
# benchmark (8 cases, realistic / coarse / dropout / turn, drift seeds 0-2; commit abf58a1):
# a re-fit that went on to be kept rendered at most 1.21x the probe's objective after its first
# stage; 8 of the 20 re-fits that went on to lose (the tube's, 1.28-1.83x) stop here, which saves
# their second stage (a quarter of those fits' time), with the same result as the whole re-fit.
# On drift seeds 3-4 (56 fits, not used to choose it) no decision changed either, but the tube's
# turned fit kept a re-fit that was at 1.29x: the margin is thin there. A wrong stop costs
# little: the probe continues, the fit the check falls back to (there the probe already rendered
# within 0.4% of the re-fit).
REFIT_GIVE_UP_RATIO = 1.3


def _checked_refit(prob: FitProblem, refit_obj, fit_model, basis, smooth_options, deadline):
    """The re-fit from the rest pose, judged on the exact render objective against the probe's
    (``prob.lookalike["render_objective"]["probe"]``, set by the caller). Returns
    (OptimizeResult, verdict): ``"given up"`` where after its first stage it renders
    REFIT_GIVE_UP_RATIO times the probe's (its later stages are not run), ``"worse"`` where the
    whole re-fit renders no better than the probe, else ``"kept"`` (also when it was interrupted
    or ran out of time: its best point is the best result so far). Records
    ``refit_first_stage`` and ``refit`` beside ``probe``."""
    ro = prob.lookalike["render_objective"]

    def go_on(stage, params):  # judged after the first stage only
        if stage > 1:
            return True
        ro["refit_first_stage"] = _render_objective(prob, fit_model, params)
        return ro["refit_first_stage"] <= REFIT_GIVE_UP_RATIO * ro["probe"]

    refit = minimize_smooth(refit_obj, basis, replace(smooth_options, time_limit=_remaining(deadline)),
                            progress=prob.config.output.progress, go_on=go_on)
    if refit.message == "stopped after stage 1":
        return refit, "given up"
    if refit.interrupted or refit.message == "time limit reached":
        return refit, "kept"
    try:
        ro["refit"] = _render_objective(prob, fit_model, refit.params)
    except KeyboardInterrupt:  # between two fits: keep the re-fit
        refit.interrupted, refit.message = True, "interrupted; best result so far kept"
        return refit, "kept"
    return refit, ("worse" if ro["refit"] >= ro["probe"] else "kept")


def _chained(last, earlier, last_prefix: str):
    """``last`` (an OptimizeResult) with the stages and history of the ``earlier`` runs before
    its own: earlier = [(stage-name prefix, result, whether its evaluations add to last's)]."""
    last.stages = ([dict(st, stage=prefix + st["stage"]) for prefix, r, _ in earlier for st in r.stages]
                   + [dict(st, stage=last_prefix + st["stage"]) for st in last.stages])
    last.history = [h for _, r, _ in earlier for h in r.history] + last.history
    last.n_evaluations += sum(r.n_evaluations for _, r, counted in earlier if counted)
    return last


def _run_reference(prob: FitProblem, basis, deadline):
    """Stage "reference": the reference objective with frozen face ids and re-casts."""
    t = time.perf_counter()
    res = minimize_frozen(prob.objective, basis, prob.config.reference.options(_remaining(deadline)),
                          progress=prob.config.output.progress)
    prob.timings["optimisation"] = time.perf_counter() - t
    return res


def _finalise(prob: FitProblem, res, record, refinement_terms) -> FitResult:
    """Stage "finalise": one cast of the result gives the exact reference objective, the
    per-frame fit error and the quality verdict; back to the input's coordinates."""
    t = time.perf_counter()
    built, anim, ref_obj, cfg = prob.built, prob.built.model, prob.objective, prob.config
    final_casts = ref_obj.cast(res.params)
    res.fun, _, res.terms = ref_obj.value_and_grad(res.params, casts=final_casts, grad=False)
    res.n_casts = ref_obj.n_casts
    fit_vertices = anim.vertices(res.params)
    fit_error = ref_obj.fit_error(res.params, final_casts)
    # the unmoved mesh's error in every frame: what the fit had to explain (the quality risk)
    static_error = ref_obj.static_error(anim.p_init)
    quality = frame_quality(prob.matches, fit_vertices, prob.camera, fit_error, prob.reference_frame)
    plausibility(quality, fit_vertices, anim.faces, prob.matches, prob.reference.vertex_features, prob.features,
                 prob.camera, prob.reference_frame, fit_error=fit_error, static_error=static_error)
    vertices = ((fit_vertices - built.offset) / built.scale).astype(np.float32)
    timings = prob.timings
    timings["finalise"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - prob.t_start
    return FitResult(
        vertices=vertices, faces=np.asarray(anim.faces).astype(np.int32), params=res.params.astype(np.float32),
        fit_error=fit_error, loss=res.fun, terms=res.terms, fit_vertices=fit_vertices.astype(np.float32),
        camera=built.camera, model=cfg.model.name, reference_frame=prob.reference_frame,
        n_evaluations=res.n_evaluations, n_casts=res.n_casts, history=res.history, stages=res.stages,
        timings=timings, preprocessing=list(built.notes), normalization=prob.normalization,
        interrupted=res.interrupted, message=res.message,
        param_groups=[{"name": g.name, "start": g.start, "stop": g.stop} for g in anim.groups],
        joints=None if built.joints is None else built.joints(res.params).astype(np.float32),
        joint_names=built.joint_names, objective=cfg.objective, config=cfg,
        match_stats=prob.matches.stats(), match_scales=prob.matches.scales, quality=quality, correspondence=record,
        refinement_terms=refinement_terms, tracks=prob.tracks,
        view_match_stats=[v.matches.stats() for v in prob.views], export=built.export,
        output_mesh=prob.output_mesh, feature_colours=_feature_colours(prob),
    )


def _feature_colours(prob: FitProblem) -> np.ndarray:
    """[L, h, w, 3] uint8 PCA colours of the first view's features, fixed by the reference
    frame's foreground (the reference mesh's footprint at feature resolution)."""
    from ..viz.preview import feature_pca_colours, footprint_on_grid

    fg = footprint_on_grid(prob.reference.footprint, prob.features.shape[2:])
    return feature_pca_colours(prob.features, fg, prob.reference_frame)


def solve(prob: FitProblem) -> FitResult:
    """The second half of :func:`fit`: run the chosen objective on a :func:`setup` problem
    (``time_limit``: one budget from here for every driver) and finalise the result."""
    from ..optim import optimize

    cfg = prob.config
    if prob.matches is None:
        raise ValueError("solve() needs the problem of setup() (setup_problem() does not match)")
    deadline = None if cfg.time_limit is None else optimize.clock() + cfg.time_limit
    L = prob.features.shape[0]
    basis = cosine_basis(L, cfg.model.n_basis, prob.reference_frame)
    if cfg.objective.startswith("correspondence"):
        res, record, refinement_terms = _run_correspondence(prob, basis, deadline)
    else:
        res, record, refinement_terms = _run_reference(prob, basis, deadline), None, None
    return _finalise(prob, res, record, refinement_terms)


def fit(mesh, camera, features, config: FitConfig | None = None, *, views=None, tracks=None,
        **overrides) -> FitResult:
    """Fit an animation of ``mesh`` to a feature video: :func:`setup` then :func:`solve`.

    mesh: a mesh file path or ``(vertices [N, 3], faces [M, 3])`` (``model="skin"``: a rigged
    .glb/.gltf or a loaded SkinAsset; smpl/smal/flame: the official model file);
    camera: a camera JSON path (torch ``params.json`` or opencv convention) or a
    :class:`~md_classic.core.camera.Camera` (mesh coordinates, video resolution);
    features: a feature file path or an array [L, A, h, w];
    config: a :class:`~md_classic.config.FitConfig` (default: the defaults); overrides: its
    flat keywords, e.g. ``model="skin"``, ``objective="reference"``, ``stages=2``,
    ``depth_weight=0.05``, ``time_limit=60`` (the table: :func:`md_classic.config.options_markdown`,
    ``md-classic options``; the keywords before FitConfig, ``options``,
    ``smooth_options`` and ``weights``, still work: :data:`md_classic.config.LEGACY_KEYWORDS`).
    views: further views of the same motion, a list of ``(camera, features)`` pairs (paths or
    objects as ``camera`` / ``features``; same frames, same reference frame, the same camera
    convention): the correspondence fit adds each view's match term (:func:`setup_view`), which
    pins down motion along the first camera's axis. The exact reference objective, the fit
    error and the quality signal stay those of the first view.
    tracks: 2-D point tracks of mesh vertices in the first view (a .npz path or a mapping with
    ``vertices`` [n], ``uv`` [L, n, 2] in video pixels, optional ``weight`` [L, n];
    :mod:`md_classic.io.tracks`), e.g. from a point tracker run on the RGB video: the
    correspondence fit uses them instead of matching the features (which still give the exact
    reference objective and the render cosine). Correspondence objectives only.
    Whatever was minimised, the result reports the exact reference objective.
    """
    result = solve(setup(mesh, camera, features, config, views=views, tracks=tracks, **overrides))
    # the files fitted: save() never replaces a folder holding one of them
    result.input_files = [os.fspath(p) for p in (mesh, camera, features, tracks, *(x for v in views or [] for x in v))
                          if isinstance(p, (str, os.PathLike))]
    return result
