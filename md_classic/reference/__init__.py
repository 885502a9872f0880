"""Torch reproduction of the published optimiser and objective, for validation only.

This is the only part of md_classic that imports torch, and it does so lazily: importing
``md_classic.reference`` (or ``md_classic.reference.compare`` for its argument parser) works
without torch; touching the torch-backed names below imports it.

Faithful to the published code (``lukasuz/MotionDreamer`` and its NJF submodule) by default;
md_classic's corrected variants are named options (``tests/test_torch_published.py`` checks
each difference against a transcription of the published code):

* :mod:`.published` - the published parameter lists (NJF; SMPL with its unused ``scale`` and
  A-pose start; SMAL's 105-value ``theta``; FLAME's seven groups, eyes frozen), their start
  poses (NJF: tangent projections ``I - n n^T``), the MLP output slicing, and the map onto
  md_classic's parameter vectors; the torch code's NJF mesh preparation.
* :mod:`.torch_objective` - the objective written with torch autograd.
  ``semantics="published"`` (default): regularisers over the published groups, depth in
  native units, start pose ``p_init="published"``, reference features reprojected in torch;
  ``semantics="md_classic"``: md_classic's groups and reference features, the same formula as
  :class:`~md_classic.objectives.reference.ReferenceObjective` (the parity tests).
* :mod:`.torch_optimizer` - the published optimiser: a time MLP, Adam, the growing-window
  curriculum, a fresh ray cast every iteration; ``layout="published"`` (default) or
  ``"contiguous"``, ``result="published"`` (one Adam step before the last update) or ``"final"``.
* :mod:`.agreement` - value and gradient agreement of md_classic's objective and its torch
  twin at given points, per term and parameter group.
* :mod:`.compare` - md_classic's fit and the torch optimiser side by side on one case;
  :func:`~.compare.run_published`, the torch optimiser on a pose-fitting benchmark case.

What the torch side computes itself (published semantics): the start pose, the parameter
groups and their normalisers, the MLP slicing, the NJF gradient operator (``igl.grad`` as the
submodule uses it) and Poisson solve, LBS posing (forward kinematics, pose and expression
blend shapes, skinning), the reference reprojection (``grid_sample`` of the reference frame,
visibility from the face ids, the mean-filled background through ``interpolate``), the depth
reference, perspective-correct barycentrics, rendering and every loss term, and - when given
``camera_params`` - the camera (``published_camera``, scalar ``y_offset`` on all of T).

What it still takes from md_classic: the face ids per pixel (md_classic's ray caster, in the
role of PyTorch3D's rasteriser), at video resolution for the reprojection and at feature
resolution every iteration; the fitted mesh and its fitting frame (md_classic's OBJ
normalisation and mesh preparation; :func:`.published.published_njf_mesh` reproduces the torch
code's own); the model's arrays (rest mesh, skeleton, skin weights, inverse binds, blend
shapes) and the order of md_classic's parameter vector, which :mod:`.published` maps; the
camera matrices unless ``camera_params`` is given; the loaded feature video; the loss weights.
With ``semantics="md_classic"`` also md_classic's groups, start pose and reference features.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "TorchObjective": "torch_objective",
    "NJFTorchPose": "torch_objective",
    "LBSTorchPose": "torch_objective",
    "pose_function": "torch_objective",
    "numpy_model_pose": "torch_objective",
    "rotvec_to_matrix": "torch_objective",
    "ParamMLP": "torch_optimizer",
    "TorchFitResult": "torch_optimizer",
    "fit_reference": "torch_optimizer",
    "curriculum_schedule": "torch_optimizer",
    "frequency_encoding": "torch_optimizer",
    "published_camera": "torch_objective",
    "torch_reproject": "torch_objective",
    "published_layout": "published",
    "published_njf_mesh": "published",
    "agreement": "agreement",
    "format_agreement": "agreement",
    "compare": "compare",
    "run_published": "compare",
    "run_torch_reference": "compare",
    "add_compare_arguments": "compare",
    "run_compare": "compare",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
