"""``md-classic features``: the GPU side's per-step activation dumps -> one feature video file.

Dump layout (the one the torch code's ``run.py`` reads back with ``read_and_delete``): a folder
of ``features_{step}.pt`` files, one per 0-based denoising step, each ``torch.save`` of a tensor
``[L, C, h, w]`` (the hooked U-Net block's output for the L frames). md_classic also accepts
``features_{step}_{layer}.pt`` and a dict ``{layer name: tensor}`` per file, for dumps of
several layers, and ``.npy`` / ``.safetensors`` files named the same way. Files are read
without torch (:func:`md_classic.io.safe_pickle.load_torch_file`: memory-mapped, nothing but
tensors and plain containers unpickled).

The output is a safetensors file with one tensor ``features`` ``[L, A, h, w]`` float16 (the
chosen step and layer, as dumped: ``fit`` normalises each pixel) and string metadata: model,
layer, step, resolutions, the reference frame (with how it was chosen) and the outlier report.

Two analyses follow the torch code exactly:

* **reference frame** (DynamiCrafter; paper supplement, ``modified_dynamicrafter.py``): for each
  pair of consecutive steps, every frame's mean (over pixels) cosine similarity between its
  features at the two steps, z-scored over the frames (torch's unbiased std, + 1e-8); the sums
  over all pairs up to the fitting step; the reference frame maximises the sum.
* **outlier frames** (``scripts/base_mesh.py`` ``latent_heuristic``): features normalised per
  pixel, S[i, j] = mean over pixels of cos(frame i, frame j) for i != j, S[i, i] = 0; a frame
  whose column mean S[:, j].mean() (dividing by L, zero diagonal included) is <= 0.1 is an
  outlier. Reported per frame, never applied (the published ``run.py`` calls the fit with
  ``use_heuristic=False``).
"""
from __future__ import annotations

import json
import os
import re

import numpy as np

from ..errors import InputError
from .video_models import VIDEO_MODELS, model_for_feature_size, video_model_spec

OUTLIER_THRESHOLD = 0.1  # the torch code's latent_heuristic
_DUMP_RE = re.compile(r"^features_(\d+)(?:_(.+?))?\.(pt|pth|npy|safetensors)$")
_CHUNK_BYTES = 16 * 2**20  # float32 working set of the pixel-chunked similarity sums
WRITTEN_BY = "md_classic features"


# ----------------------------------------------------------------------------- reading dumps

