"""Closed-loop CrowdNav evaluation of any robot policy, with CrowdNav's metrics (``Explorer.run_k_episodes``).

Every fixed case runs at once: one :class:`~gtfp.envs.CrowdNavEnv` with a sub-env per episode,
stepped until all episodes have ended (at most 97 steps with CrowdNav's time limit). Ended
sub-envs keep being stepped with the others but no longer count.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Hashable, Mapping
from typing import Any

import torch
from tqdm.auto import tqdm
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Transform, TransformedEnv
from torchrl.envs.utils import step_mdp

from gtfp._compile import compiling
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv
from gtfp.envs.outcome import COLLISION, RUNNING, SUCCESS, TIMEOUT
from gtfp.envs.scenarios import STRESS_SCENARIOS, scenario_cases, scenario_config
from gtfp.envs.cases import crowdnav_cases
from gtfp.threads import torch_threads

__all__ = ["CrowdNavMetrics", "crowdnav_metrics", "evaluate_cases", "evaluate_policies", "evaluate_policy",
           "evaluate_scenario", "max_episode_steps", "policy_evaluator", "scenario_setup"]


@dataclasses.dataclass(frozen=True)
class CrowdNavMetrics:
    """CrowdNav's test metrics over ``episodes`` episodes.

    Attributes:
        success_rate, collision_rate, timeout_rate: fractions of episodes by how they ended.
        nav_time: mean time (s) of the successful episodes (``time_limit`` when there are none).
        discomfort_freq: "frequency of being in danger": non-terminal steps with clearance below
            ``discomfort_dist`` over the total episode time in steps (a timeout counts ``time_limit``).
        min_dist: mean clearance over those danger steps (NaN when there are none).
        reward: mean total discounted reward ``sum_t gamma^(t dt v_pref) r_t``.
        path_length: mean robot path length (m) of the successful episodes, ``sum_t |p_{t+1} - p_t|``
            over every step up to the final one (NaN when none succeeded).
        jerk: mean robot jerk (m/s^3) per step, pooled over all episodes' samples (NaN when there are
            none): ``|p_{t+3} - 3 p_{t+2} + 3 p_{t+1} - p_t| / dt^3``, the third difference of the
            positions every ``time_step`` from the reset position on (the second difference of the step
            velocities ``(p_{t+1} - p_t) / dt`` over ``dt^2``); an episode of ``T`` steps gives ``T - 2``
            samples, none when ``T < 3``.
        episodes: number of episodes.

    ``path_length`` and ``jerk`` are the efficiency and smoothness metrics of the social-navigation
    guidelines (SocNavBench; Francis et al. 2023): a planner that is safe by being timid (detours,
    stop-and-go) keeps its success and collision rates but shows up in these two.
    """

    success_rate: float
    collision_rate: float
    timeout_rate: float
    nav_time: float
    discomfort_freq: float
    min_dist: float
    reward: float
    path_length: float
    jerk: float
    episodes: int

    def to_json(self) -> dict[str, Any]:
        """The metrics as JSON-ready values (NaN becomes ``None``)."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in dataclasses.asdict(self).items()}

    def summary(self, split: str = "TEST") -> str:
        """CrowdNav's two log lines."""
        return (f"{split} has success rate: {self.success_rate:.2f}, collision rate: {self.collision_rate:.2f}, "
                f"timeout rate: {self.timeout_rate:.2f}, nav time: {self.nav_time:.2f}, "
                f"total reward: {self.reward:.4f}\n"
                f"Frequency of being in danger: {self.discomfort_freq:.2f} and average min separate distance "
                f"in danger: {self.min_dist:.2f}")


def max_episode_steps(config: CrowdNavConfig) -> int:
    """Steps after which every episode has ended: the timeout fires at ``t >= time_limit - 1``."""
    return math.ceil((config.time_limit - 1) / config.time_step - 1e-9) + 1


