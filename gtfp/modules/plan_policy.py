"""A forecaster and a planner driving the robot in closed loop: forecast, plan, take the plan's first step.

The paper's models are trained and scored open loop, on windows of recorded episodes; this module
runs them in :class:`~gtfp.envs.CrowdNavEnv` (with a :class:`~gtfp.envs.transforms.PositionHistory`
transform for the histories) and replans at every step, receding-horizon style. The history mask is
rebuilt from ``episode_step`` exactly as the demonstration windows mark it: after a reset the window
repeats the first position and only the steps since the reset are observed.
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from gtfp.keys import (HUMANS_FORECAST, HUMANS_FORECAST_MODES, HUMANS_HISTORY, HUMANS_HISTORY_MASK, ROBOT_GOAL,
                       ROBOT_HISTORY, ROBOT_PLAN)

__all__ = ["PlanningPolicy"]


class PlanningPolicy(TensorDictModuleBase):
    """Robot policy ``action = clip((plan[0] - position) / dt, v_pref)`` with ``plan = planner(forecaster(obs))``.

    Reads ``("robot", "history")`` ``[*B, Th, 2]`` (ending at the current position),
    ``("robot", "goal")`` ``[*B, 2]``, ``("robot", "v_pref")`` ``[*B, 1]``, ``("humans", "history")``
    ``[*B, H, Th, 2]`` and ``"episode_step"`` ``[*B, 1]``. Writes ``("humans", "history_mask")``
    ``[*B, H, Th]``, the forecaster's ``("humans", "forecast")`` ``[*B, H, Tf, 2]``, the planner's
    ``("robot", "plan")`` ``[*B, Tf, 2]`` and ``("robot", "action")`` ``[*B, 2]``, so a recorded
    rollout carries the forecasts and plans made at every step. Runs without gradients.

    Args:
        forecaster: writes ``("humans", "forecast")`` from the human histories and mask.
        planner: writes ``("robot", "plan")`` from the histories, goal and forecasts.

    Keyword Args:
        time_step: seconds per env step (CrowdNav: 0.25); turns the first plan step into a velocity.
        refiner: optional ``refiner(plan [*B, Tf, 2], forecast [*B, H, Tf, 2], radii=[*B, H]) -> plan``,
            applied to every plan before its first step is taken (e.g.
            :class:`~gtfp.modules.plan_refiner.PlanRefiner`); ``radii`` are the observed robot + human
            radii (``("robot", "radius")`` ``[*B, 1]`` and ``("humans", "radius")`` ``[*B, H, 1]``, then
            read too). The refined plan is the one written and executed. Where the forecaster writes K
            modes (``("humans", "forecast_modes")``), the plan is refined against all of them, each mode
            one more human of its human's radius.
        presence_key: optional ``[*B, H, Th]`` bool, which humans were present at each history
            step (e.g. :class:`~gtfp.envs.transforms.PresenceHistory` on
            :class:`~gtfp.envs.replay.ReplayEnv`, whose recorded pedestrians come and go); it is
            ANDed into the history mask, and a human absent now pushes nothing in the refiner.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from gtfp.envs import CrowdNavEnv
        >>> from gtfp.envs.transforms import PositionHistory
        >>> from gtfp.modules.forecaster import Forecaster
        >>> from gtfp.modules.planner import Planner
        >>> env = TransformedEnv(CrowdNavEnv(num_envs=3, seed=0), PositionHistory(history=8))
        >>> td = PlanningPolicy(Forecaster(), Planner())(env.reset())
        >>> td["robot", "action"].shape, td["robot", "plan"].shape, td["humans", "history_mask"][0, 0].tolist()
        (torch.Size([3, 2]), torch.Size([3, 8, 2]), [False, False, False, False, False, False, False, True])
        >>> bool((td["robot", "action"].norm(dim=-1) <= 1 + 1e-6).all())
        True
    """

    def __init__(
        self,
        forecaster: TensorDictModuleBase,
        planner: TensorDictModuleBase,
        *,
        time_step: float = 0.25,
        refiner: Callable[..., torch.Tensor] | None = None,
        robot_history_key: NestedKey = ROBOT_HISTORY,
        goal_key: NestedKey = ROBOT_GOAL,
        v_pref_key: NestedKey = ("robot", "v_pref"),
        history_key: NestedKey = HUMANS_HISTORY,
        mask_key: NestedKey = HUMANS_HISTORY_MASK,
        episode_step_key: NestedKey = "episode_step",
        forecast_key: NestedKey = HUMANS_FORECAST,
        plan_key: NestedKey = ROBOT_PLAN,
        action_key: NestedKey = ("robot", "action"),
        robot_radius_key: NestedKey = ("robot", "radius"),
        human_radius_key: NestedKey = ("humans", "radius"),
        presence_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        for name, module in (("forecaster", forecaster), ("planner", planner)):
            if not isinstance(module, TensorDictModuleBase):
                raise TypeError(f"PlanningPolicy: {name} must be a TensorDictModule(Base), got {type(module).__name__}")
        if not time_step > 0:
            raise ValueError(f"PlanningPolicy: time_step must be > 0, got {time_step!r}")
        if refiner is not None and not callable(refiner):
            raise TypeError(f"PlanningPolicy: refiner must be callable(plan, forecast, radii=...), "
                            f"got {type(refiner).__name__}")
        self.forecaster, self.planner, self.time_step = forecaster, planner, float(time_step)
        self.refiner = refiner
        self.forecast_key = forecast_key
        self.robot_history_key, self.v_pref_key, self.history_key = robot_history_key, v_pref_key, history_key
        self.mask_key, self.episode_step_key = mask_key, episode_step_key
        self.plan_key, self.action_key = plan_key, action_key
        self.radius_keys = (robot_radius_key, human_radius_key)
        self.presence_key = presence_key
        self.in_keys = [robot_history_key, goal_key, v_pref_key, history_key, episode_step_key,
                        *(self.radius_keys if refiner is not None else ()),
                        *((presence_key,) if presence_key is not None else ())]
        self.out_keys = [mask_key, forecast_key, plan_key, action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        history = tensordict.get(self.history_key)  # [*B, H, Th, 2]
        window = history.shape[-2]
        steps = tensordict.get(self.episode_step_key)  # [*B, 1]
        observed = torch.arange(window, device=history.device) >= (window - 1 - steps)  # [*B, Th]
        mask = observed.unsqueeze(-2).expand(history.shape[:-1])  # [*B, H, Th]
        presence = None if self.presence_key is None else tensordict.get(self.presence_key)
        tensordict.set(self.mask_key, mask if presence is None else mask & presence)
        with torch.no_grad():
            tensordict = self.planner(self.forecaster(tensordict))
            if self.refiner is not None:
                robot, humans = (tensordict.get(key) for key in self.radius_keys)  # [*B, 1], [*B, H, 1]
                radii = (robot.unsqueeze(-2) + humans).squeeze(-1)  # [*B, H]
                forecast = tensordict.get(self.forecast_key)
                present = None if presence is None else presence[..., -1]  # [*B, H]
                modes = tensordict.get(HUMANS_FORECAST_MODES, None)
                if modes is not None:  # a K-mode forecast: the plan clears every mode, as the planner saw them
                    k = modes.shape[-3]
                    forecast, radii = modes.flatten(-4, -3), radii.repeat_interleave(k, dim=-1)
                    present = None if present is None else present.repeat_interleave(k, dim=-1)
                extra = {} if present is None else {"mask": present.unsqueeze(-1).expand(forecast.shape[:-1])}
                tensordict.set(self.plan_key, self.refiner(tensordict.get(self.plan_key), forecast, radii=radii,
                                                           **extra))
        first = tensordict.get(self.plan_key)[..., 0, :]
        velocity = (first - tensordict.get(self.robot_history_key)[..., -1, :]) / self.time_step
        v_pref = tensordict.get(self.v_pref_key).to(velocity.dtype)
        speed = velocity.norm(dim=-1, keepdim=True)
        clipped = velocity * (v_pref / speed.clamp_min(1e-12))
        tensordict.set(self.action_key, torch.where(speed > v_pref, clipped, velocity))
        return tensordict
