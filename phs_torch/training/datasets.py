"""The minibatch datasets the training loops take: validation of their rows."""

from __future__ import annotations

from typing import Any

from torch import Tensor
from torch.utils.data import TensorDataset

from ..data import PHSData, as_dataset
from ..validation import check_finite

__all__ = ["as_training_dataset", "dataset_tensors"]


def as_training_dataset(data: Any) -> TensorDataset:
    """``data`` as a dataset of rows ``(x, dx, u, noise)``: a :class:`~phs_torch.data.PHSData` is turned
    into one (:func:`~phs_torch.data.as_dataset`), a ``TensorDataset`` of four tensors is taken as it is."""
    if isinstance(data, PHSData):
        return as_dataset(data)
    if isinstance(data, TensorDataset) and len(data.tensors) == 4:
        return data
    raise TypeError(
        "`dataset` must be a PHSData (from phs_torch.prepare_data) or phs_torch.as_dataset(data), a TensorDataset of "
        f"rows (x, dx, u, noise); got {type(data).__name__}"
        + (f" with {len(data.tensors)} tensors" if isinstance(data, TensorDataset) else "")
    )


def dataset_tensors(dataset: Any, n: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The ``(x (N, n), dx (N, n), u (N, m), noise (N, n))`` tensors of a training dataset, shapes checked."""
    x, dx, u, noise = as_training_dataset(dataset).tensors
    N = x.shape[0]
    for name, value, width in (("x", x, n), ("dx", dx, n), ("noise", noise, n)):
        if value.dim() != 2 or value.shape != (N, width):
            raise ValueError(f"the dataset's `{name}` must have shape ({N}, {n}); got {tuple(value.shape)}")
    if u.dim() != 2 or u.shape[0] != N:
        raise ValueError(f"the dataset's `u` must have shape ({N}, m); got {tuple(u.shape)}")
    for name, value in (("x", x), ("dx", dx), ("u", u), ("noise", noise)):  # before any Cholesky meets them
        check_finite(value, f"dataset.{name}")
    return x, dx, u, noise
