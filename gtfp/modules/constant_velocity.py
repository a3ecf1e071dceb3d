"""Constant-velocity forecaster: the last observed displacement, extrapolated.

The standard sanity baseline on ETH-UCY (Schöller et al., 2020): an honest deterministic forecaster
should beat it, and it is the floor the MLE forecaster is compared with.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gtfp.keys import HUMANS_FORECAST, HUMANS_HISTORY, HUMANS_HISTORY_MASK

__all__ = ["ConstantVelocityForecaster", "constant_velocity_forecast"]


def constant_velocity_forecast(
    history: torch.Tensor, horizon: int, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Extrapolate each track's last observed per-step displacement ``horizon`` steps ahead.

    ``history`` is ``[*batch, Th, 2]`` ending at the current step, ``mask`` ``[*batch, Th]`` (True
    where observed; all observed if None). The velocity comes from the last two observed points
    (divided by their step gap), and the extrapolation starts from the last observed point, so a
    track that ended before the current step is carried on from where it was last seen. Tracks
    with one observation stand still; tracks with none stay at their (padded) current position.
    Returns ``[*batch, horizon, 2]``.

    >>> history = torch.tensor([[0.0, 0.0], [1.0, 0.5], [2.0, 1.0]])
    >>> constant_velocity_forecast(history, 2)
    tensor([[3.0000, 1.5000],
            [4.0000, 2.0000]])
    >>> constant_velocity_forecast(history, 1, mask=torch.tensor([True, True, False]))
    tensor([[3.0000, 1.5000]])
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if history.ndim < 2 or history.shape[-1] != 2:
        raise ValueError(f"history must be [*batch, Th, 2], got shape {tuple(history.shape)}")
    steps_h = history.shape[-2]
    if mask is None:
        mask = torch.ones(history.shape[:-1], dtype=torch.bool, device=history.device)
    elif mask.shape != history.shape[:-1]:
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match history {tuple(history.shape[:-1])}")
    idx = torch.arange(steps_h, device=history.device)
    last = torch.where(mask, idx, -1).amax(-1)
    prev = torch.where(mask & (idx < last.unsqueeze(-1)), idx, -1).amax(-1)
    p_last = torch.where(
        (last >= 0).unsqueeze(-1),
        history.gather(-2, last.clamp(min=0)[..., None, None].expand(*last.shape, 1, 2)).squeeze(-2),
        history[..., -1, :],
    )
    p_prev = history.gather(-2, prev.clamp(min=0)[..., None, None].expand(*prev.shape, 1, 2)).squeeze(-2)
    gap = (last - prev).clamp(min=1).unsqueeze(-1).to(history.dtype)
    velocity = torch.where((prev >= 0).unsqueeze(-1), (p_last - p_prev) / gap, torch.zeros_like(p_last))
    ahead = torch.arange(1, horizon + 1, device=history.device, dtype=history.dtype)
    ahead = ahead + (steps_h - 1 - last.clamp(min=0)).unsqueeze(-1).to(history.dtype)
    return p_last.unsqueeze(-2) + velocity.unsqueeze(-2) * ahead.unsqueeze(-1)


class ConstantVelocityForecaster(TensorDictModuleBase):
    """Writes a constant-velocity forecast of ``history_key`` (masked by ``mask_key``) to ``out_key``.

    Works on any history length, horizon and leading dims (``[*batch, Th, 2]`` or
    ``[*batch, H, Th, 2]``). Pass ``mask_key=None`` for an unmasked track such as the robot's.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"humans": {
    ...     "history": torch.arange(8.0).reshape(1, 1, 4, 2),
    ...     "history_mask": torch.ones(1, 1, 4, dtype=torch.bool)}}, batch_size=[1])
    >>> ConstantVelocityForecaster(horizon=2)(td)["humans", "forecast"]
    tensor([[[[ 8.,  9.],
              [10., 11.]]]])
    """

    def __init__(
        self,
        horizon: int,
        *,
        history_key: str | tuple[str, ...] = HUMANS_HISTORY,
        mask_key: str | tuple[str, ...] | None = HUMANS_HISTORY_MASK,
        out_key: str | tuple[str, ...] = HUMANS_FORECAST,
    ) -> None:
        super().__init__()
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon = horizon
        self.history_key = history_key
        self.mask_key = mask_key
        self.in_keys: Sequence = [history_key] if mask_key is None else [history_key, mask_key]
        self.out_keys: Sequence = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mask = None if self.mask_key is None else tensordict.get(self.mask_key)
        forecast = constant_velocity_forecast(tensordict.get(self.history_key), self.horizon, mask)
        tensordict.set(self.out_keys[0], forecast)
        return tensordict
