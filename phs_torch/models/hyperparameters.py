"""Named scalar values of a fitted GP-PHS model, for logs and summaries."""

from __future__ import annotations

import torch
from torch import nn

from ..kernels import unwrap_scale
from ..likelihoods import learned_noise_covar

__all__ = ["hyperparameter_values"]


def hyperparameter_values(model: nn.Module) -> dict[str, float]:
    """The diagonal of a constant R (``R_ii``, indices from 1 like the fit summary's ``R[i,i]``), the signal variance
    (``outputscale``), the lengthscales (``lengthscale_i``) and the learned homoscedastic noise (``noise``) of an exact
    or variational model, in the data's units (a model with a units transform: R, the signal variance and the
    lengthscales of H mapped back; the noise variance is per standardised derivative, the scale it acts on)."""
    out: dict[str, float] = {}
    tf = getattr(model, "transform", None)
    with torch.no_grad():
        R = model.structure.dissipation()
        if R.dim() == 2:
            R = R if tf is None else tf.data_matrix(R)
            for i in range(R.shape[0]):
                out[f"R_{i + 1}{i + 1}"] = float(R[i, i])
        scale, inner = unwrap_scale(model.covar_module.base_kernel)
        if scale is not None:
            out["outputscale"] = float(scale.outputscale) * (1.0 if tf is None else float(tf.c) ** 2)
        if getattr(inner, "has_lengthscale", False):
            ell = inner.lengthscale.reshape(-1)
            for i, v in enumerate((ell if tf is None else ell * tf.D.to(ell)).tolist()):
                out[f"lengthscale_{i}"] = v
        noise = learned_noise_covar(model.likelihood)
        if noise is not None:
            out["noise"] = float(noise.noise.reshape(-1)[0])
    return out