def crowdnav_metrics(outcomes: TensorDictBase, config: CrowdNavConfig) -> CrowdNavMetrics:
    """CrowdNav's metrics from per-episode outcomes ``[E]``: ``event``, ``steps``, ``reward``
    (discounted return), ``danger_steps`` and ``danger_dist`` (sum of clearances over danger steps),
    ``path_length`` (m), ``jerk_sum`` (sum of the per-step jerks, m/s^3) and ``jerk_steps`` (their count)."""
    event, steps = outcomes["event"], outcomes["steps"]
    n = event.shape[0]
    if n == 0:
        raise ValueError("crowdnav_metrics: no episodes")
    if bool((event == RUNNING).any()):
        raise ValueError(f"crowdnav_metrics: {int((event == RUNNING).sum())} episodes did not end")
    success = event == SUCCESS
    time = torch.where(event == TIMEOUT, config.time_limit / config.time_step, steps.double())
    danger = outcomes["danger_steps"].sum().item()
    jerk_steps = outcomes["jerk_steps"].sum().item()
    return CrowdNavMetrics(
        success_rate=success.double().mean().item(),
        collision_rate=(event == COLLISION).double().mean().item(),
        timeout_rate=(event == TIMEOUT).double().mean().item(),
        nav_time=(steps[success].double().mean().item() * config.time_step) if bool(success.any()) else config.time_limit,
        discomfort_freq=danger / time.sum().item(),
        min_dist=outcomes["danger_dist"].sum().item() / danger if danger else float("nan"),
        reward=outcomes["reward"].double().mean().item(),
        path_length=outcomes["path_length"][success].double().mean().item() if bool(success.any()) else float("nan"),
        jerk=outcomes["jerk_sum"].double().sum().item() / jerk_steps if jerk_steps else float("nan"),
        episodes=n,
    )


def evaluate_cases(policy: TensorDictModuleBase, cases: TensorDictBase, *, config: CrowdNavConfig | None = None,
                   gamma: float = 0.9, transform: Transform | None = None, dtype: torch.dtype = torch.float32,
                   device: Any = "cpu", record: bool = False, compile_step: bool | str = "auto",
                   progress: str | None = None,
                   policy_threads: int | None = None) -> tuple[CrowdNavMetrics, TensorDict, TensorDict | None]:
    """Run ``policy`` once on each case of ``cases [E]`` (e.g. :func:`~gtfp.envs.crowdnav_cases`), all at once.

    Args:
        policy: any module reading the env's observation keys (plus those ``transform`` adds) and
            writing ``("robot", "action")``.
        cases: the cases, one per episode; cases with a ``"script"`` (the stress scenarios of
            :mod:`gtfp.envs.scenarios`) run in a scripted env.
        config: the env config (CrowdNav's defaults when None).
        gamma: discount per second of the reported total reward (CrowdNav: 0.9).
        transform: applied to the env (e.g. :class:`~gtfp.envs.transforms.PositionHistory` for a
            planner that reads histories).
        record: also return the stacked rollout ``[E, T]`` (for rendering).
        compile_step: the env's ``compile_step``, which the policy follows too (the ORCA robot's hot
            path compiles with it): ``"auto"`` (the default) stays eager until the env has spent
            :data:`~gtfp.envs.crowd_nav.AUTO_COMPILE_AFTER_S` in eager steps, so a short evaluation
            never pays a compile (cold, 35 s or more) and a long one does; compiled and eager
            results are bit-equal.
        progress: a tqdm bar of this label over the steps, with the episodes still running (None: silent).
        policy_threads: torch's threads for each call of the policy, its networks' passes over every case at
            once (None: the caller's); the env's steps and the metrics' sums stay on the caller's.

    Returns:
        ``(metrics, outcomes [E], rollout or None)``; the outcomes are :func:`crowdnav_metrics`'s, with
        the robot's path and jerk taken from its positions in float64.
    """
    return evaluate_policies({"policy": policy}, cases, config=config, gamma=gamma, transform=transform, dtype=dtype,
                             device=device, record=record, compile_step=compile_step, progress=progress,
                             policy_threads=policy_threads)["policy"]


