"""The one recipe's steps as the Lightning modules run them: the problem of a data module's training data (with
the recipe's checks of those data) and the checks at the end of a fit. Both modules call these, and through them
the step functions of :mod:`phs_torch.training.recipe` that :func:`~phs_torch.training.identify` runs."""

from __future__ import annotations

import warnings
from typing import Literal

import torch
from torch import nn

from ..data import PHSData
from ..errors import ConfigError
from ..structure import PHSStructure
from ..training import (
    NOISE_MODELS,
    PrefitResult,
    RecipeProblem,
    boundary_messages,
    entry_disagreements,
    standardised_problem,
    start_entries,
)

__all__ = ["check_exact_levers", "check_recipe_settings", "recipe_checks", "recipe_problem"]


def check_recipe_settings(recipe: str, start: str, noise: str, coarse_points: int, hamiltonian_kernel: str = "se") -> None:
    """The settings both modules share, refused with a :class:`~phs_torch.errors.ConfigError` naming the setting."""
    if recipe not in ("robust", "paper"):
        raise ConfigError(f"model.recipe: must be 'robust' (the one recipe) or 'paper'; got {recipe!r}")
    if start not in ("given", "prefit"):
        raise ConfigError(f"model.start: must be 'given' or 'prefit'; got {start!r}")
    if noise not in NOISE_MODELS:
        raise ConfigError(f"model.noise: must be one of {list(NOISE_MODELS)}; got {noise!r}")
    if isinstance(coarse_points, bool) or not isinstance(coarse_points, int) or coarse_points < 10:
        raise ConfigError(f"model.coarse_points: must be an int >= 10; got {coarse_points!r}")
    if hamiltonian_kernel not in ("se", "matern52"):
        raise ConfigError(f"model.hamiltonian_kernel: must be 'se' or 'matern52'; got {hamiltonian_kernel!r}")
    if hamiltonian_kernel != "se" and recipe != "robust":
        raise ConfigError("model.hamiltonian_kernel: the paper recipe's prior on H is the SE kernel; "
                          "'matern52' needs model.recipe: robust")


def check_exact_levers(recipe: str, error_model_scale: str, iterate: bool, basis_degree: int | None, basis_variance: float,
                       learn_basis_variance: bool) -> None:
    """The exact module's levers of the one recipe (:func:`~phs_torch.training.identify`'s ``noise_scale`` as
    ``error_model_scale``, ``iterate`` and basis prior), refused with a :class:`~phs_torch.errors.ConfigError` naming the setting; each
    needs ``recipe: robust`` when it is not its default."""
    if error_model_scale not in ("fixed", "learned"):
        raise ConfigError(f"model.error_model_scale: must be 'fixed' or 'learned'; got {error_model_scale!r}")
    if not isinstance(iterate, bool):
        raise ConfigError(f"model.iterate: must be true or false; got {iterate!r}")
    if basis_degree is not None and (isinstance(basis_degree, bool) or not isinstance(basis_degree, int) or basis_degree < 1):
        raise ConfigError(f"model.basis_degree: must be null or an int >= 1; got {basis_degree!r}")
    if isinstance(basis_variance, bool) or not isinstance(basis_variance, (int, float)) or not 0 < basis_variance < float("inf"):
        raise ConfigError(f"model.basis_variance: must be a positive number; got {basis_variance!r}")
    changed = [name for name, value, default in (("error_model_scale", error_model_scale, "fixed"), ("iterate", iterate, True),
                                                 ("basis_degree", basis_degree, None),
                                                 ("learn_basis_variance", learn_basis_variance, False)) if value != default]
    if changed and recipe != "robust":
        raise ConfigError(f"model.{changed[0]}: a lever of the one recipe; it needs model.recipe: robust")


def recipe_problem(data: PHSData, structure: PHSStructure, *, noise: str, degree: int, warn_rel_std: float,
                   start: Literal["prefit", "given"]) -> tuple[RecipeProblem, PrefitResult]:
    """Steps 2 and 3 on a data module's ``data`` (refused with a :class:`~phs_torch.errors.ConfigError` naming the
    setting when they are not what the recipe needs: standardised second-order data, observed states, derivatives
    without their error model): the standardised problem and the pre-fit (its warnings issued), which sets the
    learnable entries of ``structure``."""
    if data.units is not None:
        raise ConfigError("data.standardize: the one recipe standardises its problem itself; set it to false")
    if not torch.equal(data.x, data.estimate.x_smooth):
        raise ConfigError("data.states: the one recipe (model.recipe: robust) regresses on the time-GP's smoothed "
                          "states (its errors-in-variables noise accounts for their errors); set data.states: "
                          "smoothed, or model.recipe: paper")
    if data.joint is None and any(data.estimate.hyperparameters):  # estimated derivatives without their error model
        raise ConfigError("data: the one recipe (model.recipe: robust) needs the derivatives' joint error model: "
                          "PHSDataModule.training_data(error_model=True), or prepare_data(..., "
                          "error_model='matern52'); or set model.recipe: paper")
    problem = standardised_problem(data.estimate, data.joint, data.u, structure, noise)  # type: ignore[arg-type]
    prefit = start_entries(problem, structure, degree=degree, warn_rel_std=warn_rel_std, start=start)
    for message in prefit.warnings:
        warnings.warn(message, UserWarning, stacklevel=3)
    return problem, prefit


def recipe_checks(structure: nn.Module, data_structure: PHSStructure, prefit: dict[str, torch.Tensor] | None,
                  disagreement: float, warn: bool = True) -> list[str]:
    """Step 5 at the end of a fit: the entries of the model's ``structure`` at a bound, and those of its
    ``data_structure`` the GP fit moved more than ``disagreement`` times from their ``prefit`` values (None: not
    checked, e.g. after a restore); each a warning when ``warn``."""
    messages = boundary_messages(structure)
    if prefit is not None:
        messages += entry_disagreements(data_structure, prefit, disagreement)
    if warn:
        for message in messages:
            warnings.warn(message, UserWarning, stacklevel=3)
    return messages
