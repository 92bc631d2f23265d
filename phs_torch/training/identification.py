"""The result of :func:`~phs_torch.training.identify`: the fitted model in standardised units and its
predictions in the data's units."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..derivatives import DerivativeEstimate
from ..dynamics import InputSignal
from ..models import ExactPHSModel, VariationalPHSModel
from ..structure import PHSStructure, Standardisation
from .laplace import StructurePosterior, entry_standard_errors, laplace_structure

__all__ = ["Identification"]


@dataclass
class Identification:
    """A fitted system: the exact or variational ``model`` (standardised inside, its ``transform`` the ``standardisation``: it
    predicts in the data's units), the user's ``structure`` (learned entries read as usual), the derivative ``estimate``, ``warnings``, ``seconds`` and
    ``info`` (stage timings, evaluations, final loss). Predictions are in the data's units. ``objective``: for a
    variational model, the total negative bound it was fitted by (its J/R Laplace approximation's; not saved)."""

    model: ExactPHSModel | VariationalPHSModel
    structure: PHSStructure
    standardisation: Standardisation
    estimate: DerivativeEstimate
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    objective: Callable[[], Tensor] | None = field(default=None, repr=False, compare=False)
    _posterior: StructurePosterior | None = field(default=None, init=False, repr=False)

    def structure_posterior(self) -> StructurePosterior:
        """The Laplace approximation of the learned J/R entries (:func:`~phs_torch.training.laplace_structure`,
        constant structures), computed once for the fitted model and kept (the bands and the standard errors
        share it; a variational model's is that of its collapsed bound, :attr:`objective`, or the one its file
        kept). Raises ValueError for a state-dependent structure, a Hessian that is not positive definite, or a
        variational model with neither."""
        if self._posterior is not None:
            return self._posterior
        if not isinstance(self.model, ExactPHSModel) and self.objective is None:
            raise ValueError("the J/R posterior (Laplace approximation) of a variational model needs the bound it was "
                             "fitted by, which this identification does not hold")
        if self._posterior is None:
            self._posterior = laplace_structure(self.model, self.objective)
        return self._posterior

    def to(self, device: torch.device | str) -> Identification:
        """Move this identification to ``device`` in place (like ``nn.Module.to``) and return it; the cached
        Laplace approximation is dropped."""
        self.model.to(device)  # (the standardisation is the model's transform: it moves with it)
        self.estimate = self.estimate.to(device)
        self._posterior = None
        return self

    def hamiltonian(self, x: Tensor) -> Tensor:
        """Posterior-mean H at ``x (M, n)`` in the data's units (up to an additive constant): ``(M,)``."""
        with torch.no_grad():
            return self.model.predict_hamiltonian(torch.as_tensor(x, dtype=torch.float64))

    def relative_energy(self, x: Tensor) -> Tensor:
        """Posterior-mean H at ``x (..., n)`` on the scale of the training states' energies (0 at the lowest, 1 at
        the highest): :meth:`~phs_torch.models.PHSPredictive.relative_energy` of the model."""
        return self.model.relative_energy(x)

    def entry_standard_errors(self) -> dict[str, tuple[float, float]]:
        """``{entry: (value, standard error)}`` of the learned J/R/G entries in the data's units, from the Laplace
        approximation of the marginal likelihood (:func:`~phs_torch.training.entry_standard_errors`)."""
        posterior = self.structure_posterior() if self.model.structure.is_constant else None
        return entry_standard_errors(self.model, posterior, self.objective)

    def rollout(self, x0: Tensor, t: Tensor, u: InputSignal = None, **odeint_kwargs: Any) -> Tensor:
        """Posterior-mean trajectory from ``x0 ((B,) n)`` at times ``t (T,)`` in the data's units: ``(T, [B,] n)``."""
        odeint_kwargs = {"rtol": 1e-6, "atol": 1e-8, **odeint_kwargs}
        return self.model.rollout(torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(t, dtype=torch.float64), u,
                                  **odeint_kwargs)
