r"""``ExactPHSLightningModule``: the exact GP-PHS model trained full-batch with L-BFGS, by the one recipe.

``recipe="robust"`` (default) runs the steps of :mod:`phs_torch.training.recipe`, the functions
:func:`~phs_torch.training.identify` runs: the data module estimates the derivatives with their joint error model
(``data.time_kernel``), :meth:`build_model` standardises the problem (the model keeps the units transform, so it
predicts in the data's units), starts the learnable entries at the polynomial-H pre-fit (warning about entries
the data do not identify) and builds the model with the errors-in-variables noise; :meth:`initial_fit` runs the
first fit on a thinned subset (:func:`~phs_torch.training.coarse_fit`) and sets the noise's Jacobian and the
start of the fit on all rows; the training steps fit all rows; at the end of ``fit`` the bound and
disagreement checks warn. ``recipe="paper"`` is the GP-PHS paper's recipe (Beckers et al., 2022): SE time-GP
derivatives with their variances as a fixed heteroscedastic noise, the data's own units.

One training step is one ``torch.optim.LBFGS.step`` of up to ``max_iter`` iterations (strong-Wolfe line
search) on the negative exact marginal log likelihood per observation, with the closure of
:func:`~phs_torch.training.fit_exact` (:func:`~phs_torch.training.marginal_closure`) and its optimizer settings
(:func:`~phs_torch.training.lbfgs`). The module optimizes manually (Lightning's ``automatic_optimization =
False``): its training step passes the closure to the Lightning-wrapped optimizer once, so that the L-BFGS state
is checkpointed, ``global_step`` counts L-BFGS steps, and a progress bar over the loss evaluations (with the
loss) runs while the step does (shown when ``trainer.enable_progress_bar`` is true). One epoch is one step (the
loader yields the whole data set as one batch); more epochs continue from the optimizer's state.

The training data (states, targets :math:`\dot x - G u`, the fixed noise and the units transform) are not all
in ``state_dict`` (gpytorch's ``ExactGP`` keeps them as plain attributes): they travel in the checkpoint, and
:func:`~phs_torch.lightning.load_phs_checkpoint` restores a module that predicts bit for bit what the saved one
predicted.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor

from ..data import PHSData
from ..errors import ConfigError
from ..models import ExactPHSModel
from ..training import (
    BasisPrior,
    LBFGSMemory,
    attach_basis_prior,
    basis_marginal_loss,
    basis_prior,
    coarse_fit,
    condition_on_basis,
    entry_values,
    exact_mll_loss,
    final_tolerance,
    hamiltonian_base_kernel,
    lbfgs,
    marginal_closure,
    prefit_start,
    recipe_model,
    warm_start_lbfgs,
)
from ..training.results import BestPoint
from .base import PHSLightningModule
from .one_recipe import check_exact_levers, check_recipe_settings, recipe_problem
from .refinement import refine_settings
from .progress import EvaluationBar

__all__ = ["ExactPHSLightningModule"]

Recipe = Literal["robust", "paper"]


class ExactPHSLightningModule(PHSLightningModule):
    """Exact GP-PHS (full batch, L-BFGS) as a LightningModule.

    Args:
        structure: the structure spec ``{n, J, R, G}`` (:mod:`phs_torch.structure.spec`).
        recipe: ``"robust"`` (default, the one recipe: see the module doc) or ``"paper"``.
        lr, max_iter, tolerance, history_size: L-BFGS settings (those of :func:`fit_exact`); ``max_iter`` and
            ``tolerance`` also for the robust recipe's first fit.
        tolerance_nats: the robust recipe's training steps as :func:`~phs_torch.training.identify`'s fit on all rows:
            None (default): from the first fit's values, to ``tolerance``; a number: also from the first fit's
            L-BFGS curvature pairs, stopping once an iteration changes the total log marginal likelihood by less
            than this many nats (:func:`~phs_torch.training.final_tolerance`).
        start: ``"prefit"`` (default: the polynomial-H pre-fit of the training data) or ``"given"`` (the
            structure spec's values; the robust recipe still runs the pre-fit for its warnings and Jacobian).
        noise: the robust recipe's noise model, ``"errors_in_variables"`` (default), ``"derivatives"`` or
            ``"diagonal"`` (:func:`~phs_torch.training.identify`).
        coarse_points, degree, warn_rel_std, disagreement: the robust recipe's first-fit rows, pre-fit degree,
            identifiability threshold and disagreement factor (:func:`~phs_torch.training.identify`).
        derivative_noise, learn_additional_noise: the paper recipe's noise: the derivative estimator's
            variances as fixed heteroscedastic noise (plus a learned homoscedastic part with
            ``learn_additional_noise``); else one learned i.i.d. noise.
        refine: the simulation-error refinement after the last epoch (:mod:`phs_torch.lightning.refinement`; the
            paper recipe), e.g. ``{window_length: 32, steps: 60}``; None: none.
        hamiltonian_kernel: the GP prior's kernel of H in the robust recipe, ``"se"`` (default) or ``"matern52"``
            (:func:`~phs_torch.training.identify`).
        error_model_scale, iterate, basis_degree, basis_variance, learn_basis_variance: the robust recipe's levers
            of :func:`~phs_torch.training.identify` (its ``noise_scale``: the error model's covariance fixed or times a
            learned scale; the
            noise's Jacobian from the first fit or the pre-fit; a polynomial basis of that degree in H with its
            weights marginalised, :mod:`~phs_torch.training.basis`, conditioned on after the last epoch, so a fit
            with it must end by ``trainer.max_epochs``).
    """

    model: ExactPHSModel | None

    def __init__(
        self,
        structure: dict[str, Any],
        recipe: Recipe = "robust",
        derivative_noise: bool = True,
        learn_additional_noise: bool = True,
        lr: float = 1.0,
        max_iter: int = 200,
        tolerance: float = 1e-9,
        tolerance_nats: float | None = None,
        history_size: int = 50,
        start: Literal["given", "prefit"] = "prefit",
        noise: Literal["errors_in_variables", "derivatives", "diagonal"] = "errors_in_variables",
        coarse_points: int = 150,
        degree: int = 4,
        warn_rel_std: float = 0.25,
        disagreement: float = 3.0,
        refine: dict[str, Any] | None = None,
        hamiltonian_kernel: Literal["se", "matern52"] = "se",
        error_model_scale: Literal["fixed", "learned"] = "fixed",
        iterate: bool = True,
        basis_degree: int | None = None,
        basis_variance: float = 1e4,
        learn_basis_variance: bool = False,
    ) -> None:
        super().__init__(structure)
        check_recipe_settings(recipe, start, noise, coarse_points, hamiltonian_kernel)
        check_exact_levers(recipe, error_model_scale, iterate, basis_degree, basis_variance, learn_basis_variance)
        if max_iter < 1:
            raise ConfigError(f"model.max_iter: must be a positive int; got {max_iter}")
        if lr <= 0:
            raise ConfigError(f"model.lr: must be positive; got {lr}")
        if tolerance_nats is not None and not tolerance_nats >= 0:
            raise ConfigError(f"model.tolerance_nats: must be null or >= 0; got {tolerance_nats}")
        self.refine_settings = refine_settings(refine, recipe)
        self.save_hyperparameters()
        self.automatic_optimization = False  # one L-BFGS step per epoch, driven by training_step
        self.evaluations = 0  # loss evaluations in this process: the first fit's and the training steps'
        self.first_fit_evaluations = 0
        self.basis_prior: BasisPrior | None = None  # with basis_degree: until the model is conditioned on it
        self._first_fit_memory: LBFGSMemory | None = None  # the first fit's curvature pairs, for the first step
        self._iteration_offset = 0  # 1 once a warm start has counted as torch's first L-BFGS iteration

    @property
    def needs_error_model(self) -> bool:
        return self.recipe == "robust"

    # ------------------------------------------------------------------ model
    def build_model(self, data: PHSData) -> ExactPHSModel:
        hp = self.hparams
        structure = self.new_structure()
        if self.recipe == "paper":
            model = ExactPHSModel.from_data(data, structure, derivative_noise=hp.derivative_noise,
                                            learn_additional_noise=hp.learn_additional_noise)
            if hp.get("start", "prefit") == "prefit":
                prefit_start(model)
            return model
        problem, prefit = recipe_problem(data, structure, noise=hp.noise, degree=hp.degree, warn_rel_std=hp.warn_rel_std,
                                         start=hp.start)
        self._recipe_state = {"problem": problem, "jacobian": prefit.jacobian, "prefit": entry_values(structure)}
        self.fit_warnings = list(prefit.warnings)
        model = recipe_model(problem, structure, prefit.jacobian, hamiltonian_kernel=hp.hamiltonian_kernel,
                             noise_scale=hp.error_model_scale)
        self.basis_prior = basis_prior(problem, hp.basis_degree, hp.basis_variance, hp.learn_basis_variance)
        attach_basis_prior(model, self.basis_prior)
        return model

    def initial_fit(self, data: PHSData) -> None:
        """The robust recipe's first fit on a thinned subset: its values start the training steps, its vector
        field's Jacobian enters the noise (nothing for the paper recipe)."""
        if self.recipe != "robust" or self._recipe_state is None:
            return
        hp, model, recipe = self.hparams, self._require_model(), self._recipe_state
        problem = recipe["problem"]
        with self.recording_warnings():
            state, jacobian, evaluations, memory = coarse_fit(
                problem, model.data_structure, recipe["jacobian"], coarse_points=hp.coarse_points, max_iter=hp.max_iter,
                tolerance=hp.tolerance, hamiltonian_kernel=hp.hamiltonian_kernel, noise_scale=hp.error_model_scale,
                prior=self.basis_prior, iterate=hp.iterate)
        model.likelihood.set_covariance(problem.noise_covariance(jacobian))
        model.load_state_dict(state, strict=False)
        self.evaluations += evaluations
        self.first_fit_evaluations = evaluations
        self._first_fit_memory = None if hp.get("tolerance_nats") is None else memory

    def checkpoint_payload(self) -> dict[str, Any]:
        return self._require_model().training_payload()

    def restore_model(self, payload: Mapping[str, Any]) -> None:
        payload = dict(payload)
        if "train_dx" not in payload and "train_targets" in payload:  # written before the raw data were kept
            n = self.structure_spec["n"]
            payload.update(train_dx=payload["train_targets"].reshape(-1, n), train_u=None)
        try:
            x = payload.get("train_x")
            base = None if not isinstance(x, Tensor) else hamiltonian_base_kernel(
                self.hparams.get("hamiltonian_kernel", "se"), self.structure_spec["n"], x)
            model = ExactPHSModel.from_payload(payload, self.new_structure(), base_kernel=base,
                                               learn_additional_noise=self.hparams.learn_additional_noise)
        except (ValueError, KeyError, TypeError) as err:
            raise ConfigError(f"checkpoint: {err}") from err
        if self.model is not None:
            model.to(next(self.model.parameters()))
        self.model = model
        self._recipe_state = None
        self.basis_prior = None  # (a fit with a basis saves the model conditioned on it)

    # ------------------------------------------------------------------ training
    def setup(self, stage: str) -> None:
        super().setup(stage)
        if self._trainer is not None and self.trainer.world_size > 1:
            rank_zero_warn(
                "ExactPHSLightningModule trains full-batch: with several devices every process holds and solves the "
                "whole problem (no speed-up). Use one device, or the variational model for data-parallel training."
            )

    def on_fit_start(self) -> None:
        if self.hparams.basis_degree is not None and self._trainer is not None:
            if self.trainer.max_epochs is None or self.trainer.max_epochs < 1 or self.trainer.max_steps != -1:
                raise ConfigError("model.basis_degree: the model is conditioned on the basis after the last epoch, so "
                                  f"the fit must end by trainer.max_epochs (a positive int; got {self.trainer.max_epochs!r}) "
                                  f"with trainer.max_steps unset (got {self.trainer.max_steps!r})")
            if self.basis_prior is None:
                raise ConfigError("model.basis_degree: this checkpoint's model is already conditioned on its basis: its "
                                  "fit is finished and cannot be trained further")
        super().on_fit_start()

    def _objective(self, model: ExactPHSModel) -> Tensor:
        """The training loss: the exact marginal likelihood's, or with a basis prior that of the basis's."""
        return exact_mll_loss(model) if self.basis_prior is None else basis_marginal_loss(model, self.basis_prior)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        hp = self.hparams
        model = self._require_model()
        params = [p for p in model.parameters() if p.requires_grad]
        tolerance = hp.tolerance if self.recipe != "robust" else \
            final_tolerance(hp.tolerance, hp.get("tolerance_nats"), model.train_targets.numel())
        return lbfgs(params, max_iter=hp.max_iter, tolerance=tolerance, lr=hp.lr, history_size=hp.history_size)

    def _progress_enabled(self) -> bool:
        return self._trainer is not None and self.trainer.progress_bar_callback is not None and self.trainer.is_global_zero

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        model = self._require_model()
        N = model.train_x.shape[0]
        if batch["x"].shape[0] != N:
            raise ConfigError(
                f"data.batch_size: the exact model trains full-batch on its {N} points but got a batch of "
                f"{batch['x'].shape[0]}; set data.batch_size to null"
            )
        optimizer = self.optimizers()
        lbfgs_state = optimizer.optimizer
        max_eval = lbfgs_state.defaults["max_eval"]
        state = lbfgs_state.state[lbfgs_state.param_groups[0]["params"][0]]
        if self._first_fit_memory is not None and not state.get("n_iter", 0):  # (the first step after the first fit)
            warm_start_lbfgs(lbfgs_state, self._first_fit_memory)
            self._first_fit_memory = None
            self._iteration_offset = 1  # (the warm start counts as torch's first iteration)
        before = int(state.get("n_iter", 0))  # torch's L-BFGS counts iterations over all its steps
        bar = EvaluationBar(self.hparams.max_iter, f"L-BFGS step {self.current_epoch + 1}", enabled=self._progress_enabled(),
                            iterations=lambda: int(state.get("n_iter", 0)) - before)

        best = BestPoint([p for group in lbfgs_state.param_groups for p in group["params"]])  # (as fit_exact keeps it)

        def record(loss: Tensor) -> None:
            self.evaluations += 1
            bar.update(float(loss.detach()))
            best.record(loss)

        closure = marginal_closure(model, optimizer.zero_grad, self.manual_backward, self._objective, record)
        warm = self._iteration_offset and before == 1
        try:
            loss = optimizer.step(closure=closure)
            if warm and bar.evaluations == 1:  # the pairs predicted no decrease at the start: from -g (as fit_exact)
                state.clear()
                before = 0
                self._iteration_offset = 0
                loss = optimizer.step(closure=closure)
        except FloatingPointError as err:
            if not best.losses:  # the start itself is not finite: nothing to keep
                raise
            with self.recording_warnings():  # a line-search trial left the finite region: fit_exact's rule
                best.restore(f"L-BFGS step {self.current_epoch + 1}: a step at evaluation {len(best.losses) + 1} made "
                             f"the marginal likelihood non-finite ({err})")
            self.iterations = int(state.get("n_iter", 0)) - self._iteration_offset
            self.converged = False
            state.clear()  # (its curvature pairs end at the failed point: a further step starts afresh)
            return torch.tensor(min(best.losses), dtype=torch.float64)
        finally:
            bar.close()
        self.iterations = int(state.get("n_iter", 0)) - self._iteration_offset
        self.converged = self.iterations - before < self.hparams.max_iter and bar.evaluations < max_eval
        return loss.detach()

    def on_train_epoch_end(self) -> None:
        self.refine_after_last_epoch()
        model = self._require_model()
        with torch.no_grad():
            loss = float(self._objective(model))
        self.final_loss = loss
        if self.basis_prior is not None and self.last_epoch_done:  # (before the checkpoint callback writes)
            self.fit_info["basis_variances"] = self.basis_prior.variances().detach().tolist()
            condition_on_basis(model, self.basis_prior)
            del model.basis_prior  # the fitted variances live on in the weights' posterior covariance
            self.basis_prior = None
        self.check_after_last_epoch()
        values = {"train/loss": loss, "train/evaluations": float(self.evaluations), **self.learned_values()}
        self.log_dict({k: torch.tensor(v, dtype=torch.float64) for k, v in values.items()}, sync_dist=True)
        self.log("loss", torch.tensor(loss, dtype=torch.float64), prog_bar=True, logger=False, sync_dist=True)

    def fit_record(self) -> dict[str, Any]:
        """What the training did: the final loss (negative log marginal likelihood per observation),
        loss evaluations (in this process, the robust recipe's first fit included), L-BFGS iterations (all steps,
        also those before a restore) and whether the last step stopped before its iteration and evaluation budget
        (``converged``)."""
        return {
            "objective": "negative log marginal likelihood per observation",
            "loss": getattr(self, "final_loss", None),
            "evaluations": self.evaluations,
            "iterations": getattr(self, "iterations", None),
            "converged": getattr(self, "converged", None),
            "optimizer": "L-BFGS",
            "recipe": self.recipe,
        }
