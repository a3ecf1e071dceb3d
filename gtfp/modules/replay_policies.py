"""Robot policies for :class:`~gtfp.envs.replay.ReplayEnv`: the recorded pedestrian, the straight line, planners.

The replay env's humans come and go and its goal is a whole recorded track away, so the planners
of the ETH-UCY windows meet it through :class:`WindowPlanningPolicy`, which feeds them what the
windows held: the nearest humans, with their presence masks, and a goal one horizon ahead. Every
policy reads the env's observation keys (those of :class:`~gtfp.envs.transforms.PositionHistory`
and :class:`~gtfp.envs.transforms.PresenceHistory` too, where named) and writes
``("robot", "action")`` ``[*B, 2]``.
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gtfp.keys import HUMANS_FORECAST, HUMANS_FORECAST_LOG_PROB, HUMANS_FORECAST_MODES, ROBOT_HISTORY, ROBOT_PLAN
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.robot_policies import ORCARobotPolicy

__all__ = ["EPISODE", "ORCAAmongRecorded", "RecordedPedestrian", "StraightPlanner", "StraightToGoal",
           "WindowPlanningPolicy"]

EPISODE = "episode"
"""``[*B]`` int64: each row's index into the episodes a policy was built on (what
:func:`gtfp.eval.replay.evaluate_replay` adds to the observation)."""

_ACTION = ("robot", "action")
_POSITION, _GOAL, _V_PREF = ("robot", "position"), ("robot", "goal"), ("robot", "v_pref")


def _step_to(position: torch.Tensor, goal: torch.Tensor, v_pref: torch.Tensor, time_step: float) -> torch.Tensor:
    """``[*B, 2]``: the velocity toward ``goal`` at ``v_pref [*B, 1]`` that stops on it (within one step: onto it)."""
    velocity = (goal - position) / time_step
    speed = velocity.norm(dim=-1, keepdim=True)
    v_pref = v_pref.to(velocity.dtype)
    return torch.where(speed > v_pref, velocity * (v_pref / speed.clamp_min(1e-12)), velocity)


class RecordedPedestrian(TensorDictModuleBase):
    """The recorded pedestrian: at step ``k`` of episode ``e``, ``(path[e, k + 1] - path[e, k]) / dt``.

    Reads :data:`EPISODE` ``[*B]`` and ``"episode_step"`` ``[*B, 1]``; the path is the episodes'
    ``("robot", "path")`` ``[E, T, 2]`` (:func:`~gtfp.data.replay_tracks.replay_episodes`: the goal
    repeated after the track, so it then stands still). It walks its own speed, up to 1.5 m/s and
    beyond ``v_pref``: run it with ``ReplayConfig(clip_action=False)``, or it is no longer the recording.

    Example:
        >>> path = torch.tensor([[[0.0, 0.0], [0.4, 0.0], [0.4, 0.0]]])
        >>> td = TensorDict({"episode": torch.tensor([0]), "episode_step": torch.tensor([[0]])}, [1])
        >>> RecordedPedestrian(path, time_step=0.4)(td)["robot", "action"].tolist()
        [[1.0, 0.0]]
    """

    def __init__(self, path: torch.Tensor, *, time_step: float = 0.4):
        super().__init__()
        if path.dim() != 3 or path.shape[-1] != 2 or path.shape[1] < 2:
            raise ValueError(f"RecordedPedestrian: path must be [E, T >= 2, 2], got {list(path.shape)}")
        self.register_buffer("velocity", (path[:, 1:] - path[:, :-1]) / time_step, persistent=False)  # [E, T-1, 2]
        self.in_keys, self.out_keys = [EPISODE, "episode_step"], [_ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        episode = tensordict.get(EPISODE)
        step = tensordict.get("episode_step").squeeze(-1).clamp_max(self.velocity.shape[1] - 1)
        tensordict.set(_ACTION, self.velocity[episode, step])
        return tensordict


class StraightToGoal(TensorDictModuleBase):
    """Straight at the goal at ``v_pref``, stopping on it: ``clip((goal - position) / dt, v_pref)``.

    Unlike :class:`~gtfp.modules.robot_policies.LinearRobotPolicy` (always ``v_pref``), its last
    step lands on the goal, which a replay episode's success test (within 0.1 m) needs.

    Example:
        >>> td = TensorDict({"robot": {"position": torch.zeros(2, 2), "goal": torch.tensor([[0.0, 4.0], [0.2, 0.0]]),
        ...                            "v_pref": torch.ones(2, 1)}}, [2])
        >>> StraightToGoal(time_step=0.4)(td)["robot", "action"].tolist()
        [[0.0, 1.0], [0.5, 0.0]]
    """

    def __init__(self, *, time_step: float = 0.4):
        super().__init__()
        self.time_step = float(time_step)
        self.in_keys, self.out_keys = [_POSITION, _GOAL, _V_PREF], [_ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(_ACTION, _step_to(*(tensordict.get(k) for k in self.in_keys), self.time_step))
        return tensordict


class StraightPlanner(TensorDictModuleBase):
    """The plan ``[*B, Tf, 2]`` of :class:`StraightToGoal`: ``Tf`` steps at ``v_pref`` toward the goal, stopping on it.

    Reads ``("robot", "history")`` ``[*B, Th, 2]`` (its last entry is the robot now), ``("robot", "goal")``
    and ``("robot", "v_pref")``; a planner for :class:`~gtfp.modules.plan_policy.PlanningPolicy`
    whose forecasts only its refiner reads (the constant-velocity + refiner baseline).

    Example:
        >>> td = TensorDict({"robot": {"history": torch.zeros(1, 8, 2), "goal": torch.tensor([[1.0, 0.0]]),
        ...                            "v_pref": torch.ones(1, 1)}}, [1])
        >>> StraightPlanner(horizon=4, time_step=0.4)(td)["robot", "plan"][0, :, 0].tolist()
        [0.4000000059604645, 0.800000011920929, 1.0, 1.0]
    """

    def __init__(self, *, horizon: int = 12, time_step: float = 0.4):
        super().__init__()
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"StraightPlanner: horizon must be an int >= 1, got {horizon!r}")
        self.horizon, self.time_step = horizon, float(time_step)
        self.in_keys, self.out_keys = [ROBOT_HISTORY, _GOAL, _V_PREF], [ROBOT_PLAN]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        now = tensordict.get(ROBOT_HISTORY)[..., -1, :]
        to_goal = tensordict.get(_GOAL) - now
        distance = to_goal.norm(dim=-1, keepdim=True)  # [*B, 1]
        ahead = torch.arange(1, self.horizon + 1, dtype=now.dtype, device=now.device) * self.time_step
        along = torch.minimum(tensordict.get(_V_PREF).to(now.dtype) * ahead, distance)  # [*B, Tf]
        unit = to_goal / distance.clamp_min(1e-12)
        tensordict.set(ROBOT_PLAN, now.unsqueeze(-2) + along.unsqueeze(-1) * unit.unsqueeze(-2))
        return tensordict


class WindowPlanningPolicy(TensorDictModuleBase):
    """A :class:`~gtfp.modules.plan_policy.PlanningPolicy` fed as the ETH-UCY windows were, on the replay env.

    * humans: the ``max_humans`` present now nearest the robot (the test windows' ``max_neighbors``,
      nearest first), with their :class:`~gtfp.envs.transforms.PresenceHistory` windows ANDed into
      the history mask, so a pedestrian who appears or leaves is never read at
      :data:`~gtfp.envs.replay.ABSENT_POSITION`; fewer present fill the rest with absent ones.
    * goal: with ``goal_steps``, the point ``goal_steps`` steps ahead at ``v_pref`` on the straight
      line to the episode's goal (through it when nearer). A window's goal is where its pedestrian
      is 12 steps (4.8 s) later, so the Trajectron planner heads for a goal a horizon away at the
      speed that reaches it; given the episode's goal it would plan far beyond its training range,
      and near the goal each replan would slow it to ``distance / 4.8 s``, never arriving.
    * arrival: once the goal is within one step at ``v_pref`` the robot steps onto it, as
      :class:`StraightToGoal` does (the planners stop short of, or pass, a goal 0.1 m wide).

    Reads ``("robot", "history" | "position" | "goal" | "v_pref" | "radius")``, ``("humans", "history"
    | "presence" | "radius")`` (``[*B, H, Th, 2]``, ``[*B, H, Th]``, ``[*B, H, 1]``) and
    ``"episode_step"``; writes ``("robot", "plan")`` ``[*B, Tf, 2]``, ``("robot", "action")`` and
    ``("humans", "forecast")`` ``[*B, H, Tf, 2]`` in the env's human order, NaN for the humans not among
    the ``max_humans`` it forecast (what a GIF of the episode draws); a K-mode forecaster's modes and their
    log probabilities (``[*B, H, K, Tf, 2]``, ``[*B, H, K]``) the same way.

    Args:
        forecaster, planner, time_step, refiner: the :class:`~gtfp.modules.plan_policy.PlanningPolicy`'s.
        max_humans: humans the policy sees.
        goal_steps: the goal's distance in steps at ``v_pref`` (the planner's horizon); None: the
            episode's goal itself (a planner that stops on it, :class:`StraightPlanner`).
    """

    def __init__(self, forecaster: TensorDictModuleBase, planner: TensorDictModuleBase, *, time_step: float = 0.4,
                 refiner: Callable[..., torch.Tensor] | None = None, max_humans: int = 16,
                 goal_steps: int | None = None):
        super().__init__()
        for name, value, low in (("max_humans", max_humans, 1), ("goal_steps", goal_steps, 1)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
                raise ValueError(f"WindowPlanningPolicy: {name} must be an int >= {low}, got {value!r}")
        self.policy = PlanningPolicy(forecaster, planner, time_step=time_step, refiner=refiner,
                                     presence_key=("humans", "presence"))
        self.time_step, self.max_humans, self.goal_steps = float(time_step), max_humans, goal_steps
        robot = [("robot", k) for k in ("history", "position", "goal", "v_pref", "radius")]
        self.in_keys = [*robot, *(("humans", k) for k in ("history", "presence", "radius")), "episode_step"]
        self.out_keys = [ROBOT_PLAN, _ACTION, HUMANS_FORECAST]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        position, goal, v_pref = (tensordict.get(k) for k in (_POSITION, _GOAL, _V_PREF))
        history, presence = tensordict.get(("humans", "history")), tensordict.get(("humans", "presence"))
        radius = tensordict.get(("humans", "radius"))
        k = min(self.max_humans, history.shape[-3])
        distance = torch.linalg.vector_norm(history[..., -1, :] - position.unsqueeze(-2), dim=-1)  # [*B, H]
        nearest = torch.where(presence[..., -1], distance, torch.inf).topk(k, dim=-1, largest=False).indices
        window = history.gather(-3, nearest[..., None, None].expand(*nearest.shape, *history.shape[-2:]))
        to_goal = goal - position
        reach = to_goal.norm(dim=-1, keepdim=True)
        window_goal = goal if self.goal_steps is None else position + to_goal / reach.clamp_min(1e-12) * (
            v_pref.to(goal.dtype) * self.goal_steps * self.time_step)
        batch = tensordict.batch_size
        inner = TensorDict({
            "robot": {"history": tensordict.get(ROBOT_HISTORY), "goal": window_goal, "v_pref": v_pref,
                      "radius": tensordict.get(("robot", "radius"))},
            "humans": TensorDict({"history": window,
                                  "presence": presence.gather(-2, nearest[..., None].expand(*nearest.shape,
                                                                                            presence.shape[-1])),
                                  "radius": radius.gather(-2, nearest[..., None])}, [*batch, k]),
            "episode_step": tensordict.get("episode_step")}, batch)
        inner = self.policy(inner)
        arrive = reach <= v_pref.to(reach.dtype) * self.time_step
        action = torch.where(arrive, to_goal / self.time_step, inner.get(_ACTION))
        forecast = inner.get(HUMANS_FORECAST)  # [*B, k, Tf, 2]; an absent one's (fewer than k present) is NaN
        forecast = torch.where(inner.get(("humans", "presence"))[..., -1, None, None], forecast, torch.nan)
        every = forecast.new_full((*history.shape[:-2], *forecast.shape[-2:]), torch.nan)
        every.scatter_(-3, nearest[..., None, None].expand(forecast.shape), forecast)
        tensordict.set(ROBOT_PLAN, inner.get(ROBOT_PLAN))
        tensordict.set(_ACTION, action)
        tensordict.set(HUMANS_FORECAST, every)
        modes = inner.get(HUMANS_FORECAST_MODES, None)  # [*B, k, K, Tf, 2] from a K-mode forecaster
        if modes is not None:
            shown = inner.get(("humans", "presence"))[..., -1]  # [*B, k]
            for key, value in ((HUMANS_FORECAST_MODES, modes), (HUMANS_FORECAST_LOG_PROB, inner.get(HUMANS_FORECAST_LOG_PROB))):
                value = torch.where(shown.reshape(*shown.shape, *(1,) * (value.dim() - shown.dim())), value, torch.nan)
                full = value.new_full((*history.shape[:-2], *value.shape[nearest.dim():]), torch.nan)
                index = nearest.reshape(*nearest.shape, *(1,) * (value.dim() - nearest.dim())).expand(value.shape)
                tensordict.set(key, full.scatter_(nearest.dim() - 1, index, value))
        return tensordict


class ORCAAmongRecorded(TensorDictModuleBase):
    """CrowdNav's ORCA robot (:class:`~gtfp.modules.robot_policies.ORCARobotPolicy`) among recorded pedestrians.

    ORCA reads each human's ``v_pref``, which a recording has none of; in the robot's RVO2 step it is
    only a human's own speed limit, and the humans' new velocities are not what the robot takes, so
    the robot's ``v_pref`` stands in for it. Absent humans sit at
    :data:`~gtfp.envs.replay.ABSENT_POSITION`, beyond ORCA's 10 m ``neighbor_dist``, so it ignores
    them. ORCA assumes the humans take half of every avoidance; the recorded ones take none.

    Args:
        safety_space, time_step: the ORCA robot's (``time_step`` the env's, 0.4 s).
    """

    def __init__(self, safety_space: float = 0.0, *, time_step: float = 0.4):
        super().__init__()
        self.orca = ORCARobotPolicy(safety_space, time_step=time_step)
        self.in_keys = [k for k in self.orca.in_keys if k != ("humans", "v_pref")]
        self.out_keys = [_ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        radius = tensordict.get(("humans", "radius"))  # [*B, H, 1]
        v_pref = tensordict.get(_V_PREF).unsqueeze(-2).expand(radius.shape)
        inner = tensordict.select(*self.in_keys)
        inner.set(("humans", "v_pref"), v_pref)
        tensordict.set(_ACTION, self.orca(inner).get(_ACTION))
        return tensordict
