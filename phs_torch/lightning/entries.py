r"""The learned entries of J, R and G with standard errors, for the fit summary.

Entries are named as matrix entries with indices from 1, like the states x1, x2, ...: ``J[1,2]``,
``R[2,2]``, ``G[2,1]``. Standard errors (exact model only) come from the Laplace approximation of the
marginal likelihood over the raw parameters (a Gaussian over the unconstrained values, e.g. the
softplus pre-image of a damping), carried to the entries by the delta method
(:func:`phs_torch.training.entry_standard_errors`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..models import ExactPHSModel
from ..structure import PHSStructure, named_entries
from ..training import AT_BOUND_RTOL, entry_standard_errors

__all__ = ["AT_BOUND_TOLERANCE", "LearnedEntry", "learned_entries"]

#: a learned entry with a lower bound (a damping, bound 0) closer to it than this is reported at its bound
#: (the tolerance of the training layer's bound warnings)
AT_BOUND_TOLERANCE = AT_BOUND_RTOL


@dataclass(frozen=True)
class LearnedEntry:
    """One learned entry: ``name`` (e.g. ``"R[2,2]"``), ``value``, ``std_error`` (None where no
    Laplace approximation is available) and ``lower_bound`` (0 for a damping, None if unbounded)."""

    name: str
    value: float
    std_error: float | None
    lower_bound: float | None

    @property
    def at_bound(self) -> bool:
        return self.lower_bound is not None and self.value - self.lower_bound < AT_BOUND_TOLERANCE


def learned_entries(model: nn.Module) -> tuple[list[LearnedEntry], list[str], list[str]]:
    """The learned entries of ``model.structure``, warnings (entries at a bound, a Laplace approximation
    that failed) and notes (standard errors not defined for the model, state-dependent parts not listed)."""
    structure: PHSStructure = getattr(model, "data_structure", model.structure)  # (the user's, in the data's units)
    warnings: list[str] = []
    notes: list[str] = []
    with torch.enable_grad():
        found, skipped, _ = named_entries(structure)
        notes.extend(skipped)
        errors: list[float | None] = [None] * len(found)
        if found and isinstance(model, ExactPHSModel) and structure.is_constant:
            try:
                se = entry_standard_errors(model)
            except ValueError as err:
                warnings.append(f"no standard errors: {err}")
            else:
                errors = [se[name][1] for name, _, _ in found]
        elif found and not isinstance(model, ExactPHSModel):
            notes.append("standard errors need the exact model's marginal likelihood (Laplace approximation); "
                         f"not available for {type(model).__name__}")
    entries = [LearnedEntry(name, float(v.detach()), se, bound) for (name, v, bound), se in zip(found, errors)]
    for k, e in enumerate(entries):
        if e.at_bound:  # a maximum on the boundary has no Gaussian approximation: no standard error
            entries[k] = LearnedEntry(e.name, e.value, None, e.lower_bound)
            warnings.append(f"{e.name} = {e.value:.3g} is at its lower bound {e.lower_bound:g}: the data do not identify "
                            "it (no dissipation seen there, or too little excitation); no standard error")
    return entries, warnings, notes