def evaluate_policies(policies: Mapping[Hashable, TensorDictModuleBase], cases: TensorDictBase, *,
                      config: CrowdNavConfig | None = None, gamma: float = 0.9, transform: Transform | None = None,
                      dtype: torch.dtype = torch.float32, device: Any = "cpu", record: bool = False,
                      compile_step: bool | str = "auto", progress: str | None = None,
                      policy_threads: int | None = None) -> dict[Hashable, tuple[CrowdNavMetrics, TensorDict, TensorDict | None]]:
    """:func:`evaluate_cases` of every policy on the same ``cases [E]``, in one env of ``P * E`` sub-envs.

    A step is one env step for all the policies (on few cases, an eager step costs about as much for 16 rows as
    for 100: per-op overhead) and one call of each policy on its own ``E`` rows, the rows it would see alone, so
    every policy's results equal its :func:`evaluate_cases` ones, number for number (tested). A policy whose
    episodes have all ended is no longer called: its rows are stepped with its last outputs, and count no more.
    The policies must write the same keys (``("robot", "action")`` and, e.g., a planner's plans and forecasts).

    Returns ``{name: (metrics, outcomes [E], rollout [E, T] or None)}``, in the order of ``policies``.

    Example:
        >>> from gtfp.envs import crowdnav_cases
        >>> from gtfp.modules import ORCARobotPolicy
        >>> cases = crowdnav_cases("circle_crossing", "test", 4)
        >>> both = evaluate_policies({"orca": ORCARobotPolicy(), "wide": ORCARobotPolicy(safety_space=0.15)}, cases)
        >>> both["wide"][0] == evaluate_cases(ORCARobotPolicy(safety_space=0.15), cases)[0]
        True
    """
    config = CrowdNavConfig() if config is None else config
    e = cases.batch_size[0] if cases.batch_dims == 1 else None
    if e is None or e < 1:
        raise ValueError(f"evaluate_cases: cases must have batch [E] with E >= 1, got {list(cases.batch_size)}")
    if not policies:
        raise ValueError("evaluate_policies: no policies")
    names, n = list(policies), len(policies) * e
    rows = [slice(i * e, (i + 1) * e) for i in range(len(names))]
    scripted = "script" in cases.keys()
    env = CrowdNavEnv(config, num_envs=n, device=device, seed=0, dtype=dtype, compile_step=compile_step, scripted=scripted)
    base = env
    env = TransformedEnv(env, transform) if transform is not None else env
    f64 = dict(dtype=torch.float64, device=env.device)
    event = torch.zeros(n, dtype=torch.int64, device=env.device)
    steps = torch.zeros(n, dtype=torch.int64, device=env.device)
    total = torch.zeros(n, **f64)
    danger_steps = torch.zeros(n, dtype=torch.int64, device=env.device)
    danger_dist = torch.zeros(n, **f64)
    path_length = torch.zeros(n, **f64)
    jerk_sum = torch.zeros(n, **f64)
    jerk_steps = torch.zeros(n, dtype=torch.int64, device=env.device)
    frames = []
    cases = cases.to(env.device)
    td = env.reset(cases=torch.cat([cases] * len(names)) if len(names) > 1 else cases)
    p0 = p1 = p2 = td["robot", "position"].double()  # p_t, p_{t-1}, p_{t-2} [E, 2], the reset position at first
    discount = torch.pow(torch.tensor(gamma, **f64), config.time_step * td["robot", "v_pref"].squeeze(-1).double())
    bar = tqdm(total=max_episode_steps(config), desc=progress, unit="step", disable=progress is None, leave=False)
    last: list[TensorDictBase | None] = [None] * len(names)
    with torch.no_grad(), bar:
        for t in range(max_episode_steps(config)):
            with compiling(base.compiled):  # the policies compile when the env does
                with torch_threads(policy_threads):
                    td = _act(policies, names, rows, td, event, last)
                td = env.step(td)
            nxt = td["next"]
            running = event == RUNNING
            now = nxt["event"].squeeze(-1)
            total += torch.where(running, discount**t * nxt["reward"].squeeze(-1).double(), 0.0)
            dmin = nxt["dmin"].squeeze(-1)
            danger = running & (now == RUNNING) & (dmin < config.discomfort_dist)
            danger_steps += danger.to(torch.int64)
            danger_dist += torch.where(danger, dmin.double(), 0.0)
            p = nxt["robot", "position"].double()
            path_length += torch.where(running, torch.linalg.vector_norm(p - p0, dim=-1), 0.0)
            sampled = running & (t >= 2)  # p_{t-2} .. p_{t+1} all exist from t = 2 on
            third = torch.linalg.vector_norm(p - 3 * p0 + 3 * p1 - p2, dim=-1) / config.time_step**3
            jerk_sum += torch.where(sampled, third, 0.0)
            jerk_steps += sampled.to(torch.int64)
            p0, p1, p2 = p, p0, p1
            ended = running & (now != RUNNING)
            event = torch.where(ended, now, event)
            steps = torch.where(ended, nxt["episode_step"].squeeze(-1), steps)
            if record:
                frames.append(td.clone())
            running_now = int((event == RUNNING).sum())
            bar.set_postfix(running=running_now, refresh=False)
            bar.update()
            if running_now == 0:
                break
            td = step_mdp(td)
    outcomes = TensorDict({"event": event, "steps": steps, "reward": total, "danger_steps": danger_steps,
                           "danger_dist": danger_dist, "path_length": path_length, "jerk_sum": jerk_sum,
                           "jerk_steps": jerk_steps}, batch_size=[n])
    rollout = torch.stack(frames, dim=1) if record else None
    return {name: (crowdnav_metrics(outcomes[r], config), outcomes[r], None if rollout is None else rollout[r])
            for name, r in zip(names, rows)}


