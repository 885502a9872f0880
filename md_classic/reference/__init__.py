"""Torch re-implementation of the reference objective and optimiser, for validation only.

This is the only part of md_classic that imports torch, and it does so lazily: importing
``md_classic.reference`` (or ``md_classic.reference.compare`` for its argument parser) works
without torch; touching the torch-backed names below imports it.

* :mod:`.torch_objective` - the objective written with torch autograd (posing, camera,
  perspective-correct barycentrics, feature rendering, cosine loss, regularisers). It shares
  nothing with md_classic's hand-written VJPs; only the face ids come from md_classic's ray
  caster (as PyTorch3D's rasteriser supplies them to the torch code).
* :mod:`.torch_optimizer` - the published optimiser: a time MLP, Adam, the growing-window
  curriculum, a fresh ray cast every iteration.
* :mod:`.compare` - md_classic's fit and the torch optimiser side by side on one case;
  :func:`~.compare.run_published`, the torch optimiser on a pose-fitting benchmark case.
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
