"""The two pre-training losses of the paper (Eq. 2-3): MLE-Forecaster and Nom-Planner.

Both are imitation losses: the forecaster matches the observed human futures (masked MSE, a
fixed-variance Gaussian, or a real Gaussian NLL when the forecaster predicts a scale), and the
nominal planner matches the demonstrated robot future while reading the frozen forecaster's
forecasts. They initialise the game of :mod:`gtfp.objectives.game` (Algorithm 1, lines 1-2).
"""
from __future__ import annotations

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
from gtfp.objectives.errors import FORECAST_LOSSES, ade, fde, forecast_loss, min_ade, min_fde

__all__ = ["MLEForecasterLoss", "NominalPlannerLoss"]


class MLEForecasterLoss(ForecastPlanLoss):
    """Maximum-likelihood forecaster loss (MLE-Forecaster, paper Eq. 2).

    ``loss="mse"``: MSE between forecast and observed future positions, averaged over the
    coordinates of valid future steps only (the released code averaged zeros of padded steps in).
    ``loss="nll"``: Gaussian NLL with the forecaster's ``forecast_scale`` (requires a forecaster
    that writes it, e.g. ``Forecaster(gaussian=True)``).
    ``loss="ade"``: the mean Euclidean error, the likelihood of an isotropic Laplace-type density
    (:func:`~gtfp.objectives.errors.forecast_loss`); its optimum is the point ADE / FDE score.
    ``loss="mixture_nll"``: the NLL of a K-mode forecaster's mixture over whole tracks
    (:func:`~gtfp.objectives.errors.mixture_nll`; ``modes > 1``, reading its modes, their stds and
    log probabilities).

    Metrics: ``ade`` (mean L2 over valid human steps) and ``fde`` (L2 at each human's last valid
    future step, mean over humans with any) of ``forecast`` (a K-mode forecaster's most likely
    mode), and with ``mixture_nll`` also ``min_ade`` / ``min_fde``, each human's best mode; all detached.

    Args:
        forecaster: writes ``forecast`` (``[*B, H, Tf, 2]``) and, for NLL, ``forecast_scale``.

    Keyword Args:
        loss: ``"mse"``, ``"nll"`` or ``"ade"``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (``[*B]``), see :mod:`gtfp.objectives`.

    Examples:
        >>> from tensordict import TensorDict
        >>> from gtfp.modules.forecaster import Forecaster
        >>> data = TensorDict({"humans": {
        ...     "history": torch.randn(16, 5, 8, 2), "history_mask": torch.ones(16, 5, 8, dtype=torch.bool),
        ...     "future": torch.randn(16, 5, 8, 2), "future_mask": torch.rand(16, 5, 8) > 0.2}}, [16])
        >>> loss = MLEForecasterLoss(Forecaster(gaussian=True), loss="nll")
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['ade', 'fde', 'loss_forecaster']
        >>> out["loss_forecaster"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``).

        Attributes:
            forecast (NestedKey): where the forecaster writes its forecast ``[*B, H, Tf, 2]``.
            forecast_scale (NestedKey): where it writes the position std (``loss="nll"`` only).
            human_future (NestedKey): observed human futures ``[*B, H, Tf, 2]``.
            human_future_mask (NestedKey): optional ``[*B, H, Tf]`` bool, True where the future step
                exists; absent, every step does.
            forecast_modes, forecast_modes_scale (NestedKey): a K-mode forecaster's modes and their
                stds ``[*B, H, K, Tf, 2]`` (``loss="mixture_nll"`` only).
            forecast_log_prob (NestedKey): their log probabilities ``[*B, H, K]``.
        """

        forecast: NestedKey = HUMANS_FORECAST
        forecast_scale: NestedKey = HUMANS_FORECAST_SCALE
        human_future: NestedKey = HUMANS_FUTURE
        human_future_mask: NestedKey = HUMANS_FUTURE_MASK
        forecast_modes: NestedKey = HUMANS_FORECAST_MODES
        forecast_modes_scale: NestedKey = HUMANS_FORECAST_MODES_SCALE
        forecast_log_prob: NestedKey = HUMANS_FORECAST_LOG_PROB

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_forecaster", "ade", "fde"]
    """The entries of every output; ``loss="mixture_nll"`` adds ``min_ade`` and ``min_fde``."""

    forecaster: TensorDictModule
    forecaster_params: TensorDictParams

    def __init__(self, forecaster: TensorDictModule, *, loss: str = "mse", reduction: str | None = None) -> None:
        super().__init__(reduction)
        if loss not in FORECAST_LOSSES:
            raise ValueError(f"MLEForecasterLoss: loss must be one of {FORECAST_LOSSES}, got {loss!r}")
        self._check_network(forecaster, "forecaster", type(self).__name__)
        self.loss = loss
        self.convert_to_functional(forecaster, "forecaster")

    def _read_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.human_future]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self._run("forecaster", self._prepare(tensordict), trainable=True)
        forecast = self._output(td, "forecast", "forecaster")
        future, mask = self._forecast_targets(td, forecast)
        scale, modes = self._likelihood_inputs(td, self.loss, forecast)
        dims = self._sample_dims(forecast.ndim - 3)
        value = self._total(forecast_loss(self.loss, forecast, future, mask, scale, batch_dims=dims, modes=modes))
        with torch.no_grad():
            metrics = {"ade": self._total(ade(forecast, future, mask, batch_dims=dims)),
                       "fde": self._total(fde(forecast, future, mask, batch_dims=dims))}
            if modes is not None:
                metrics.update(min_ade=self._total(min_ade(modes[0], future, mask, batch_dims=dims)),
                               min_fde=self._total(min_fde(modes[0], future, mask, batch_dims=dims)))
        return TensorDict({"loss_forecaster": value, **metrics}, batch_size=[])


