"""Open-loop evaluation of the models on recorded windows: the paper's plan x forecast matrix and ADE / FDE.

Each planner is fed its own forecaster, as in the paper: ``nom`` = Nom-Planner on MLE forecasts,
``safe`` = Safe-Planner on adversarial forecasts, ``demo`` = the demonstrated robot future; the
control ``cost`` (the Cost-Planner, when given) plans on the MLE forecasts. Every
plan is scored against every forecast set, ``gt`` (the observed human futures), ``mle`` and
``adv``, with the CHOMP cost (Eq. 7: summed over time, max over humans) and a collision flag (any
step closer than ``radius_sum``), both per window; rates are over windows (frames), not episodes.
The humans' future mask (and the robot's, when the windows carry one) applies to every pair, so
padded steps and padded humans never count.

Nothing here is CrowdNav-specific: any forecaster / planner ``TensorDictModule`` speaking the
:mod:`gtfp.keys` contract works, on any number of humans and any horizon (ETH-UCY: 12 steps).

Example:
    >>> from gtfp.modules.forecaster import Forecaster
    >>> from gtfp.modules.planner import Planner
    >>> from tensordict import TensorDict
    >>> w = TensorDict({
    ...     "robot": {"history": torch.randn(6, 8, 2), "goal": torch.randn(6, 2), "future": torch.randn(6, 8, 2)},
    ...     "humans": {"history": torch.randn(6, 3, 8, 2), "history_mask": torch.ones(6, 3, 8, dtype=torch.bool),
    ...                "future": torch.randn(6, 3, 8, 2), "future_mask": torch.ones(6, 3, 8, dtype=torch.bool)}}, [6])
    >>> result, per_window = evaluate_open_loop(w, mle_forecaster=Forecaster(), adv_forecaster=Forecaster(),
    ...                                         nom_planner=Planner(), safe_planner=Planner())
    >>> sorted(result.cost), sorted(result.cost["demo"]), sorted(result.ade)[:4]
    (['demo', 'nom', 'safe'], ['adv', 'gt', 'mle'], ['adv_forecaster', 'cv_forecaster', 'cv_planner', 'mle_forecaster'])
    >>> per_window["cost", "nom", "gt"].shape
    torch.Size([6])
"""
from __future__ import annotations

import contextlib
import dataclasses
from typing import Iterator, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import Tensor, nn

from gtfp.keys import (
    HUMANS_FORECAST,
    HUMANS_FORECAST_LOG_PROB,
    HUMANS_FORECAST_MODES,
    HUMANS_FUTURE,
    HUMANS_FUTURE_MASK,
    HUMANS_HISTORY,
    HUMANS_HISTORY_MASK,
    ROBOT_FUTURE,
    ROBOT_FUTURE_MASK,
    ROBOT_GOAL,
    ROBOT_HISTORY,
    ROBOT_PLAN,
)
from gtfp.eval.claims import claim_values
from gtfp.model_ids import FORECASTS
from gtfp.modules.constant_velocity import constant_velocity_forecast
from gtfp.objectives.chomp import chomp_cost, collisions
from gtfp.objectives.errors import ade, fde, min_ade, min_fde
from gtfp.objectives.game import SafePlannerLoss
from gtfp.threads import torch_threads

__all__ = [
    "MLE_SIDE",
    "OpenLoopResult",
    "evaluate_open_loop",
    "game_validation",
    "mle_side",
    "performance_gap",
    "plan_forecast_matrix",
    "predict",
    "straight_to_goal",
    "trajectory_errors",
    "with_forecasts",
]