def _act(policies: Mapping[Hashable, TensorDictModuleBase], names: list, rows: list[slice], td: TensorDictBase,
         event: torch.Tensor, last: list) -> TensorDictBase:
    """Each policy's outputs on its rows of ``td``, in row order; a policy with no episode running keeps its
    ``last`` outputs (the env steps those rows, which no longer count) and is not called."""
    if len(names) == 1:
        return policies[names[0]](td)
    outs = []
    for i, (name, r) in enumerate(zip(names, rows)):
        if last[i] is None or bool((event[r] == RUNNING).any()):
            last[i] = policies[name](td[r])
        outs.append(last[i])
    keys = [set(o.keys(include_nested=True, leaves_only=True)) for o in outs]
    if any(k != keys[0] for k in keys):
        odd = next(name for name, k in zip(names, keys) if k != keys[0])
        raise ValueError(f"evaluate_policies: policy {odd!r} writes {sorted(map(str, keys[names.index(odd)] ^ keys[0]))} "
                         f"that {names[0]!r} does not (or the other way round); the policies must write the same keys")
    return torch.cat(outs)


def evaluate_policy(policy: TensorDictModuleBase, *, scenario: str = "circle_crossing", split: str = "test",
                    episodes: int | None = None, robot_visible: bool = False, config: CrowdNavConfig | None = None,
                    **kwargs) -> tuple[CrowdNavMetrics, TensorDict, TensorDict | None]:
    """:func:`evaluate_cases` on CrowdNav's fixed ``split`` cases of ``scenario`` (the first ``episodes``,
    all when None: 500 test, 100 val), with the robot visible to the humans or not."""
    config = dataclasses.replace(config or CrowdNavConfig(), scenario=scenario, robot_visible=robot_visible)
    cases = crowdnav_cases(scenario, split, episodes, config=config)
    return evaluate_cases(policy, cases, config=config, **kwargs)


def policy_evaluator(config: CrowdNavConfig | None = None, **kwargs):
    """``evaluate(policy, split, episodes) -> CrowdNavMetrics`` on the first ``episodes`` of CrowdNav's fixed
    ``split`` cases under ``config`` (its scenario and robot visibility): the check a trainer runs."""
    config = config or CrowdNavConfig()

    def evaluate(policy: TensorDictModuleBase, split: str, episodes: int) -> CrowdNavMetrics:
        return evaluate_policy(policy, scenario=config.scenario, split=split, episodes=episodes,
                               robot_visible=config.robot_visible, config=config, **kwargs)[0]

    return evaluate


def scenario_setup(scenario: str, *, split: str = "test", episodes: int | None = None,
                   config: CrowdNavConfig | None = None) -> tuple[CrowdNavConfig, TensorDict]:
    """``(config, cases)`` of a CrowdNav scenario (``circle_crossing``, ``square_crossing``) or of a stress scenario of
    :data:`gtfp.envs.scenarios.STRESS_SCENARIOS`: its env config from the base ``config`` (its ``robot_visible``
    included), which a stress scenario adapts, and its first ``episodes`` fixed ``split`` cases."""
    config = config or CrowdNavConfig()
    if scenario in STRESS_SCENARIOS:
        config = scenario_config(scenario, config)
        return config, scenario_cases(scenario, split, episodes, config=config)
    config = dataclasses.replace(config, scenario=scenario)
    return config, crowdnav_cases(scenario, split, episodes, config=config)


def evaluate_scenario(policy: TensorDictModuleBase, scenario: str, *, split: str = "test", episodes: int | None = None,
                      config: CrowdNavConfig | None = None,
                      **kwargs) -> tuple[CrowdNavMetrics, TensorDict, TensorDict | None]:
    """:func:`evaluate_cases` on the cases of :func:`scenario_setup`."""
    config, cases = scenario_setup(scenario, split=split, episodes=episodes, config=config)
    return evaluate_cases(policy, cases, config=config, **kwargs)
