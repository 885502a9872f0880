"""``FitConfig``: every option of a fit, in one frozen, validated schema.

This module is the single source of each option's default, per-model preset, validity check,
command-line flag (``md-classic fit``'s options are generated from the fields' metadata) and
record in ``report.json`` (its ``config`` section: the resolved values and which presets were
applied). It imports nothing heavy so that the CLI starts fast.

Groups (``FitConfig.<group>.<field>``; the flat keyword of :func:`md_classic.fit` in brackets)::

    objective [objective], render_loss [render_loss], backend [backend], time_limit [time_limit]
    model:          name [model], reference_frame, image_size, max_vertices, skin_index, n_basis, betas
    matching:       search [match_search], smoothing [match_smoothing], channels [match_channels]
    weights:        render, depth, smooth, fidelity, jacobian (the reference objective, torch
                    defaults), correspondence_depth, match, isometry, acceleration
                    [<name>_weight, e.g. depth_weight; or weights={...}]
    correspondence: schedule, ftol, njf_handles, fit_vertices  (the correspondence driver)
    reference:      n_stages [stages], inner_iterations, max_recasts, rtol, backtracks
                    (the frozen-face-id driver of the reference objective)
    refinement:     the same five [refine_stages, refine_inner_iterations, ...] (the
                    frozen-face-id driver of ``correspondence+render``'s refinement)
    output:         fps, preview, progress, strict

Rules (deliberate, documented in docs/report.md):

* Presets fill the fields whose default is ``None`` (:meth:`FitConfig.resolve`), each recorded
  in ``config.presets``: ``weights.correspondence_depth`` (rigs 0.3, NJF = ``weights.depth``),
  ``weights.acceleration`` (rigs 0.4, NJF 0), ``correspondence.njf_handles`` (NJF 32; 0 when
  the isometry prior is on, since it acts on per-face Jacobians), ``backend`` (``auto``) and
  ``model.n_basis`` (about L/2, once the video's length is known). Setting one weight never
  changes another weight's preset.
* ``time_limit`` is one budget in seconds for the whole optimisation (every driver: the
  correspondence fit, then the refinement with what is left, or the reference driver).
* The reference driver and the refinement have their own stage counts (4 and 1); nothing
  depends on whether another option was given.
* An option set away from its default that does not apply to the chosen model or objective
  is reported by one :class:`OptionWarning` and ignored (as ``scipy.optimize.minimize`` warns
  of unknown solver options).
* A bad value raises one :class:`~md_classic.errors.InputError` naming the keyword and flag.
"""
from __future__ import annotations

import math
import operator
import warnings
from dataclasses import dataclass, field, fields, is_dataclass, replace

from .errors import InputError

MODELS = ("njf", "skin", "smpl", "smal", "flame")
BODY_MODELS = ("smpl", "smal", "flame")
OBJECTIVES = ("correspondence", "correspondence+render", "reference")
RENDER_LOSSES = ("cosine", "mse")
BACKENDS = ("auto", "open3d", "embreex")
MATCH_SEARCHES = ("candidates", "exact")
ROBUST_PENALTIES = ("huber", "geman_mcclure", "l2")  # md_classic.matching.correspond.ROBUST (tested)

# Rigs, correspondence fits: the depth regulariser (relative view depths kept as in the
# reference frame) at 30x the torch weight resolves part of the depth ambiguity of 2-D matches
# (benchmarks/pose_fitting.py, README); NJF keeps the torch weight (its bends towards the
# camera are genuine depth motion, which the stronger prior suppressed).
RIG_CORRESPONDENCE_DEPTH_WEIGHT = 0.3
DEFAULT_NJF_HANDLES = 32  # benchmarks/pose_fitting.py NJF cases: 16-256 measured, README
# Rigs, correspondence fits: squared second difference of the joint rotations
# (md_classic.core.losses.acceleration_loss, group "body_pose" only: root motion and orientation keep
# their genuine accelerations, e.g. a jump's) damps the frame-to-frame jitter noisy matches put
# into the fit (benchmarks/pose_fitting.py; NJF: none).
RIG_ACCELERATION_WEIGHT = 0.4
RIG_ACCELERATION_GROUPS = ("body_pose",)
COARSE_SIGMA = 0.7  # md_classic.matching.correspond.COARSE_SIGMA (tested equal)
NOISY_SHARE = 0.3  # md_classic.matching.correspond.NOISY_SHARE (tested equal)
REPORT_SCHEMA_VERSION = 2  # report.json (docs/report.md); 1 = the unversioned layout before it


class OptionWarning(UserWarning):
    """An option was set that does not apply to the chosen model or objective (it is ignored)."""


# ----------------------------------------------------------------------------- field metadata