@dataclasses.dataclass(frozen=True)
class OpenLoopResult:
    """Means over ``windows`` windows.

    Attributes:
        cost: ``cost[plan][forecast]``, mean CHOMP cost.
        collision_rate: ``collision_rate[plan][forecast]``, fraction of windows with a collision.
        ade, fde: ``ade[model]`` in metres for :data:`gtfp.model_ids.MODELS` and the baselines ``cv_forecaster``
            (constant velocity), ``cv_planner`` (the robot at constant velocity) and, when a step
            length is given, ``goal_planner`` (straight to the goal).
        windows: number of windows.
        min_ade, min_fde: with K-mode forecasters, each one's best of its modes per human
            (:func:`~gtfp.objectives.errors.min_ade`); empty otherwise.
    """

    cost: dict[str, dict[str, float]]
    collision_rate: dict[str, dict[str, float]]
    ade: dict[str, float]
    fde: dict[str, float]
    windows: int
    min_ade: dict[str, float] = dataclasses.field(default_factory=dict)
    min_fde: dict[str, float] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        """Plain nested dicts of floats (the best-of-K errors only where there are some)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v != {} or k not in ("min_ade", "min_fde")}


@contextlib.contextmanager
def _eval_mode(*modules: nn.Module) -> Iterator[None]:
    """Eval mode (no dropout, frozen norms) for the duration, then each module's own mode back."""
    modes = [m.training for m in modules]
    try:
        for m in modules:
            m.eval()
        yield
    finally:
        for m, mode in zip(modules, modes):
            m.train(mode)


def _check_module(module, name: str) -> None:
    if not isinstance(module, TensorDictModuleBase):
        raise TypeError(f"{name} must be a TensorDictModule(Base), got {type(module).__name__}")


MLE_SIDE = (("forecast", "mle"), ("plan", "nom"), ("modes", "mle"), ("mode_log_prob", "mle"))
"""The entries of :func:`predict` that only the MLE-Forecaster and the Nom-Planner make (the modes with K > 1)."""


def _mle_side(chunk: TensorDictBase, mle_forecaster: TensorDictModuleBase, nom_planner: TensorDictModuleBase,
              forecast_key: NestedKey, plan_key: NestedKey) -> dict:
    forecast = mle_forecaster(chunk.copy())
    side = {("forecast", "mle"): forecast.get(forecast_key), ("plan", "nom"): nom_planner(forecast).get(plan_key)}
    if HUMANS_FORECAST_MODES in forecast.keys(include_nested=True):
        side["modes", "mle"] = forecast.get(HUMANS_FORECAST_MODES)
        side["mode_log_prob", "mle"] = forecast.get(HUMANS_FORECAST_LOG_PROB)
    return side


@torch.no_grad()
def mle_side(windows: TensorDictBase, mle_forecaster: TensorDictModuleBase, nom_planner: TensorDictModuleBase,
             batch_size: int = 4096) -> TensorDict:
    """The :data:`MLE_SIDE` entries of :func:`predict` on ``windows [W]`` alone, in eval mode: its ``frozen``.

    A window's forecast can differ in the last bit between batches of a few windows (the LSTM's kernels depend on
    the batch), so it is made in the batches :func:`predict` would use."""
    _check_module(mle_forecaster, "mle_forecaster")
    _check_module(nom_planner, "nom_planner")
    with _eval_mode(mle_forecaster, nom_planner):
        return torch.cat([TensorDict(_mle_side(chunk, mle_forecaster, nom_planner, HUMANS_FORECAST, ROBOT_PLAN),
                                     batch_size=chunk.batch_size) for chunk in windows.split(batch_size)])


