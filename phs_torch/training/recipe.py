r"""The one recipe's steps: how every exact GP-PHS model is trained, from Python and from Lightning.

The steps, each a function here, each a default chosen by measurement on the generalisation suite
(``experiments/generalisation.py``):

1. **Derivatives and their error model** (:func:`~phs_torch.derivatives.estimate_with_error_model`): a
   Matern-5/2 time-GP per trajectory gives the smoothed states, the derivatives and their joint posterior
   covariance (done before these steps: by :func:`~phs_torch.training.identify` or by the data module).
2. **Units** (:func:`standardised_problem`): states, time and energy standardised
   (:class:`~phs_torch.structure.StandardisedStructure`); the model keeps the map as its units transform, so
   it predicts in the data's units.
3. **Start** (:func:`start_entries`): the learnable J/R/G entries start at a polynomial-H pre-fit
   (:func:`~phs_torch.training.prefit.prefit_structure`), which also warns about entries the data do not
   identify.
4. **Noise** (:meth:`RecipeProblem.noise_covariance`, :func:`recipe_model`): the errors-in-variables covariance
   of the joint error model (McHutchon & Rasmussen, NeurIPS 2011) with the vector field's Jacobian, plus a
   learned i.i.d. part. A first fit on at most ``coarse_points`` rows (:func:`coarse_fit`) gives the Jacobian
   of its vector field; the exact marginal likelihood is then maximised on all rows from that fit's values.
5. **Checks** (:func:`entry_disagreements`, and the bound warnings of
   :func:`~phs_torch.training.bounds.warn_at_bounds`): every learnable entry that ends at a bound, or that
   the GP fit moved more than ``disagreement`` times from the pre-fit, is named in a warning.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from gpytorch.kernels import Kernel, MaternKernel, ScaleKernel
from torch import Tensor

from ..derivatives import DEFAULT_BAND, BandedJoint, DerivativeEstimate, TimeGPJoint
from ..kernels import RadialKind
from ..models import ExactPHSModel, PolynomialBasis, VariationalPHSModel, select_inducing_points
from ..noise import (
    BandedNoise,
    DenseNoiseGaussianLikelihood,
    errors_in_variables_band,
    errors_in_variables_covariance,
    trajectory_positions,
)
from ..structure import PHSStructure, Standardisation, StandardisedStructure, entry_labels, standardisation_from_data
from .basis import BasisPrior, basis_marginal_loss, condition_on_basis
from .exact import fit_exact
from .optimizers import LBFGSMemory
from .prefit import PrefitResult, field_jacobian, prefit_structure, structure_parameters

__all__ = ["NOISE_MODELS", "CoarseFit", "NoiseModel", "RecipeProblem", "attach_basis_prior", "basis_prior", "coarse_fit",
           "entry_disagreements", "entry_values", "final_tolerance",
           "hamiltonian_base_kernel", "recipe_model", "standardised_problem", "start_entries", "start_hyperparameters", "variational_recipe_model"]

NoiseModel = Literal["errors_in_variables", "derivatives", "diagonal"]
NOISE_MODELS: tuple[str, ...] = ("errors_in_variables", "derivatives", "diagonal")


@dataclass
class RecipeProblem:
    """The standardised regression problem (step 2): the data-unit ``estimate`` and ``joint`` error model (None
    for measured derivatives), the ``standardisation``, the standardised states ``X``, derivatives ``DX`` and
    derivative variances ``var`` ``(N, n)``, the inputs ``U (N, m)`` (None without), the standardised joint
    ``joint_std`` and the ``noise`` model (``"diagonal"`` whenever there is no joint). The joint error model is
    dense (:class:`~phs_torch.derivatives.TimeGPJoint`, for the exact model) or banded
    (:class:`~phs_torch.derivatives.BandedJoint`, long trajectories, for the variational model)."""

    estimate: DerivativeEstimate
    joint: TimeGPJoint | BandedJoint | None
    standardisation: Standardisation
    X: Tensor
    DX: Tensor
    U: Tensor | None
    var: Tensor
    joint_std: TimeGPJoint | BandedJoint | None
    noise: NoiseModel

    @property
    def num_points(self) -> int:
        return self.X.shape[0]

    def noise_covariance(self, jacobian: Tensor | None, rows: Tensor | None = None) -> Tensor:
        r"""The fixed noise covariance ``(R n, R n)`` (point-major) of the regression on ``rows`` (None: all N):
        the diagonal of the derivative variances, or the dense errors-in-variables covariance with the vector
        field's ``jacobian (N, n, n)`` (``"derivatives"``: without it, :math:`C_{dd}` alone); ``rows`` ascending (as
        :meth:`thinned_rows` gives them)."""
        if self.noise == "diagonal":
            return torch.diag((self.var if rows is None else self.var[rows]).reshape(-1))
        if isinstance(self.joint_std, BandedJoint):
            return self.banded_noise(jacobian).dense(rows)
        joint = self.joint_std
        if rows is not None:  # (each entry depends on its own pair of rows: the rows' blocks alone, not all N^2)
            joint, jacobian = joint.restricted(rows), None if jacobian is None else jacobian[rows]
        return errors_in_variables_covariance(joint, jacobian if self.noise == "errors_in_variables" else None)

    def banded_noise(self, jacobian: Tensor | None) -> BandedNoise:
        r"""The noise of all rows as a :class:`~phs_torch.noise.BandedNoise` (the variational model's): the banded
        errors-in-variables covariance with the vector field's ``jacobian (N, n, n)`` (``"derivatives"``:
        :math:`C_{dd}` alone; ``"diagonal"``: the derivative variances). A dense joint error model is cut to
        the band of :data:`~phs_torch.derivatives.DEFAULT_BAND` lags."""
        position = trajectory_positions(self.estimate.trajectory.to(self.X.device))
        if self.noise == "diagonal":
            return BandedNoise(torch.diag_embed(self.var)[:, None], position)
        joint = self.joint_std
        if isinstance(joint, TimeGPJoint):
            joint = BandedJoint.from_dense(joint, DEFAULT_BAND)
        return BandedNoise(errors_in_variables_band(joint, position, jacobian if self.noise == "errors_in_variables" else None),
                           position)

    def prefit_weights(self) -> Tensor:
        """Weights ``(N, n)`` of the pre-fit: the inverse derivative variances (ones when all are zero)."""
        var = self.var
        return 1.0 / var.clamp_min(1e-12 * float(var.mean())) if bool((var > 0).any()) else torch.ones_like(var)

    def thinned_rows(self, points: int) -> Tensor | None:
        """Every k-th row of each trajectory, about ``points`` in all (None when there are no more rows)."""
        if self.num_points <= points:
            return None
        estimate = self.estimate
        step = -(-estimate.t.shape[0] // points)
        return torch.cat([torch.nonzero(estimate.trajectory == k).reshape(-1)[::step]
                          for k in range(estimate.num_trajectories)])


def standardised_problem(estimate: DerivativeEstimate, joint: TimeGPJoint | None, U: Tensor | None,
                         structure: PHSStructure, noise: NoiseModel = "errors_in_variables") -> RecipeProblem:
    """Step 2: the standardisation of the smoothed states and derivatives (and of the structure at its start,
    :func:`~phs_torch.structure.standardisation_from_data`) and the problem in its units."""
    if noise not in NOISE_MODELS:
        raise ValueError(f"`noise` must be one of {NOISE_MODELS}; got {noise!r}")
    st = standardisation_from_data(estimate.x_smooth, estimate.dx, structure)
    X, DX = st.states(estimate.x_smooth), st.derivatives(estimate.dx)
    var = estimate.dx_var * st.derivative_scale().square()
    joint_std = None if joint is None else joint.scaled(st.D, st.D / st.T)
    return RecipeProblem(estimate, joint, st, X, DX, U, var, joint_std, noise if joint is not None else "diagonal")


def start_entries(problem: RecipeProblem, structure: PHSStructure, *, degree: int = 4, warn_rel_std: float = 0.25,
                  start: Literal["prefit", "given"] = "prefit") -> PrefitResult:
    """Step 3: the polynomial-H pre-fit of the standardised problem sets the learnable entries of ``structure``
    (``start="given"``: they keep their values; the pre-fit still runs for its warnings and Jacobian)."""
    if start not in ("prefit", "given"):
        raise ValueError(f"`start` must be 'prefit' or 'given'; got {start!r}")
    given = {name: p.detach().clone() for name, p, _ in structure_parameters(structure)}
    standardised = StandardisedStructure(structure, problem.standardisation)
    with torch.no_grad():
        Y = standardised.drift_targets(problem.X, problem.DX, problem.U)
    prefit = prefit_structure(standardised, problem.X, Y, weights=problem.prefit_weights(), degree=degree,
                              warn_rel_std=warn_rel_std)
    if start == "given":
        with torch.no_grad():
            for name, p, _ in structure_parameters(structure):
                p.copy_(given[name])
    return prefit


def hamiltonian_base_kernel(kind: RadialKind, n: int, like: Tensor) -> Kernel | None:
    """The base kernel of H for ``kind`` (``"se"``: None, the model's default SE; ``"matern52"``) on ``like``'s
    dtype and device."""
    if kind == "se":
        return None
    if kind != "matern52":
        raise ValueError(f"`hamiltonian_kernel` must be 'se' or 'matern52'; got {kind!r}")
    return ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=n)).to(dtype=like.dtype, device=like.device)


class DataUnitsEnergy(torch.nn.Module):
    r"""A known energy :math:`H_k(x)` of the data's states as a function of the standardised ones,
    :math:`\tilde H_k(\tilde x) = H_k(\mu + D \tilde x) / c` (the map of :mod:`phs_torch.structure.standardised`):
    a grey-box prior mean of H in the model's units. ``energy`` maps ``(..., n) -> (...)`` (a torch function)."""

    def __init__(self, energy: Callable[[Tensor], Tensor], standardisation: Standardisation) -> None:
        super().__init__()
        if not callable(energy):
            raise TypeError(f"`hamiltonian_mean` must be a torch function of the states (..., n) -> (...); got "
                            f"{type(energy).__name__}")
        self.energy = energy
        self.standardisation = standardisation

    def forward(self, xs: Tensor) -> Tensor:
        st = self.standardisation
        return self.energy(st.data_states(xs)) / st.c.to(xs)


def recipe_model(problem: RecipeProblem, structure: PHSStructure, jacobian: Tensor | None, rows: Tensor | None = None, *,
                 noise_scale: Literal["fixed", "learned"] = "fixed", hamiltonian_kernel: RadialKind = "se",
                 hamiltonian_mean: Callable[[Tensor], Tensor] | None = None) -> ExactPHSModel:
    """Step 4: the exact model of the standardised problem on ``rows`` (None: all), its noise the covariance of
    :meth:`RecipeProblem.noise_covariance` with ``jacobian`` plus a learned i.i.d. part (starting at 1 % of the
    covariance's mean diagonal), its units transform the problem's standardisation; ``hamiltonian_mean`` a known
    energy of the data's states, the GP's prior mean (:class:`DataUnitsEnergy`: the GP learns the residual)."""
    Sigma = problem.noise_covariance(jacobian, rows)
    sel = slice(None) if rows is None else rows
    X, DX, U = problem.X[sel], problem.DX[sel], None if problem.U is None else problem.U[sel]
    model = ExactPHSModel(X, DX, StandardisedStructure(structure, problem.standardisation), U,
                          likelihood=DenseNoiseGaussianLikelihood(Sigma, learn_scale=noise_scale == "learned"),
                          base_kernel=hamiltonian_base_kernel(hamiltonian_kernel, X.shape[1], X),
                          hamiltonian_mean=None if hamiltonian_mean is None
                          else DataUnitsEnergy(hamiltonian_mean, problem.standardisation))
    with torch.no_grad():  # the start: 1 % of the mean noise variance (of 1, the standardised scale, when it is 0)
        level = Sigma.diagonal().mean()  # (a float64 tensor: a Python float would pass through float32)
        model.likelihood.noise = 1e-2 * (level if level > 0 else torch.ones_like(level))
    return model


def variational_recipe_model(problem: RecipeProblem, structure: PHSStructure, jacobian: Tensor | None,
                             start: dict[str, Tensor], *, num_inducing: int = 256, seed: int = 0,
                             hamiltonian_kernel: RadialKind = "se",
                             hamiltonian_mean: Callable[[Tensor], Tensor] | None = None,
                             ) -> tuple[VariationalPHSModel, BandedNoise]:
    """Step 4 for the variational model: ``num_inducing`` inducing values of H at k-means centres of the
    standardised states (``seed``; held fixed), the kernel's hyperparameters and the learned i.i.d. noise from
    ``start`` (the :func:`coarse_fit` state), the noise the banded covariance of
    :meth:`RecipeProblem.banded_noise` with ``jacobian`` plus that learned part, ``hamiltonian_mean`` as for
    :func:`recipe_model`; its units transform the problem's standardisation. Fit it by :func:`~phs_torch.training.fit_collapsed` with the returned noise."""
    X = problem.X
    model = VariationalPHSModel(select_inducing_points(X, num_inducing, seed=seed),
                                StandardisedStructure(structure, problem.standardisation),
                                base_kernel=hamiltonian_base_kernel(hamiltonian_kernel, X.shape[1], X),
                                learn_inducing_locations=False,
                                hamiltonian_mean=None if hamiltonian_mean is None
                                else DataUnitsEnergy(hamiltonian_mean, problem.standardisation)).to(X)
    start_hyperparameters(model, start)
    return model, problem.banded_noise(jacobian)


def start_hyperparameters(model: VariationalPHSModel, start: dict[str, Tensor]) -> None:
    """Set the variational ``model``'s kernel hyperparameters and learned i.i.d. noise to those of ``start`` (the
    :func:`coarse_fit` state of an exact model of the same problem; entries it does not have are kept)."""
    for name in ("covar_module", "likelihood"):  # (per submodule: gpytorch's strategy refuses a partial state)
        part = getattr(model, name)
        own = part.state_dict()
        prefix = name + "."
        part.load_state_dict({k[len(prefix):]: v for k, v in start.items() if k.startswith(prefix)
                              and k[len(prefix):] in own and own[k[len(prefix):]].shape == v.shape}, strict=False)


class CoarseFit(NamedTuple):
    """The outcome of :func:`coarse_fit`: its ``state_dict`` (to start the fit on all rows from), the Jacobian
    ``(N, n, n)`` of its vector field at all states (with ``iterate`` and the errors-in-variables noise; else the
    ``jacobian`` given), its loss evaluations and its L-BFGS curvature pairs (``memory``, the start of the
    inverse-Hessian approximation of the fit on all rows: the model's parameters are the same and its loss per
    observation has about the same curvature)."""

    state: dict[str, Tensor]
    jacobian: Tensor | None
    evaluations: int
    memory: LBFGSMemory | None


def coarse_fit(problem: RecipeProblem, structure: PHSStructure, jacobian: Tensor | None, *, coarse_points: int = 150,
               max_iter: int = 200, tolerance: float = 1e-9, noise_scale: Literal["fixed", "learned"] = "fixed",
               hamiltonian_kernel: RadialKind = "se", prior: BasisPrior | None = None,
               iterate: bool = True, hamiltonian_mean: Callable[[Tensor], Tensor] | None = None,
               ) -> CoarseFit:
    """Step 4's first fit: the model on at most ``coarse_points`` rows from the pre-fit's ``jacobian``, fitted by
    the exact marginal likelihood (``structure``'s entries are fitted in place; with a basis ``prior`` its
    marginal likelihood, :func:`~phs_torch.training.basis.basis_marginal_loss`). Returns a :class:`CoarseFit`."""
    first = recipe_model(problem, structure, jacobian, problem.thinned_rows(coarse_points), noise_scale=noise_scale,
                         hamiltonian_kernel=hamiltonian_kernel, hamiltonian_mean=hamiltonian_mean)
    objective = attach_basis_prior(first, prior)
    fit = fit_exact(first, max_iter=max_iter, tolerance=tolerance, check_bounds=False, start="given", objective=objective)
    state = dict(first.state_dict())
    if iterate and problem.noise == "errors_in_variables":  # (the other noise models use no Jacobian)
        if prior is not None:
            condition_on_basis(first, prior)
        jacobian = field_jacobian(first._model_drift, problem.X)
    return CoarseFit(state, jacobian, fit.evaluations, fit.memory)


def final_tolerance(tolerance: float, tolerance_nats: float | None, outputs: int) -> float:
    r"""The L-BFGS tolerance per observation of the fit on all rows: ``tolerance`` or, when larger,
    ``tolerance_nats / outputs`` (None: ``tolerance``), so that the fit stops once an iteration changes the total
    log marginal likelihood (or the quadratic model predicts it to change) by less than ``tolerance_nats``. A change
    of :math:`\delta` nats near the optimum is a step of about :math:`\sqrt{2\delta}` standard errors of the
    parameters (the log likelihood falls by 1/2 at one standard error of the asymptotic normal approximation), so
    1e-3 nats stops well inside the statistical precision of every identified entry whatever the number of
    observations."""
    if tolerance_nats is None:
        return tolerance
    return max(tolerance, tolerance_nats / outputs)


def basis_prior(problem: RecipeProblem, degree: int | None, variance: float = 1e4, learn: bool = False) -> BasisPrior | None:
    """The polynomial basis prior of H of degree ``degree`` on the standardised states of ``problem`` (centred and
    scaled by their mean and std; :class:`~phs_torch.training.basis.BasisPrior` with the weights' prior
    ``variance``, learned with ``learn``); None without a degree."""
    if degree is None:
        return None
    X = problem.X
    return BasisPrior(PolynomialBasis(X.mean(0), X.std(0), degree).to(X.device), variance, learn)


def attach_basis_prior(model: ExactPHSModel, prior: BasisPrior | None) -> Callable[[ExactPHSModel], Tensor] | None:
    """Put a basis ``prior`` on ``model`` (its variances are then trained with the model's hyperparameters) and
    return the objective of a fit, its marginal likelihood (:func:`~phs_torch.training.basis.basis_marginal_loss`);
    None without a prior (the exact marginal likelihood)."""
    if prior is None:
        return None
    model.basis_prior = prior
    return lambda m: basis_marginal_loss(m, prior)


def entry_values(structure: PHSStructure) -> dict[str, Tensor]:
    """The learnable entries of ``structure`` after their constraints: ``{parameter name: (k,)}``."""
    return {name: (p if c is None else c.transform(p)).detach().clone().reshape(-1)
            for name, p, c in structure_parameters(structure)}


def entry_disagreements(structure: PHSStructure, before: dict[str, Tensor], factor: float) -> list[str]:
    """Step 5: a message for every entry whose value and ``before`` (the pre-fit's, :func:`entry_values`) differ
    by more than ``factor``."""
    out, labels = [], entry_labels(structure)
    for name, value in entry_values(structure).items():
        label = labels.get(name, [f"{name}[{i}]" for i in range(value.numel())])
        for i, (v, b) in enumerate(zip(value.tolist(), before[name].tolist())):
            if b != 0 and not (1 / factor <= abs(v / b) <= factor):
                out.append(f"learnable structure entry {label[i]}: the GP fit ({v:.4g}) and the polynomial-H pre-fit "
                           f"({b:.4g}) differ by more than {factor:g}x: the data may not identify it (the GP prior on H, "
                           "not the data, decides)")
    return out