def find_dumps(paths) -> list[tuple[int, str | None, str]]:
    """(step, layer from the name or None, path) of every dump file in ``paths`` (folders or files),
    sorted by step. A file whose name does not follow ``features_{step}[_{layer}].pt`` is refused."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    found = []
    for p in map(os.fspath, paths):
        if os.path.isdir(p):
            names = sorted(n for n in os.listdir(p) if _DUMP_RE.match(n))
            if not names:
                raise InputError(p, "no dump files named features_{step}.pt in this folder")
            found += [(p, os.path.join(p, n)) for n in names]
        elif os.path.isfile(p):
            if not _DUMP_RE.match(os.path.basename(p)):
                raise InputError(p, "dump file names must look like features_{step}.pt "
                                    "(the 0-based diffusion step), optionally features_{step}_{layer}.pt")
            found.append((os.path.dirname(p), p))
        else:
            raise InputError(p, "file not found")
    out = []
    for _, f in found:
        m = _DUMP_RE.match(os.path.basename(f))
        out.append((int(m.group(1)), m.group(2), f))
    return sorted(out, key=lambda x: (x[0], x[1] or ""))


def _as_video(path: str, name: str, arr) -> np.ndarray:
    if not isinstance(arr, np.ndarray):
        raise InputError(path, f"{name} holds a {type(arr).__name__}, not a tensor")
    a = arr[0] if arr.ndim == 5 and arr.shape[0] == 1 else arr
    if a.ndim != 4 or 0 in a.shape:
        raise InputError(path, f"{name} has shape {list(arr.shape)}; expected [L, C, h, w] "
                               "(frames, channels, height, width)")
    if a.dtype.kind != "f":
        raise InputError(path, f"{name} has dtype {a.dtype}; expected floating point")
    return a


def read_dump(path: str, layer_from_name: str | None) -> dict[str | None, np.ndarray]:
    """{layer name (None: unnamed) -> [L, C, h, w] array (memory-mapped where possible)}."""
    ext = os.path.splitext(path)[1].lower()
    if ext in (".pt", ".pth"):
        from ..io.safe_pickle import load_torch_file

        obj = load_torch_file(path)
        if isinstance(obj, np.ndarray):
            return {layer_from_name: _as_video(path, "the tensor", obj)}
        if isinstance(obj, dict) and obj and all(isinstance(k, str) for k in obj):
            if layer_from_name is not None:
                raise InputError(path, "a file named for one layer must hold one tensor, not a dict")
            return {k: _as_video(path, f"layer {k!r}", v) for k, v in obj.items()}
        raise InputError(path, f"the file holds a {type(obj).__name__}; expected a tensor [L, C, h, w] "
                               "or a dict {layer name: tensor}")
    from ..io.features import load_features

    return {layer_from_name: load_features(path)}


class Dumps:
    """Every (step, layer) activation found, read lazily. ``arrays[(step, layer)]`` -> [L, C, h, w]."""

    def __init__(self, paths):
        self.files = find_dumps(paths)
        self.arrays: dict[tuple[int, str | None], np.ndarray] = {}
        self.source: dict[tuple[int, str | None], str] = {}
        for step, layer, path in self.files:
            for name, arr in read_dump(path, layer).items():
                key = (step, name)
                if key in self.arrays:
                    raise InputError(path, f"step {step} layer {name or '(unnamed)'} appears twice "
                                           f"(also in {self.source[key]})")
                self.arrays[key], self.source[key] = arr, path
        shapes = {a.shape for a in self.arrays.values()}
        by_layer: dict[str | None, set] = {}
        for (s, n), a in self.arrays.items():
            by_layer.setdefault(n, set()).add(a.shape)
        for n, sh in by_layer.items():
            if len(sh) > 1:
                raise InputError(self.source[next(k for k in self.arrays if k[1] == n)],
                                 f"layer {n or '(unnamed)'} has different shapes across steps: "
                                 f"{sorted(map(list, sh))}")
        self.shapes = shapes

    def layers(self) -> list[str | None]:
        return sorted({n for _, n in self.arrays}, key=lambda n: n or "")

    def steps(self, layer) -> list[int]:
        return sorted(s for s, n in self.arrays if n == layer)


# ----------------------------------------------------------------------------- analyses

def _frame_cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over pixels of the cosine similarity of two [C, h, w] feature maps (torch eps 1e-8)."""
    C = a.shape[0]
    x = np.asarray(a, np.float32).reshape(C, -1)
    y = np.asarray(b, np.float32).reshape(C, -1)
    dot = np.einsum("cp,cp->p", x, y, dtype=np.float64)
    nx = np.sqrt(np.einsum("cp,cp->p", x, x, dtype=np.float64))
    ny = np.sqrt(np.einsum("cp,cp->p", y, y, dtype=np.float64))
    return float(np.mean(dot / np.maximum(nx * ny, 1e-8)))


