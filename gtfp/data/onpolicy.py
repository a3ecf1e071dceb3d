"""Windows from the planner's own rollouts, labelled by the expert: the data of on-policy (DAgger) rounds.

Offline, the planners only ever see states the expert visited; driving the robot themselves they
drift into states it never reached, and compound their errors there. A round of the on-policy game
rolls the current policy out (:func:`rollout`), samples states it visited (:func:`visited_states`),
and asks the expert what it would do from each (:func:`expert_continuation`): the env restarts
from the exact state (``CrowdNavEnv.reset(states=...)``) and the expert drives for ``horizon``
steps. That continuation is the window's robot future, the DAgger label; its humans' futures come
from the same simulation, and since the humans never see the robot they are the futures the
rollout itself went on to. :func:`relabelled_windows` packs both into windows with exactly the
keys of :func:`~gtfp.data.windows.make_windows`, so losses, trainers and replay buffers
cannot tell them from demonstrations.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from gtfp import keys
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv
from gtfp.envs.outcome import RUNNING
from gtfp.envs.transforms import PositionHistory

__all__ = ["expert_continuation", "relabelled_windows", "rollout", "visited_states"]

_STATE = [("robot", k) for k in ("position", "velocity", "goal", "radius", "v_pref")] + \
         [("humans", k) for k in ("position", "velocity", "goal", "radius", "v_pref", "next_velocity")] + \
         ["episode_step", "dmin", ("robot", "history"), ("humans", "history")]


def rollout(policy: TensorDictModuleBase, config: CrowdNavConfig, *, num_envs: int, seed: int,
            history: int) -> TensorDict:
    """``num_envs`` training cases (sampled from ``seed``; never CrowdNav's val / test cases) driven by
    ``policy`` for one episode's worth of steps through a torchrl ``Collector``, ``[num_envs, T]``.

    The env carries :class:`~gtfp.envs.transforms.PositionHistory` (``history`` positions), and ended
    sub-envs restart on fresh cases, so every row is a stream of whole and partial episodes.
    """
    steps = math.ceil((config.time_limit - 1) / config.time_step) + 1
    env = TransformedEnv(CrowdNavEnv(config, num_envs=num_envs, seed=seed, compile_step=False),
                         PositionHistory(history=history))
    collector = Collector(env, policy, frames_per_batch=num_envs * steps, total_frames=num_envs * steps,
                          auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    return batch


def visited_states(batch: TensorDictBase, count: int, generator: torch.Generator) -> TensorDict:
    """``count`` states ``[M]`` drawn uniformly without replacement from the running steps of a rollout
    ``[N, T]`` (all of them when there are fewer), with the keys an env restarts from and the histories."""
    flat = batch.reshape(-1)
    running = (flat.get("event").squeeze(-1) == RUNNING).nonzero().squeeze(-1)
    pick = running[torch.randperm(running.shape[0], generator=generator)[:count]].sort().values
    return flat[pick].select(*_STATE)


@torch.no_grad()
def expert_continuation(states: TensorDictBase, expert: TensorDictModuleBase, config: CrowdNavConfig,
                        horizon: int) -> TensorDict:
    """The expert's ``horizon``-step continuation from each state of ``states [M]``, ``[M, horizon]``.

    Each row restarts a ``CrowdNavEnv`` at its state and steps the expert (no execution noise: the
    label is what the expert would do). Returns ``("robot", "position")`` and ``("humans",
    "position")`` after each step, ``("robot", "action")`` (the expert's actions) and ``"alive"``,
    True while the continuation's episode has not ended before that step.
    """
    m = states.batch_size[0]
    env = CrowdNavEnv(config, num_envs=m, seed=0, compile_step=False)
    td = env.reset(states=states)
    frames, alive = [], torch.ones(m, dtype=torch.bool)
    for _ in range(horizon):
        td = env.step(expert(td))
        nxt = td["next"]
        frames.append(TensorDict({("robot", "position"): nxt["robot", "position"],
                                  ("humans", "position"): nxt["humans", "position"],
                                  ("robot", "action"): td["robot", "action"], "alive": alive.clone()}, [m]))
        alive = alive & (nxt["event"].squeeze(-1) == RUNNING)
        td = nxt
    return torch.stack(frames, dim=1)


def relabelled_windows(states: TensorDictBase, continuation: TensorDictBase, *, episode: int) -> TensorDict:
    """Windows ``[M]`` of visited ``states`` with the expert's ``continuation`` as the robot's future.

    The keys and conventions are :func:`~gtfp.data.windows.make_windows`': a future step past
    the continuation's episode end holds the last position and is masked (robot and humans alike);
    history steps before the episode's start repeat its first position and are masked. ``episode``
    tags the windows' ``"episode"`` entry (e.g. ``-round``), apart from the demonstrations' ids.
    """
    m, horizon = continuation.batch_size
    alive = continuation.get("alive")  # [M, Tf]: step j is real when the episode was running before it
    last = alive.sum(-1).clamp_min(1) - 1
    hold = torch.minimum(torch.arange(horizon).expand(m, horizon), last.unsqueeze(-1))
    robot = continuation.get(("robot", "position")).gather(1, hold.unsqueeze(-1).expand(m, horizon, 2))
    humans = continuation.get(("humans", "position"))  # [M, Tf, H, 2]
    humans = humans.gather(1, hold[..., None, None].expand_as(humans)).transpose(1, 2)
    h, window = humans.shape[1], states.get(("robot", "history")).shape[-2]
    step = states.get("episode_step").squeeze(-1)
    history_mask = torch.arange(window) >= (window - 1 - step.unsqueeze(-1))  # as PlanningPolicy marks it
    return TensorDict({
        keys.ROBOT_HISTORY: states.get(("robot", "history")),
        keys.ROBOT_FUTURE: robot,
        keys.ROBOT_FUTURE_MASK: alive,
        keys.ROBOT_GOAL: states.get(("robot", "goal")),
        ("robot", "velocity"): states.get(("robot", "velocity")),
        ("robot", "expert_action"): continuation.get(("robot", "action"))[:, 0],
        keys.HUMANS_HISTORY: states.get(("humans", "history")),
        keys.HUMANS_HISTORY_MASK: history_mask.unsqueeze(1).expand(m, h, window).clone(),
        keys.HUMANS_FUTURE: humans,
        keys.HUMANS_FUTURE_MASK: alive.unsqueeze(1).expand(m, h, horizon).clone(),
        ("humans", "velocity"): states.get(("humans", "velocity")),
        "episode": torch.full((m,), episode, dtype=torch.int64),
        "t": step,
        "event": torch.full((m,), RUNNING, dtype=torch.int64),
    }, batch_size=[m])
