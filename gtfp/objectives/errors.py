"""Masked trajectory errors: MSE, Gaussian and mixture NLL and ADE (training signals), ADE / FDE and their best
over a K-mode forecast's modes (metrics).

Trajectories are ``[*batch, T, 2]`` with an optional ``[*batch, T]`` mask (True = the target
step exists). Masked entries are selected away with ``torch.where``, so padded targets may hold
anything, including NaN, and they never enter a denominator: every mean is over valid entries
only (0 when there are none).

Each function pools over the whole input by default (one scalar). With ``batch_dims=k`` it keeps
the first ``k`` dims and gives one value per sample, the mean over that sample's valid entries
(what a loss with ``reduction="none"`` returns).

A K-mode forecast holds its modes on a dim of its own, ``[*batch, K, T, 2]``, beside the target's
``[*batch, T, 2]`` (:func:`mixture_nll`, :func:`min_ade`, :func:`min_fde`).
"""
from __future__ import annotations

import math

import torch

__all__ = ["FORECAST_LOSSES", "masked_mse", "gaussian_nll", "mixture_nll", "ade", "fde", "min_ade", "min_fde",
           "forecast_loss"]

FORECAST_LOSSES = ("mse", "nll", "ade", "mixture_nll")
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


def mixture_nll(
    locs: torch.Tensor,
    scales: torch.Tensor,
    log_probs: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    batch_dims: int | None = None,
) -> torch.Tensor:
    """Negative log-likelihood of each track under a mixture of K trajectory modes, per valid coordinate.

    Mode ``k`` is independent ``N(locs_k, scales_k^2)`` per coordinate; a track's likelihood is
    ``sum_k exp(log_probs_k) prod_{valid t, d} N(target_td | locs_ktd, scales_ktd)``, so the modes
    compete for whole tracks, not for steps. Its negative log is divided by the track's valid
    coordinates, which puts one mode (``K = 1``) on :func:`gaussian_nll`'s scale: per track it is
    exactly :func:`gaussian_nll` of that track. The pooled value is the mean over tracks with a
    valid step (each weighted by its coordinates, as :func:`gaussian_nll` pools).

    Args:
        locs, scales: ``[*batch, K, T, 2]``; log_probs: ``[*batch, K]`` (normalised over K).
        target: ``[*batch, T, 2]``; mask: ``[*batch, T]``.

    >>> loc = torch.zeros(1, 2, 1, 2); scale = torch.ones(1, 2, 1, 2)
    >>> half = torch.full((1, 2), 0.5).log()                      # two equal modes: one mode's NLL
    >>> mixture_nll(loc, scale, half, torch.zeros(1, 1, 2))       # log(2 pi) / 2
    tensor(0.9189)
    """
    valid = _valid(target, mask)
    if locs.shape[:-3] != target.shape[:-2] or locs.shape[-2:] != target.shape[-2:] or scales.shape != locs.shape:
        raise ValueError(f"mixture_nll: modes {tuple(locs.shape)} / scales {tuple(scales.shape)} do not match "
                         f"[*batch, K, T, 2] for trajectories {tuple(target.shape)}")
    if log_probs.shape != locs.shape[:-2]:
        raise ValueError(f"mixture_nll: log_probs {tuple(log_probs.shape)} must be {tuple(locs.shape[:-2])}")
    target = torch.where(valid.unsqueeze(-1), target, 0.0).unsqueeze(-3)
    per_step = (scales.log() + 0.5 * ((target - locs) / scales).pow(2) + 0.5 * math.log(2 * math.pi)).sum(-1)
    per_mode = torch.where(valid.unsqueeze(-2), per_step, 0.0).sum(-1)  # [*batch, K], -log N of the track
    coords = 2 * valid.sum(-1)  # [*batch]
    nll = -torch.logsumexp(log_probs - per_mode, dim=-1)  # [*batch]
    has = coords > 0
    if batch_dims is None:
        return torch.where(has, nll, 0.0).sum() / coords.sum().clamp_min(1)
    per_track = torch.where(has, nll / coords.clamp_min(1), 0.0)
    if per_track.ndim == batch_dims:
        return per_track
    weights = coords.flatten(batch_dims)
    return (per_track.flatten(batch_dims) * weights).sum(-1) / weights.sum(-1).clamp_min(1)


