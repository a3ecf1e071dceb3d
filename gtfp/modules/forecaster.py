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

from gtfp.keys import (HUMANS_FORECAST, HUMANS_FORECAST_LOG_PROB, HUMANS_FORECAST_MODES, HUMANS_FORECAST_MODES_SCALE,
                       HUMANS_FORECAST_SCALE, HUMANS_HISTORY, HUMANS_HISTORY_MASK, ROBOT_HISTORY)
from gtfp.modules._tracks import TrackEncoder, integrate, masked_attention, mlp, track_features
from gtfp.modules.modes import check_modes, most_likely

__all__ = ["ForecasterConfig", "Forecaster"]


@dataclass(frozen=True)
class ForecasterConfig:
    """Sizes of a :class:`Forecaster`.

    Attributes:
        history: Th, observed steps per human, ending at the current one (8 on both benchmarks).
        horizon: Tf, forecast steps (8 on CrowdNav, 12 on ETH-UCY).
        hidden: width of the LSTM, MLP and attention.
        gaussian: add a per-step std head (writes ``forecast_scale``) for Gaussian NLL training.
        min_std: floor on each step's displacement std (m), keeps the NLL bounded.
        robot_context: also read the robot's history, encoded in each human's local frame. The
            paper's graph makes the robot one more node of the shared scene context (its goal
            stays private to the planner). Humans that ignore the robot give an MLE forecaster
            nothing to learn from it, but an adversarial forecaster needs it to aim at the robot.
        modes: K trajectory modes per human (a Gaussian mixture over trajectories: K displacement
            heads with their stds and a mode-probability head on the same features); 1 is the
            unimodal model, bit for bit (the same parameters and outputs).
    """

    history: int = 8
    horizon: int = 8
    hidden: int = 64
    gaussian: bool = False
    min_std: float = 1e-3
    robot_context: bool = False
    modes: int = 1

    def __post_init__(self) -> None:
        check_modes("ForecasterConfig", self.modes)
        for name in ("history", "horizon", "hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ForecasterConfig.{name} must be a positive int, got {value!r}")
        if not self.min_std > 0:
            raise ValueError(f"ForecasterConfig.min_std must be > 0, got {self.min_std!r}")