def step_similarities(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """[L] mean cosine similarity of each frame's features between two steps ([L, C, h, w] each)."""
    return np.array([_frame_cosine(prev[l], cur[l]) for l in range(prev.shape[0])])


def zscore(x: np.ndarray) -> np.ndarray:
    """(x - mean) / (unbiased std + 1e-8), as the torch code standardises each step."""
    x = np.asarray(x, np.float64)
    return (x - x.mean()) / (x.std(ddof=1) + 1e-8)


def reference_frame_scores(videos: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """videos: the feature videos [L, C, h, w] of consecutive steps, in step order.

    Returns (summed z-scores [L], per-pair similarities [[L], ...]); the reference frame is
    the argmax of the sum (the frame whose features change least between steps)."""
    if len(videos) < 2:
        raise ValueError("reference-frame detection needs at least two steps")
    sims = [step_similarities(a, b) for a, b in zip(videos[:-1], videos[1:])]
    return np.sum([zscore(s) for s in sims], axis=0), sims


def frame_similarity_matrix(video: np.ndarray) -> np.ndarray:
    """[L, L] mean over pixels of the cosine similarity of each pair of frames ([L, C, h, w]).

    Computed over pixel chunks (bounded memory); the diagonal is set to 0 as in the torch code."""
    L, C, h, w = video.shape
    flat = video.reshape(L, C, h * w)
    P = h * w
    step = max(1, _CHUNK_BYTES // (4 * L * C))
    G = np.zeros((L, L), np.float64)
    for p0 in range(0, P, step):
        U = np.asarray(flat[:, :, p0:p0 + step], np.float32)  # [L, C, p]
        n = np.sqrt(np.einsum("lcp,lcp->lp", U, U))
        U = U / np.maximum(n, 1e-12)[:, None, :]  # F.normalize-like: zero vectors stay zero
        G += np.einsum("icp,jcp->ij", U, U, dtype=np.float64)
    G /= P
    np.fill_diagonal(G, 0.0)
    return G


def outlier_report(video: np.ndarray, threshold: float = OUTLIER_THRESHOLD) -> list[dict]:
    """The torch code's outlier-frame heuristic, per frame of ``video`` [L, C, h, w].

    Each entry: frame, mean_similarity (column mean of :func:`frame_similarity_matrix`, over L),
    outlier (<= threshold), nearest_inlier (closest inlier frame index, what the paper
    describes) and torch_code_copies (the frame the torch code would copy in: its
    ``argmin(outlier - inliers)`` picks the position of the LAST inlier in the inlier list and
    uses that position as a frame index - a published quirk, reported, not reproduced)."""
    S = frame_similarity_matrix(video)
    mean = S.mean(axis=0)
    outlier = mean <= threshold
    inliers = np.flatnonzero(~outlier)
    rows = []
    for l in range(len(mean)):
        row = {"frame": l, "mean_similarity": float(mean[l]), "outlier": bool(outlier[l])}
        if outlier[l]:
            row["nearest_inlier"] = int(inliers[np.argmin(np.abs(inliers - l))]) if len(inliers) else None
            row["torch_code_copies"] = int(np.argmin(l - inliers)) if len(inliers) else None
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- the feature file

def _pick_layer(dumps: Dumps, spec: dict, layer: str | None, where: str) -> tuple[str | None, str]:
    layers = dumps.layers()
    listed = ", ".join(repr(n) if n else "(unnamed)" for n in layers)
    if layer is not None:
        if layer not in layers:
            raise InputError(where, f"no dumps of layer {layer!r} (found: {listed})")
        return layer, layer
    if spec["layer"] in layers:
        return spec["layer"], spec["layer"]
    if layers == [None]:
        return None, f"{spec['layer']} (assumed: the dumps name no layer)"
    if len(layers) == 1:
        return layers[0], layers[0]
    raise InputError(where, f"the dumps hold several layers ({listed}) and not the paper's "
                            f"{spec['layer']!r}: choose one with --layer")


def build_feature_video(dumps_paths, *, video_model: str | None = None, step: int | None = None,
                        layer: str | None = None, reference_frame: int | None = None) -> tuple[np.ndarray, dict]:
    """Read the dumps and pick the feature video: -> (features [L, A, h, w] float16, metadata dict).

    video_model: 'videocomposer' / 'dynamicrafter' (default: video_model.json beside the dumps,
    else from the feature size); step: the 0-based denoising step (default: the paper's, in
    :mod:`md_classic.pipeline.video_models`); layer: a dumped layer name (default: the paper's, or the
    only one); reference_frame: overrides the detection.
    """
    dumps = Dumps(dumps_paths)
    where = os.fspath(dumps_paths if isinstance(dumps_paths, (str, os.PathLike)) else dumps_paths[0])
    if video_model is None:
        folder = where if os.path.isdir(where) else os.path.dirname(where)
        vm_path = os.path.join(folder, "video_model.json")
        if os.path.isfile(vm_path):
            try:
                with open(vm_path, encoding="utf-8") as fh:
                    video_model = json.load(fh).get("video_model")
            except (OSError, ValueError, AttributeError):
                raise InputError(vm_path, "unreadable video_model.json") from None
            if video_model not in VIDEO_MODELS:
                raise InputError(vm_path, f"unknown video_model {video_model!r}")
        else:
            _, _, h, w = next(iter(dumps.shapes))
            video_model = model_for_feature_size(h, w)
            if video_model is None:
                raise InputError(where, f"features of {h}x{w} match neither video model of the paper; "
                                        "name it with --video-model")
    if video_model not in VIDEO_MODELS:
        raise InputError(None, f"unknown video model {video_model!r}; choose from {', '.join(VIDEO_MODELS)}")
    spec = video_model_spec(video_model)
    key_layer, layer_name = _pick_layer(dumps, spec, layer, where)
    steps = dumps.steps(key_layer)
    chosen = spec["dump_step"] if step is None else int(step)
    if chosen not in steps:
        raise InputError(where, f"no dump of step {chosen} (found steps {steps}); "
                                + ("the paper's step for this model; " if step is None else "")
                                + "choose one with --step")
    video = dumps.arrays[(chosen, key_layer)]
    L, A, h, w = video.shape
    finite = np.isfinite(np.add.reduce(np.asarray(video, np.float32).reshape(-1), dtype=np.float64))
    if not finite:
        raise InputError(dumps.source[(chosen, key_layer)], "features contain NaN or inf")
    f16 = np.asarray(video).astype(np.float16)
    if not np.isfinite(np.add.reduce(f16.reshape(-1), dtype=np.float64)):
        raise InputError(dumps.source[(chosen, key_layer)], "features overflow float16 (|x| > 65504)")

    meta = {"written_by": WRITTEN_BY, "video_model": video_model, "layer": layer_name, "step": str(chosen),
            "num_inference_steps": str(spec["num_inference_steps"]),
            "video_size": f"{spec['video_size'][0]}x{spec['video_size'][1]}",
            "feature_size": f"{h}x{w}", "n_frames": str(L), "channels": str(A),
            "dtype": "float16 (as dumped; fit normalises each pixel's vector)",
            "sources": json.dumps([os.path.basename(dumps.source[(s, key_layer)]) for s in steps])}
    if [h, w] != spec["feature_size"]:
        meta["warning"] = f"feature size {h}x{w} differs from the paper's {spec['feature_size']} for {video_model}"

    # reference frame
    if reference_frame is not None:
        if not -L <= int(reference_frame) < L:
            raise InputError(None, f"--reference-frame {reference_frame} is outside frames 0..{L - 1}")
        ref, method = int(reference_frame) % L, "given by the user (--reference-frame)"
    elif video_model == "dynamicrafter":
        used = [s for s in steps if s <= chosen]
        if len(used) < 2:
            raise InputError(where, "DynamiCrafter's reference frame is detected from consecutive steps, "
                                    f"but only step(s) {used} up to step {chosen} were dumped: dump every step "
                                    "(or give --reference-frame)")
        scores, sims = reference_frame_scores([dumps.arrays[(s, key_layer)] for s in used])
        ref = int(np.argmax(scores))
        gaps = [b for a, b in zip(used[:-1], used[1:]) if b != a + 1]
        method = ("detected: frame whose features change least between consecutive steps "
                  "(per-step z-scored mean cosine similarity, summed; paper supplement / torch code)")
        meta["reference_scores"] = json.dumps([round(float(x), 6) for x in scores])
        meta["reference_steps"] = json.dumps(used)
        if gaps or used[0] != 0:
            meta["reference_note"] = ("the torch code compares every consecutive step from step 0; these dumps "
                                      f"start at {used[0]}" + (f" and skip before steps {gaps}" if gaps else ""))
    else:
        ref, method = int(spec["reference_frame"]), spec["sources"]["reference_frame"]
    meta["reference_frame"] = str(ref)
    meta["reference_frame_method"] = method
    report = outlier_report(video)
    meta["outlier_frames"] = json.dumps(report)
    meta["outlier_rule"] = (f"torch code latent_heuristic: mean cosine similarity to the other frames <= "
                            f"{OUTLIER_THRESHOLD}; reported only (run.py fits with use_heuristic=False)")
    return f16, meta


def refuse_foreign_file(path: str) -> None:
    """An existing ``path`` is replaced only if it is a safetensors file this command wrote."""
    if not os.path.exists(path):
        return
    if os.path.isdir(path):
        raise InputError(path, "output path is a folder; expected a .safetensors file name")
    from ..io.safetensors import load_safetensors_metadata

    try:
        meta = load_safetensors_metadata(path)
    except InputError:
        meta = {}
    if meta.get("written_by") != WRITTEN_BY:
        raise InputError(path, "output file exists and was not written by md-classic features; "
                               "choose a new name")


def write_feature_file(path, features: np.ndarray, metadata: dict) -> None:
    """Write ``features`` [L, A, h, w] and ``metadata`` as safetensors, atomically (a temporary
    sibling renamed over ``path`` once complete)."""
    from pathlib import Path

    from ..io.atomic import make_unique
    from ..io.safetensors import save_safetensors

    target = Path(os.path.abspath(os.fspath(path)))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp, _ = make_unique(target, "tmp", lambda p: open(p, "x").close())
    try:
        save_safetensors(tmp, {"features": features}, metadata)
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def features_from_dumps(dumps_paths, out, **kw) -> dict:
    """:func:`build_feature_video` then write ``out`` (.safetensors); returns the metadata."""
    out = os.fspath(out)
    if not out.lower().endswith(".safetensors"):
        raise InputError(out, "the output must be a .safetensors file")
    refuse_foreign_file(out)
    feats, meta = build_feature_video(dumps_paths, **kw)
    write_feature_file(out, feats, meta)
    return meta


# ----------------------------------------------------------------------------- CLI

def add_features_arguments(subparsers) -> None:
    p = subparsers.add_parser("features", help="turn the GPU side's activation dumps into features.safetensors")
    p.add_argument("dumps", nargs="+", help="folder(s) or files features_{step}.pt (0-based diffusion step)")
    p.add_argument("--out", required=True, help="output .safetensors (new, or one md-classic features wrote)")
    p.add_argument("--video-model", default=None, choices=list(VIDEO_MODELS),
                   help="default: video_model.json beside the dumps, else from the feature size")
    p.add_argument("--step", type=int, default=None, help="diffusion step to use (default: the paper's: "
                   + ", ".join(f"{k} {v['dump_step']}" for k, v in VIDEO_MODELS.items()) + ")")
    p.add_argument("--layer", default=None, help="dumped layer to use (default: the paper's, or the only one)")
    p.add_argument("--reference-frame", type=int, default=None,
                   help="override the reference frame (default: 0 for videocomposer, detected for dynamicrafter)")
    p.set_defaults(run=run_features)


def run_features(args) -> int:
    meta = features_from_dumps(args.dumps, args.out, video_model=args.video_model, step=args.step,
                               layer=args.layer, reference_frame=args.reference_frame)
    outliers = [r["frame"] for r in json.loads(meta["outlier_frames"]) if r["outlier"]]
    print(f"md-classic: {meta['video_model']} step {meta['step']} layer {meta['layer']}: "
          f"{meta['n_frames']} x {meta['channels']} x {meta['feature_size']}, reference frame "
          f"{meta['reference_frame']}, outlier frames {outliers or 'none'} -> {os.path.abspath(args.out)}")
    return 0