def option(default, help: str, *, key: str | None = None, flag: str | None = None, type=None,
           choices=None, parse=None, metavar=None, applies=None, action=None, preset: str | None = None):
    """A config field with its CLI/API metadata.

    key: the flat keyword of :func:`md_classic.fit` (default: group prefix + field name);
    flag: the CLI flag (default ``--`` + key with dashes); type: argparse type of the flag's
    value; parse: str -> value for flags that need more than ``type`` (errors as InputError);
    applies: (config) -> bool, when the option has an effect (else setting it warns);
    action: argparse ``store_true`` / ``store_false`` for booleans; preset: how ``None`` is
    resolved (help text)."""
    md = {"help": help, "key": key, "flag": flag, "type": type, "choices": choices, "parse": parse,
          "metavar": metavar, "applies": applies, "action": action, "preset": preset}
    if isinstance(default, (list, dict, set)):
        raise TypeError("config defaults must be immutable")
    return field(default=default, metadata=md)


def _is_correspondence(c) -> bool:
    return c.objective.startswith("correspondence")


def _is_njf_correspondence(c) -> bool:
    return c.model.name == "njf" and _is_correspondence(c)


def _is_rig(c) -> bool:
    return c.model.name != "njf"


def _fail(key: str, flag: str, problem: str):
    raise InputError(None, f"{key} {problem} ({flag})")


def _check_int(value, key, flag, lo, allow_none=False, what=""):
    if value is None and allow_none:
        return None
    try:
        if isinstance(value, bool):
            raise TypeError
        v = operator.index(value)
    except TypeError:
        if not (isinstance(value, float) and value.is_integer()):
            _fail(key, flag, f"must be an integer{what}, got {value!r}")
        v = int(value)
    if v < lo:
        _fail(key, flag, f"must be >= {lo}{what}, got {v}")
    return int(v)


def _check_float(value, key, flag, lo=None, positive=False, allow_none=False, what="", hi=None):
    if value is None and allow_none:
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        _fail(key, flag, f"must be a number{what}, got {value!r}")
    if isinstance(value, bool) or not math.isfinite(x):
        _fail(key, flag, f"must be a finite number{what}, got {value!r}")
    if positive and not x > 0:
        _fail(key, flag, f"must be > 0{what}, got {value!r}")
    if lo is not None and x < lo:
        _fail(key, flag, f"must be >= {lo:g}{what}, got {value!r}")
    if hi is not None and x > hi:
        _fail(key, flag, f"must be <= {hi:g}{what}, got {value!r}")
    return x


def _check_choice(value, key, flag, choices):
    if value not in choices:
        _fail(key, flag, f"must be one of {', '.join(choices)}; got {value!r}")
    return value


class _Group:
    """Shared behaviour of the config groups: validation through the fields' metadata."""

    _prefix = ""

    def _set(self, name, value):
        object.__setattr__(self, name, value)

    @classmethod
    def key_of(cls, f) -> str:
        return f.metadata.get("key") or cls._prefix + f.name

    @classmethod
    def flag_of(cls, f) -> str:
        return f.metadata.get("flag") or "--" + cls.key_of(f).replace("_", "-")

    def _where(self, name):
        f = next(f for f in fields(self) if f.name == name)
        return type(self).key_of(f), type(self).flag_of(f)


# ----------------------------------------------------------------------------- parsers (CLI text)

def parse_image_size(text: str) -> tuple[int, int]:
    """'704x1280' -> (704, 1280)."""
    try:
        h, w = (int(s) for s in str(text).lower().split("x"))
    except ValueError:
        raise InputError(None, f"--image-size must look like HxW (e.g. 704x1280), got {text!r}") from None
    if h < 1 or w < 1:
        raise InputError(None, f"--image-size must be positive, got {text!r}")
    return h, w