class Forecaster(TensorDictModuleBase):
    """Forecasts every human's next Tf positions from all humans' histories.

    Reads ``history_key`` ``[*B, H, Th, 2]`` (world frame), ``mask_key`` ``[*B, H, Th]`` (True
    where observed) and, with ``robot_context=True``, ``robot_history_key`` ``[*B, Th, 2]``.
    Writes ``out_key`` ``[*B, H, Tf, 2]`` and, with ``gaussian=True``, ``scale_key``
    ``[*B, H, Tf, 2]``: the std of each forecast position, assuming independent Gaussian step
    displacements (so it grows with the horizon). With ``modes=K > 1`` it also writes the K modes
    ``modes_key`` and their stds ``modes_scale_key`` ``[*B, H, K, Tf, 2]`` and ``log_prob_key``
    ``[*B, H, K]``, and ``out_key`` / ``scale_key`` are the most likely mode's. A human is present when its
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
    >>> Forecaster(modes=3)(td)["humans", "forecast_modes"].shape
    torch.Size([4, 3, 3, 8, 2])
    """

    def __init__(
        self,
        config: ForecasterConfig | None = None,
        *,
        history_key: NestedKey = HUMANS_HISTORY,
        mask_key: NestedKey = HUMANS_HISTORY_MASK,
        robot_history_key: NestedKey = ROBOT_HISTORY,
        out_key: NestedKey = HUMANS_FORECAST,
        scale_key: NestedKey = HUMANS_FORECAST_SCALE,
        modes_key: NestedKey = HUMANS_FORECAST_MODES,
        modes_scale_key: NestedKey = HUMANS_FORECAST_MODES_SCALE,
        log_prob_key: NestedKey = HUMANS_FORECAST_LOG_PROB,
        **overrides,
    ) -> None:
        super().__init__()
        config = dataclasses.replace(config or ForecasterConfig(), **overrides)
        self.config = config
        hidden, k = config.hidden, config.modes
        self.in_keys = [history_key, mask_key] + ([robot_history_key] if config.robot_context else [])
        self.out_keys = [out_key, scale_key] if config.gaussian or k > 1 else [out_key]
        if k > 1:
            self.out_keys += [modes_key, modes_scale_key, log_prob_key]
        self.encoder = TrackEncoder(5, hidden)
        self.embed = mlp([hidden, hidden, hidden, hidden])
        self.query = nn.Linear(hidden, hidden)
        self.key = nn.Linear(hidden, hidden)
        self.value = nn.Linear(hidden, hidden)
        self.robot_encoder = TrackEncoder(4, hidden) if config.robot_context else None
        width = (3 if config.robot_context else 2) * hidden
        self.head = nn.Linear(width, 2 * config.horizon * k)
        self.std_head = nn.Linear(width, 2 * config.horizon * k) if config.gaussian or k > 1 else None
        self.mode_head = nn.Linear(width, k) if k > 1 else None

    def forecast(
        self,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        robot_history: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Tensor API: ``[*B, H, Th, 2]``, ``[*B, H, Th]`` and, with ``robot_context``, the robot's
        ``[*B, Th, 2]`` -> (forecast, scale or None), each ``[*B, H, Tf, 2]`` (K > 1: the most likely mode's)."""
        if self.mode_head is None:
            return self._forecast(history, history_mask, robot_history)
        modes, scales, log_probs = self._forecast(history, history_mask, robot_history)
        return most_likely(log_probs, modes, scales)

    def forecast_modes(
        self,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        robot_history: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tensor API of a K-mode forecaster (``modes > 1``): the modes and their stds ``[*B, H, K, Tf, 2]``
        and their log probabilities ``[*B, H, K]``."""
        if self.mode_head is None:
            raise ValueError(f"Forecaster.forecast_modes: this forecaster has one mode (modes={self.config.modes})")
        return self._forecast(history, history_mask, robot_history)

    def _forecast(self, history, history_mask, robot_history):
        self._check(history, history_mask, robot_history)
        present = history_mask[..., -1]
        current = torch.where(present.unsqueeze(-1), history[..., -1, :], 0.0)
        embedding = self.embed(self.encoder(track_features(history, current, history_mask)))
        social = masked_attention(
            self.query(embedding), self.key(embedding), self.value(embedding), present
        )
        parts = [embedding, social]
        if self.robot_encoder is not None:
            robot = robot_history.unsqueeze(-3).expand(history.shape)
            parts.append(self.robot_encoder(track_features(robot, current)))
        features = torch.cat(parts, dim=-1)
        k, shape = self.config.modes, (self.config.horizon, 2) if self.mode_head is None else (
            self.config.modes, self.config.horizon, 2)
        steps = self.head(features).unflatten(-1, shape)
        forecast = integrate(current if k == 1 else current.unsqueeze(-2), steps)
        if self.std_head is None:
            return forecast, None
        step_std = F.softplus(self.std_head(features)).unflatten(-1, shape)
        step_std = step_std + self.config.min_std
        scale = step_std.pow(2).cumsum(dim=-2).sqrt()
        if self.mode_head is None:
            return forecast, scale
        return forecast, scale, F.log_softmax(self.mode_head(features), dim=-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = [tensordict.get(key) for key in self.in_keys]
        if self.mode_head is None:
            forecast, scale = self.forecast(*inputs)
        else:
            modes, scales, log_probs = self.forecast_modes(*inputs)
            forecast, scale = most_likely(log_probs, modes, scales)
            for key, value in zip(self.out_keys[2:], (modes, scales, log_probs)):
                tensordict.set(key, value)
        tensordict.set(self.out_keys[0], forecast)
        if scale is not None:
            tensordict.set(self.out_keys[1], scale)
        return tensordict

    def _check(
        self, history: torch.Tensor, history_mask: torch.Tensor, robot_history: torch.Tensor | None
    ) -> None:
        history_key, mask_key = self.in_keys[:2]
        th = self.config.history
        if history.ndim < 3 or history.shape[-2:] != (th, 2):
            raise ValueError(
                f"Forecaster: {history_key!r} must be [*B, H, {th}, 2] (history={th}), "
                f"got {tuple(history.shape)}"
            )
        if history_mask.dtype != torch.bool or history_mask.shape != history.shape[:-1]:
            raise ValueError(
                f"Forecaster: {mask_key!r} must be a bool tensor of shape {tuple(history.shape[:-1])}, "
                f"got {history_mask.dtype} {tuple(history_mask.shape)}"
            )
        if self.robot_encoder is None:
            return
        expected = (*history.shape[:-3], th, 2)
        if robot_history is None or tuple(robot_history.shape) != expected:
            got = None if robot_history is None else tuple(robot_history.shape)
            raise ValueError(
                f"Forecaster(robot_context=True): the robot history {self.in_keys[2]!r} must be "
                f"{expected}, got {got}"
            )