def _per_mode(metric, modes: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
              batch_dims: int | None) -> torch.Tensor:
    """``metric`` of each track's best mode: its value per track and mode, the min over K, pooled as ``metric``."""
    if modes.ndim != target.ndim + 1 or modes.shape[:-3] != target.shape[:-2] or modes.shape[-2:] != target.shape[-2:]:
        raise ValueError(f"modes {tuple(modes.shape)} must be [*batch, K, T, 2] for trajectories "
                         f"{tuple(target.shape)}")
    valid = _valid(target, mask)
    expanded = target.unsqueeze(-3).expand(modes.shape)
    per_mode = metric(modes, expanded, valid.unsqueeze(-2).expand(modes.shape[:-1]), batch_dims=target.ndim - 1)
    best = per_mode.min(dim=-1).values  # [*batch]: each track's best mode
    has = valid.any(-1)
    if batch_dims is not None and best.ndim == batch_dims:
        return torch.where(has, best, 0.0)
    return _masked_mean(best, has, batch_dims)


def min_ade(modes: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, *,
            batch_dims: int | None = None) -> torch.Tensor:
    """The best of K modes' ADE per track (minADE_K), mean over tracks with a valid step: ``[*batch, K, T, 2]``.

    A track's ADE is over its own valid steps, so tracks weigh equally (with one mode and full tracks this
    is :func:`ade`).

    >>> modes = torch.stack([torch.zeros(1, 2, 2), torch.ones(1, 2, 2)], dim=1)  # [1, K=2, T=2, 2]
    >>> min_ade(modes, torch.ones(1, 2, 2)), ade(modes[:, 0], torch.ones(1, 2, 2))
    (tensor(0.), tensor(1.4142))
    """
    return _per_mode(ade, modes, target, mask, batch_dims)


def min_fde(modes: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, *,
            batch_dims: int | None = None) -> torch.Tensor:
    """The best of K modes' FDE per track (minFDE_K), at each track's last valid step (:func:`fde`)."""
    return _per_mode(fde, modes, target, mask, batch_dims)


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
                  scale: torch.Tensor | None = None, *, batch_dims: int | None = None,
                  modes: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """The negative log-likelihood term of a forecast under one of four noise models.

    * ``"mse"``: a fixed-variance Gaussian per coordinate (:func:`masked_mse`); its optimum is the
      conditional mean, which shortens forecasts whose direction is uncertain.
    * ``"nll"``: a Gaussian with the forecaster's own ``scale`` (:func:`gaussian_nll`).
    * ``"ade"``: an isotropic 2-D density ``exp(-|e| / b)`` with fixed ``b``, whose likelihood is
      maximised by minimising the mean Euclidean error, i.e. :func:`ade` itself; its optimum is
      the spatial median, the point forecast the ADE / FDE benchmarks score.
    * ``"mixture_nll"``: a K-mode forecaster's Gaussian mixture over whole tracks (:func:`mixture_nll`);
      ``modes`` is its ``(locs, scales, log_probs)`` and ``forecast`` / ``scale`` are unused.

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
    if kind == "mixture_nll":
        if modes is None:
            raise ValueError("forecast_loss('mixture_nll') needs the modes: (locs, scales, log_probs) of a K-mode "
                             "forecaster")
        return mixture_nll(*modes, future, mask, batch_dims=batch_dims)
    raise ValueError(f"forecast_loss: kind must be one of {FORECAST_LOSSES}, got {kind!r}")
