"""The learned human forecaster: per-human LSTM, self-attention over humans, displacement head.

It follows the released GTFP forecaster (LSTM 64 -> MLP -> attention -> 2*Tf displacements
integrated from the current position, ~44k parameters) but fixes what kept it from leaving
CrowdNav: inputs are in each human's local frame (positions relative to its current one plus
step displacements), attention is scaled and masked so any number of humans works, and an
optional Gaussian head gives a real likelihood for ETH-UCY style NLL training.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from gtfp.keys import HUMANS_FORECAST, HUMANS_FORECAST_SCALE, HUMANS_HISTORY, HUMANS_HISTORY_MASK
from gtfp.modules._tracks import TrackEncoder, integrate, masked_attention, mlp, track_features

__all__ = ["ForecasterConfig", "Forecaster"]


@dataclass(frozen=True)
class ForecasterConfig:
    """Sizes of a :class:`Forecaster`.

    Attributes:
        history_len: Th, observed steps per human, ending at the current one (8 on both benchmarks).
        horizon: Tf, forecast steps (8 on CrowdNav, 12 on ETH-UCY).
        hidden: width of the LSTM, MLP and attention.
        gaussian: add a per-step std head (writes ``forecast_scale``) for Gaussian NLL training.
        min_std: floor on each step's displacement std (m), keeps the NLL bounded.
    """

    history_len: int = 8
    horizon: int = 8
    hidden: int = 64
    gaussian: bool = False
    min_std: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("history_len", "horizon", "hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ForecasterConfig.{name} must be a positive int, got {value!r}")
        if not self.min_std > 0:
            raise ValueError(f"ForecasterConfig.min_std must be > 0, got {self.min_std!r}")


class Forecaster(TensorDictModuleBase):
    """Forecasts every human's next Tf positions from all humans' histories.

    Reads ``history_key`` ``[*B, H, Th, 2]`` (world frame) and ``mask_key`` ``[*B, H, Th]`` (True
    where observed); writes ``out_key`` ``[*B, H, Tf, 2]`` and, with ``gaussian=True``,
    ``scale_key`` ``[*B, H, Tf, 2]``: the std of each forecast position, assuming independent
    Gaussian step displacements (so it grows with the horizon). A human is present when its
    current (last) step is observed; absent humans are ignored by everyone's attention and get a
    finite but meaningless forecast.

    Args:
        config: sizes; keyword ``overrides`` replace its fields (``Forecaster(horizon=12)``).

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"humans": {"history": torch.randn(4, 3, 8, 2),
    ...                             "history_mask": torch.ones(4, 3, 8, dtype=torch.bool)}}, [4])
    >>> forecaster = Forecaster(horizon=12)
    >>> forecaster(td)["humans", "forecast"].shape
    torch.Size([4, 3, 12, 2])
    >>> sum(p.numel() for p in Forecaster().parameters())
    45200
    """

    def __init__(
        self,
        config: ForecasterConfig | None = None,
        *,
        history_key: NestedKey = HUMANS_HISTORY,
        mask_key: NestedKey = HUMANS_HISTORY_MASK,
        out_key: NestedKey = HUMANS_FORECAST,
        scale_key: NestedKey = HUMANS_FORECAST_SCALE,
        **overrides,
    ) -> None:
        super().__init__()
        config = dataclasses.replace(config or ForecasterConfig(), **overrides)
        self.config = config
        hidden = config.hidden
        self.in_keys = [history_key, mask_key]
        self.out_keys = [out_key, scale_key] if config.gaussian else [out_key]
        self.encoder = TrackEncoder(5, hidden)
        self.embed = mlp([hidden, hidden, hidden, hidden])
        self.query = nn.Linear(hidden, hidden)
        self.key = nn.Linear(hidden, hidden)
        self.value = nn.Linear(hidden, hidden)
        self.head = nn.Linear(2 * hidden, 2 * config.horizon)
        self.std_head = nn.Linear(2 * hidden, 2 * config.horizon) if config.gaussian else None

    def forecast(
        self, history: torch.Tensor, history_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Tensor API: ``[*B, H, Th, 2]``, ``[*B, H, Th]`` -> (forecast, scale or None), each ``[*B, H, Tf, 2]``."""
        self._check(history, history_mask)
        present = history_mask[..., -1]
        current = torch.where(present.unsqueeze(-1), history[..., -1, :], 0.0)
        embedding = self.embed(self.encoder(track_features(history, current, history_mask)))
        social = masked_attention(
            self.query(embedding), self.key(embedding), self.value(embedding), present
        )
        features = torch.cat([embedding, social], dim=-1)
        steps = self.head(features).unflatten(-1, (self.config.horizon, 2))
        forecast = integrate(current, steps)
        if self.std_head is None:
            return forecast, None
        step_std = F.softplus(self.std_head(features)).unflatten(-1, (self.config.horizon, 2))
        step_std = step_std + self.config.min_std
        return forecast, step_std.pow(2).cumsum(dim=-2).sqrt()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        forecast, scale = self.forecast(tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1]))
        tensordict.set(self.out_keys[0], forecast)
        if scale is not None:
            tensordict.set(self.out_keys[1], scale)
        return tensordict

    def _check(self, history: torch.Tensor, history_mask: torch.Tensor) -> None:
        history_key, mask_key = self.in_keys
        th = self.config.history_len
        if history.ndim < 3 or history.shape[-2:] != (th, 2):
            raise ValueError(
                f"Forecaster: {history_key!r} must be [*B, H, {th}, 2] (history_len={th}), "
                f"got {tuple(history.shape)}"
            )
        if history_mask.dtype != torch.bool or history_mask.shape != history.shape[:-1]:
            raise ValueError(
                f"Forecaster: {mask_key!r} must be a bool tensor of shape {tuple(history.shape[:-1])}, "
                f"got {history_mask.dtype} {tuple(history_mask.shape)}"
            )