def parse_betas(text: str) -> tuple[float, ...]:
    """'0.5,-1' or a .npy file -> shape coefficients."""
    if str(text).endswith(".npy"):
        import numpy as np

        try:
            arr = np.load(text, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(text, f"cannot read betas ({e})") from None
        if arr.dtype.kind not in "fiu" or arr.size > 10_000:
            raise InputError(text, f"betas must be at most 10000 numbers, got {arr.dtype} {list(arr.shape)}")
        return tuple(float(x) for x in arr.ravel())
    try:
        return tuple(float(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise InputError(None, f"--betas must be numbers or a .npy file, got {text!r}") from None


def parse_schedule(text: str) -> tuple[tuple[str, int], ...]:
    """'huber:150,geman_mcclure:150' -> (("huber", 150), ("geman_mcclure", 150))."""
    out = []
    for item in filter(None, (s.strip() for s in str(text).split(","))):
        name, sep, n = item.partition(":")
        try:
            out.append((name.strip(), int(n)))
        except ValueError:
            raise InputError(None, f"--schedule expects penalty:iterations pairs "
                                   f"(e.g. huber:150,geman_mcclure:150), got {item!r}") from None
    return tuple(out)


def parse_fit_vertices(text: str):
    """CLI: 0 = all vertices (None)."""
    try:
        n = int(text)
    except ValueError:
        raise InputError(None, f"--fit-vertices must be an integer, got {text!r}") from None
    return None if n == 0 else n


def parse_weights(text: str) -> dict:
    """'render=5,depth=0.01' -> {"render": 5.0, "depth": 0.01} (names checked by WeightsConfig)."""
    out = {}
    for item in filter(None, str(text).split(",")):
        k, sep, v = item.partition("=")
        if not sep:
            raise InputError(None, f"--weights expects name=value pairs, got {item!r}")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise InputError(None, f"--weights: {v!r} is not a number") from None
    return out


# ----------------------------------------------------------------------------- groups

# experimental candidate matching (issue 14; md_classic.optim.ambiguity.AMBIGUITY_MODES, tested equal)
AMBIGUITY_MODES = ("off", "candidates", "tracked", "parts")
# the correspondence fit's handling of look-alike parts (md_classic.matching.lookalike)
LOOKALIKE_MODES = ("auto", "on", "off")

@dataclass(frozen=True)
class ModelConfig(_Group):
    """The animation model and the problem's frame."""

    name: str = option("njf", "animation model: njf (any mesh), skin (rigged .glb/.gltf), smpl/smal/flame "
                              "(the official model file as the mesh)", key="model", choices=MODELS)
    reference_frame: int | None = option(None, "the video frame the mesh's pose matches", type=int,
                                         preset="the frame `md-classic features` recorded, else 0")
    image_size: tuple | None = option(None, "video resolution HxW for params.json cameras", parse=parse_image_size,
                                      metavar="HxW", preset="704x1280 for params.json cameras")
    max_vertices: int = option(8000, "njf: decimate the mesh above this many vertices", type=int,
                               applies=lambda c: c.model.name == "njf")
    skin_index: int | None = option(None, "skin: the skin to fit when the .glb/.gltf has several (every mesh "
                                          "bound to it is fitted and animated)", type=int, metavar="N",
                                    preset="the file's only skin", applies=lambda c: c.model.name == "skin")
    n_basis: int | None = option(None, "temporal basis size (cosine modes per parameter)", key="n_basis",
                                 flag="--basis", type=int, preset="about L/2 for L frames")
    betas: tuple | None = option(None, "smpl/smal/flame: shape coefficients, comma-separated numbers or a .npy "
                                       "file", parse=parse_betas, preset="zeros",
                                 applies=lambda c: c.model.name in BODY_MODELS)

    def __post_init__(self):
        _check_choice(self.name, *self._where("name"), MODELS)
        self._set("reference_frame", _check_int(self.reference_frame, *self._where("reference_frame"), 0,
                                                allow_none=True))
        if self.image_size is not None:
            size = self.image_size
            if isinstance(size, str):
                size = parse_image_size(size)
            try:
                size = tuple(int(s) for s in size)
            except (TypeError, ValueError):
                _fail(*self._where("image_size"), f"must be (H, W), got {self.image_size!r}")
            if len(size) != 2 or min(size) < 1:
                _fail(*self._where("image_size"), f"must be two positive integers (H, W), got {self.image_size!r}")
            self._set("image_size", size)
        self._set("max_vertices", _check_int(self.max_vertices, *self._where("max_vertices"), 4))
        self._set("skin_index", _check_int(self.skin_index, *self._where("skin_index"), 0, allow_none=True))
        self._set("n_basis", _check_int(self.n_basis, *self._where("n_basis"), 1, allow_none=True,
                                        what=" (cosine modes; None for the default)"))
        if self.betas is not None:
            b = self.betas
            if isinstance(b, str):
                b = parse_betas(b)
            try:
                b = tuple(float(x) for x in (b.ravel() if hasattr(b, "ravel") else b))
            except (TypeError, ValueError):
                _fail(*self._where("betas"), f"must be numbers, got {self.betas!r}")
            if not all(math.isfinite(x) for x in b):
                _fail(*self._where("betas"), "must be finite numbers")
            self._set("betas", b)


@dataclass(frozen=True)
class MatchingConfig(_Group):
    """Matching vertices into the frames by feature (every objective: the quality signal; the
    correspondence objectives fit them)."""

    _prefix = "match_"
    search: str = option("candidates", "matching search: candidates (exact scores over the pixels an approximate "
                                       "search keeps) or exact (every pixel at full channels; the same matches "
                                       "up to rare near-ties, slower)", choices=MATCH_SEARCHES)
    smoothing: float = option(COARSE_SIGMA, "coarse matching scale: a Gaussian of SIGMA feature pixels (0 = off); "
                                            "coarse matches fill in where the fine ones fail their check",
                              type=float, metavar="SIGMA")
    channels: int | None = option(None, "match in the top N principal directions of the reference features "
                                        "(faster at high channel counts; off by default)", type=int, metavar="N")
    noisy_share: float = option(NOISY_SHARE, "noisy features: where the fine and the coarse matches lie over 2 "
                                             "feature pixels apart on more than SHARE of the pairs both found, "
                                             "those pairs are dropped (1 = never)", type=float, metavar="SHARE")

    def __post_init__(self):
        _check_choice(self.search, *self._where("search"), MATCH_SEARCHES)
        self._set("noisy_share", _check_float(self.noisy_share, *self._where("noisy_share"), lo=0.0, hi=1.0,
                                              what=" (a share; 1 = never)"))
        self._set("smoothing", _check_float(self.smoothing, *self._where("smoothing"), lo=0.0,
                                            what=" feature pixels (0 = off)"))
        self._set("channels", _check_int(self.channels, *self._where("channels"), 1, allow_none=True))


_REFERENCE_WEIGHTS = ("render", "depth", "smooth", "fidelity", "jacobian")


@dataclass(frozen=True)
class WeightsConfig(_Group):
    """Loss weights: the reference objective's five (torch defaults) and the correspondence
    objective's own."""

    _prefix = ""
    render: float = option(5.0, "render term of the reference objective", key="render_weight", type=float)
    depth: float = option(0.01, "depth regulariser of the reference objective", key="depth_weight", type=float)
    smooth: float = option(0.1, "temporal smoothness regulariser", key="smooth_weight", type=float)
    fidelity: float = option(0.01, "fidelity (parameter size) regulariser", key="fidelity_weight", type=float)
    jacobian: float = option(0.5, "njf: Jacobian regulariser", key="jacobian_weight", type=float)
    correspondence_depth: float | None = option(
        None, "depth regulariser of the correspondence objective", key="correspondence_depth_weight", type=float,
        applies=_is_correspondence, preset=f"rigs {RIG_CORRESPONDENCE_DEPTH_WEIGHT}, njf = depth")
    match: float = option(1.0, "match (robust reprojection) term of the correspondence objective",
                          key="match_weight", type=float, applies=_is_correspondence)
    isometry: float = option(0.0, "njf, correspondence objectives: isometry prior (penalises stretch, not "
                                  "bends; turns the handles off)", key="isometry_weight", type=float,
                             applies=_is_njf_correspondence)
    acceleration: float | None = option(None, "correspondence objectives: temporal acceleration prior on the "
                                              "joint rotations", key="acceleration_weight", type=float,
                                        applies=_is_correspondence,
                                        preset=f"rigs {RIG_ACCELERATION_WEIGHT}, njf 0")

    NAMES = ("render", "depth", "smooth", "fidelity", "jacobian", "correspondence_depth", "match",
             "isometry", "acceleration")

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in ("correspondence_depth", "acceleration"):
                continue
            self._set(f.name, _check_float(v, *self._where(f.name), lo=0.0))

    def loss_weights(self, correspondence: bool = False):
        """The :class:`~md_classic.core.losses.LossWeights` of the reference objective (or, with
        ``correspondence``, of the correspondence objective: its own depth weight)."""
        from .core.losses import LossWeights

        kw = {n: getattr(self, n) for n in _REFERENCE_WEIGHTS}
        if correspondence:
            kw["depth"] = self.depth if self.correspondence_depth is None else self.correspondence_depth
        return LossWeights(**kw)


@dataclass(frozen=True)
class CorrespondenceConfig(_Group):
    """The correspondence driver (:func:`md_classic.optim.optimize.minimize_smooth`) and its model."""

    _prefix = ""
    schedule: tuple = option((("huber", 150), ("geman_mcclure", 150)),
                             "robust penalties and their L-BFGS iterations, in order "
                             "(huber:150,geman_mcclure:150)", parse=parse_schedule, metavar="PENALTY:N,...",
                             applies=_is_correspondence)
    ftol: float | None = option(None, "L-BFGS-B's relative-decrease stop of the correspondence fit "
                                      "(default scipy's)", type=float, applies=_is_correspondence)
    njf_handles: int | None = option(None, "njf: smooth handle fields spanning the Jacobians in the "
                                           "correspondence fit (0 = free per-face Jacobians)", type=int,
                                     applies=_is_njf_correspondence,
                                     preset=f"{DEFAULT_NJF_HANDLES}; 0 with the isometry prior")
    ambiguity: str = option("off", "experimental: keep a second candidate match where two places score alike "
                                   "(mirror limbs) and choose between them: candidates (EM from the first "
                                   "matches), tracked (windows outwards from the reference frame), parts (rig "
                                   "part swaps tested on the render objective); docs/issue14_realistic_features.md",
                            choices=AMBIGUITY_MODES, applies=_is_correspondence)
    lookalike: str = option("auto", "where distant parts look alike (mirror limbs): ambiguous matches take the "
                                    "candidate that continues the vertex's motion, and a first fit's pose drops "
                                    "the matches of vertices it shows in no feature pixel; auto: when 14% of the "
                                    "reference vertices have a distant look-alike, on, off",
                            choices=LOOKALIKE_MODES, applies=_is_correspondence)
    fit_vertices: int | None = option(None, "correspondence fit over at most N vertices spread by farthest-point "
                                            "sampling (faster on dense meshes, costs accuracy; 0 or none = all)",
                                      parse=parse_fit_vertices, metavar="N", applies=_is_correspondence)

    def __post_init__(self):
        _check_choice(self.ambiguity, *self._where("ambiguity"), AMBIGUITY_MODES)
        sched = self.schedule
        if isinstance(sched, str):
            sched = parse_schedule(sched)
        try:
            sched = tuple((str(r), int(n)) for r, n in sched)
        except (TypeError, ValueError):
            _fail(*self._where("schedule"), f"must be (penalty, iterations) pairs, got {self.schedule!r}")
        if not sched:
            _fail(*self._where("schedule"), "must name at least one (penalty, iterations) stage")
        for r, n in sched:
            _check_choice(r, "schedule penalty", "--schedule", ROBUST_PENALTIES)
            if n < 1:
                _fail(*self._where("schedule"), f"iterations must be >= 1, got {r}:{n}")
        self._set("schedule", sched)
        self._set("ftol", _check_float(self.ftol, *self._where("ftol"), positive=True, allow_none=True))
        self._set("njf_handles", _check_int(self.njf_handles, *self._where("njf_handles"), 0, allow_none=True,
                                            what=" (0 = per-face Jacobians)"))
        _check_choice(self.lookalike, *self._where("lookalike"), LOOKALIKE_MODES)
        self._set("fit_vertices", _check_int(self.fit_vertices, *self._where("fit_vertices"), 1, allow_none=True,
                                             what=" (None for all vertices)"))


@dataclass(frozen=True)
class ReferenceConfig(_Group):
    """The frozen-face-id driver (:func:`md_classic.optim.optimize.minimize_frozen`) of the reference
    objective."""

    _prefix = ""
    n_stages: int = option(4, "curriculum stages (growing frame windows)", key="stages", type=int,
                           applies=lambda c: c.objective == "reference")
    inner_iterations: int = option(15, "L-BFGS iterations per frozen-face-id solve", type=int,
                                   applies=lambda c: c.objective == "reference")
    max_recasts: int = option(6, "re-casts (frozen-face-id solves) per stage", type=int,
                              applies=lambda c: c.objective == "reference")
    rtol: float = option(1e-4, "a stage ends once a re-cast improves its window objective by less (relative)",
                         type=float, applies=lambda c: c.objective == "reference")
    backtracks: int = option(2, "step halvings after a re-cast made the exact objective worse", type=int,
                             applies=lambda c: c.objective == "reference")

    def __post_init__(self):
        for n in ("n_stages", "inner_iterations", "max_recasts"):
            self._set(n, _check_int(getattr(self, n), *self._where(n), 1))
        self._set("backtracks", _check_int(self.backtracks, *self._where("backtracks"), 0))
        self._set("rtol", _check_float(self.rtol, *self._where("rtol"), lo=0.0))

    def options(self, time_limit=None):
        """The driver's :class:`~md_classic.optim.optimize.OptimizeOptions`."""
        from .optim.optimize import OptimizeOptions

        return OptimizeOptions(n_stages=self.n_stages, inner_iterations=self.inner_iterations,
                               max_recasts=self.max_recasts, rtol=self.rtol, backtracks=self.backtracks,
                               time_limit=time_limit)


def _is_refined(c) -> bool:
    return c.objective == "correspondence+render"


@dataclass(frozen=True)
class RefinementConfig(ReferenceConfig):
    """The frozen-face-id driver of ``correspondence+render``'s refinement (one stage: the
    correspondence fit has already covered every frame)."""

    _prefix = "refine_"
    n_stages: int = option(1, "refinement curriculum stages", type=int, key="refine_stages", applies=_is_refined)
    inner_iterations: int = option(15, "refinement: L-BFGS iterations per solve", type=int, applies=_is_refined)
    max_recasts: int = option(6, "refinement: re-casts per stage", type=int, applies=_is_refined)
    rtol: float = option(1e-4, "refinement: relative stop of a stage", type=float, applies=_is_refined)
    backtracks: int = option(2, "refinement: step halvings after a worse re-cast", type=int, applies=_is_refined)


@dataclass(frozen=True)
class OutputConfig(_Group):
    """What the run writes and prints."""

    _prefix = ""
    fps: float = option(16.0, "animation.glb frame rate", type=float)
    preview: bool = option(True, "skip preview.gif", flag="--no-preview", action="store_false")
    progress: bool = option(True, "no progress output", flag="--quiet", action="store_false")
    strict: bool = option(False, "exit with code 3 when the quality check fails (outputs are still written)",
                          action="store_true")

    def __post_init__(self):
        self._set("fps", _check_float(self.fps, *self._where("fps"), positive=True))
        for n in ("preview", "progress", "strict"):
            if not isinstance(getattr(self, n), bool):
                _fail(*self._where(n), f"must be True or False, got {getattr(self, n)!r}")


GROUPS = {"model": ModelConfig, "matching": MatchingConfig, "weights": WeightsConfig,
          "correspondence": CorrespondenceConfig, "reference": ReferenceConfig,
          "refinement": RefinementConfig, "output": OutputConfig}


@dataclass(frozen=True)
class FitConfig(_Group):
    """Every option of :func:`md_classic.fit` (see the module docstring for groups and rules).

    Build one with ``FitConfig(...)``, :meth:`from_kwargs` (flat keywords) or
    :meth:`replace`; :meth:`resolve` fills the presets."""

    objective: str = option("correspondence", "what to minimise: correspondence (match vertices by feature, fit a "
                                              "robust reprojection loss plus the reference regularisers), "
                                              "correspondence+render (then refine on the reference objective) or "
                                              "reference (the torch objective with frozen face ids and re-casts)",
                            choices=OBJECTIVES)
    render_loss: str = option("cosine", "render loss of the reference objective: cosine (features) or mse (the "
                                        "paper's RGB baseline: the features are then a rendered colour video)",
                              choices=RENDER_LOSSES)
    backend: str = option("auto", "ray-casting front-end (auto: embreex for the correspondence fit, open3d for "
                                  "the re-casting objectives)", choices=BACKENDS)
    time_limit: float | None = option(None, "stop optimising after this many seconds (one budget for every "
                                            "driver)", type=float, metavar="SECONDS")
    model: ModelConfig = field(default_factory=ModelConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    weights: WeightsConfig = field(default_factory=WeightsConfig)
    correspondence: CorrespondenceConfig = field(default_factory=CorrespondenceConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    # set by resolve(): the presets applied, as "field=value (reason)" strings
    presets: tuple = field(default=(), metadata={"internal": True})

    def __post_init__(self):
        _check_choice(self.objective, *self._where("objective"), OBJECTIVES)
        _check_choice(self.render_loss, *self._where("render_loss"), RENDER_LOSSES)
        _check_choice(self.backend, *self._where("backend"), BACKENDS)
        self._set("time_limit", _check_float(self.time_limit, *self._where("time_limit"), lo=0.0, allow_none=True,
                                             what=" seconds"))
        for name, cls in GROUPS.items():
            v = getattr(self, name)
            if isinstance(v, dict):
                v = cls(**v)
            if type(v) is not cls:
                raise TypeError(f"FitConfig.{name} must be a {cls.__name__}, got {type(v).__name__}")
            self._set(name, v)
        self._set("presets", tuple(self.presets))

    # ------------------------------------------------------------------ building

    def replace(self, **kw) -> "FitConfig":
        """A copy with fields replaced (group fields by group objects or dicts of their fields)."""
        out = {}
        for k, v in kw.items():
            if k in GROUPS and isinstance(v, dict):
                v = replace(getattr(self, k), **v)
            out[k] = v
        return replace(self, **out)

    @classmethod
    def from_kwargs(cls, base: "FitConfig | None" = None, **kw) -> "FitConfig":
        """``base`` (default: the defaults) with the flat keywords of :func:`md_classic.fit`
        applied (see :func:`option_table`; legacy keywords: :data:`LEGACY_KEYWORDS`)."""
        cfg = base or cls()
        per_group: dict[str, dict] = {}
        top: dict = {}
        kw = dict(kw)
        _apply_legacy(kw, per_group, top)
        table = keyword_table()
        for k, v in kw.items():
            if k in GROUPS and (isinstance(v, dict) or is_dataclass(v)):
                per_group.setdefault(k, {}).update(v if isinstance(v, dict) else
                                                   {f.name: getattr(v, f.name) for f in fields(v)})
                continue
            if k not in table:
                raise TypeError(f"fit() got an unexpected keyword argument {k!r} "
                                f"(options: {', '.join(sorted(table))})")
            group, name = table[k]
            if group is None:
                top[name] = v
            else:
                per_group.setdefault(group, {})[name] = v
        legacy_refinement = per_group.pop("_legacy_refinement", None)
        if legacy_refinement is not None and top.get("objective", cfg.objective) == "correspondence+render":
            per_group.setdefault("refinement", {}).update(legacy_refinement)
        for g, vals in per_group.items():
            top[g] = replace(getattr(cfg, g), **vals)
        return replace(cfg, **top) if top else cfg

    # ------------------------------------------------------------------ resolving

    def resolve(self, n_frames: int | None = None, *, warn: bool = True) -> "FitConfig":
        """This config with every applicable preset filled (recorded in ``presets``), non-
        applicable options warned about (:class:`OptionWarning`); n_frames: the video's
        length, for the basis size."""
        presets = list(self.presets)
        c = self
        m, w, corr = c.model, c.weights, c.correspondence
        if warn:
            _warn_unused(c)
        wkw, ckw, top, mkw = {}, {}, {}, {}
        rig = m.name != "njf"
        if _is_correspondence(c):
            if w.correspondence_depth is None:
                wkw["correspondence_depth"] = RIG_CORRESPONDENCE_DEPTH_WEIGHT if rig else w.depth
                presets.append(f"weights.correspondence_depth={wkw['correspondence_depth']:g} "
                               + ("(rig correspondence preset)" if rig else "(njf: = weights.depth)"))
            if w.acceleration is None:
                wkw["acceleration"] = RIG_ACCELERATION_WEIGHT if rig else 0.0
                presets.append(f"weights.acceleration={wkw['acceleration']:g} ({'rig' if rig else 'njf'} preset)")
            if m.name == "njf":
                if w.isometry and corr.fit_vertices is not None:
                    warnings.warn("fit_vertices (--fit-vertices) is ignored with the isometry prior (it acts on "
                                  "every face)", OptionWarning, stacklevel=3)
                    ckw["fit_vertices"] = None
                if corr.njf_handles is None:
                    ckw["njf_handles"] = 0 if w.isometry else DEFAULT_NJF_HANDLES
                    presets.append(f"correspondence.njf_handles={ckw['njf_handles']} "
                                   + ("(the isometry prior acts on per-face Jacobians)" if w.isometry
                                      else "(njf preset)"))
                elif corr.njf_handles and w.isometry:
                    warnings.warn(f"njf_handles={corr.njf_handles} (--njf-handles) is ignored with the isometry "
                                  "prior (it acts on per-face Jacobians)", OptionWarning, stacklevel=3)
                    ckw["njf_handles"] = 0
        if c.backend == "auto":
            top["backend"] = resolve_backend(c.backend, c.objective)
            presets.append(f"backend={top['backend']} (auto: "
                           + ("the correspondence fit casts few rays" if top["backend"] == "embreex"
                              else "re-casting objective or open3d already loaded") + ")")
        if n_frames is not None and m.n_basis is None:
            from .core.basis import default_n_basis

            mkw["n_basis"] = int(default_n_basis(int(n_frames)))
            presets.append(f"model.n_basis={mkw['n_basis']} (default for {int(n_frames)} frames)")
        if wkw:
            top["weights"] = replace(w, **wkw)
        if ckw:
            top["correspondence"] = replace(corr, **ckw)
        if mkw:
            top["model"] = replace(m, **mkw)
        return replace(c, presets=tuple(presets), **top)

    # ------------------------------------------------------------------ recording

    def to_dict(self) -> dict:
        """JSON-ready nested dict (the report's ``config`` section)."""
        def conv(v):
            if isinstance(v, tuple):
                return [conv(x) for x in v]
            return v

        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if is_dataclass(v):
                out[f.name] = {g.name: conv(getattr(v, g.name)) for g in fields(v)}
            else:
                out[f.name] = conv(v)
        return out


def resolve_backend(backend: str, objective: str) -> str:
    """``"auto"``: embreex for the correspondence fit, open3d otherwise (or once loaded).

    The correspondence fit casts rays 17 times (the reference frame at video resolution, every
    frame once at the end), so importing open3d (0.5-1.3 s, half of it its plotly
    visualisation) costs more than its faster casts save; the reference objective re-casts
    hundreds of times, where open3d's 3-4x faster casts win (benchmarks/raycast.py). Both give
    the same face ids (tested).
    """
    import sys

    if backend != "auto":
        return backend
    if objective == "correspondence" and "open3d" not in sys.modules:
        return "embreex"
    return "open3d"


# ----------------------------------------------------------------------------- tables

def iter_options():
    """(group name or None, group class, field) of every user option, in schema order."""
    for f in fields(FitConfig):
        if f.name in GROUPS:
            cls = GROUPS[f.name]
            for g in fields(cls):
                yield f.name, cls, g
        elif not f.metadata.get("internal"):
            yield None, FitConfig, f


def keyword_table() -> dict:
    """flat keyword -> (group or None, field name)."""
    return {cls.key_of(f): (group, f.name) for group, cls, f in iter_options()}


def _default_text(cls, f) -> str:
    if f.metadata.get("preset"):
        return f.metadata["preset"]
    d = f.default
    if d is None:
        return "none"
    if isinstance(d, tuple) and d and isinstance(d[0], tuple):
        return ",".join(f"{a}:{b}" for a, b in d)
    if isinstance(d, bool):
        return "on" if d else "off"
    return f"{d:g}" if isinstance(d, float) else str(d)


def option_table() -> list[dict]:
    """One row per option: field path, keyword, CLI flag, default, choices, help."""
    rows = []
    for group, cls, f in iter_options():
        rows.append({"field": f"{group}.{f.name}" if group else f.name, "keyword": cls.key_of(f),
                     "flag": cls.flag_of(f), "default": _default_text(cls, f),
                     "choices": f.metadata.get("choices"), "help": f.metadata["help"]})
    return rows


def options_markdown() -> str:
    """The options table as markdown (for the README): ``md-classic options``."""
    lines = ["| flag | `fit()` keyword | default | meaning |", "|---|---|---|---|"]
    for r in option_table():
        meaning = r["help"] + (f" ({' / '.join(r['choices'])})" if r["choices"] else "")
        lines.append(f"| `{r['flag']}` | `{r['keyword']}` | {r['default']} | {meaning.replace('|', '/')} |")
    return "\n".join(lines)


def add_arguments(parser) -> None:
    """Add every FitConfig option as a flag of ``parser`` (one argument group per config group).

    Flags default to ``argparse.SUPPRESS``: only the flags given reach :func:`from_cli`, so the
    config's own defaults and presets apply to the rest."""
    import argparse

    groups = {}
    for group, cls, f in iter_options():
        if group not in groups:
            groups[group] = parser if group is None else parser.add_argument_group(
                f"{group} options", (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " "))
        md = f.metadata
        kw = {"dest": cls.key_of(f), "default": argparse.SUPPRESS}
        help_ = md["help"]
        if md.get("action"):
            kw["action"] = md["action"]
        else:
            if md.get("choices"):
                kw["choices"] = md["choices"]
            if md.get("type") is not None and md.get("parse") is None:
                kw["type"] = md["type"]
            if not md.get("choices"):
                kw["metavar"] = md.get("metavar") or {int: "N", float: "X"}.get(md.get("type"), "VALUE")
            help_ += f" (default: {_default_text(cls, f)})"
        kw["help"] = help_.replace("%", "%%")
        groups[group].add_argument(cls.flag_of(f), **kw)
    parser.add_argument("--weights", dest="weights", default=argparse.SUPPRESS, metavar="NAME=VALUE,...",
                        help="several loss weights at once, e.g. render=5,depth=0.01 (names: "
                             + ", ".join(WeightsConfig.NAMES) + ")")


def from_cli(args, base: FitConfig | None = None) -> FitConfig:
    """The FitConfig of parsed ``md-classic fit`` arguments (only the flags given override)."""
    given = vars(args)
    kw = {}
    parsers = {cls.key_of(f): f.metadata.get("parse") for _, cls, f in iter_options()}
    for k, p in parsers.items():
        if k in given:
            kw[k] = p(given[k]) if p is not None else given[k]
    if "weights" in given:
        kw["weights"] = parse_weights(given["weights"])
    return FitConfig.from_kwargs(base, **kw)


# ----------------------------------------------------------------------------- legacy keywords

LEGACY_KEYWORDS = {
    "options": "OptimizeOptions -> reference.* and refinement.* (n_stages, inner_iterations, max_recasts, "
               "rtol, backtracks; as before, the refinement used the same options when given); its "
               "time_limit -> time_limit",
    "smooth_options": "SmoothOptions -> correspondence.schedule, correspondence.ftol; its time_limit -> time_limit",
    "weights": "a LossWeights -> the five reference weights and weights.correspondence_depth (= its depth: a "
               "complete LossWeights is what both objectives use, as before); a dict -> only the weights named "
               "(any of WeightsConfig.NAMES)",
    "objective=None / match_smoothing=None / fit_vertices=None": "the default",
    "progress": "output.progress",
}


def _apply_legacy(kw: dict, per_group: dict, top: dict) -> None:
    """Map the keywords of md_classic.fit before FitConfig onto config fields (in place)."""
    limits = []
    if kw.get("objective", "") is None:
        kw.pop("objective")
    if "match_smoothing" in kw and kw["match_smoothing"] is None:
        kw.pop("match_smoothing")
    if "options" in kw:
        opt = kw.pop("options")
        if opt is not None:
            vals = {"n_stages": opt.n_stages, "inner_iterations": opt.inner_iterations,
                    "max_recasts": opt.max_recasts, "rtol": opt.rtol, "backtracks": opt.backtracks}
            per_group.setdefault("reference", {}).update(vals)
            # the refinement used them too (applied in from_kwargs once the objective is known)
            per_group["_legacy_refinement"] = vals
            if opt.time_limit is not None:
                limits.append(opt.time_limit)
    if "smooth_options" in kw:
        so = kw.pop("smooth_options")
        if so is not None:
            per_group.setdefault("correspondence", {}).update(schedule=so.schedule, ftol=so.ftol)
            if so.time_limit is not None:
                limits.append(so.time_limit)
    if limits:
        if kw.get("time_limit") is not None:
            limits.append(kw["time_limit"])
        kw["time_limit"] = min(limits)
    if "weights" in kw:
        wts = kw.pop("weights")
        if wts is not None:
            g = per_group.setdefault("weights", {})
            if isinstance(wts, dict):
                unknown = sorted(set(wts) - set(WeightsConfig.NAMES))
                if unknown:
                    raise InputError(None, f"unknown loss weight(s) {', '.join(map(repr, unknown))} in weights "
                                           f"(--weights); names: {', '.join(WeightsConfig.NAMES)}")
                g.update(wts)
            elif is_dataclass(wts):  # LossWeights
                d = {f.name: getattr(wts, f.name) for f in fields(wts)}
                g.update(d, correspondence_depth=d["depth"])
            else:
                raise InputError(None, f"weights must be a LossWeights or a dict, got {type(wts).__name__}")


def _warn_unused(c: FitConfig) -> None:
    """One OptionWarning naming every option set away from its default that has no effect."""
    unused = []
    for group, cls, f in iter_options():
        pred = f.metadata.get("applies")
        if pred is None or pred(c):
            continue
        value = getattr(getattr(c, group) if group else c, f.name)
        if value != f.default:
            unused.append(f"{cls.key_of(f)} ({cls.flag_of(f)})")
    if unused:
        warnings.warn(f"options that do not apply to model {c.model.name!r} with objective {c.objective!r} "
                      f"are ignored: {', '.join(unused)}", OptionWarning, stacklevel=3)
