"""The two players of the forecasting / planning game (paper Eq. 5-7, Algorithm 1).

With C the CHOMP cost (:func:`~gtfp.objectives.chomp.chomp_cost`, humans' future mask applied,
averaged over the batch under the default ``reduction="mean"``), y the observed human futures, xi*
the demonstrated robot future and pi_psi the planner:

* Adv-Forecaster: ``mle_coeff * MSE(y_hat, y) + cost_coeff * [C(xi*, y_hat) - C(pi_psi(y_hat), y_hat)]``,
  i.e. it maximises the planner's regret against the demonstrator while staying near the data.
  The gradient flows through the planner's response pi_psi(y_hat) (the forecaster anticipates
  the planner, as in the released code), but the planner's parameters are detached.
  ``objective="released"`` flips the sign of the cost term, as the released code does.
* Safe-Planner: ``mle_coeff * MSE(xi_hat, xi*) + cost_coeff * [C(xi_hat, y_adv) - C(xi*, y_adv)]``
  against the adversarial forecasts, detached.

The two losses are meant to be stepped alternately with one optimizer each, over the same
modules (their parameters are shared objects).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey

from gtfp.keys import (
    HUMANS_FORECAST,
    HUMANS_FORECAST_LOG_PROB,
    HUMANS_FORECAST_MODES,
    HUMANS_FORECAST_MODES_SCALE,
    HUMANS_FORECAST_SCALE,
    HUMANS_FUTURE,
    HUMANS_FUTURE_MASK,
    ROBOT_FUTURE,
    ROBOT_PLAN,
)
from gtfp.objectives._base import ForecastPlanLoss
from gtfp.objectives.chomp import chomp_cost
from gtfp.objectives.errors import FORECAST_LOSSES, ade, fde, forecast_loss, masked_mse
from gtfp.objectives.risk import RISKS, chomp_risk

__all__ = ["AdvForecasterLoss", "SafePlannerLoss"]


class _GameLoss(ForecastPlanLoss):
    """Coefficients and the cost shared by both players."""

    _schedulable_buffers = frozenset({"cost_coeff", "mle_coeff"})

    def _init_game(self, *, cost_coeff: float, mle_coeff: float, radius_sum: float, epsilon: float,
                   risk: str | None = "mean", alpha: float = 1.0) -> None:
        name = type(self).__name__
        if risk is not None and risk not in RISKS:
            raise ValueError(f"{name}: risk must be one of {RISKS} or None, got {risk!r}")
        if not (isinstance(alpha, (int, float)) and 0 < alpha <= 1):
            raise ValueError(f"{name}: alpha must be in (0, 1], got {alpha!r}")
        self.risk, self.alpha = risk, float(alpha)
        for what, value in (("cost_coeff", cost_coeff), ("mle_coeff", mle_coeff), ("radius_sum", radius_sum)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: {what} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(epsilon) and epsilon > 0):
            raise ValueError(f"{name}: epsilon must be finite and > 0, got {epsilon!r}")
        self.register_coeff_buffer("cost_coeff", cost_coeff)
        self.register_coeff_buffer("mle_coeff", mle_coeff)
        self.radius_sum = float(radius_sum)
        self.epsilon = float(epsilon)

    @staticmethod
    def _scored_steps(demo: torch.Tensor, robot_mask: torch.Tensor | None, mask: torch.Tensor | None,
                      forecast: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(demo, cost mask)``: a step is scored where both the human and the robot step exist, and
        the demonstration's missing steps are selected away (they may hold anything)."""
        if robot_mask is None:
            return demo, mask
        step = robot_mask.unsqueeze(-2).expand(forecast.shape[:-1])
        return torch.where(robot_mask.unsqueeze(-1), demo, 0.0), step if mask is None else mask & step

    def _cost(self, plan: torch.Tensor, forecast: torch.Tensor, mask: torch.Tensor | None,
              modes: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """The reduced CHOMP cost of ``plan`` against the existing forecast steps: against one forecast per
        human, or with a K-mode forecaster's ``modes`` (``(modes, log_probs)``), the ``risk`` over its modes
        (:func:`~gtfp.objectives.risk.chomp_risk`)."""
        if modes is None:
            cost = chomp_cost(plan, forecast, mask=mask, radius_sum=self.radius_sum, epsilon=self.epsilon)
        else:
            cost = chomp_risk(plan, *modes, mask=mask, risk=self.risk, alpha=self.alpha, radius_sum=self.radius_sum,
                              epsilon=self.epsilon)
        return self._reduce(cost)

    def _modes(self, td: TensorDictBase, *, detach: bool) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(modes, log_probs)`` where the forecasts come with their modes (a K-mode forecaster) and the loss has a
        ``risk``, else None."""
        keys = (self.tensor_keys.forecast_modes, self.tensor_keys.forecast_log_prob)
        if self.risk is None or any(key not in td.keys(include_nested=True) for key in keys):
            return None
        values = tuple(td.get(key) for key in keys)
        return tuple(v.detach() for v in values) if detach else values


class AdvForecasterLoss(_GameLoss):
    """Adversarial forecaster loss (Adv-Forecaster, paper Eq. 6 with the released code's gradient path).

    Writes ``loss_forecaster`` and the detached metrics ``cost_demo`` = C(xi*, y_hat),
    ``cost_plan`` = C(pi(y_hat), y_hat), ``regret`` = cost_plan - cost_demo (what the paper's
    forecaster maximises), ``mse`` (masked, as in :class:`~gtfp.objectives.mle.MLEForecasterLoss`),
    ``ade``, ``fde``.

    Args:
        forecaster: writes ``forecast`` ``[*B, H, Tf, 2]`` (and ``forecast_scale`` for NLL).
        planner: reads the forecasts, writes ``plan`` ``[*B, Tf, 2]``; its parameters get no gradient.

    Keyword Args:
        cost_coeff: lambda, weight of the cost difference (0.1 in the paper's code); schedulable.
        mle_coeff: weight of the likelihood term; schedulable.
        objective: ``"paper"`` (maximise regret) or ``"released"`` (the released code's sign: minimise it).
        mle_loss: ``"mse"``, ``"nll"`` (Gaussian NLL with ``forecast_scale``, paper Eq. 6's log-likelihood),
            ``"ade"`` or ``"mixture_nll"`` (a K-mode forecaster's mixture; see
            :func:`~gtfp.objectives.errors.forecast_loss`); the same choice as the MLE-Forecaster's
            keeps the anchor where the MLE-Forecaster was trained.
        through_planner: differentiate through pi_psi(y_hat) (default). False treats the plan as data,
            the literal reading of Algorithm 1 where xi_hat^i comes from the round's dataset.
        radius_sum, epsilon: CHOMP clearance offset and margin (m).
        risk, alpha: with a K-mode forecaster, the measure over its modes of both costs (``"mean"``,
            ``"cvar"`` with tail mass ``alpha``, ``"max"``; :mod:`gtfp.objectives.risk`): the adversary moves
            the modes and, for the mean and CVaR, their probabilities.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (``[*B]``), see :mod:`gtfp.objectives`.

    Examples:
        >>> from tensordict import TensorDict
        >>> from gtfp.modules.forecaster import Forecaster
        >>> from gtfp.modules.planner import Planner
        >>> data = TensorDict({
        ...     "robot": {"history": torch.randn(16, 8, 2), "goal": torch.randn(16, 2),
        ...               "future": torch.randn(16, 8, 2)},
        ...     "humans": {"history": torch.randn(16, 5, 8, 2),
        ...                "history_mask": torch.ones(16, 5, 8, dtype=torch.bool),
        ...                "future": torch.randn(16, 5, 8, 2),
        ...                "future_mask": torch.ones(16, 5, 8, dtype=torch.bool)}}, [16])
        >>> forecaster, planner = Forecaster(), Planner()
        >>> loss = AdvForecasterLoss(forecaster, planner, cost_coeff=0.1)
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['ade', 'cost_demo', 'cost_plan', 'fde', 'loss_forecaster', 'mse', 'regret']
        >>> out["loss_forecaster"].backward()
        >>> all(p.grad is None for p in planner.parameters())
        True
        >>> loss.cost_coeff = 0.05  # in-place schedule of the buffer
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``).

        Attributes:
            forecast (NestedKey): where the forecaster writes (and the planner reads) the forecasts.
            forecast_scale (NestedKey): the forecast std, read only with ``mle_loss="nll"``.
            forecast_modes, forecast_modes_scale, forecast_log_prob (NestedKey): a K-mode forecaster's
                modes, their stds and log probabilities, read only with ``mle_loss="mixture_nll"``
                (the likelihood term is the mixture's; the regret is scored on ``forecast``, the most
                likely mode).
            plan (NestedKey): where the planner writes its plan ``[*B, Tf, 2]``.
            robot_future (NestedKey): the demonstration xi* ``[*B, Tf, 2]``.
            human_future (NestedKey): observed human futures ``[*B, H, Tf, 2]``.
            human_future_mask (NestedKey): optional ``[*B, H, Tf]`` bool, True where the future step
                exists; masks both the likelihood term and the costs. Absent, every step exists.
            robot_future_mask (NestedKey, optional): ``[*B, Tf]`` bool, True where the demonstrated
                step exists; both costs leave the others out. Defaults to ``None`` (every step counts),
                as for :class:`SafePlannerLoss`.
        """

        forecast: NestedKey = HUMANS_FORECAST
        forecast_scale: NestedKey = HUMANS_FORECAST_SCALE
        forecast_modes: NestedKey = HUMANS_FORECAST_MODES
        forecast_modes_scale: NestedKey = HUMANS_FORECAST_MODES_SCALE
        forecast_log_prob: NestedKey = HUMANS_FORECAST_LOG_PROB
        plan: NestedKey = ROBOT_PLAN
        robot_future: NestedKey = ROBOT_FUTURE
        human_future: NestedKey = HUMANS_FUTURE
        human_future_mask: NestedKey = HUMANS_FUTURE_MASK
        robot_future_mask: NestedKey | None = None

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_forecaster", "cost_demo", "cost_plan", "regret", "mse", "ade", "fde"]

    forecaster: TensorDictModule
    forecaster_params: TensorDictParams
    planner: TensorDictModule
    planner_params: TensorDictParams

    def __init__(
        self,
        forecaster: TensorDictModule,
        planner: TensorDictModule,
        *,
        cost_coeff: float = 0.1,
        mle_coeff: float = 1.0,
        objective: str = "paper",
        mle_loss: str = "mse",
        through_planner: bool = True,
        radius_sum: float = 0.6,
        epsilon: float = 0.2,
        risk: str = "mean",
        alpha: float = 1.0,
        reduction: str | None = None,
    ) -> None:
        super().__init__(reduction)
        name = type(self).__name__
        if objective not in ("paper", "released"):
            raise ValueError(f"{name}: objective must be 'paper' or 'released', got {objective!r}")
        if mle_loss not in FORECAST_LOSSES:
            raise ValueError(f"{name}: mle_loss must be one of {FORECAST_LOSSES}, got {mle_loss!r}")
        self._check_network(forecaster, "forecaster", name)
        self._check_network(planner, "planner", name)
        self._init_game(cost_coeff=cost_coeff, mle_coeff=mle_coeff, radius_sum=radius_sum, epsilon=epsilon,
                        risk=risk, alpha=alpha)
        self.objective = objective
        self.mle_loss = mle_loss
        self.through_planner = bool(through_planner)
        self.convert_to_functional(forecaster, "forecaster")
        self.convert_to_functional(planner, "planner")

    def _read_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.robot_future, self.tensor_keys.human_future]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self._run("forecaster", self._prepare(tensordict), trainable=True)
        forecast = self._output(td, "forecast", "forecaster")
        future, mask = self._forecast_targets(td, forecast)
        scale, modes = self._likelihood_inputs(td, self.mle_loss, forecast)
        if not self.through_planner:
            for key in (self.tensor_keys.forecast, self.tensor_keys.forecast_modes):
                if key in td.keys(include_nested=True):
                    td.set(key, td.get(key).detach())
        td = self._run("planner", td, trainable=False)
        plan = self._output(td, "plan", "planner")
        self._check_shape(plan, "plan", [*forecast.shape[:-3], forecast.shape[-2], 2],
                          f"the forecast's [*B, H, Tf, 2] is {list(forecast.shape)}")
        demo, cost_mask = self._scored_steps(*self._plan_targets(td, plan), mask, forecast)
        risk_modes = self._modes(td, detach=False)
        cost_demo = self._cost(demo, forecast, cost_mask, risk_modes)
        cost_plan = self._cost(plan, forecast, cost_mask, risk_modes)
        regret = cost_plan - cost_demo
        dims = self._sample_dims(forecast.ndim - 3)
        mse = self._total(masked_mse(forecast, future, mask, batch_dims=dims))
        likelihood = mse if self.mle_loss == "mse" else self._total(
            forecast_loss(self.mle_loss, forecast, future, mask, scale, batch_dims=dims, modes=modes))
        sign = -1.0 if self.objective == "paper" else 1.0
        loss = self.mle_coeff * likelihood + sign * self.cost_coeff * regret
        with torch.no_grad():
            metrics = {
                "cost_demo": cost_demo.detach(),
                "cost_plan": cost_plan.detach(),
                "regret": regret.detach(),
                "mse": mse.detach(),
                "ade": self._total(ade(forecast, future, mask, batch_dims=dims)),
                "fde": self._total(fde(forecast, future, mask, batch_dims=dims)),
            }
        return TensorDict({"loss_forecaster": loss, **metrics}, batch_size=[])


class SafePlannerLoss(_GameLoss):
    """Safe planner loss (Safe-Planner, paper Eq. 7 plus the code's imitation term).

    ``loss_planner = mle_coeff * MSE(xi_hat, xi*) + cost_coeff * [C(xi_hat, y_adv) - C(xi*, y_adv)]``.
    The forecasts carry no gradient: the given ``forecaster`` runs with detached parameters
    under ``no_grad``, or, with ``forecaster=None``, the forecasts already in the input
    (``tensor_keys.forecast``, e.g. written by a forecaster earlier in the round) are detached.
    Metrics (detached): ``cost_plan`` = C(xi_hat, y_adv), ``cost_demo`` = C(xi*, y_adv), ``mse``,
    and the plan's ``ade`` / ``fde`` (final = step Tf).

    Args:
        planner: writes ``plan`` ``[*B, Tf, 2]``.
        forecaster: the adversarial forecaster feeding the planner, or None.

    Keyword Args:
        cost_coeff, mle_coeff: weights (schedulable buffers). radius_sum, epsilon: CHOMP parameters (m).
        risk, alpha: with a K-mode forecaster, the measure over its modes (``"mean"``, ``"cvar"`` with tail
            mass ``alpha``, ``"max"``; :mod:`gtfp.objectives.risk`); unused with one forecast per human;
            ``risk=None`` scores ``forecast`` alone whatever the forecaster writes (as against the true futures).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (``[*B]``), see :mod:`gtfp.objectives`.

    Examples:
        >>> from tensordict import TensorDict
        >>> from gtfp.modules.forecaster import Forecaster
        >>> from gtfp.modules.planner import Planner
        >>> data = TensorDict({
        ...     "robot": {"history": torch.randn(16, 8, 2), "goal": torch.randn(16, 2),
        ...               "future": torch.randn(16, 8, 2)},
        ...     "humans": {"history": torch.randn(16, 5, 8, 2),
        ...                "history_mask": torch.ones(16, 5, 8, dtype=torch.bool),
        ...                "future_mask": torch.ones(16, 5, 8, dtype=torch.bool)}}, [16])
        >>> forecaster, planner = Forecaster(), Planner()
        >>> loss = SafePlannerLoss(planner, forecaster)
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['ade', 'cost_demo', 'cost_plan', 'fde', 'loss_planner', 'mse']
        >>> out["loss_planner"].backward()
        >>> all(p.grad is None for p in forecaster.parameters())
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``).

        Attributes:
            forecast (NestedKey): the (adversarial) forecasts the planner reads ``[*B, H, Tf, 2]``.
            forecast_modes, forecast_log_prob (NestedKey): a K-mode forecaster's modes and their log
                probabilities; where the forecasts have them, both costs are the ``risk`` over the modes.
            plan (NestedKey): where the planner writes its plan ``[*B, Tf, 2]``.
            robot_future (NestedKey): the demonstration xi* ``[*B, Tf, 2]``.
            human_future_mask (NestedKey): optional ``[*B, H, Tf]`` bool, True where the human
                future exists; forecast steps beyond it are left out of the costs. Absent, every
                step exists.
            robot_future_mask (NestedKey, optional): ``[*B, Tf]`` bool, True where the demonstrated
                step exists; the imitation term, the metrics and both costs leave the others out.
                Defaults to ``None``: every step counts, as CrowdNav's windows are trained (they pad
                the robot's future with its resting final position);
                ``set_keys(robot_future_mask=ROBOT_FUTURE_MASK)`` reads it where present.
        """

        forecast: NestedKey = HUMANS_FORECAST
        forecast_modes: NestedKey = HUMANS_FORECAST_MODES
        forecast_log_prob: NestedKey = HUMANS_FORECAST_LOG_PROB
        plan: NestedKey = ROBOT_PLAN
        robot_future: NestedKey = ROBOT_FUTURE
        human_future_mask: NestedKey = HUMANS_FUTURE_MASK
        robot_future_mask: NestedKey | None = None

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_planner", "cost_plan", "cost_demo", "mse", "ade", "fde"]

    planner: TensorDictModule
    planner_params: TensorDictParams
    forecaster: TensorDictModule
    forecaster_params: TensorDictParams

    def __init__(
        self,
        planner: TensorDictModule,
        forecaster: TensorDictModule | None = None,
        *,
        cost_coeff: float = 0.1,
        mle_coeff: float = 1.0,
        radius_sum: float = 0.6,
        epsilon: float = 0.2,
        risk: str = "mean",
        alpha: float = 1.0,
        reduction: str | None = None,
    ) -> None:
        super().__init__(reduction)
        name = type(self).__name__
        self._check_network(planner, "planner", name)
        self._init_game(cost_coeff=cost_coeff, mle_coeff=mle_coeff, radius_sum=radius_sum, epsilon=epsilon,
                        risk=risk, alpha=alpha)
        self.convert_to_functional(planner, "planner")
        if forecaster is None:
            self.forecaster = None
        else:
            self._check_network(forecaster, "forecaster", name)
            self.convert_to_functional(forecaster, "forecaster")

    def _read_keys(self) -> list[NestedKey]:
        keys = [self.tensor_keys.robot_future]
        return keys if self.forecaster is not None else keys + [self.tensor_keys.forecast]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self._frozen_forecasts(self._prepare(tensordict))
        td = self._run("planner", td, trainable=True)
        plan = self._output(td, "plan", "planner")
        demo, robot_mask = self._plan_targets(td, plan)
        forecast = td.get(self.tensor_keys.forecast)
        self._check_shape(forecast, "forecast", [*plan.shape[:-2], "H", *plan.shape[-2:]],
                          f"the plan's [*B, Tf, 2] is {list(plan.shape)}")
        mask = self._optional_mask(td, "human_future_mask", forecast.shape[:-1], "the forecast's [*B, H, Tf]")
        demo_steps, mask = self._scored_steps(demo, robot_mask, mask, forecast)
        self._check_finite(forecast, "forecast", mask)
        risk_modes = self._modes(td, detach=True)
        cost_plan = self._cost(plan, forecast, mask, risk_modes)
        cost_demo = self._cost(demo_steps, forecast, mask, risk_modes)
        mse = self._imitation(plan, demo, robot_mask)
        loss = self.mle_coeff * mse + self.cost_coeff * (cost_plan - cost_demo)
        dims = self._sample_dims(plan.ndim - 2)
        with torch.no_grad():
            metrics = {
                "cost_plan": cost_plan.detach(),
                "cost_demo": cost_demo.detach(),
                "mse": mse.detach(),
                "ade": self._total(ade(plan, demo, robot_mask, batch_dims=dims)),
                "fde": self._total(fde(plan, demo, robot_mask, batch_dims=dims)),
            }
        return TensorDict({"loss_planner": loss, **metrics}, batch_size=[])
