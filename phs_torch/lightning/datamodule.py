"""``PHSDataModule``: trajectory files (or a simulated known system) -> GP-PHS training data.

The module reads and validates the trajectories in ``__init__`` (a bad file fails at once, before
any training), estimates the state derivatives with :func:`phs_torch.data.prepare_data` in
``setup`` (measured ``dx`` are used as they are), and splits *by trajectory* into training and
validation sets. Loaders yield dicts of point tensors ``{"x": (B, n), "dx": (B, n),
"dx_var": (B, n), "u": (B, m)}`` (``dx_var``: the regression noise, :attr:`PHSData.regression_noise`;
``u`` is ``(B, 0)`` without input); ``batch_size=None`` is one full batch in file order (what the
exact model needs). Shuffled minibatches follow :class:`EpochSeededSampler`:
the order of every epoch is a function of ``shuffle_seed`` and the epoch number, so a run resumed from
a checkpoint sees the batches the interrupted run would have seen. (``torch.utils.data.RandomSampler`` draws
each epoch's permutation from torch's global random state, which a checkpoint does not hold; Lightning calls
:meth:`EpochSeededSampler.set_epoch` before every epoch, also the first after a restore, and under DDP its
``DistributedSamplerWrapper`` forwards the call and shards the shared permutation, so every rank and every
resumed run agree.)
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any, Literal

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler

from ..data import PHSData, is_noise_scale, prepare_data, standardized
from ..derivatives import TIME_KERNELS, TimeKernel, estimate_derivatives, estimate_derivatives_windowed
from ..errors import ConfigError
from ..systems import MEASURED, KnownCase, get_case
from ..trajectories import TrajectorySet, read_trajectory_file, trajectory_set

__all__ = ["EpochSeededSampler", "PHSDataModule", "PHSPointDataset", "read_trajectory_source"]


def read_trajectory_source(path: str | None, source: str | None, options: dict[str, Any]) -> TrajectorySet:
    """The trajectories of a data section: the file ``path`` (``.npz``/``.csv``, :mod:`phs_torch.trajectories`), else
    the known system ``source`` simulated with ``options`` (:mod:`phs_torch.systems.cases`) or the measured data set
    ``source`` (:mod:`phs_torch.systems.measured`); a :class:`~phs_torch.errors.ConfigError` names the field."""
    if path is not None:
        return trajectory_set(read_trajectory_file(path), str(path))
    if source is None:
        raise ConfigError("data.path: give a trajectory file (data.path) or a known system to simulate (data.source)")
    if source in MEASURED:
        make = MEASURED[source]
    else:
        try:
            make = get_case(source, "data.source").make_data
        except ConfigError as err:
            raise ConfigError(f"{err}, or a measured data set: {sorted(MEASURED)}") from None
    try:
        arrays = make(**options)
    except TypeError as err:
        raise ConfigError(f"data.source_options: {err}") from err
    return trajectory_set(arrays, f"data.source={source}")

ESTIMATORS = {"exact": estimate_derivatives, "windowed": estimate_derivatives_windowed}


class PHSPointDataset(Dataset):
    """The points of a :class:`~phs_torch.data.PHSData` as a map-style dataset of dicts."""

    def __init__(self, data: PHSData) -> None:
        self.data = data
        N = data.num_points
        self._u = data.u if data.u is not None else data.x.new_zeros(N, 0)
        self._noise = data.regression_noise  # the derivative variances as the regression sees them

    def __len__(self) -> int:
        return self.data.num_points

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        d = self.data
        return {"x": d.x[i], "dx": d.dx[i], "dx_var": self._noise[i], "u": self._u[i]}


class PHSDataModule(pl.LightningDataModule):
    """Trajectories from a file or a known system, derivative estimation, split by trajectory.

    Args:
        path: an ``.npz`` or ``.csv`` trajectory file (format: :mod:`phs_torch.trajectories`).
        source: a known system to simulate when no ``path`` is given (``"magnet"``: the GP-PHS
            paper's data set; ``"coupled_msd"``: the 4-state example; see :mod:`phs_torch.systems.cases`)
            or a measured data set (``"silverbox"``, :mod:`phs_torch.systems.measured`).
        source_options: keyword arguments of the case's generator, e.g. ``{seed: 1, noise_std: 0.1}``
            (for ``silverbox``: ``{path: ..., split: train}``).
        states: ``"smoothed"`` (time-GP posterior mean, default) or ``"observed"`` states as GP inputs.
        derivatives: ``"auto"`` (measured ``dx`` when the file has them, else estimated),
            ``"estimate"`` or ``"measured"``.
        noise_scale: factor on the derivative variances for the regression noise: ``"auto"`` (the
            smoothing error's autocorrelation time, calibrated bands) or a positive number
            (:func:`phs_torch.data.prepare_data`).
        first_points: keep only the first k samples of every trajectory (e.g. for the paper's sweep).
        val_fraction: fraction of the trajectories held out for validation (at least one when > 0;
            needs two or more trajectories). Chosen at random with ``split_seed``.
        val_trajectories: explicit trajectory ids for validation (instead of ``val_fraction``).
        batch_size: points per batch; None for one full batch (the exact model).
        shuffle: shuffle the training points (default: True for minibatches, never for a full batch).
        shuffle_seed: seed of the shuffled order (epoch e uses the permutation seeded with
            ``shuffle_seed + e``).
        num_workers: DataLoader workers.
        order: 1 (the file's ``x`` are the states) or 2 (``x`` are measured positions q; the state is
            ``(q, q')``, :func:`phs_torch.data.prepare_data`).
        standardize: for ``order: 2``, train in the standardised units of the training data
            (:class:`~phs_torch.derivatives.units.SecondOrderUnits`; validation data in the same units).
        estimator: the derivative estimator, ``"exact"`` (:func:`~phs_torch.estimate_derivatives`) or
            ``"windowed"`` (:func:`~phs_torch.estimate_derivatives_windowed`, linear in N).
        estimator_options: its keyword arguments, e.g. ``{window: 128, overlap: 64, min_noise: 1.0e-10}``.
        time_kernel: the time-GP kernel of the derivatives with their joint error model, for a model trained by
            the one recipe (:func:`~phs_torch.derivatives.estimate_with_error_model`: ``"matern52"``, default,
            ``"matern72"`` or ``"se"``); ``estimator`` is then not used.

    The training data are estimated when first asked for (:meth:`training_data`): a model trained by the one
    recipe asks for them with their error model in its ``setup``, the paper recipe's without.
    """

    def __init__(
        self,
        path: str | None = None,
        source: str | None = None,
        source_options: dict[str, Any] | None = None,
        states: Literal["smoothed", "observed"] = "smoothed",
        derivatives: Literal["auto", "estimate", "measured"] = "auto",
        noise_scale: float | Literal["auto"] = "auto",
        first_points: int | None = None,
        val_fraction: float = 0.0,
        val_trajectories: list[int] | None = None,
        split_seed: int = 0,
        batch_size: int | None = None,
        shuffle: bool | None = None,
        shuffle_seed: int = 0,
        num_workers: int = 0,
        order: int = 1,
        standardize: bool = False,
        estimator: Literal["exact", "windowed"] = "exact",
        estimator_options: dict[str, Any] | None = None,
        time_kernel: TimeKernel = "matern52",
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if order not in (1, 2) or isinstance(order, bool):
            raise ConfigError(f"data.order: must be 1 (states observed) or 2 (positions observed); got {order!r}")
        if standardize and order != 2:
            raise ConfigError("data.standardize: needs data.order: 2 (it keeps the structure of second-order states)")
        if time_kernel not in TIME_KERNELS:
            raise ConfigError(f"data.time_kernel: must be one of {list(TIME_KERNELS)}; got {time_kernel!r}")
        if estimator not in ESTIMATORS:
            raise ConfigError(f"data.estimator: must be one of {sorted(ESTIMATORS)}; got {estimator!r}")
        if states not in ("smoothed", "observed"):
            raise ConfigError(f"data.states: must be 'smoothed' or 'observed'; got {states!r}")
        if derivatives not in ("auto", "estimate", "measured"):
            raise ConfigError(f"data.derivatives: must be 'auto', 'estimate' or 'measured'; got {derivatives!r}")
        if not is_noise_scale(noise_scale):
            raise ConfigError(f"data.noise_scale: must be 'auto' or a positive number; got {noise_scale!r}")
        if batch_size is not None and (isinstance(batch_size, bool) or batch_size < 1):
            raise ConfigError(f"data.batch_size: must be a positive int or null (full batch); got {batch_size!r}")
        if first_points is not None and first_points < 3:
            raise ConfigError(f"data.first_points: needs at least 3 points per trajectory; got {first_points}")
        if not 0.0 <= val_fraction < 1.0:
            raise ConfigError(f"data.val_fraction: must be in [0, 1); got {val_fraction}")
        self.trajectories = read_trajectory_source(path, source, source_options or {})
        if first_points is not None:
            self.trajectories = self.trajectories.head(first_points)
        if derivatives == "measured" and self.trajectories.dx is None:
            raise ConfigError(f"data.derivatives: 'measured' but {self.trajectories.source} has no `dx`")
        self.train_ids, self.val_ids = self._split(val_fraction, val_trajectories, split_seed)
        self._train_data: PHSData | None = None
        self._prepared: dict[tuple[bool, int | None, int | None], PHSData] = {}  # per (error model, window, band)
        self.val_data: PHSData | None = None
        self.setup_seconds: float | None = None  # time of the derivative estimation

    # ------------------------------------------------------------------ reading and splitting

    def _split(self, fraction: float, ids: list[int] | None, seed: int) -> tuple[list[int], list[int]]:
        all_ids = self.trajectories.ids
        if ids is not None:
            unknown = [i for i in ids if i not in all_ids]
            if unknown:
                raise ConfigError(f"data.val_trajectories: ids {unknown} are not in {self.trajectories.source} (ids: {all_ids})")
            val = [i for i in all_ids if i in ids]
        elif fraction > 0:
            if len(all_ids) < 2:
                raise ConfigError(
                    f"data.val_fraction: the validation split is by trajectory, but {self.trajectories.source} holds one "
                    "trajectory; set val_fraction to 0 or give several trajectories (a `trajectory` id key/column)"
                )
            k = max(1, int(round(fraction * len(all_ids))))
            perm = np.random.default_rng(seed).permutation(len(all_ids))[:k]
            val = [all_ids[i] for i in sorted(perm)]
        else:
            val = []
        train = [i for i in all_ids if i not in val]
        if not train:
            raise ConfigError("data.val_trajectories: every trajectory is held out; none is left for training")
        return train, val

    @property
    def known_case(self) -> KnownCase | None:
        """The known system the data were simulated from (``source`` without ``path``), else None (a user's
        file, or a measured data set such as the Silverbox)."""
        source = self.hparams.source
        if self.hparams.path is not None or source is None or source in MEASURED:
            return None
        return get_case(source, "data.source")

    @property
    def data_name(self) -> str:
        """A short name of the data for run names: the file's stem, or the known system's name."""
        path = self.hparams.path
        return Path(path).stem if path is not None else str(self.hparams.source)

    @property
    def n(self) -> int:
        """State dimension of the training data: the file's columns, twice that for second-order
        (position-only) data, whose state is (q, q')."""
        return self.trajectories.n * self.hparams.order

    @property
    def m(self) -> int:
        """Input dimension (0 without input)."""
        return self.trajectories.m

    # ------------------------------------------------------------------ derivative estimation
    def _prepare(self, ids: list[int], train: bool = True, error_model: bool = False,
                 window: int | None = None, band: int | None = None) -> PHSData:
        tr = self.trajectories
        sub = tr.select([tr.ids.index(i) for i in ids])
        as_t = lambda values: None if values is None else [torch.as_tensor(v, dtype=torch.float64) for v in values]  # noqa: E731
        one = len(ids) == 1
        pick = (lambda v: None if v is None else v[0]) if one else (lambda v: v)  # noqa: E731
        hp = self.hparams
        use_dx = hp.derivatives != "estimate" and sub.dx is not None and hp.order == 1
        estimator = partial(ESTIMATORS[hp.estimator], **(hp.estimator_options or {}))
        try:
            data = prepare_data(
                pick(as_t(sub.t)),
                pick(as_t(sub.x)),
                u=pick(as_t(sub.u)),
                dx=pick(as_t(sub.dx)) if use_dx else None,
                dx_var=pick(as_t(sub.dx_var)) if use_dx else None,
                states=hp.states,
                noise_scale=hp.noise_scale,
                estimator=estimator,
                order=hp.order,
                error_model=hp.time_kernel if error_model else None,
                error_window=window if error_model else None,
                error_band=band if error_model else None,
            )
        except (ValueError, TypeError) as err:
            raise ConfigError(f"{tr.source}: {err}") from err
        if not hp.standardize:
            return data
        # validation data in the training data's units
        return standardized(data, None if train or self._train_data is None else self._train_data.units)

    def training_data(self, error_model: bool = False, window: int | None = None, band: int | None = None) -> PHSData:
        """The training data, estimated once: with ``error_model`` the derivatives' joint error model
        (:attr:`~phs_torch.data.PHSData.joint`; first-order data) as the one recipe needs it, banded (lags up to
        ``band``, time-GP windows of ``window`` points: the variational model's) or dense (``window`` None)."""
        key = (error_model, window if error_model else None, band if error_model else None)
        data = self._prepared.get(key)
        if data is None:
            if error_model and self.hparams.order != 1:
                raise ConfigError("data.order: the one recipe (model.recipe: robust) needs first-order data (order: 1); "
                                  "use model.recipe: paper for position-only data")
            start = time.perf_counter()
            with torch.inference_mode(False), torch.enable_grad():  # (a loader asked under Lightning's inference mode)
                data = self._prepared[key] = self._prepare(self.train_ids, error_model=error_model, window=key[1],
                                                           band=key[2])
            self.setup_seconds = (self.setup_seconds or 0.0) + time.perf_counter() - start
        self._train_data = data  # what the loaders serve: the data the model asked for last
        return data

    @property
    def train_data(self) -> PHSData:
        """The training data the model asked for last (:meth:`training_data`; estimated without the error model when
        none has asked yet)."""
        return self._train_data if self._train_data is not None else self.training_data()

    def setup(self, stage: str | None = None) -> None:
        """Estimate the derivatives of the validation trajectories, once (the training data are estimated when a
        model first asks for them, :meth:`training_data`, or by the loaders)."""
        if self.val_ids and self.val_data is None:
            if self.hparams.standardize:
                self.training_data()  # the validation data are given in the training data's units
            start = time.perf_counter()
            with torch.inference_mode(False), torch.enable_grad():
                self.val_data = self._prepare(self.val_ids, train=False)
            self.setup_seconds = (self.setup_seconds or 0.0) + time.perf_counter() - start

    # ------------------------------------------------------------------ loaders
    def _loader(self, data: PHSData, train: bool) -> DataLoader:
        points = PHSPointDataset(data)
        bs = self.hparams.batch_size
        if bs is None:  # one full batch in file order
            return DataLoader(points, batch_size=len(points), shuffle=False, num_workers=0)
        shuffle = (self.hparams.shuffle if self.hparams.shuffle is not None else True) and train
        sampler = EpochSeededSampler(len(points), self.hparams.shuffle_seed) if shuffle else None
        return DataLoader(points, batch_size=bs, sampler=sampler, num_workers=self.hparams.num_workers)

    def _need(self) -> PHSData:
        if self.val_ids and self.val_data is None:
            self.setup()
        return self.train_data

    def train_dataloader(self) -> DataLoader:
        return self._loader(self._need(), train=True)

    def val_dataloader(self) -> DataLoader | list:
        self._need()
        return self._loader(self.val_data, train=False) if self.val_data is not None else []

    def test_dataloader(self) -> DataLoader | list:
        """The validation trajectories (there is no separate test split)."""
        return self.val_dataloader()

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self._need(), train=False)

    def describe(self) -> str:
        tr = self.trajectories
        return (
            f"{tr.source}: {len(tr.ids)} trajector{'y' if len(tr.ids) == 1 else 'ies'}, {tr.num_points} points, "
            f"n = {tr.n}, m = {tr.m}; training ids {self.train_ids}, validation ids {self.val_ids}"
        )


class EpochSeededSampler(Sampler[int]):
    """Indices ``0..size-1`` in the permutation of epoch ``epoch`` (``torch.randperm`` seeded with
    ``seed + epoch``).

    Args:
        size: number of items.
        seed: base seed of the permutations.
    """

    def __init__(self, size: int, seed: int = 0) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"`size` must be a positive int; got {size!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"`seed` must be an int; got {seed!r}")
        self.size = size
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the permutation of ``epoch`` (Lightning calls this at the start of every epoch)."""
        self.epoch = int(epoch)

    def permutation(self) -> torch.Tensor:
        """The current epoch's order ``(size,)``."""
        return torch.randperm(self.size, generator=torch.Generator().manual_seed(self.seed + self.epoch))

    def __iter__(self) -> Iterator[int]:
        return iter(self.permutation().tolist())

    def __len__(self) -> int:
        return self.size
