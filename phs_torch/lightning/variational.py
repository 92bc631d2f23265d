r"""``VariationalPHSLightningModule``: the sparse variational GP-PHS model on minibatches.

Wraps :class:`phs_torch.models.variational.VariationalPHSModel` (inter-domain inducing values of H)
and trains it on the minibatch ELBO of :func:`phs_torch.training.variational_elbo_loss`, with the
derivative estimator's variances as known per-output noise: Adam on every parameter (Cholesky
variational distribution, automatic optimization), or natural-gradient steps on q(v) plus Adam on
the rest (``variational_distribution: natural``; manual optimization, two optimizers).

The loss is the negative ELBO per output with ``num_data = N n`` (N training points): on a
minibatch it is an unbiased estimate of the full objective, so under DDP (``trainer.strategy:
ddp``) the gradient average over ranks is the gradient of the union of their minibatches. Every rank
builds the same initial model (deterministic derivative estimation and k-means inducing points) and
DDP broadcasts rank 0's parameters at the start anyway.

Everything the model needs is in ``state_dict``; the checkpoint adds only ``num_data`` and the
number of inducing points, so that ``load_phs_checkpoint`` builds a skeleton and loads the state
(and, for standardised second-order data, the data's units: ``payload["units"]``).

``recipe: robust`` (default) trains by the one recipe (:func:`~phs_torch.training.identify` with
``model="variational"``): the data module estimates the derivatives with the banded joint error model
(time-GP windows of ``window`` points), :meth:`build_model` standardises the problem and runs the pre-fit,
:meth:`initial_fit` the first exact fit on a thinned subset (its hyperparameters start the variational model, its
vector field's Jacobian enters the banded errors-in-variables noise), the epochs are L-BFGS steps on the collapsed
bound with that noise; after the last epoch q(v) is widened to cover the time-GP's smoothing bias
(:func:`~phs_torch.training.identify.cover_smoothing_bias`), its J/R posterior computed, and the end of ``fit`` warns
about entries at a bound or far from the pre-fit.
``recipe: paper`` is the model as below, on the data's (or the second-order units') own scale.

``fit_mode: collapsed`` trains instead by L-BFGS on the collapsed (Titsias) bound of all the data at
once (:func:`phs_torch.training.fit_collapsed`; one epoch = one L-BFGS step of ``max_iter``
iterations, the loader a single full batch in time order), q(v) set to its optimum after each epoch;
with a ``regression_noise`` (learned per-row variances, AR(p) equation error) the bound is that of the
whitened rows. This is the mode of ``configs/silverbox.yaml``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import gpytorch
import torch
from torch import Tensor
from torch.utils.data import TensorDataset

from ..data import PHSData, as_dataset
from ..errors import ConfigError
from ..models import VariationalPHSModel, as_hamiltonian_mean, linear_start
from ..noise import BandedNoise, RegressionNoise
from ..structure import Standardisation, StandardisedStructure
from ..training.identify import cover_smoothing_bias
from ..training import (
    VARIATIONAL_DEFAULTS,
    coarse_fit,
    collapsed_bound,
    collapsed_warm_start,
    entry_values,
    hamiltonian_base_kernel,
    laplace_structure,
    lbfgs,
    set_optimal_variational_distribution,
    split_variational_parameters,
    variational_elbo_loss,
    start_hyperparameters,
    variational_optimizers,
    variational_recipe_model,
)
from .base import PHSLightningModule
from .one_recipe import check_recipe_settings, recipe_problem
from .refinement import refine_settings

__all__ = ["VariationalPHSLightningModule"]


class VariationalPHSLightningModule(PHSLightningModule):
    """Sparse variational GP-PHS (minibatch ELBO) as a LightningModule.

    Args:
        structure: the structure spec ``{n, J, R, G}`` (:mod:`phs_torch.structure.spec`).
        recipe: ``"robust"`` (default, the one recipe: see the module doc; ``fit_mode: collapsed``) or ``"paper"``.
        start, noise, coarse_points, degree, warn_rel_std, disagreement: the one recipe's settings, as for
            :class:`~phs_torch.lightning.ExactPHSLightningModule` (``max_iter`` also bounds the first fit).
        window, band: the one recipe's time-GP windows (points) and error-model band (lags; None: 3 time-GP
            lengthscales, clamped to [4, 16]).
        num_inducing: number of inducing points M (k-means centres of the training states).
        lr: Adam learning rate (all parameters, or all but q(v) with natural gradients).
        natural_lr: natural-gradient step size for q(v) (``variational_distribution: natural``).
        schedule: ``"cosine"`` annealing of the Adam rate to 0 over the whole run
            (``trainer.estimated_stepping_batches`` steps) or ``"constant"``.
        variational_distribution: ``"natural"`` (NGD on q(v) + Adam) or ``"cholesky"`` (Adam on everything).
        (The defaults of lr, natural_lr, schedule and the distribution are those of
        :func:`phs_torch.fit_variational`: :data:`phs_torch.training.VARIATIONAL_DEFAULTS`.)
        learn_inducing_locations: whether the inducing points move.
        derivative_noise: pass the derivative estimator's variances as known noise per output.
        inducing_seed: seed of the k-means initialisation (and of the warm start's subset).
        warm_start_points: if given, before the first epoch (or in :meth:`attach`) the
            hyperparameters, J/R entries and Z are fitted by L-BFGS on the collapsed bound of a
            random subset of this many points and q(v) is set to its optimum for all data
            (:func:`phs_torch.training.collapsed_warm_start`); the minibatch epochs then refine.
            Without it, Adam must move the signal variance far from its data-based start and
            converges slowly. Not run when the Trainer restores a checkpoint (``ckpt_path``). Under
            DDP every rank runs it on the same subset (deterministic). Not used with ``fit_mode: collapsed``.
        fit_mode: ``"elbo"`` (minibatch ELBO, the paper recipe's default) or ``"collapsed"`` (full-batch L-BFGS on
            the collapsed bound, see the module doc; needs ``data.batch_size: null``; the one recipe's).
        max_iter: L-BFGS iterations per epoch in ``collapsed`` mode.
        hamiltonian_mean: the prior mean of H as a spec, e.g. ``{type: kinetic, velocity: [1]}``
            (:func:`phs_torch.models.as_hamiltonian_mean`).
        regression_noise: a :class:`~phs_torch.noise.RegressionNoise` spec, e.g. ``{ar_rows: [1], ar_order: 2}``
            (``n`` is the structure's; ``collapsed`` mode only).
        linear_start: start the learnable G entries and diagonal R entries (and the regression noise) from
            the least-squares linear model of the data (:func:`phs_torch.models.linear_start`).
        refine: the simulation-error refinement after the last epoch, e.g. ``{window_length: 32,
            windows_per_batch: 128, steps: 60, lr: 0.01}`` (:mod:`phs_torch.lightning.refinement`; the paper
            recipe; with a ``regression_noise`` that noise is refined too); None: none.
        hamiltonian_kernel: the GP prior's kernel of H in the robust recipe, ``"se"`` (default) or ``"matern52"``
            (:func:`~phs_torch.training.identify`).
    """

    model: VariationalPHSModel | None

    def __init__(
        self,
        structure: dict[str, Any],
        recipe: Literal["robust", "paper"] = "robust",
        num_inducing: int = 64,
        lr: float = VARIATIONAL_DEFAULTS.lr,
        natural_lr: float = VARIATIONAL_DEFAULTS.natural_lr,
        schedule: Literal["cosine", "constant"] = VARIATIONAL_DEFAULTS.schedule,  # type: ignore[assignment]
        variational_distribution: Literal["cholesky", "natural"] = "natural",
        learn_inducing_locations: bool = True,
        derivative_noise: bool = True,
        inducing_seed: int = 0,
        warm_start_points: int | None = VARIATIONAL_DEFAULTS.warm_start_points,
        fit_mode: Literal["elbo", "collapsed"] | None = None,
        max_iter: int = 200,
        hamiltonian_mean: dict[str, Any] | None = None,
        regression_noise: dict[str, Any] | None = None,
        linear_start: bool = False,
        start: Literal["given", "prefit"] = "prefit",
        noise: Literal["errors_in_variables", "derivatives", "diagonal"] = "errors_in_variables",
        coarse_points: int = 150,
        degree: int = 4,
        warn_rel_std: float = 0.25,
        disagreement: float = 3.0,
        window: int = 256,
        band: int | None = None,
        refine: dict[str, Any] | None = None,
        hamiltonian_kernel: Literal["se", "matern52"] = "se",
    ) -> None:
        super().__init__(structure)
        check_recipe_settings(recipe, start, noise, coarse_points, hamiltonian_kernel)
        if fit_mode is None:
            fit_mode = "collapsed" if recipe == "robust" else "elbo"
        if recipe == "robust":
            if fit_mode != "collapsed":
                raise ConfigError("model.fit_mode: the one recipe (model.recipe: robust) trains the variational model "
                                  "by the collapsed bound with the banded error model: set fit_mode: collapsed (or "
                                  "model.recipe: paper for the minibatch ELBO)")
            for name, value in (("regression_noise", regression_noise), ("hamiltonian_mean", hamiltonian_mean)):
                if value is not None:
                    raise ConfigError(f"model.{name}: not part of the one recipe (its noise is the banded "
                                      "errors-in-variables model, its prior mean zero); set model.recipe: paper")
            if linear_start:
                raise ConfigError("model.linear_start: the one recipe starts at its polynomial-H pre-fit; set it to "
                                  "false (or model.recipe: paper)")
        if isinstance(window, bool) or not isinstance(window, int) or window < 16:
            raise ConfigError(f"model.window: must be an int >= 16; got {window!r}")
        if band is not None and (isinstance(band, bool) or not isinstance(band, int) or not 1 <= band < window // 2):
            raise ConfigError(f"model.band: must be null or an int in [1, window / 2); got {band!r}")
        if isinstance(num_inducing, bool) or num_inducing < 1:
            raise ConfigError(f"model.num_inducing: must be a positive int; got {num_inducing!r}")
        if not lr > 0:
            raise ConfigError(f"model.lr: must be positive; got {lr}")
        if not natural_lr > 0:
            raise ConfigError(f"model.natural_lr: must be positive; got {natural_lr}")
        if schedule not in ("cosine", "constant"):
            raise ConfigError(f"model.schedule: must be 'cosine' or 'constant'; got {schedule!r}")
        if variational_distribution not in ("cholesky", "natural"):
            raise ConfigError(f"model.variational_distribution: must be 'cholesky' or 'natural'; got {variational_distribution!r}")
        if warm_start_points is not None and (isinstance(warm_start_points, bool) or not isinstance(warm_start_points, int)
                                              or warm_start_points < 1):
            raise ConfigError(f"model.warm_start_points: must be a positive int or null; got {warm_start_points!r}")
        if fit_mode not in ("elbo", "collapsed"):
            raise ConfigError(f"model.fit_mode: must be 'elbo' or 'collapsed'; got {fit_mode!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ConfigError(f"model.max_iter: must be a positive int; got {max_iter!r}")
        if regression_noise is not None and fit_mode != "collapsed":
            raise ConfigError("model.regression_noise: needs model.fit_mode: collapsed (the minibatch ELBO cannot "
                              "whiten the rows)")
        n = self.structure_spec["n"]
        try:
            as_hamiltonian_mean(hamiltonian_mean, n)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"model.hamiltonian_mean: {err}") from err
        try:
            self.regression_noise = None if regression_noise is None else RegressionNoise.from_spec({"n": n, **regression_noise})
        except (TypeError, ValueError) as err:
            raise ConfigError(f"model.regression_noise: {err}") from err
        self.refine_settings = refine_settings(refine, recipe)
        self.save_hyperparameters()
        self.hparams.fit_mode = fit_mode
        self.automatic_optimization = variational_distribution == "cholesky" or fit_mode == "collapsed"
        self.num_data: int | None = None  # training points N (the ELBO's num_data is N n)
        self.units: dict[str, Any] | None = None  # the data's standardised units (second-order data)
        self._trajectory: Tensor | None = None  # the rows' trajectory ids (collapsed mode)
        self._last_batch: dict[str, Tensor] | None = None
        self.banded_noise: BandedNoise | None = None  # the one recipe's noise of the training rows
        self.bias_inflation = 1.0  # the one recipe's widening of q(v)'s covariance (cover_smoothing_bias)

    @property
    def needs_error_model(self) -> bool:
        return self.recipe == "robust"

    @property
    def error_model_options(self) -> dict[str, int | None]:
        return {"window": self.hparams.window, "band": self.hparams.band} if self.recipe == "robust" else {}

    # ------------------------------------------------------------------ model
    def _model_options(self) -> dict[str, Any]:
        hp = self.hparams
        return {"learn_inducing_locations": hp.learn_inducing_locations, "variational_distribution": hp.variational_distribution,
                "hamiltonian_mean": hp.hamiltonian_mean}

    def build_model(self, data: PHSData) -> VariationalPHSModel:
        hp = self.hparams
        self.num_data = data.num_points
        if self.recipe == "robust":
            structure = self.new_structure()
            problem, prefit = recipe_problem(data, structure, noise=hp.noise, degree=hp.degree,
                                             warn_rel_std=hp.warn_rel_std, start=hp.start)
            self._recipe_state = {"problem": problem, "jacobian": prefit.jacobian, "prefit": entry_values(structure)}
            self.fit_warnings = list(prefit.warnings)
            model, self.banded_noise = variational_recipe_model(problem, structure, prefit.jacobian, {},
                                                                num_inducing=hp.num_inducing, seed=hp.inducing_seed,
                                                                hamiltonian_kernel=hp.hamiltonian_kernel)
            return model
        self.units = None if data.units is None else data.units.to_dict()
        trajectory = data.estimate.trajectory
        self._trajectory = trajectory if trajectory.shape[0] == data.num_points else None
        structure = self.new_structure()
        if hp.linear_start:
            residuals = linear_start(structure, data)
            if self.regression_noise is not None:
                self.regression_noise.initialize_from_residuals(residuals, self._trajectory)
        return VariationalPHSModel.from_data(data, structure, hp.num_inducing, seed=hp.inducing_seed,
                                             **self._model_options())

    def initial_fit(self, data: PHSData) -> None:
        """The one recipe's first fit on a thinned subset (its hyperparameters start the model, its vector field's
        Jacobian enters the banded noise); for the paper recipe the collapsed warm start (``warm_start_points``,
        ELBO mode), on the model's device."""
        hp = self.hparams
        if self.recipe == "robust":
            if self._recipe_state is None:
                return
            model, recipe = self._require_model(), self._recipe_state
            problem = recipe["problem"]
            with self.recording_warnings():
                state, jacobian, _, _ = coarse_fit(problem, model.data_structure, recipe["jacobian"],
                                                   coarse_points=hp.coarse_points, max_iter=hp.max_iter,
                                                   hamiltonian_kernel=hp.hamiltonian_kernel)
            start_hyperparameters(model, state)
            self.banded_noise = problem.banded_noise(jacobian)
            return
        if hp.warm_start_points is None or hp.fit_mode == "collapsed":
            return
        model = self._require_model()
        ref = next(model.parameters())
        x, dx, u, noise = (v.to(ref) for v in as_dataset(data).tensors)
        if not hp.derivative_noise:
            noise = torch.zeros_like(noise)
        collapsed_warm_start(model, TensorDataset(x, dx, u, noise), hp.warm_start_points, seed=hp.inducing_seed,
                             name="model.warm_start_points")

    def checkpoint_payload(self) -> dict[str, Any]:
        model = self._require_model()
        return {"num_data": self.num_data, "num_inducing": model.num_inducing, "units": self.units}

    def restore_model(self, payload: Mapping[str, Any]) -> None:
        self.num_data = int(payload["num_data"])
        self.units = payload.get("units")
        self._recipe_state = None
        if self.model is None:  # a skeleton; load_state_dict then sets every value (the units transform too)
            n = self.structure_spec["n"]
            Z = torch.zeros(int(payload["num_inducing"]), n, dtype=torch.float64)
            structure = self.new_structure()
            if self.recipe == "robust":
                structure = StandardisedStructure(structure, Standardisation.identity(n))
            options = self._model_options()
            if self.recipe == "robust":
                options["learn_inducing_locations"] = False
            base = hamiltonian_base_kernel(self.hparams.get("hamiltonian_kernel", "se"), n, Z)
            self.model = VariationalPHSModel(Z, structure, base_kernel=base, **options)

    # ------------------------------------------------------------------ training
    def _mll(self) -> gpytorch.mlls.VariationalELBO:
        model = self._require_model()
        if self.num_data is None:
            raise RuntimeError("num_data is unknown: build the model from data or load a checkpoint")
        return gpytorch.mlls.VariationalELBO(model.likelihood, model, num_data=self.num_data * model.n)

    def configure_optimizers(self) -> Any:
        model = self._require_model()
        if self.hparams.fit_mode == "collapsed":  # q(v) is set to its optimum, not optimised
            params = split_variational_parameters(model)[1]
            if self.regression_noise is not None:  # its learned part replaces the likelihood's noise
                likelihood = {id(p) for p in model.likelihood.parameters()}
                params = [p for p in params if id(p) not in likelihood] + [
                    p for p in self.regression_noise.parameters() if p.requires_grad]
            return lbfgs(params, max_iter=self.hparams.max_iter, tolerance=1e-9)
        optimizers = variational_optimizers(model, self.num_data * model.n, self.hparams.lr, self.hparams.natural_lr)
        if self.hparams.schedule == "constant":
            return optimizers
        adam = optimizers[-1]
        steps = max(1, int(self.trainer.estimated_stepping_batches)) if self._trainer is not None else 1
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(adam, steps)
        return optimizers, [{"scheduler": scheduler, "interval": "step"}]

    def _batch_terms(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor | None]:
        x = batch["x"]
        y = self._require_model().regression_targets(x, batch["dx"], self.batch_input(batch))
        return x, y, batch["dx_var"] if self.hparams.derivative_noise else None

    def _collapsed_terms(self, batch: dict[str, Tensor]) -> dict[str, Any]:
        """Keyword arguments of the collapsed bound for the full batch (its rows in time order)."""
        x = batch["x"]
        N = self.num_data
        if x.shape[0] != N:
            raise ConfigError(f"data.batch_size: model.fit_mode collapsed trains full-batch on all {N} points but got a "
                              f"batch of {x.shape[0]}; set data.batch_size to null")
        if self.recipe == "robust":  # the standardised problem's rows with the banded noise (not the batch's)
            return self._recipe_terms()
        x, y, noise = self._batch_terms(batch)
        ids = None if self._trajectory is None else self._trajectory.to(x.device)
        return {"x": x, "y": y, "noise": noise, "regression_noise": self.regression_noise, "trajectory": ids}

    def _recipe_terms(self) -> dict[str, Any]:
        """The one recipe's collapsed-bound arguments: the standardised rows and the banded noise, on the model's
        device."""
        if self._recipe_state is None or self.banded_noise is None:
            raise RuntimeError("the one recipe's training rows are not here (a restored module): build it from data "
                               "to train it")
        model = self._require_model()
        ref = next(model.parameters())
        problem = self._recipe_state["problem"]
        X, DX = problem.X.to(ref), problem.DX.to(ref)
        U = None if problem.U is None else problem.U.to(ref)
        self.banded_noise.to(ref.device)
        return {"x": X, "y": model.regression_targets(X, DX, U), "banded_noise": self.banded_noise}

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor | None:
        model = self._require_model()
        if self.hparams.fit_mode == "collapsed":
            self._last_batch = {k: v.detach() for k, v in batch.items()}
            return -collapsed_bound(model, **self._collapsed_terms(batch))
        x, y, noise = self._batch_terms(batch)
        if self.automatic_optimization:
            loss = variational_elbo_loss(model, self._mll(), x, y, noise)
        else:
            optimizers = self.optimizers()
            for opt in optimizers:
                opt.zero_grad()
            loss = variational_elbo_loss(model, self._mll(), x, y, noise)
            self.manual_backward(loss)
            for opt in optimizers:
                opt.step()
            scheduler = self.lr_schedulers()
            if scheduler is not None:
                scheduler.step()
        self.log("train/loss", loss.detach(), prog_bar=True, on_step=False, on_epoch=True, batch_size=x.shape[0], sync_dist=True)
        return loss if self.automatic_optimization else None

    def on_train_batch_end(self, outputs: Any, batch: dict[str, Tensor], batch_idx: int) -> None:
        # collapsed mode: q(v) at its optimum once the L-BFGS step is done (before any checkpoint is written)
        if self.hparams.fit_mode == "collapsed" and self._last_batch is not None:
            model, terms = self._require_model(), self._collapsed_terms(self._last_batch)
            with torch.no_grad():
                set_optimal_variational_distribution(model, **terms)
                loss = -collapsed_bound(model, **terms)  # the final negative bound per output
            self.log("train/loss", loss, prog_bar=True, on_step=False, on_epoch=True, batch_size=1)

    def learned_values(self) -> dict[str, float]:
        """As for every module, plus the regression noise's learned variances and AR coefficients (which then
        replace the likelihood's noise)."""
        values = super().learned_values()
        noise = self.regression_noise
        if noise is not None:
            values.pop("noise", None)
            with torch.no_grad():
                values.update({f"noise_{i}": float(v) for i, v in enumerate(noise.variances()) if noise.learned[i]})
                for row, a in zip(noise.ar_rows, noise.ar_coefficients()):
                    values.update({f"ar_{row}_{j + 1}": float(v) for j, v in enumerate(a)})
        return values

    def on_train_epoch_end(self) -> None:
        self.refine_after_last_epoch()
        self.finish_after_last_epoch()
        self.check_after_last_epoch()
        values = self.learned_values()
        self.log_dict({k: torch.tensor(v, dtype=torch.float64) for k, v in values.items()}, sync_dist=True)

    def finish_after_last_epoch(self) -> None:
        """The one recipe's last steps, as :func:`~phs_torch.training.identify` takes them, once the last epoch is
        done and before the checkpoint callback writes it (a checkpoint does not hold the rows' banded noise both
        need): q(v) widened to cover the time-GP's smoothing bias
        (:func:`~phs_torch.training.identify.cover_smoothing_bias`, with the data module's time kernel; the factor in
        :attr:`bias_inflation`), then the J/R posterior of the bands (:func:`~phs_torch.training.laplace_structure`
        of the total collapsed bound over the training rows; None where there is none: a state-dependent structure,
        no learnable J/R entry, a Hessian that is not positive definite)."""
        if self.recipe != "robust" or self._recipe_state is None or self.banded_noise is None or not self.last_epoch_done:
            return
        model = self._require_model()
        datamodule = getattr(self.trainer, "datamodule", None)
        kernel = getattr(datamodule, "hparams", {}).get("time_kernel", "matern52") if datamodule is not None else "matern52"
        if kernel in ("matern52", "matern72"):  # (the banded error model's kernels)
            self.bias_inflation = cover_smoothing_bias(model, self._recipe_state["problem"], self.banded_noise, kernel,
                                                       self.hparams.window)
        if not model.structure.is_constant:
            return

        def objective() -> Tensor:
            terms = self._recipe_terms()
            return -collapsed_bound(model, **terms) * terms["x"].numel()

        try:
            with torch.inference_mode(False), torch.enable_grad():
                self.structure_posterior = laplace_structure(model, objective)
        except ValueError:
            self.structure_posterior = None

    def fit_record(self) -> dict[str, Any]:
        """The last epoch's loss (the mean negative ELBO per output of its minibatches, or in collapsed mode the
        negative collapsed bound at the epoch's end), the epochs and the optimizer."""
        loss = None
        if self._trainer is not None and "train/loss" in self.trainer.callback_metrics:
            loss = float(self.trainer.callback_metrics["train/loss"])
        epochs = self.trainer.current_epoch if self._trainer is not None else None
        if self.hparams.fit_mode == "collapsed":
            return {"objective": "negative collapsed (Titsias) bound per output, q(v) at its optimum", "loss": loss,
                    "epochs": epochs, "optimizer": f"L-BFGS ({self.hparams.max_iter} iterations per epoch)",
                    "converged": None, "recipe": self.recipe}
        optimizer = "Adam" if self.automatic_optimization else "natural gradient (q(v)) + Adam"
        return {"objective": "negative ELBO per output (last epoch's mean)", "loss": loss, "epochs": epochs,
                "optimizer": optimizer, "converged": None, "recipe": self.recipe}
