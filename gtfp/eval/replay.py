"""Closed-loop evaluation among replayed ETH-UCY pedestrians (:class:`~gtfp.envs.replay.ReplayEnv`), with metrics
measured against the recorded pedestrian the robot replaces.

Every episode runs at once, as :func:`~gtfp.eval.closed_loop.evaluate_cases`: one env row per
episode, stepped until all have ended (at most the largest budget); the policy only sees the rows
still running. An episode's reference is its recorded pedestrian under the same success rule: the
first step of the recorded track ending within the robot radius of the goal, and the track's length
up to it, so the recorded pedestrian replayed as the robot has time and path ratios of exactly 1
whenever it succeeds.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, Transform, TransformedEnv
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from gtfp._compile import compiling
from gtfp.envs.outcome import COLLISION, RUNNING, SUCCESS, TIMEOUT
from gtfp.envs.replay import ReplayConfig, ReplayEnv
from gtfp.envs.transforms import PositionHistory, PresenceHistory
from gtfp.keys import HUMANS_FORECAST, HUMANS_FORECAST_LOG_PROB, HUMANS_FORECAST_MODES, ROBOT_PLAN
from gtfp.modules.constant_velocity import ConstantVelocityForecaster
from gtfp.modules.replay_policies import (EPISODE, ORCAAmongRecorded, RecordedPedestrian, StraightPlanner,
                                          StraightToGoal, WindowPlanningPolicy)

__all__ = ["RECORDED", "ReplayMetrics", "evaluate_replay", "reference", "replay_baselines", "replay_metrics",
           "replay_planners", "replay_transform"]

_ACTION = ("robot", "action")


@dataclasses.dataclass(frozen=True)
class ReplayMetrics:
    """Closed-loop metrics over ``episodes`` replay episodes.

    Attributes:
        success_rate, collision_rate, timeout_rate: fractions of episodes by how they ended.
        time_to_goal: mean time (s) of the successful episodes (NaN when none succeeded).
        time_ratio: mean over the successful episodes of their steps over the reference's (:func:`reference`).
        path_length: mean robot path length (m) of the successful episodes.
        path_ratio: mean over the successful episodes of their path length over the reference's.
        min_clearance: mean over the episodes of each one's smallest clearance (m, centre distance minus
            both radii, negative in a collision) to anyone present; episodes that never met anyone are
            left out (NaN when all are).
        discomfort_frac: the fraction of all steps taken, pooled over the episodes, whose clearance fell
            below ``discomfort_dist`` (0.2 m) at some time during the step (a collision step included).
        jerk: mean robot jerk (m/s^3) per step, pooled, as :class:`~gtfp.eval.closed_loop.CrowdNavMetrics`
            defines it: ``|p_{t+3} - 3 p_{t+2} + 3 p_{t+1} - p_t| / dt^3`` from the reset on.
        episodes: number of episodes.
    """

    success_rate: float
    collision_rate: float
    timeout_rate: float
    time_to_goal: float
    time_ratio: float
    path_length: float
    path_ratio: float
    min_clearance: float
    discomfort_frac: float
    jerk: float
    episodes: int

    def to_json(self) -> dict[str, Any]:
        """The metrics as JSON-ready values (NaN becomes ``None``)."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in dataclasses.asdict(self).items()}

    def summary(self) -> str:
        """One log line."""
        return (f"success {self.success_rate:.3f}, collision {self.collision_rate:.3f}, timeout {self.timeout_rate:.3f}, "
                f"time to goal {self.time_to_goal:.2f} s (x{self.time_ratio:.2f} recorded), path {self.path_length:.2f} m "
                f"(x{self.path_ratio:.2f}), min clearance {self.min_clearance:.2f} m, discomfort "
                f"{self.discomfort_frac:.3f}, jerk {self.jerk:.2f} m/s^3, {self.episodes} episodes")