class NominalPlannerLoss(ForecastPlanLoss):
    """Imitation loss of the nominal planner (Nom-Planner, paper Eq. 3 as trained in the code).

    ``loss_planner = MSE(plan, robot_future)``. The planner reads forecasts that carry no
    gradient: the given ``forecaster`` is run with detached parameters under ``no_grad``, or, with
    ``forecaster=None``, the forecasts already in the input (``tensor_keys.forecast``) are
    detached. Metrics ``ade`` / ``fde`` are the plan's mean and final (step Tf) L2 errors.

    Args:
        planner: writes ``plan`` ``[*B, Tf, 2]`` from (among others) the forecasts.
        forecaster: the frozen forecaster feeding the planner, or None.

    Keyword Args:
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (``[*B]``), see :mod:`gtfp.objectives`.

    Examples:
        >>> from tensordict import TensorDict
        >>> from gtfp.modules.forecaster import Forecaster
        >>> from gtfp.modules.planner import Planner
        >>> data = TensorDict({
        ...     "robot": {"history": torch.randn(16, 8, 2), "goal": torch.randn(16, 2),
        ...               "future": torch.randn(16, 8, 2)},
        ...     "humans": {"history": torch.randn(16, 5, 8, 2),
        ...                "history_mask": torch.ones(16, 5, 8, dtype=torch.bool)}}, [16])
        >>> forecaster = Forecaster()
        >>> loss = NominalPlannerLoss(Planner(), forecaster)
        >>> loss(data)["loss_planner"].backward()
        >>> all(p.grad is None for p in forecaster.parameters())
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``).

        Attributes:
            forecast (NestedKey): the forecasts the planner reads ``[*B, H, Tf, 2]``.
            plan (NestedKey): where the planner writes its plan ``[*B, Tf, 2]``.
            robot_future (NestedKey): the demonstrated robot future ``[*B, Tf, 2]``.
            robot_future_mask (NestedKey, optional): ``[*B, Tf]`` bool, True where the demonstrated
                step exists; the imitation term and metrics leave the others out. Defaults to
                ``None``: every step counts, as CrowdNav's windows are trained (they pad the robot's
                future with its resting final position); ``set_keys(robot_future_mask=ROBOT_FUTURE_MASK)``
                reads it where present.
        """

        forecast: NestedKey = HUMANS_FORECAST
        plan: NestedKey = ROBOT_PLAN
        robot_future: NestedKey = ROBOT_FUTURE
        robot_future_mask: NestedKey | None = None

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_planner", "ade", "fde"]

    planner: TensorDictModule
    planner_params: TensorDictParams
    forecaster: TensorDictModule
    forecaster_params: TensorDictParams

    def __init__(
        self, planner: TensorDictModule, forecaster: TensorDictModule | None = None, *, reduction: str | None = None
    ) -> None:
        super().__init__(reduction)
        name = type(self).__name__
        self._check_network(planner, "planner", name)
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
        dims = self._sample_dims(plan.ndim - 2)
        with torch.no_grad():
            metrics = {"ade": self._total(ade(plan, demo, robot_mask, batch_dims=dims)),
                       "fde": self._total(fde(plan, demo, robot_mask, batch_dims=dims))}
        return TensorDict({"loss_planner": self._imitation(plan, demo, robot_mask), **metrics}, batch_size=[])

