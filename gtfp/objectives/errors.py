"""Masked trajectory errors: MSE, Gaussian NLL and ADE (training signals) and ADE / FDE (metrics).

Trajectories are ``[*batch, T, 2]`` with an optional ``[*batch, T]`` mask (True = the target
step exists). Masked entries are selected away with ``torch.where``, so padded targets may hold
anything, including NaN, and they never enter a denominator: every mean is over valid entries
only (0 when there are none).

Each function pools over the whole input by default (one scalar). With ``batch_dims=k`` it keeps
the first ``k`` dims and gives one value per sample, the mean over that sample's valid entries
(what a loss with ``reduction="none"`` returns).
"""
from __future__ import annotations

import math

import torch

__all__ = ["FORECAST_LOSSES", "masked_mse", "gaussian_nll", "ade", "fde", "forecast_loss"]

FORECAST_LOSSES = ("mse", "nll", "ade")
"""Likelihood terms a forecaster can be trained with: see :func:`forecast_loss`."""


def _valid(target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return torch.ones(target.shape[:-1], dtype=torch.bool, device=target.device)
    if mask.shape != target.shape[:-1]:
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match trajectories {tuple(target.shape[:-1])}")
    return mask


def _masked_mean(values: torch.Tensor, valid: torch.Tensor, batch_dims: int | None = None) -> torch.Tensor:
    """Mean of ``values`` over ``valid`` entries (``valid`` broadcasts over trailing dims), pooled or
    per sample of the first ``batch_dims`` dims."""
    valid = valid.reshape(valid.shape + (1,) * (values.ndim - valid.ndim)).expand_as(values)
    kept = torch.where(valid, values, 0.0)
    if batch_dims is None:
        return kept.sum() / valid.sum().clamp_min(1)
    if values.ndim == batch_dims:  # one entry per sample
        return kept
    return kept.flatten(batch_dims).sum(-1) / valid.flatten(batch_dims).sum(-1).clamp_min(1)


def masked_mse(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, *, batch_dims: int | None = None
) -> torch.Tensor:
    """Mean squared error per coordinate over valid steps (``nn.MSELoss`` when nothing is masked).

    >>> pred, target = torch.zeros(1, 2, 2), torch.tensor([[[1.0, 1.0], [float("nan"), 5.0]]])
    >>> masked_mse(pred, target, torch.tensor([[True, False]]))
    tensor(1.)
    >>> masked_mse(torch.zeros(2, 1, 2), torch.ones(2, 1, 2), batch_dims=1)  # one value per sample
    tensor([1., 1.])
    """
    valid = _valid(target, mask)
    return _masked_mean((pred - torch.where(valid.unsqueeze(-1), target, pred)).pow(2), valid, batch_dims)


def gaussian_nll(
    loc: torch.Tensor,
    scale: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    batch_dims: int | None = None,
) -> torch.Tensor:
    """Negative log-likelihood of ``target`` under independent ``N(loc, scale^2)`` per coordinate.

    Mean over valid coordinates: ``log(scale) + (target - loc)^2 / (2 scale^2) + log(2 pi) / 2``.

    >>> gaussian_nll(torch.zeros(1, 2), torch.ones(1, 2), torch.zeros(1, 2))  # log(2 pi) / 2
    tensor(0.9189)
    """
    valid = _valid(target, mask)
    target = torch.where(valid.unsqueeze(-1), target, loc)
    nll = scale.log() + 0.5 * ((target - loc) / scale).pow(2) + 0.5 * math.log(2 * math.pi)
    return _masked_mean(nll, valid, batch_dims)


def _distance(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return (pred - torch.where(valid.unsqueeze(-1), target, pred)).norm(dim=-1)


def ade(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, *, batch_dims: int | None = None
) -> torch.Tensor:
    """Average displacement error: mean L2 distance over all valid steps of all tracks.

    >>> ade(torch.zeros(1, 2, 2), torch.tensor([[[3.0, 4.0], [0.0, 1.0]]]))
    tensor(3.)
    """
    valid = _valid(target, mask)
    return _masked_mean(_distance(pred, target, valid), valid, batch_dims)


def fde(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, *, batch_dims: int | None = None
) -> torch.Tensor:
    """Final displacement error: L2 distance at each track's last valid step, mean over tracks.

    A track's final step is its last valid one (T when unmasked), so a pedestrian leaving the
    scene early is scored where it was last seen; tracks with no valid step are left out.

    >>> fde(torch.zeros(1, 2, 2), torch.tensor([[[3.0, 4.0], [9.0, 9.0]]]), torch.tensor([[True, False]]))
    tensor(5.)
    """
    if target.ndim >= 2 and target.shape[-2] == 0:
        raise ValueError(f"fde: trajectories of shape {tuple(target.shape)} have no final step; T must be >= 1")
    valid = _valid(target, mask)
    steps = torch.arange(1, valid.shape[-1] + 1, device=valid.device)
    last = torch.where(valid, steps, 0).argmax(dim=-1, keepdim=True)
    final = _distance(pred, target, valid).gather(-1, last).squeeze(-1)
    return _masked_mean(final, valid.any(dim=-1), batch_dims)


def forecast_loss(kind: str, forecast: torch.Tensor, future: torch.Tensor, mask: torch.Tensor | None = None,
                  scale: torch.Tensor | None = None, *, batch_dims: int | None = None) -> torch.Tensor:
    """The negative log-likelihood term of a forecast under one of three noise models.

    * ``"mse"``: a fixed-variance Gaussian per coordinate (:func:`masked_mse`); its optimum is the
      conditional mean, which shortens forecasts whose direction is uncertain.
    * ``"nll"``: a Gaussian with the forecaster's own ``scale`` (:func:`gaussian_nll`).
    * ``"ade"``: an isotropic 2-D density ``exp(-|e| / b)`` with fixed ``b``, whose likelihood is
      maximised by minimising the mean Euclidean error, i.e. :func:`ade` itself; its optimum is
      the spatial median, the point forecast the ADE / FDE benchmarks score.

    >>> pred, target = torch.zeros(1, 2, 2), torch.tensor([[[3.0, 4.0], [0.0, 0.0]]])
    >>> forecast_loss("mse", pred, target), forecast_loss("ade", pred, target)
    (tensor(6.2500), tensor(2.5000))
    """
    if kind == "mse":
        return masked_mse(forecast, future, mask, batch_dims=batch_dims)
    if kind == "ade":
        return ade(forecast, future, mask, batch_dims=batch_dims)
    if kind == "nll":
        if scale is None:
            raise ValueError("forecast_loss('nll') needs the forecast scale")
        return gaussian_nll(forecast, scale, future, mask, batch_dims=batch_dims)
    raise ValueError(f"forecast_loss: kind must be one of {FORECAST_LOSSES}, got {kind!r}")
