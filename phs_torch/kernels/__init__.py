"""Kernels of GP-PHS models: the PHS kernel and the closed-form / autograd pieces of its base kernel."""

from .phs_kernel import PHSKernel
from .closed_form import RadialKind, radial_hyperparameters, to_point_major, unwrap_scale

__all__ = ["PHSKernel", "RadialKind", "radial_hyperparameters", "to_point_major", "unwrap_scale"]