@torch.no_grad()
def predict(
    windows: TensorDictBase,
    *,
    mle_forecaster: TensorDictModuleBase,
    adv_forecaster: TensorDictModuleBase,
    nom_planner: TensorDictModuleBase,
    safe_planner: TensorDictModuleBase,
    cost_planner: TensorDictModuleBase | None = None,
    risk_planners: Mapping[str, TensorDictModuleBase] | None = None,
    batch_size: int = 4096,
    forecast_key: NestedKey = HUMANS_FORECAST,
    plan_key: NestedKey = ROBOT_PLAN,
    frozen: TensorDictBase | None = None,
) -> TensorDict:
    """Forecasts and plans of the models on ``windows [W]``, ``batch_size`` windows at a time.

    The forecasters write ``forecast_key`` (which the planners read) and the planners ``plan_key``; the
    Cost-Planner and the ``risk_planners`` (``{short name: planner}``, e.g. ``risk_cvar``), when given, plan on
    the MLE forecasts (all their modes) as the Nom-Planner does. Returns ``[W]`` with
    ``("forecast", "mle" | "adv")`` ``[W, H, Tf, 2]`` and ``("plan", "nom" | "cost" | "safe" | <risk>)`` ``[W, Tf, 2]``,
    and from K-mode forecasters ``("modes", "mle" | "adv")`` ``[W, H, K, Tf, 2]`` and ``("mode_log_prob", ...)``
    ``[W, H, K]``.
    The modules run in eval mode; the windows are not modified. ``frozen``: :func:`mle_side` of these windows, the
    same MLE-Forecaster and Nom-Planner and ``batch_size`` (so the very values), taken instead of running those two:
    a game's validation, where they do not train.
    """
    fed_mle = {**({} if cost_planner is None else {"cost": cost_planner}), **(risk_planners or {})}
    modules = {"mle_forecaster": mle_forecaster, "adv_forecaster": adv_forecaster, "nom_planner": nom_planner,
               "safe_planner": safe_planner, **{f"{name}_planner": m for name, m in fed_mle.items()}}
    for name, module in modules.items():
        _check_module(module, name)
    if windows.batch_dims != 1:
        raise ValueError(f"windows must have batch [W], got {list(windows.batch_size)}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if frozen is not None and frozen.batch_size != windows.batch_size:
        raise ValueError(f"frozen holds {list(frozen.batch_size)} windows' predictions, not the {list(windows.batch_size)} given")
    out = []
    with _eval_mode(*modules.values()):
        for i, chunk in enumerate(windows.split(batch_size)):
            if frozen is None:
                side = _mle_side(chunk, mle_forecaster, nom_planner, forecast_key, plan_key)
            else:
                known = frozen[i * batch_size:(i + 1) * batch_size]
                side = {key: known.get(key) for key in MLE_SIDE if key in known.keys(include_nested=True)}
            mle = side["forecast", "mle"]
            safe = safe_planner(adv_forecaster(chunk.copy()))
            entries = {("forecast", "mle"): mle, ("forecast", "adv"): safe.get(forecast_key),
                       ("plan", "nom"): side["plan", "nom"]}
            for name, planner in fed_mle.items():
                fed = chunk.copy().set(forecast_key, mle)
                if ("modes", "mle") in side:  # a K-mode planner reads them
                    fed.set(HUMANS_FORECAST_MODES, side["modes", "mle"])
                entries["plan", name] = planner(fed).get(plan_key)
            entries["plan", "safe"] = safe.get(plan_key)
            if ("modes", "mle") in side:
                entries["modes", "mle"], entries["mode_log_prob", "mle"] = side["modes", "mle"], side["mode_log_prob", "mle"]
            if HUMANS_FORECAST_MODES in safe.keys(include_nested=True):
                entries["modes", "adv"] = safe.get(HUMANS_FORECAST_MODES)
                entries["mode_log_prob", "adv"] = safe.get(HUMANS_FORECAST_LOG_PROB)
            out.append(TensorDict(entries, batch_size=chunk.batch_size))
    return torch.cat(out)


@torch.no_grad()
def with_forecasts(windows: TensorDictBase, forecaster: TensorDictModuleBase, batch_size: int = 4096) -> TensorDictBase:
    """``windows [W]`` with what the frozen ``forecaster`` writes (its ``out_keys``: the forecasts, and a K-mode
    forecaster's modes), run once in eval mode, ``batch_size`` windows at a time; the windows are not modified.

    A planner trained or scored on a frozen forecaster reads these instead of running it on every minibatch
    and every val pass. A window's forecast is the same in the pipeline's batches (CrowdNav's LSTM forecaster,
    5 humans: batches of 1, 3, 7, 65, 128 and 1024 windows against 4096, measured), so the planner sees the
    values it would otherwise; in some batches of a few windows they differ in the last bit.
    """
    _check_module(forecaster, "forecaster")
    if windows.batch_dims != 1:
        raise ValueError(f"windows must have batch [W], got {list(windows.batch_size)}")
    with _eval_mode(forecaster):
        written = torch.cat([forecaster(chunk.copy()).select(*forecaster.out_keys)
                             for chunk in windows.split(batch_size)])
    return windows.copy().update(written)


def _step_mask(windows: TensorDictBase, human_mask_key: NestedKey, robot_mask_key: NestedKey) -> Tensor:
    """``[W, H, Tf]``: the human step exists and (when the windows have a robot future mask) so does the robot's."""
    mask = windows.get(human_mask_key)
    robot = windows.get(robot_mask_key, None)
    return mask if robot is None else mask & robot.unsqueeze(-2)


def plan_forecast_matrix(
    plans: Mapping[str, Tensor],
    forecasts: Mapping[str, Tensor],
    mask: Tensor,
    *,
    radius_sum: float = 0.6,
    epsilon: float = 0.2,
) -> TensorDict:
    """Per-window CHOMP cost and collision flag of every plan against every forecast set.

    Args:
        plans: ``name -> [W, Tf, 2]``.
        forecasts: ``name -> [W, H, Tf, 2]``.
        mask: ``[W, H, Tf]``, True where the step counts.

    Returns:
        ``[W]`` with ``("cost", plan, forecast)`` (float) and ``("collision", plan, forecast)`` (bool).
    """
    out = TensorDict(batch_size=mask.shape[:1])
    for p, plan in plans.items():  # 3 x 3 named pairs
        for f, forecast in forecasts.items():
            out.set(("cost", p, f), chomp_cost(plan, forecast, mask=mask, radius_sum=radius_sum, epsilon=epsilon))
            out.set(("collision", p, f), collisions(plan, forecast, mask=mask, radius_sum=radius_sum))
    return out


def straight_to_goal(robot_history: Tensor, goal: Tensor, horizon: int, step: float) -> Tensor:
    """The robot walking straight at its goal, ``step`` metres per step, stopping on it; ``[*B, horizon, 2]``.

    >>> straight_to_goal(torch.zeros(1, 2, 2), torch.tensor([[0.0, 0.6]]), 3, 0.25)
    tensor([[[0.0000, 0.2500],
             [0.0000, 0.5000],
             [0.0000, 0.6000]]])
    """
    if not step > 0:
        raise ValueError(f"straight_to_goal: step must be > 0, got {step!r}")
    position = robot_history[..., -1, :]
    offset = goal - position
    distance = offset.norm(dim=-1, keepdim=True)
    direction = torch.where(distance > 0, offset / distance.clamp_min(1e-12), 0.0)
    travelled = (step * torch.arange(1, horizon + 1, dtype=position.dtype, device=position.device)).unsqueeze(-1)
    travelled = torch.minimum(travelled, distance.unsqueeze(-2))  # [*B, horizon, 1]
    return position.unsqueeze(-2) + travelled * direction.unsqueeze(-2)


def _window_ade(pred: Tensor, target: Tensor, mask: Tensor | None) -> Tensor:
    """``[W]`` mean L2 error over each window's valid steps (``pred, target [W, ..., T, 2]``, ``mask [W, ..., T]``)."""
    dist = (pred - target).norm(dim=-1).flatten(1)
    if mask is None:
        return dist.mean(-1)
    valid = mask.flatten(1)
    return torch.where(valid, dist, 0.0).sum(-1) / valid.sum(-1).clamp_min(1)


def trajectory_errors(
    windows: TensorDictBase,
    predictions: TensorDictBase,
    *,
    goal_step: float | None = None,
    robot_mask_key: NestedKey = ROBOT_FUTURE_MASK,
) -> tuple[dict[str, float], dict[str, float]]:
    """ADE and FDE (metres) of the models in ``predictions`` and of the baselines against the recorded futures.

    Forecasters are scored on the valid steps of the humans' futures (FDE at each human's last
    valid step), planners on the demonstrated robot future (its mask when the windows have one).
    ``goal_step`` (metres per step, e.g. ``v_pref * dt``) enables the straight-to-goal baseline.
    """
    human_future, human_mask = windows.get(HUMANS_FUTURE), windows.get(HUMANS_FUTURE_MASK)
    robot_future = windows.get(ROBOT_FUTURE)
    robot_mask = windows.get(robot_mask_key, None)
    horizon = robot_future.shape[-2]
    robot_history = windows.get(ROBOT_HISTORY)
    forecasts = {
        "mle_forecaster": predictions.get(("forecast", "mle")),
        "adv_forecaster": predictions.get(("forecast", "adv")),
        "cv_forecaster": constant_velocity_forecast(windows.get(HUMANS_HISTORY), horizon,
                                                    windows.get(HUMANS_HISTORY_MASK)),
    }
    plans = {f"{name}_planner": predictions.get(("plan", name)) for name in predictions.get("plan").keys()}
    plans["cv_planner"] = constant_velocity_forecast(robot_history, horizon)
    if goal_step is not None:
        plans["goal_planner"] = straight_to_goal(robot_history, windows.get(ROBOT_GOAL), horizon, goal_step)
    errors_ade, errors_fde = {}, {}
    for name, forecast in forecasts.items():
        errors_ade[name] = ade(forecast, human_future, human_mask).item()
        errors_fde[name] = fde(forecast, human_future, human_mask).item()
    for name, plan in plans.items():
        errors_ade[name] = ade(plan, robot_future, robot_mask).item()
        errors_fde[name] = fde(plan, robot_future, robot_mask).item()
    return errors_ade, errors_fde


@torch.no_grad()
def performance_gap(
    windows: TensorDictBase,
    forecaster: TensorDictModuleBase | None,
    planner: TensorDictModuleBase,
    *,
    cost_coeff: float,
    mle_coeff: float = 1.0,
    radius_sum: float = 0.6,
    epsilon: float = 0.2,
    batch_size: int = 4096,
    plan_key: NestedKey = ROBOT_PLAN,
    robot_mask_key: NestedKey = ROBOT_FUTURE_MASK,
) -> dict[str, float]:
    """The planner (fed ``forecaster``) against the demonstrator on what the humans really did (paper Eq. 1).

    The game's losses score plans against forecasts, which move as the forecaster trains, so their
    values are not comparable across epochs; this is, so it can select a game epoch on val. It is
    the :class:`~gtfp.objectives.SafePlannerLoss` with the true futures y in place of the forecasts
    (per window, ``reduction="none"``), the step mask of the evaluation matrix on both costs, and
    means over ``windows`` accumulated in float64: ``gt_cost`` = C(plan, y), ``gt_regret`` =
    C(plan, y) - C(xi*, y), ``mse`` = MSE(plan, xi*) and ``gt_loss = mle_coeff * mse + cost_coeff *
    gt_regret``, the mean of the loss itself. ``forecaster=None``: the windows already hold the forecasts
    the planner reads (:func:`with_forecasts`).

    >>> from gtfp.modules.forecaster import Forecaster
    >>> from gtfp.modules.planner import Planner
    >>> from tensordict import TensorDict
    >>> w = TensorDict({
    ...     "robot": {"history": torch.randn(4, 8, 2), "goal": torch.randn(4, 2), "future": torch.randn(4, 8, 2)},
    ...     "humans": {"history": torch.randn(4, 3, 8, 2), "history_mask": torch.ones(4, 3, 8, dtype=torch.bool),
    ...                "future": torch.randn(4, 3, 8, 2), "future_mask": torch.ones(4, 3, 8, dtype=torch.bool)}}, [4])
    >>> sorted(performance_gap(w, Forecaster(), Planner(), cost_coeff=0.1))
    ['gt_cost', 'gt_loss', 'gt_regret', 'mse']
    """
    if forecaster is not None:
        _check_module(forecaster, "forecaster")
    _check_module(planner, "planner")
    models = (planner,) if forecaster is None else (forecaster, planner)
    loss = SafePlannerLoss(TensorDictSequential(*models), cost_coeff=cost_coeff, mle_coeff=mle_coeff,
                           radius_sum=radius_sum, epsilon=epsilon, reduction="none", risk=None)  # y, not modes
    loss.set_keys(forecast=HUMANS_FUTURE, plan=plan_key)
    sums = {"gt_cost": 0.0, "gt_regret": 0.0, "mse": 0.0, "gt_loss": 0.0}
    with _eval_mode(*models):
        for chunk in windows.split(batch_size):
            chunk = chunk.copy().set(HUMANS_FUTURE_MASK, _step_mask(chunk, HUMANS_FUTURE_MASK, robot_mask_key))
            per_window = loss(chunk)
            cost_plan, cost_demo = per_window.get("cost_plan"), per_window.get("cost_demo")
            sums["gt_cost"] += cost_plan.double().sum().item()
            sums["gt_regret"] += (cost_plan - cost_demo).double().sum().item()
            sums["mse"] += per_window.get("mse").double().sum().item()
            sums["gt_loss"] += per_window.get("loss_planner").double().sum().item()
    return {k: v / windows.shape[0] for k, v in sums.items()}


def game_validation(
    windows: TensorDictBase,
    *,
    mle_forecaster: TensorDictModuleBase,
    nom_planner: TensorDictModuleBase,
    adv_forecaster: TensorDictModuleBase,
    safe_planner: TensorDictModuleBase,
    cost_coeff: float,
    mle_coeff: float = 1.0,
    radius_sum: float = 0.6,
    epsilon: float = 0.2,
    batch_size: int = 4096,
    frozen: TensorDictBase | None = None,
) -> dict[str, float]:
    """A game epoch's val metrics: :func:`performance_gap` of the Safe-Planner fed the
    Adv-Forecaster (``planner/*``, what the selection rule reads) and the paper's claims on the val
    windows' plan x forecast matrix (``claims/*``, :func:`gtfp.eval.claims.claim_values`; ``o1/*``:
    C(nom, adv), C(nom, mle) and their ratio), so each epoch's claims are on record next to the losses.
    A claim undefined on these windows (a zero denominator) is left out. ``frozen``: :func:`mle_side` on
    ``windows``, made once for every epoch of a game (its MLE-Forecaster and Nom-Planner do not train)."""
    gap = performance_gap(windows, adv_forecaster, safe_planner, cost_coeff=cost_coeff, mle_coeff=mle_coeff,
                          radius_sum=radius_sum, epsilon=epsilon, batch_size=batch_size)
    result, _ = evaluate_open_loop(windows, mle_forecaster=mle_forecaster, adv_forecaster=adv_forecaster,
                                   nom_planner=nom_planner, safe_planner=safe_planner, radius_sum=radius_sum,
                                   epsilon=epsilon, batch_size=batch_size, frozen=frozen)
    claims = claim_values(result.cost, result.collision_rate, result.ade)
    o1 = {"nom_adv_cost": result.cost["nom"]["adv"], "nom_mle_cost": result.cost["nom"]["mle"],
          "ratio": claims["o1_cost"]}
    return {**{f"planner/{k}": v for k, v in gap.items()},
            **{f"o1/{k}": v for k, v in o1.items() if v is not None},
            **{f"claims/{k}": v for k, v in claims.items() if v is not None}}


def evaluate_open_loop(
    windows: TensorDictBase,
    *,
    mle_forecaster: TensorDictModuleBase,
    adv_forecaster: TensorDictModuleBase,
    nom_planner: TensorDictModuleBase,
    safe_planner: TensorDictModuleBase,
    cost_planner: TensorDictModuleBase | None = None,
    risk_planners: Mapping[str, TensorDictModuleBase] | None = None,
    radius_sum: float = 0.6,
    epsilon: float = 0.2,
    goal_step: float | None = None,
    batch_size: int = 4096,
    robot_mask_key: NestedKey = ROBOT_FUTURE_MASK,
    frozen: TensorDictBase | None = None,
    threads: int | None = None,
) -> tuple[OpenLoopResult, TensorDict]:
    """The plan x forecast matrix and the trajectory errors of the models on ``windows [W]``.

    Args:
        windows: the :mod:`gtfp.keys` entries, with the observed futures.
        mle_forecaster, adv_forecaster, nom_planner, safe_planner: the paper's four models.
        cost_planner: the Cost-Planner (on the MLE forecasts), a row ``cost`` of the matrix; None leaves it out.
        risk_planners: ``{short name: planner}`` of the risk-aware planners (on the MLE forecasts), a row each.
        radius_sum, epsilon: CHOMP clearance offset and margin (m); collisions are centre
            distances below ``radius_sum``.
        goal_step: metres per step of the straight-to-goal baseline (omitted when None).
        batch_size: windows per forward pass.
        robot_mask_key: the robot future mask, used when the windows have it.
        frozen: the MLE-Forecaster's and Nom-Planner's predictions already made on ``windows`` (:func:`predict`).
        threads: torch's threads for the models' forward passes (None: the caller's); the matrix and the means
            are reduced on the caller's, whose sums over the windows a second thread would reorder.

    Returns:
        ``(result, per_window)``: the means, and ``[W]`` with the predictions of :func:`predict`,
        the entries of :func:`plan_forecast_matrix` and each window's ADE ``("ade", model)`` of the
        models (for picking scenes to plot).
    """
    with torch_threads(threads):
        predictions = predict(windows, mle_forecaster=mle_forecaster, adv_forecaster=adv_forecaster,
                              nom_planner=nom_planner, safe_planner=safe_planner, cost_planner=cost_planner,
                              risk_planners=risk_planners, batch_size=batch_size, frozen=frozen)
    plans = {"demo": windows.get(ROBOT_FUTURE),
             **{name: predictions.get(("plan", name)) for name in predictions.get("plan").keys()}}
    forecasts = {"gt": windows.get(HUMANS_FUTURE), "mle": predictions.get(("forecast", "mle")),
                 "adv": predictions.get(("forecast", "adv"))}
    matrix = plan_forecast_matrix(plans, forecasts, _step_mask(windows, HUMANS_FUTURE_MASK, robot_mask_key),
                                  radius_sum=radius_sum, epsilon=epsilon)
    errors_ade, errors_fde = trajectory_errors(windows, predictions, goal_step=goal_step, robot_mask_key=robot_mask_key)
    robot_mask = windows.get(robot_mask_key, None)
    for name in ("mle", "adv"):
        matrix.set(("ade", f"{name}_forecaster"), _window_ade(forecasts[name], forecasts["gt"],
                                                              windows.get(HUMANS_FUTURE_MASK)))
    for name in plans:
        if name != "demo":
            matrix.set(("ade", f"{name}_planner"), _window_ade(plans[name], plans["demo"], robot_mask))
    result = OpenLoopResult(
        cost={p: {f: matrix.get(("cost", p, f)).double().mean().item() for f in FORECASTS} for p in plans},
        collision_rate={p: {f: matrix.get(("collision", p, f)).double().mean().item() for f in FORECASTS}
                        for p in plans},
        ade=errors_ade,
        fde=errors_fde,
        windows=int(windows.shape[0]),
    )
    if "modes" in predictions.keys():
        gt, mask = forecasts["gt"], windows.get(HUMANS_FUTURE_MASK)
        for name in predictions.get("modes").keys():
            modes = predictions.get(("modes", name))
            result.min_ade[f"{name}_forecaster"] = min_ade(modes, gt, mask).item()
            result.min_fde[f"{name}_forecaster"] = min_fde(modes, gt, mask).item()
    return result, predictions.update(matrix)
