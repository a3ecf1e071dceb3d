"""The learned robot planner: robot state attends over humans' histories and forecasts.

It follows the released GTFP planner (separate history and forecast LSTMs per human, a single
robot query over humans, a goal/velocity encoder, 2*Tf displacements integrated from the robot's
position, ~67k parameters) in the robot's local frame: every position is taken relative to the
robot's current one, so the same weights work wherever the scene is (ETH-UCY), and attention is
scaled and masked for any number of humans.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from gtfp.keys import (HUMANS_FORECAST, HUMANS_FORECAST_MODES, HUMANS_HISTORY, HUMANS_HISTORY_MASK, ROBOT_GOAL,
                       ROBOT_HISTORY, ROBOT_PLAN)
from gtfp.modules._tracks import TrackEncoder, integrate, masked_attention, mlp, track_features
from gtfp.modules.modes import check_modes

__all__ = ["PlannerConfig", "Planner"]


@dataclass(frozen=True)
class PlannerConfig:
    """Sizes of a :class:`Planner`.

    Attributes:
        history: Th, observed steps of the robot and the humans (>= 2: the robot's velocity is
            its last step displacement).
        horizon: Tf, plan and forecast steps.
        hidden: width of the LSTMs, MLPs and attention.
        modes: with a K-mode forecaster (``K > 1``), read its modes instead of its most likely forecast, each
            mode one more agent of the attention (see :meth:`Planner.plan`); 1 reads one
            forecast per human, bit for bit the unimodal planner (the parameters do not depend on it).
    """

    history: int = 8
    horizon: int = 8
    hidden: int = 64
    modes: int = 1

    def __post_init__(self) -> None:
        check_modes("PlannerConfig", self.modes)
        for name, low in (("history", 2), ("horizon", 1), ("hidden", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or value < low:
                raise ValueError(f"PlannerConfig.{name} must be an int >= {low}, got {value!r}")


class Planner(TensorDictModuleBase):
    """Plans the robot's next Tf positions given its goal, the humans' histories and their forecasts.

    Reads (world frame) ``robot_history_key`` ``[*B, Th, 2]``, ``goal_key`` ``[*B, 2]``,
    ``history_key`` ``[*B, H, Th, 2]``, ``mask_key`` ``[*B, H, Th]`` and ``forecast_key``
    ``[*B, H, Tf, 2]`` (with ``modes=K > 1``, ``modes_key`` ``[*B, H, K, Tf, 2]`` instead, every mode an
    agent); writes ``out_key`` ``[*B, Tf, 2]``. Humans whose current step is
    unobserved are masked out of the attention (their history and forecast may hold anything).
    The plan is differentiable in the forecasts, which the adversarial forecaster relies on.

    Args:
        config: sizes; keyword ``overrides`` replace its fields (``Planner(horizon=12)``).

    >>> from tensordict import TensorDict
    >>> td = TensorDict({
    ...     "robot": {"history": torch.randn(4, 8, 2), "goal": torch.randn(4, 2)},
    ...     "humans": {"history": torch.randn(4, 3, 8, 2),
    ...                "history_mask": torch.ones(4, 3, 8, dtype=torch.bool),
    ...                "forecast": torch.randn(4, 3, 12, 2)}}, [4])
    >>> Planner(horizon=12)(td)["robot", "plan"].shape
    torch.Size([4, 12, 2])
    >>> sum(p.numel() for p in Planner().parameters())
    67536
    """

    def __init__(
        self,
        config: PlannerConfig | None = None,
        *,
        robot_history_key: NestedKey = ROBOT_HISTORY,
        goal_key: NestedKey = ROBOT_GOAL,
        history_key: NestedKey = HUMANS_HISTORY,
        mask_key: NestedKey = HUMANS_HISTORY_MASK,
        forecast_key: NestedKey = HUMANS_FORECAST,
        modes_key: NestedKey = HUMANS_FORECAST_MODES,
        out_key: NestedKey = ROBOT_PLAN,
        **overrides,
    ) -> None:
        super().__init__()
        config = dataclasses.replace(config or PlannerConfig(), **overrides)
        self.config = config
        hidden = config.hidden
        self.in_keys = [robot_history_key, goal_key, history_key, mask_key,
                        forecast_key if config.modes == 1 else modes_key]
        self.out_keys = [out_key]
        self.robot_encoder = mlp([4, hidden, hidden, hidden])
        self.history_encoder = TrackEncoder(5, hidden)
        self.forecast_encoder = TrackEncoder(4, hidden)
        self.human_encoder = mlp([2 * hidden, hidden])
        self.query = nn.Linear(hidden, hidden)
        self.key = nn.Linear(hidden, hidden)
        self.value = nn.Linear(hidden, hidden)
        self.head = nn.Linear(2 * hidden, 2 * config.horizon)

    def plan(
        self,
        robot_history: torch.Tensor,
        goal: torch.Tensor,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        forecast: torch.Tensor,
    ) -> torch.Tensor:
        """Tensor API with the shapes of the class docstring; returns the plan ``[*B, Tf, 2]``. ``forecast`` may
        also be K modes per human, ``[*B, H, K, Tf, 2]``: each mode is one more agent of the attention, with its
        human's history encoded once (what :func:`~gtfp.modules.modes.modes_as_agents` gives, for less)."""
        modes = forecast.ndim == history.ndim + 1
        self._check(robot_history, goal, history, history_mask, forecast[..., 0, :, :] if modes else forecast)
        position = robot_history[..., -1, :]
        velocity = position - robot_history[..., -2, :]
        robot = self.robot_encoder(torch.cat([goal - position, velocity], dim=-1))
        present = history_mask[..., -1]
        origin = position.unsqueeze(-2).expand(history.shape[:-2] + (2,))
        human_now = torch.where(present.unsqueeze(-1), history[..., -1, :], origin)
        past = self.history_encoder(track_features(history, origin, history_mask))
        if modes:  # [*B, H, K, ...] -> [*B, H * K, ...]
            k = forecast.shape[-3]
            per_mode = lambda x: x.unsqueeze(-2).expand(*x.shape[:-1], k, x.shape[-1])  # noqa: E731
            forecast = torch.where(present[..., None, None, None], forecast, human_now[..., None, None, :])
            future = self.forecast_encoder(track_features(forecast, per_mode(origin), start=per_mode(human_now)))
            past, future = per_mode(past).flatten(-3, -2), future.flatten(-3, -2)
            present = present.unsqueeze(-1).expand(*present.shape, k).flatten(-2)
        else:
            forecast = torch.where(present[..., None, None], forecast, human_now.unsqueeze(-2))
            future = self.forecast_encoder(track_features(forecast, origin, start=human_now))
        humans = self.human_encoder(torch.cat([past, future], dim=-1))
        social = masked_attention(
            self.query(robot).unsqueeze(-2), self.key(humans), self.value(humans), present
        ).squeeze(-2)
        steps = self.head(torch.cat([robot, social], dim=-1)).unflatten(-1, (self.config.horizon, 2))
        return integrate(position, steps)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.plan(*(tensordict.get(key) for key in self.in_keys)))
        return tensordict

    def _check(
        self,
        robot_history: torch.Tensor,
        goal: torch.Tensor,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        forecast: torch.Tensor,
    ) -> None:
        robot_key, goal_key, history_key, mask_key, forecast_key = self.in_keys
        th, tf = self.config.history, self.config.horizon
        batch = robot_history.shape[:-2]
        if robot_history.ndim < 2 or robot_history.shape[-2:] != (th, 2):
            raise ValueError(
                f"Planner: {robot_key!r} must be [*B, {th}, 2] (history={th}), got {tuple(robot_history.shape)}"
            )
        if history.ndim != len(batch) + 3 or history.shape[:-3] != batch or history.shape[-2:] != (th, 2):
            raise ValueError(
                f"Planner: {history_key!r} must be [*B, H, {th}, 2] with *B = {tuple(batch)}, "
                f"got {tuple(history.shape)}"
            )
        humans = history.shape[:-2]
        if goal.shape != batch + (2,):
            raise ValueError(f"Planner: {goal_key!r} must have shape {tuple(batch) + (2,)}, got {tuple(goal.shape)}")
        if history_mask.dtype != torch.bool or history_mask.shape != humans + (th,):
            raise ValueError(
                f"Planner: {mask_key!r} must be a bool tensor of shape {tuple(humans) + (th,)}, "
                f"got {history_mask.dtype} {tuple(history_mask.shape)}"
            )
        if forecast.shape != humans + (tf, 2):
            raise ValueError(
                f"Planner: {forecast_key!r} must have shape {tuple(humans) + (tf, 2)} (horizon={tf}), "
                f"got {tuple(forecast.shape)}"
            )