def reference(episodes: TensorDictBase, robot_radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(steps [E] int64, path length [E] float64)`` of each episode's recorded pedestrian to its first position
    within ``robot_radius`` of the goal (strictly, the env's success test) at a step ``>= 1``.

    Reads ``("robot", "path" | "path_mask" | "goal")``; the track's last position is the goal, so there is one.
    """
    path = episodes.get(("robot", "path")).double()  # [E, T, 2]
    goal = episodes.get(("robot", "goal")).double()
    arrived = (torch.linalg.vector_norm(path - goal.unsqueeze(-2), dim=-1) < robot_radius)
    arrived &= episodes.get(("robot", "path_mask"))
    arrived[:, 0] = False
    steps = arrived.to(torch.int64).argmax(-1)  # [E], the first True
    walked = torch.linalg.vector_norm(path[:, 1:] - path[:, :-1], dim=-1)  # [E, T - 1]
    before = torch.arange(walked.shape[1]) < steps.unsqueeze(-1)
    return steps, torch.where(before, walked, 0.0).sum(-1)


def replay_metrics(outcomes: TensorDictBase, time_step: float) -> ReplayMetrics:
    """:class:`ReplayMetrics` of per-episode ``outcomes [E]`` (:func:`evaluate_replay`'s)."""
    event, steps = outcomes["event"], outcomes["steps"]
    n = event.shape[0]
    if n == 0:
        raise ValueError("replay_metrics: no episodes")
    if bool((event == RUNNING).any()):
        raise ValueError(f"replay_metrics: {int((event == RUNNING).sum())} episodes did not end")
    success = event == SUCCESS

    def over_successes(x: torch.Tensor) -> float:
        return x[success].double().mean().item() if bool(success.any()) else math.nan

    met = outcomes["min_clearance"].isfinite()
    jerk_steps = outcomes["jerk_steps"].sum().item()
    return ReplayMetrics(
        success_rate=success.double().mean().item(),
        collision_rate=(event == COLLISION).double().mean().item(),
        timeout_rate=(event == TIMEOUT).double().mean().item(),
        time_to_goal=over_successes(steps.double() * time_step),
        time_ratio=over_successes(steps.double() / outcomes["reference_steps"]),
        path_length=over_successes(outcomes["path_length"]),
        path_ratio=over_successes(outcomes["path_length"] / outcomes["reference_length"]),
        min_clearance=outcomes["min_clearance"][met].double().mean().item() if bool(met.any()) else math.nan,
        discomfort_frac=outcomes["discomfort_steps"].sum().item() / steps.sum().item(),
        jerk=outcomes["jerk_sum"].sum().item() / jerk_steps if jerk_steps else math.nan,
        episodes=n,
    )


def replay_transform(history: int = 8) -> Transform:
    """The observations a planning policy reads: :class:`~gtfp.envs.transforms.PositionHistory` and
    :class:`~gtfp.envs.transforms.PresenceHistory` windows of ``history`` steps."""
    return Compose(PositionHistory(history=history), PresenceHistory(history=history))


def evaluate_replay(policy: TensorDictModuleBase, episodes: TensorDictBase, *, config: ReplayConfig | None = None,
                    transform: Transform | None = None, dtype: torch.dtype = torch.float32,
                    progress: str | None = None, record: bool = False):
    """Run ``policy`` once on each episode of ``episodes [E]`` (:func:`~gtfp.data.replay_tracks.replay_episodes`).

    Args:
        policy: reads the env's observation keys (plus ``transform``'s and :data:`~gtfp.modules.replay_policies.EPISODE`,
            each row's index in ``episodes``) of the running episodes ``[n <= E]`` and writes ``("robot", "action")``.
        config: the env's (:class:`~gtfp.envs.replay.ReplayConfig` defaults when None).
        transform: applied to the env (e.g. :func:`replay_transform` for a planner).
        dtype: the env's float dtype.
        progress: a tqdm bar of this label over the steps (None: silent).
        record: also return the rollout ``[E, T]`` (:data:`RECORDED` keys of every step and of its ``"next"``
            state, with ``("next", "done")``): what :func:`~gtfp.envs.render.render_episode` animates.

    Returns:
        ``(metrics, outcomes [E])``: per episode ``event``, ``steps``, ``path_length`` (m), ``reference_steps`` and
        ``reference_length`` (:func:`reference`), ``min_clearance`` (m, ``inf`` when nobody was met),
        ``discomfort_steps``, ``jerk_sum`` and ``jerk_steps`` (:class:`ReplayMetrics`), the robot's path and jerk
        from its positions in float64. ``encode_events(outcomes["event"])`` pairs two policies on the same episodes.
        With ``record``, ``(metrics, outcomes, rollout)``: the rollout's ``("robot", "plan")`` ``[E, T, Tf, 2]`` and
        ``("humans", "forecast")`` ``[E, T, H, Tf, 2]`` are the policy's (when it writes them), NaN in a row that
        had ended.
    """
    config = ReplayConfig() if config is None else config
    n = episodes.batch_size[0] if episodes.batch_dims == 1 else 0
    if n < 1:
        raise ValueError(f"evaluate_replay: episodes must have batch [E] with E >= 1, got {list(episodes.batch_size)}")
    env = ReplayEnv(episodes, config, dtype=dtype)
    env = TransformedEnv(env, transform) if transform is not None else env
    f64 = dict(dtype=torch.float64, device=env.device)
    count = dict(dtype=torch.int64, device=env.device)
    event, steps = torch.zeros(n, **count), torch.zeros(n, **count)
    discomfort, jerk_steps = torch.zeros(n, **count), torch.zeros(n, **count)
    path_length, jerk_sum = torch.zeros(n, **f64), torch.zeros(n, **f64)
    min_clearance = torch.full((n,), math.inf, **f64)
    dt = config.time_step
    td = env.reset()
    p0 = p1 = p2 = td["robot", "position"].double()  # p_t, p_{t-1}, p_{t-2} [E, 2], the reset position at first
    limit = int(episodes["budget"].max())
    bar = tqdm(total=limit, desc=progress, unit="step", disable=progress is None, leave=False)
    steps_recorded = []
    with torch.no_grad(), bar:
        for t in range(limit):
            running = event == RUNNING
            rows = running.nonzero().squeeze(-1)
            inputs = td[rows]
            inputs.set(EPISODE, rows)
            action = torch.zeros(n, 2, dtype=dtype, device=env.device)
            with compiling(False):  # the rows shrink as episodes end: a compile per batch size would never pay
                out = policy(inputs)
            action[rows] = out.get(_ACTION).to(dtype)
            td.set(_ACTION, action)
            td = env.step(td)
            nxt = td["next"]
            if record:
                steps_recorded.append(_recorded_step(td, out, rows))
            now, clearance = nxt["event"].squeeze(-1), nxt["dmin"].squeeze(-1).double()
            min_clearance = torch.where(running, torch.minimum(min_clearance, clearance), min_clearance)
            discomfort += (running & (clearance < config.discomfort_dist)).to(torch.int64)
            p = nxt["robot", "position"].double()
            path_length += torch.where(running, torch.linalg.vector_norm(p - p0, dim=-1), 0.0)
            sampled = running & (t >= 2)  # p_{t-2} .. p_{t+1} all exist from t = 2 on
            jerk_sum += torch.where(sampled, torch.linalg.vector_norm(p - 3 * p0 + 3 * p1 - p2, dim=-1) / dt**3, 0.0)
            jerk_steps += sampled.to(torch.int64)
            p0, p1, p2 = p, p0, p1
            ended = running & (now != RUNNING)
            event = torch.where(ended, now, event)
            steps = torch.where(ended, nxt["episode_step"].squeeze(-1), steps)
            left = int((event == RUNNING).sum())
            bar.set_postfix(running=left, refresh=False)
            bar.update()
            if left == 0:
                break
            td = step_mdp(td)
    reference_steps, reference_length = reference(episodes, config.robot_radius)
    outcomes = TensorDict({"event": event, "steps": steps, "path_length": path_length,
                           "reference_steps": reference_steps.to(env.device),
                           "reference_length": reference_length.to(env.device), "min_clearance": min_clearance,
                           "discomfort_steps": discomfort, "jerk_sum": jerk_sum, "jerk_steps": jerk_steps},
                          batch_size=[n])
    if record:
        return replay_metrics(outcomes, dt), outcomes, torch.stack(steps_recorded, dim=1)
    return replay_metrics(outcomes, dt), outcomes


RECORDED = (("robot", "position"), ("robot", "goal"), ("robot", "radius"), ("humans", "position"),
            ("humans", "radius"), ("humans", "mask"), "episode_step", "event")
"""The state keys :func:`evaluate_replay` records, of each step and of its ``"next"`` state."""


def _recorded_step(td: TensorDictBase, out: TensorDictBase, rows: torch.Tensor) -> TensorDict:
    """One step of the recorded rollout ``[E]``: :data:`RECORDED` of ``td`` and of its ``"next"`` (with ``done``),
    and the plan / forecasts (a K-mode forecaster's modes too) the policy wrote in ``out`` for the running
    ``rows``, NaN for the others."""
    step = td.select(*RECORDED)
    step.set("next", td.get("next").select(*RECORDED, "done"))
    for key in (ROBOT_PLAN, HUMANS_FORECAST, HUMANS_FORECAST_MODES, HUMANS_FORECAST_LOG_PROB):
        made = out.get(key, None)
        if made is not None:
            full = made.new_full((td.batch_size[0], *made.shape[1:]), torch.nan)
            full[rows] = made
            step.set(key, full)
    return step


def replay_baselines(episodes: TensorDictBase, config: ReplayConfig, *, refiner: Callable | None = None,
                     max_humans: int = 16, horizon: int = 12) -> dict[str, tuple[TensorDictModuleBase, ReplayConfig]]:
    """``{name: (policy, config)}``, the non-learned policies on ``episodes`` under ``config``:

    * ``recorded``: the recorded pedestrian (:class:`~gtfp.modules.replay_policies.RecordedPedestrian`),
      unclipped: the data's own contact rate and the reference of the ratios;
    * ``straight``: straight at the goal at ``v_pref`` (:class:`~gtfp.modules.replay_policies.StraightToGoal`);
    * ``orca``: CrowdNav's ORCA robot (:class:`~gtfp.modules.replay_policies.ORCAAmongRecorded`);
    * ``cv_refined`` (with a ``refiner``): the straight plan refined against constant-velocity forecasts of the
      ``max_humans`` nearest humans (:class:`~gtfp.modules.replay_policies.WindowPlanningPolicy`), the learned
      planners' simplest competitor with the same refiner.
    """
    dt = config.time_step
    policies = {"recorded": (RecordedPedestrian(episodes.get(("robot", "path")), time_step=dt),
                             dataclasses.replace(config, clip_action=False)),
                "straight": (StraightToGoal(time_step=dt), config),
                "orca": (ORCAAmongRecorded(time_step=dt), config)}
    if refiner is not None:
        policies["cv_refined"] = (WindowPlanningPolicy(ConstantVelocityForecaster(horizon),
                                                       StraightPlanner(horizon=horizon, time_step=dt), time_step=dt,
                                                       refiner=refiner, max_humans=max_humans), config)
    return policies


def replay_planners(pairs: Mapping[str, tuple[TensorDictModuleBase, TensorDictModuleBase]], *, time_step: float,
                    horizon: int, refiner: Callable | None = None,
                    max_humans: int = 16) -> dict[str, TensorDictModuleBase]:
    """``{planner: policy}`` of each ``planner: (forecaster, planner)`` pair (e.g. ``TrainedGame.pairs()``) as a
    :class:`~gtfp.modules.replay_policies.WindowPlanningPolicy` with its goal ``horizon`` steps ahead, and with a
    ``refiner`` the same refining its plans, as ``<planner>_refined``."""
    forms = {"": None, **({"_refined": refiner} if refiner is not None else {})}
    return {name + suffix: WindowPlanningPolicy(f, p, time_step=time_step, refiner=r, max_humans=max_humans,
                                                goal_steps=horizon)
            for suffix, r in forms.items() for name, (f, p) in pairs.items()}
