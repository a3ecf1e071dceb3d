"""Building blocks shared by the learned forecaster and planner: local-frame track encoding,
masked attention over a variable number of agents, and integration of per-step displacements.

Everything is batched over any leading dims and any number of agents; masked entries may hold
garbage (even NaN) because they are selected away with ``torch.where``, never multiplied by 0.
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["TrackEncoder", "integrate", "masked_attention", "mlp", "track_features"]


def track_features(
    positions: torch.Tensor,
    origin: torch.Tensor,
    mask: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-step inputs of a track in the frame centred at ``origin``.

    ``positions`` is ``[*lead, T, 2]``, ``origin`` ``[*lead, 2]``, ``mask`` ``[*lead, T]`` (True where
    observed; None = all). ``start`` ``[*lead, 2]`` is the position just before the first step, so
    the first displacement is defined (e.g. a forecast starts from the current position).
    Returns ``[*lead, T, 5]`` = (position - origin, step displacement, observed flag) with the mask
    flag, or ``[*lead, T, 4]`` when ``mask`` is None. Unobserved entries are zeros; a displacement
    is kept only when both of its ends are observed.
    """
    rel = positions - origin.unsqueeze(-2)
    if start is None:
        prev = torch.cat([positions[..., :1, :], positions[..., :-1, :]], dim=-2)
    else:
        prev = torch.cat([start.unsqueeze(-2), positions[..., :-1, :]], dim=-2)
    disp = positions - prev
    if mask is None:
        return torch.cat([rel, disp], dim=-1)
    first = mask[..., :1] if start is None else torch.ones_like(mask[..., :1])
    prev_mask = torch.cat([first, mask[..., :-1]], dim=-1)
    rel = torch.where(mask.unsqueeze(-1), rel, 0.0)
    disp = torch.where((mask & prev_mask).unsqueeze(-1), disp, 0.0)
    return torch.cat([rel, disp, mask.unsqueeze(-1).to(positions.dtype)], dim=-1)


class TrackEncoder(nn.Module):
    """Single-layer LSTM over each track's per-step features; returns the last hidden state.

    ``[*lead, T, F] -> [*lead, hidden]``: all leading dims are folded into the LSTM batch.
    """

    def __init__(self, in_features: int, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(in_features, hidden, batch_first=True)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        lead = features.shape[:-2]
        _, (h_n, _) = self.lstm(features.reshape(-1, *features.shape[-2:]))
        return h_n[-1].reshape(*lead, h_n.shape[-1])


def masked_attention(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, key_mask: torch.Tensor
) -> torch.Tensor:
    """Scaled dot-product attention ``[*, Q, D] x [*, K, D] -> [*, Q, D]`` over valid keys only.

    ``key_mask`` ``[*, K]`` is True for present agents. Masked keys get exactly zero weight, so
    padding extra absent agents leaves the output unchanged; a query with no valid key gets 0.
    """
    logits = query @ key.transpose(-1, -2) / math.sqrt(query.shape[-1])
    valid = key_mask.unsqueeze(-2)
    logits = logits.masked_fill(~valid, torch.finfo(logits.dtype).min)
    weights = torch.softmax(logits, dim=-1) * valid
    return weights @ value


def integrate(origin: torch.Tensor, displacements: torch.Tensor) -> torch.Tensor:
    """Positions ``origin + cumsum(displacements)``: ``[*lead, 2]``, ``[*lead, T, 2] -> [*lead, T, 2]``."""
    return origin.unsqueeze(-2) + displacements.cumsum(dim=-2)


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with a ReLU after each one (the encoders' shape in the paper's code)."""
    layers: list[nn.Module] = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(n_in, n_out), nn.ReLU()]
    return nn.Sequential(*layers)
