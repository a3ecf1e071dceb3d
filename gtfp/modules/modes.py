"""K-mode forecasts: each human's K candidate futures with their log probabilities.

A K-mode forecaster (``modes=K`` of :class:`~gtfp.modules.forecaster.Forecaster` and
:class:`~gtfp.modules.trajectron.TrajectronForecaster`) writes the modes beside its most likely
one (:data:`~gtfp.keys.HUMANS_FORECAST_MODES` and friends, :mod:`gtfp.keys`), so a caller that
reads one forecast per human is unchanged; the helpers here go between the two.
"""
from __future__ import annotations

import torch

__all__ = ["check_modes", "modes_as_agents", "most_likely"]


def check_modes(owner: str, modes: int) -> int:
    """``modes`` as a config field: an int >= 1 (1 is the unimodal model, bit for bit)."""
    if isinstance(modes, bool) or not isinstance(modes, int) or modes < 1:
        raise ValueError(f"{owner}.modes must be an int >= 1 (1: one forecast per human), got {modes!r}")
    return modes


def most_likely(log_probs: torch.Tensor, *modes: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Each human's most likely mode of every ``[*B, H, K, Tf, 2]`` tensor in ``modes``, ``[*B, H, Tf, 2]``.

    ``log_probs`` ``[*B, H, K]``; ties go to the first mode. The pick is a gather, so gradients reach
    the chosen mode's positions (not the probabilities).

    >>> lp = torch.tensor([[0.2, 0.8]]).log()                       # [H=1, K=2]
    >>> m = torch.stack([torch.zeros(3, 2), torch.ones(3, 2)])[None]  # [1, 2, 3, 2]
    >>> most_likely(lp, m)[0][0, :, 0].tolist()
    [1.0, 1.0, 1.0]
    """
    best = log_probs.argmax(dim=-1)  # [*B, H]
    out = []
    for tensor in modes:
        index = best[..., None, None, None].expand(*best.shape, 1, *tensor.shape[-2:])
        out.append(tensor.gather(-3, index).squeeze(-3))
    return tuple(out)


def modes_as_agents(history: torch.Tensor, history_mask: torch.Tensor,
                    modes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A K-mode forecast as ``H * K`` agents for a planner that reads one forecast per agent: mode ``k`` of human
    ``h`` is agent ``h * K + k``, with ``h``'s history and mask, so the planner sees every future a human may take.

    ``history`` ``[*B, H, Th, 2]``, ``history_mask`` ``[*B, H, Th]``, ``modes`` ``[*B, H, K, Tf, 2]`` ->
    ``[*B, H*K, Th, 2]``, ``[*B, H*K, Th]``, ``[*B, H*K, Tf, 2]``.

    >>> h, m = torch.zeros(1, 2, 8, 2), torch.ones(1, 2, 8, dtype=torch.bool)
    >>> [tuple(t.shape) for t in modes_as_agents(h, m, torch.zeros(1, 2, 3, 12, 2))]
    [(1, 6, 8, 2), (1, 6, 8), (1, 6, 12, 2)]
    """
    k = modes.shape[-3]
    if modes.shape[:-3] != history.shape[:-2]:
        raise ValueError(f"modes_as_agents: modes {tuple(modes.shape)} must be [*B, H, K, Tf, 2] for the history "
                         f"{tuple(history.shape)}")
    lead = history.shape[:-2]
    return (history.unsqueeze(-3).expand(*lead, k, *history.shape[-2:]).flatten(-4, -3),
            history_mask.unsqueeze(-2).expand(*lead, k, history_mask.shape[-1]).flatten(-3, -2),
            modes.flatten(-4, -3))
