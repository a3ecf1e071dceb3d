"""CrowdNav (Chen et al., ICRA 2019) as one batched TorchRL env: ``num_envs`` scenes per tensor op.

Everything CrowdNav's ``CrowdSim`` does per step is reproduced, quirks included, so an ORCA robot
on CrowdNav's 500 test cases gets CrowdNav's numbers (0.43 success / 0.57 collision / 10.86 s):

* the robot-human check is continuous over the step but uses each human's *old* velocity and the
  robot's *new* action; the goal is tested on the end position only; precedence
  Timeout > Collision > Goal > Danger with the timeout tested before time advances (so an episode
  has at most 97 steps); agents move even on the terminal step (:mod:`gtfp.envs.outcome`);
* humans move by one shared ORCA step (RVO2 in float32, every radius ``+ 0.01``, preferred
  velocity ``g - p`` clipped to unit length, no stop at the goal); the robot is in it only when
  ``robot_visible``. Human actions depend only on the pre-step state, never on the robot's action,
  so they are computed once at the end of every step/reset and exposed as
  ``("humans", "next_velocity")`` (what SARL's privileged look-ahead reads);
* CrowdNav's exact val/test scenes (numpy legacy RNG, its draw order) come from
  :func:`crowdnav_cases`; training scenes are sampled with torch by vectorised rejection sampling
  under CrowdNav's rules, from a counter-based hash so env ``i``'s ``k``-th episode depends only on
  ``(seed, i, k)``, never on when other envs reset.

Precision: ``dtype`` is the dtype of every float key; ORCA always runs in float32 like RVO2.
CrowdNav integrates positions in float64 and applies RVO2's velocities unclipped; with
``dtype=torch.float64`` and ``CrowdNavConfig(clip_action=False)`` all 500 ORCA-robot test episodes
come out bit-identical to the unmodified CrowdNav code. The defaults (float32, actions clipped to
``v_pref``) drift by rounding: one of the 500 episodes ends differently and the mean navigation
time is 10.8615 s instead of 10.8627 s, so every reported two-decimal number is unchanged
(``tests/test_crowd_nav.py``).

Example:
    >>> env = CrowdNavEnv(num_envs=3, seed=0)
    >>> td = env.reset()
    >>> td["humans", "position"].shape, td["humans", "next_velocity"].shape
    (torch.Size([3, 5, 2]), torch.Size([3, 5, 2]))
    >>> td["robot", "action"] = torch.tensor([[0.0, 1.0]]).expand(3, 2)
    >>> out = env.step(td)["next"]
    >>> out["step_count"].squeeze(-1).tolist(), out["robot", "position"][0].tolist()
    ([1, 1, 1], [0.0, -3.75])
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import operator
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from gtfp._compile import maybe_compile
from gtfp.envs.orca import at_least_two, exact_sqrt, orca_lines, orca_parameters, orca_resolve, rows_vary
from gtfp.envs.outcome import RUNNING, TIMEOUT, step_outcome

__all__ = [
    "CrowdNavConfig",
    "CrowdNavEnv",
    "crowdnav_cases",
    "orca_inputs",
    "preferred_velocity",
    "robot_orca_action",
    "sample_scenes",
]

SCENARIOS = ("circle_crossing", "square_crossing")
PHASES = {"val": (0, 100), "test": (1000, 500), "train": (2000, 2**32 - 1 - 2000)}
"""CrowdNav's seed offset and number of fixed cases per phase (case k uses seed offset + k)."""

ORCA_RADIUS_PAD = 0.01
"""CrowdNav adds 0.01 m to every radius it hands to RVO2."""


@dataclasses.dataclass
class CrowdNavConfig:
    """CrowdNav's ``env.config`` (ICRA defaults). Robot kinematics are holonomic."""

    time_step: float = 0.25
    time_limit: float = 25.0
    human_num: int = 5
    human_radius: float = 0.3
    robot_radius: float = 0.3
    human_v_pref: float = 1.0
    robot_v_pref: float = 1.0
    scenario: str = "circle_crossing"
    circle_radius: float = 4.0
    square_width: float = 10.0
    robot_start: tuple[float, float] = (0.0, -4.0)
    robot_goal: tuple[float, float] = (0.0, 4.0)
    robot_visible: bool = False
    success_reward: float = 1.0
    collision_penalty: float = -0.25
    discomfort_dist: float = 0.2
    discomfort_penalty_factor: float = 0.5
    neighbor_dist: float = 10.0
    max_neighbors: int = 10
    time_horizon: float = 5.0
    randomize_attributes: bool = False
    clip_action: bool = True
    """Scale robot actions longer than ``robot_v_pref`` down to it. CrowdNav applies actions as
    given, and RVO2's output can exceed ``maxSpeed`` (1.0053 m/s in test case 406), so turn this
    off to reproduce CrowdNav's ORCA robot step for step."""

    def __post_init__(self):
        positive = ("time_step", "time_limit", "human_radius", "robot_radius", "human_v_pref",
                    "robot_v_pref", "circle_radius", "square_width", "neighbor_dist", "time_horizon")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"CrowdNavConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("success_reward", "collision_penalty", "discomfort_dist", "discomfort_penalty_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"CrowdNavConfig.{name} must be a finite number, got {value!r}")
        for name in ("discomfort_dist", "discomfort_penalty_factor"):
            if getattr(self, name) < 0:
                raise ValueError(f"CrowdNavConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name, low in (("human_num", 1), ("max_neighbors", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"CrowdNavConfig.{name} must be an int >= {low}, got {value!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"CrowdNavConfig.scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        for name in ("robot_start", "robot_goal"):
            value = getattr(self, name)
            try:
                point = tuple(float(x) for x in value)
            except (TypeError, ValueError):
                point = ()
            if len(point) != 2 or not all(math.isfinite(x) for x in point):
                raise ValueError(f"CrowdNavConfig.{name} must be two finite numbers, got {value!r}")
            setattr(self, name, point)
        for name in ("robot_visible", "randomize_attributes", "clip_action"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"CrowdNavConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if self.time_limit - 1 <= 0:
            raise ValueError(f"CrowdNavConfig.time_limit must exceed 1 s (timeout at time_limit - 1), got {self.time_limit!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "CrowdNavConfig":
        """Build from a mapping, rejecting unknown keys by name."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"CrowdNavConfig: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "CrowdNavConfig":
        """Build from a YAML mapping file (field names as keys)."""
        import yaml

        with open(path) as f:
            values = yaml.safe_load(f) or {}
        if not isinstance(values, Mapping):
            raise ValueError(f"{path}: expected a mapping of CrowdNavConfig fields, got {type(values).__name__}")
        try:
            return cls.from_dict(values)
        except (ValueError, TypeError) as err:
            raise ValueError(f"{path}: {err}") from None


# ----------------------------------------------------------------------------- ORCA inputs


def preferred_velocity(position: Tensor, goal: Tensor) -> Tensor:
    """CrowdNav's ORCA preferred velocity ``g - p``, scaled to unit length when longer; ``[..., 2]``.

    Unit length, not ``v_pref``: RVO2's ``maxSpeed = v_pref`` does the clipping.
    """
    d = goal - position
    return torch.stack(_unit_clip(d[..., 0], d[..., 1]), dim=-1)


def _unit_clip(dx: Tensor, dy: Tensor) -> tuple[Tensor, Tensor]:
    """``(dx, dy)`` scaled to unit length when longer, per component."""
    speed = exact_sqrt(dx * dx + dy * dy)
    far = speed > 1
    return torch.where(far, dx / speed, dx), torch.where(far, dy / speed, dy)


def orca_inputs(position: Tensor, velocity: Tensor, goal: Tensor, radius: Tensor, v_pref: Tensor,
                safety_space: float = 0.0) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The float32 ``(position, velocity, preferred_velocity, radius, max_speed)`` CrowdNav gives RVO2.

    ``position, velocity, goal [*B, A, 2]``, ``radius, v_pref [*B, A, 1]`` in any float dtype;
    the preferred velocity is formed in that dtype and ``radius + 0.01 + safety_space`` in
    float64, as CrowdNav does in Python, then both are rounded to RVO2's float32.
    """
    pref = preferred_velocity(position, goal)
    f32 = torch.float32
    return (position.to(f32), velocity.to(f32), pref.to(f32), _padded_radius(radius.squeeze(-1), safety_space),
            v_pref.squeeze(-1).to(f32))


def _padded_radius(radius: Tensor, safety_space: float) -> Tensor:
    """RVO2's float32 radius ``r + 0.01 + safety_space``, summed in float64 as CrowdNav does."""
    return (radius.to(torch.float64) + ORCA_RADIUS_PAD + safety_space).to(torch.float32)


def robot_orca_action(tensordict: TensorDictBase, safety_space: float = 0.0, *, time_step: float = 0.25,
                      neighbor_dist: float = 10.0, max_neighbors: int = 10, time_horizon: float = 5.0) -> Tensor:
    """CrowdNav's ORCA robot: agent 0 of one RVO2 step over ``[robot] + humans``, ``[*B, 2]``.

    The robot sees the humans' positions and current velocities. Every radius is
    ``r + 0.01 + safety_space``, the robot's maxSpeed is its ``v_pref`` and its preferred
    velocity is ``g - p`` clipped to unit length; the humans' preferred velocities do not affect
    agent 0, so they are set to zero. The RVO2 parameters are :func:`orca_velocities`'.
    """
    names = ("position", "velocity", "goal", "radius", "v_pref")
    robot = {k: tensordict.get(("robot", k)) for k in names}
    humans = {k: tensordict.get(("humans", k)) for k in names if k != "goal"}
    batch = robot["position"].shape[:-1]
    params = orca_parameters(max_neighbors, humans["position"].shape[-2] + 1, time_step, time_horizon,
                             neighbor_dist, torch.float32)
    if batch.numel() == 0:
        return robot["position"].new_zeros(*batch, 2)
    robot = {k: v.reshape(-1, v.shape[-1]) for k, v in robot.items()}
    humans = {k: v.reshape(-1, *v.shape[-2:]) for k, v in humans.items()}
    return _robot_orca(robot, humans, float(safety_space), params).reshape(*batch, 2)


def _agent_major_inputs(groups: list[dict[str, Tensor]], safety_space: float = 0.0) -> tuple:
    """:func:`orca_agent_major` of the agents of ``groups`` in order, as :func:`orca_inputs` forms
    them (same arithmetic, bit for bit), each group's ``position, velocity, goal [R, A, 2]`` and
    ``radius, v_pref [R, A, 1]`` (``A`` omitted for a single agent).

    Transposed first, computed after: the arithmetic then runs along the long row dim instead
    of a last dim of 2, several times faster compiled.
    """
    def agent_major(key: str) -> Tensor:  # [C, agents, R]
        parts = [g[key] if g[key].dim() == 3 else g[key].unsqueeze(-2) for g in groups]
        return torch.cat([t.permute(2, 1, 0) for t in parts], dim=1).contiguous()

    (px, py), (vx, vy), (gx, gy) = agent_major("position"), agent_major("velocity"), agent_major("goal")
    pvx, pvy = _unit_clip(gx - px, gy - py)
    f32 = torch.float32
    return (*(t.to(f32) for t in (px, py, vx, vy, pvx, pvy)), _padded_radius(agent_major("radius")[0], safety_space),
            agent_major("v_pref")[0].to(f32), None)


def _robot_orca_agents(robot: dict[str, Tensor], humans: dict[str, Tensor], safety_space: float) -> tuple:
    """:func:`orca_agent_major` of ``[robot] + humans``, whose preferred velocities are zero."""
    return _agent_major_inputs([robot, dict(humans, goal=humans["position"])], safety_space)


_robot_orca_agents = maybe_compile(_robot_orca_agents, dynamic=False)


def _robot_orca(robot: dict[str, Tensor], humans: dict[str, Tensor], safety_space: float, params: tuple) -> Tensor:
    k, *consts = params
    velocity = orca_resolve(*orca_lines(*_robot_orca_agents(robot, humans, safety_space), k, 1, *consts))
    return velocity.reshape(robot["position"].shape).to(robot["position"].dtype)


def _human_orca_agents(robot: dict[str, Tensor], humans: dict[str, Tensor], robot_visible: bool) -> tuple:
    """:func:`orca_agent_major` of the humans' shared RVO2 step (with the robot first, and its last
    velocity, when visible)."""
    return _agent_major_inputs([robot, humans] if robot_visible else [humans])


def _human_velocity(agents: tuple, humans: dict[str, Tensor], config: "CrowdNavConfig",
                    varying_batch: bool = False) -> Tensor:
    """The humans' new velocities ``[N, H, 2]`` in the state dtype from :func:`_human_orca_agents`."""
    visible = config.robot_visible
    k, *consts = _orca_params(config, visible)
    position = humans["position"]
    lines = orca_lines(*agents, k, position.shape[-2] + int(visible), *consts, varying_batch=varying_batch)
    new = orca_resolve(*lines).reshape(*position.shape[:-2], -1, 2)
    if visible:
        new = new[..., 1:, :]
    return new.to(position.dtype)


def _transition_agents(robot: dict[str, Tensor], humans: dict[str, Tensor], step_count: Tensor, action: Tensor,
                       config: "CrowdNavConfig"):
    """Everything of one step up to the humans' ORCA solve: outcome of ``action``, the moves, and
    the humans' :func:`orca_agent_major` inputs. One compiled graph per batch size."""
    if config.clip_action:
        action = _clip_speed(action, robot["v_pref"])
    reward, event, dmin = step_outcome(
        robot["position"], action, robot["radius"].squeeze(-1), robot["goal"],
        humans["position"], humans["velocity"], humans["radius"].squeeze(-1), step_count.squeeze(-1),
        time_step=config.time_step, time_limit=config.time_limit, success_reward=config.success_reward,
        collision_penalty=config.collision_penalty, discomfort_dist=config.discomfort_dist,
        discomfort_penalty_factor=config.discomfort_penalty_factor,
    )
    dt = config.time_step
    robot = dict(robot, position=robot["position"] + action * dt, velocity=action)
    moved = humans["next_velocity"]
    humans = dict(humans, position=humans["position"] + moved * dt, velocity=moved)
    agents = _human_orca_agents(robot, humans, config.robot_visible)
    return robot, humans, step_count + 1, reward.unsqueeze(-1), event.unsqueeze(-1), dmin.unsqueeze(-1), agents


_transition_agents_compiled = maybe_compile(_transition_agents, dynamic=False)


def _transition(robot: dict[str, Tensor], humans: dict[str, Tensor], step_count: Tensor, action: Tensor,
                *, config: "CrowdNavConfig") -> tuple[dict, dict, Tensor, Tensor, Tensor, Tensor]:
    """One CrowdNav step on ``[N]`` scenes: outcome of ``action`` (clipped to ``v_pref`` when the
    config says so), then move every agent.

    Returns the new robot and human states (with the humans' next ORCA velocities), the new step
    count ``[N, 1]`` and ``reward, event, dmin`` ``[N, 1]``.
    """
    robot, humans, step_count, reward, event, dmin, agents = _transition_agents_compiled(
        robot, humans, step_count, action, config)
    humans["next_velocity"] = _human_velocity(agents, humans, config)
    return robot, humans, step_count, reward, event, dmin


def _orca_params(config: CrowdNavConfig, robot_visible: bool) -> tuple[int, float, float, float]:
    """:func:`orca_parameters` of the humans' shared ORCA step."""
    return orca_parameters(config.max_neighbors, config.human_num + int(robot_visible), config.time_step,
                           config.time_horizon, config.neighbor_dist, torch.float32)


def _clip_speed(action: Tensor, v_pref: Tensor) -> Tensor:
    """``action [N, 2]`` scaled down to norm ``v_pref [N, 1]`` when longer, else unchanged."""
    speed = exact_sqrt(action[..., 0] * action[..., 0] + action[..., 1] * action[..., 1]).unsqueeze(-1)
    return torch.where(speed > v_pref, action * (v_pref / speed), action)


def _clearance(robot: dict[str, Tensor], humans: dict[str, Tensor]) -> Tensor:
    """Smallest robot-human boundary distance now, ``[N, 1]``."""
    d = humans["position"] - robot["position"].unsqueeze(-2)
    d = exact_sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    return (d - humans["radius"].squeeze(-1) - robot["radius"]).amin(-1, keepdim=True)


def _start_rows(scene: dict[str, Tensor], config: CrowdNavConfig):
    """Start states of ``M`` envs from their human scenes (``position, goal [M, H, 2]``, ``radius,
    v_pref [M, H, 1]``, in the state dtype): the robot at its start, everyone at rest.

    Returns the robot and human dicts, the humans' :func:`orca_agent_major` inputs (their first
    ORCA velocities follow from them) and the robot's clearance ``dmin [M, 1]``.
    """
    position = scene["position"]
    m, dtype, device = position.shape[0], position.dtype, position.device
    humans = dict(scene, velocity=torch.zeros_like(position))
    robot = dict(
        position=torch.tensor(config.robot_start, dtype=dtype, device=device).expand(m, 2).clone(),
        velocity=torch.zeros(m, 2, dtype=dtype, device=device),
        goal=torch.tensor(config.robot_goal, dtype=dtype, device=device).expand(m, 2).clone(),
        radius=torch.full((m, 1), config.robot_radius, dtype=dtype, device=device),
        v_pref=torch.full((m, 1), config.robot_v_pref, dtype=dtype, device=device),
    )
    return robot, humans, _human_orca_agents(robot, humans, config.robot_visible), _clearance(robot, humans)


def _start_rows_any_rows(*args):
    """:func:`_start_rows` under its own code object (generic in the row count, cached apart)."""
    return _start_rows(*args)


def _merge_rows(robot: dict, humans: dict, step_count: Tensor, event: Tensor, dmin: Tensor, idx: Tensor,
                new_robot: dict, new_humans: dict, new_dmin: Tensor):
    """The state with rows ``idx [M]`` replaced by fresh starts (step 0, running): new tensors."""
    def put(old: Tensor, new: Tensor) -> Tensor:
        return old.index_put((idx,), new)

    zero = torch.zeros((), dtype=step_count.dtype, device=step_count.device)
    return ({k: put(v, new_robot[k]) for k, v in robot.items()},
            {k: put(v, new_humans[k]) for k, v in humans.items()},
            step_count.index_put((idx,), zero), event.index_put((idx,), zero), put(dmin, new_dmin))


_start_rows_all = maybe_compile(_start_rows, dynamic=False)
_start_rows_any = maybe_compile(_start_rows_any_rows)
_merge_rows = maybe_compile(_merge_rows)


# ----------------------------------------------------------------------------- training scenes

_M32 = 0xFFFFFFFF
_CANDIDATES = 8
"""Proposals per human per rejection round; with CrowdNav's defaults a round rarely rejects all."""
_MAX_ROUNDS = 64
_ATTR, _SIDE, _START, _GOAL = range(4)


def _mix32(x):
    """A 32-bit integer finaliser with full avalanche (multipliers < 2**31: no int64 overflow).

    Works on Python ints and int64 tensors holding values in ``[0, 2**32)``.
    """
    x = x ^ (x >> 16)
    x = (x * 0x21F0AAAD) & _M32
    x = x ^ (x >> 15)
    x = (x * 0x735A2D97) & _M32
    return x ^ (x >> 15)


def _episode_keys(seed: int, env_index: Tensor, episode: Tensor) -> tuple[Tensor, Tensor]:
    """Two independent 32-bit hash lanes per ``(seed, env index, episode index)``, each ``[M]``."""
    lanes = []
    for salt in (0x2545F491, 0x9E3779B9):
        key = _mix32(_mix32(_mix32(salt ^ (seed & _M32)) ^ ((seed >> 32) & _M32)))
        key = _mix32(key ^ (env_index & _M32))
        key = _mix32(key ^ (episode & _M32))
        lanes.append(_mix32(key ^ ((episode >> 32) & _M32)))
    return lanes[0], lanes[1]


def _uniform(keys: tuple[Tensor, Tensor], counter: Tensor) -> Tensor:
    """Float64 draws in ``[0, 1)``, ``[M, *counter.shape]``: draw ``counter`` of each episode ``keys``.

    Counter-based, so a draw depends on nothing but the episode and its counter. The second lane
    keeps two episodes whose first lanes collide (32 bits) from sharing a scene.
    """
    c = _mix32((counter ^ 0x68E31DA4) & _M32)
    shape = (-1,) + (1,) * counter.dim()
    bits = _mix32(keys[0].view(shape) ^ c) ^ keys[1].view(shape)
    return bits.to(torch.float64) * 2.0**-32


def _counter(stage: int, human, rnd, candidate, component, device) -> Tensor:
    """The distinct draw index of ``(stage, human, round, candidate, component)`` (broadcasting)."""
    t = lambda x: torch.as_tensor(x, dtype=torch.int64, device=device)  # noqa: E731
    return (((t(stage) * 4096 + t(human)) * _MAX_ROUNDS + t(rnd)) * _CANDIDATES + t(candidate)) * 3 + t(component)


def sample_scenes(config: CrowdNavConfig, seed: int, env_index: Tensor, episode: Tensor) -> dict[str, Tensor]:
    """Training scenes by vectorised rejection sampling under CrowdNav's rules, float64.

    ``env_index, episode [M]`` int64 pick the counter-based draws. Humans are placed in order
    (human ``h`` is tested against the robot and humans ``< h``, as in CrowdNav), each taking
    the first of ``_CANDIDATES`` proposals that passes; proposals for every human are drawn in
    one op, and a scene whose proposals all fail draws a further round for that human only.
    Returns ``position, goal [M, H, 2]`` and ``radius, v_pref [M, H, 1]``.
    """
    device, m, h_num = env_index.device, env_index.shape[0], config.human_num
    if h_num > 4096:
        raise ValueError(f"sample_scenes: human_num must be <= 4096, got {h_num}")
    keys = _episode_keys(seed, env_index, episode)
    f64 = dict(dtype=torch.float64, device=device)
    humans = torch.arange(h_num, device=device)
    cand = torch.arange(_CANDIDATES, device=device)
    radius = torch.full((m, h_num), config.human_radius, **f64)
    v_pref = torch.full((m, h_num), config.human_v_pref, **f64)
    if config.randomize_attributes:  # CrowdNav's sample_random_attributes: U(0.5, 1.5), U(0.3, 0.5)
        u = _uniform(keys, _counter(_ATTR, humans[:, None], 0, 0, torch.arange(2, device=device), device))
        v_pref, radius = 0.5 + u[..., 0], 0.3 + 0.2 * u[..., 1]
    circle = config.scenario == "circle_crossing"
    w = config.square_width

    def proposals(stage: int, human, rnd) -> Tensor:  # [M, *human.shape, K, 2]
        human = torch.as_tensor(human, device=device)
        u = _uniform(keys, _counter(stage, human[..., None, None], rnd, cand[:, None], torch.arange(3, device=device), device))
        if circle:
            vp = v_pref[:, human, None]
            angle = u[..., 0] * np.pi * 2
            return torch.stack([config.circle_radius * torch.cos(angle) + (u[..., 1] - 0.5) * vp,
                                config.circle_radius * torch.sin(angle) + (u[..., 2] - 0.5) * vp], -1)
        s = side[:, human, None] * (1.0 if stage == _START else -1.0)
        return torch.stack([u[..., 0] * w * 0.5 * s, (u[..., 1] - 0.5) * w], -1)

    if not circle:
        side = torch.where(_uniform(keys, _counter(_SIDE, humans, 0, 0, 0, device)) > 0.5, -1.0, 1.0)
    first = {_START: proposals(_START, humans, 0)}  # [M, H, K, 2]
    if not circle:
        first[_GOAL] = proposals(_GOAL, humans, 0)

    pos = torch.empty(m, h_num, 2, **f64)
    goal = torch.empty(m, h_num, 2, **f64)
    placed_pos = torch.tensor(config.robot_start, **f64).expand(m, 1, 2)
    placed_goal = torch.tensor(config.robot_goal, **f64).expand(m, 1, 2)
    placed_r = torch.full((m, 1), config.robot_radius, **f64)
    rows = torch.arange(m, device=device)
    for h in range(h_num):  # sequential by construction: human h is tested against humans < h
        min_dist = (radius[:, h, None] + placed_r + config.discomfort_dist).unsqueeze(1)  # [M, 1, h + 1]

        def clear(p: Tensor, fixed: Tensor) -> Tensor:  # [M, K, 2] against [M, h + 1, 2] -> [M, K]
            return ((p.unsqueeze(2) - fixed.unsqueeze(1)).norm(dim=-1) >= min_dist).all(-1)

        def first_clear(stage: int, check) -> Tensor:
            p = first[stage][:, h]
            ok = check(p)
            found = ok.any(-1)
            out = p[rows, ok.to(torch.int8).argmax(-1)]
            rnd = 1
            while not bool(found.all()):
                if rnd == _MAX_ROUNDS:
                    raise RuntimeError(
                        f"sample_scenes: could not place human {h} clear of the others in "
                        f"{_MAX_ROUNDS * _CANDIDATES} proposals; human_num={h_num} is too dense for "
                        f"this {config.scenario} scene")
                p = proposals(stage, h, rnd)
                ok = check(p)
                new = ~found & ok.any(-1)
                out = torch.where(new.unsqueeze(-1), p[rows, ok.to(torch.int8).argmax(-1)], out)
                found, rnd = found | new, rnd + 1
            return out

        if circle:
            pos[:, h] = first_clear(_START, lambda p: clear(p, placed_pos) & clear(p, placed_goal))
            goal[:, h] = -pos[:, h]
        else:
            pos[:, h] = first_clear(_START, lambda p: clear(p, placed_pos))
            goal[:, h] = first_clear(_GOAL, lambda p: clear(p, placed_goal))
        placed_pos = torch.cat([placed_pos, pos[:, h, None]], 1)
        placed_goal = torch.cat([placed_goal, goal[:, h, None]], 1)
        placed_r = torch.cat([placed_r, radius[:, h, None]], 1)
    return dict(position=pos, goal=goal, radius=radius.unsqueeze(-1), v_pref=v_pref.unsqueeze(-1))


# ----------------------------------------------------------------------------- CrowdNav's fixed cases


def crowdnav_cases(scenario: str = "circle_crossing", phase: str = "test", count: int | None = None,
                   *, config: CrowdNavConfig | None = None) -> TensorDict:
    """CrowdNav's fixed scenes, regenerated exactly with numpy's legacy RNG.

    Case ``k`` of ``phase`` reseeds ``np.random.RandomState(offset + k)`` (test 1000, val 0,
    train 2000) and draws humans in CrowdNav's order: per human, the random attributes first when
    ``randomize_attributes``, then rejection sampling against ``[robot] + humans placed so far``
    (circle crossing: 3 draws per attempt, start and goal both tested; square crossing: a side
    draw, then start attempts tested on positions, then goal attempts tested on goals).
    ``scenario`` overrides ``config.scenario`` (CrowdNav's ``test_sim`` / ``train_val_sim``).

    Returns a float64 TensorDict ``[count]`` with ``("humans", "position" | "goal")`` ``[count, H, 2]``,
    ``("humans", "radius" | "v_pref")`` ``[count, H, 1]`` and ``"seed"`` ``[count]``.

    Example:
        >>> cases = crowdnav_cases("circle_crossing", "test", 2)
        >>> cases["seed"].tolist(), [round(x, 6) for x in cases["humans", "position"][0, 0].tolist()]
        ([1000, 1001], [-2.662556, -2.837985])
    """
    config = config or CrowdNavConfig()
    if scenario not in SCENARIOS:
        raise ValueError(f"crowdnav_cases: scenario must be one of {SCENARIOS}, got {scenario!r}")
    if phase not in PHASES:
        raise ValueError(f"crowdnav_cases: phase must be one of {sorted(PHASES)}, got {phase!r}")
    offset, size = PHASES[phase]
    if count is None:
        if phase == "train":
            raise ValueError("crowdnav_cases: count is required for phase 'train'")
        count = size
    if isinstance(count, bool) or not isinstance(count, int) or not 0 < count <= size:
        raise ValueError(f"crowdnav_cases: count must be an int in [1, {size}] for phase {phase!r}, got {count!r}")
    h_num = config.human_num
    pos, goal = np.zeros((count, h_num, 2)), np.zeros((count, h_num, 2))
    radius, v_pref = np.full((count, h_num), config.human_radius), np.full((count, h_num), config.human_v_pref)
    for k in range(count):  # one-off generation, sequential by definition of the legacy stream
        rng = np.random.RandomState(offset + k)
        agents = [(config.robot_start, config.robot_goal, config.robot_radius)]
        for h in range(h_num):
            if config.randomize_attributes:
                v_pref[k, h] = rng.uniform(0.5, 1.5)
                radius[k, h] = rng.uniform(0.3, 0.5)
            if scenario == "circle_crossing":
                while True:
                    angle = rng.random_sample() * np.pi * 2
                    nx = (rng.random_sample() - 0.5) * v_pref[k, h]
                    ny = (rng.random_sample() - 0.5) * v_pref[k, h]
                    p = (config.circle_radius * np.cos(angle) + nx, config.circle_radius * np.sin(angle) + ny)
                    if not any(_near(p, a_pos, radius[k, h] + a_r + config.discomfort_dist)
                               or _near(p, a_goal, radius[k, h] + a_r + config.discomfort_dist)
                               for a_pos, a_goal, a_r in agents):
                        break
                g = (-p[0], -p[1])
            else:
                sign = -1 if rng.random_sample() > 0.5 else 1
                w = config.square_width
                while True:
                    p = (rng.random_sample() * w * 0.5 * sign, (rng.random_sample() - 0.5) * w)
                    if not any(_near(p, a_pos, radius[k, h] + a_r + config.discomfort_dist) for a_pos, _, a_r in agents):
                        break
                while True:
                    g = (rng.random_sample() * w * 0.5 * -sign, (rng.random_sample() - 0.5) * w)
                    if not any(_near(g, a_goal, radius[k, h] + a_r + config.discomfort_dist) for _, a_goal, a_r in agents):
                        break
            pos[k, h], goal[k, h] = p, g
            agents.append((p, g, radius[k, h]))
    return TensorDict(
        {
            ("humans", "position"): torch.from_numpy(pos),
            ("humans", "goal"): torch.from_numpy(goal),
            ("humans", "radius"): torch.from_numpy(radius).unsqueeze(-1),
            ("humans", "v_pref"): torch.from_numpy(v_pref).unsqueeze(-1),
            "seed": torch.arange(offset, offset + count, dtype=torch.int64),
        },
        batch_size=[count],
    )


def _near(p, q, min_dist: float) -> bool:
    """CrowdNav's strict rejection test ``||p - q|| < min_dist``."""
    return bool(np.linalg.norm((p[0] - q[0], p[1] - q[1])) < min_dist)


# ----------------------------------------------------------------------------- the env


class CrowdNavEnv(EnvBase):
    """``num_envs`` CrowdNav scenes stepped together; TorchRL ``EnvBase`` with ``batch_size=[num_envs]``.

    Observation keys (float keys in ``dtype``): ``("robot", "position" | "velocity" | "goal")``
    ``[N, 2]``, ``("robot", "radius" | "v_pref")`` ``[N, 1]``; ``("humans", "position" | "velocity"
    | "goal" | "next_velocity")`` ``[N, H, 2]``, ``("humans", "radius" | "v_pref")`` ``[N, H, 1]``;
    ``"step_count"`` ``[N, 1]`` int64; ``"event"`` ``[N, 1]`` int64 (0 running, 1 success,
    2 collision, 3 timeout); ``"dmin"`` ``[N, 1]`` (closest robot-human clearance over the last
    step; the current clearance after a reset). Action ``("robot", "action")`` ``[N, 2]``, a
    holonomic velocity, scaled down to norm ``v_pref`` when longer (``config.clip_action``). ``"reward"`` ``[N, 1]``;
    ``"done" | "terminated" | "truncated"`` ``[N, 1]`` (timeout is truncation).

    The authoritative state is internal (the last observation); inputs other than the action and
    ``"_reset"`` are ignored. ``reset(cases=td)`` puts the rows being reset onto given scenes:
    ``td`` has batch ``[num_envs]`` (e.g. :func:`crowdnav_cases` output) and row ``i`` of it is
    used for env ``i`` when env ``i`` is reset (with a partial ``"_reset"``, only those rows read
    ``td``); it needs ``("humans", "position" | "goal")`` and may give ``("humans", "radius" |
    "v_pref")``. Without ``cases``, env ``i``'s ``k``-th reset draws scene ``(seed, i, k)``.
    ``set_seed`` restarts every env's episode count.

    Args:
        config: a :class:`CrowdNavConfig` (defaults when None).
        num_envs: scenes per batch.
        device: where every tensor lives.
        seed: seeds scene sampling (drawn from torch's global RNG when None).
        dtype: float dtype of the state and keys; ``torch.float64`` reproduces CrowdNav's float64
            positions exactly.
    """

    def __init__(self, config: CrowdNavConfig | None = None, *, num_envs: int = 1, device="cpu",
                 seed: int | None = None, dtype: torch.dtype = torch.float32):
        config = CrowdNavConfig() if config is None else config
        if not isinstance(config, CrowdNavConfig):
            raise ValueError(f"CrowdNavEnv: config must be a CrowdNavConfig, got {type(config).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"CrowdNavEnv: num_envs must be an int >= 1, got {num_envs!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"CrowdNavEnv: dtype must be torch.float32 or torch.float64, got {dtype}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config, self.num_envs, self.dtype = config, num_envs, dtype
        self._make_specs()
        self._episodes = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self._state: tuple | None = None  # (robot, humans, step_count, event, dmin): never written in place
        self._set_seed(seed)

    def _make_specs(self) -> None:
        n, h, dt, dev = self.num_envs, self.config.human_num, self.dtype, self.device
        vec = lambda *s: Unbounded(shape=(n, *s), dtype=dt, device=dev)  # noqa: E731
        self.full_observation_spec = Composite(
            robot=Composite(position=vec(2), velocity=vec(2), goal=vec(2), radius=vec(1), v_pref=vec(1),
                            shape=(n,), device=dev),
            humans=Composite(position=vec(h, 2), velocity=vec(h, 2), goal=vec(h, 2), radius=vec(h, 1),
                             v_pref=vec(h, 1), next_velocity=vec(h, 2), shape=(n, h), device=dev),
            step_count=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            event=Categorical(4, shape=(n, 1), dtype=torch.int64, device=dev),
            dmin=vec(1),
            shape=(n,), device=dev,
        )
        v = self.config.robot_v_pref
        self.full_action_spec = Composite(
            robot=Composite(action=Bounded(-v, v, shape=(n, 2), dtype=dt, device=dev), shape=(n,), device=dev),
            shape=(n,), device=dev,
        )
        self.full_reward_spec = Composite(reward=vec(1), shape=(n,), device=dev)
        self.full_done_spec = Composite(
            {k: Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev) for k in ("done", "terminated", "truncated")},
            shape=(n,), device=dev,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        try:
            value = operator.index(seed)
        except TypeError:
            value = -1
        if isinstance(seed, bool) or not 0 <= value < 2**64:
            raise ValueError(f"CrowdNavEnv: seed must be an int in [0, 2**64), got {seed!r}")
        self._seed = value
        self._episodes.zero_()

    # -- state <-> tensordict

    def _output(self, robot: dict, humans: dict, step_count: Tensor, event: Tensor, dmin: Tensor,
                **entries: Tensor) -> TensorDict:
        """The observation TensorDict of a state, with further root ``entries`` (reward, done, ...)."""
        n, dev = self.num_envs, self.device
        return TensorDict(
            {"robot": TensorDict(robot, batch_size=[n], device=dev),
             "humans": TensorDict(humans, batch_size=[n, self.config.human_num], device=dev),
             "step_count": step_count, "event": event, "dmin": dmin, **entries},
            batch_size=[n], device=dev,
        )

    # -- reset

    def _reset(self, tensordict: TensorDictBase | None = None, *, cases: TensorDictBase | None = None,
               **kwargs) -> TensorDict:
        n, cfg = self.num_envs, self.config
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None or self._state is None:
            mask = torch.ones(n, dtype=torch.bool, device=self.device)
        idx = mask.reshape(n).nonzero().squeeze(-1)
        episodes = self._episodes[idx]
        self._episodes[idx] += 1
        partial = idx.shape[0] < n
        if partial:
            idx, episodes = at_least_two(idx, episodes)
        if cases is not None:
            scene = self._case_rows(cases, idx)
        else:
            scene = sample_scenes(cfg, self._seed, idx, episodes)
        scene = {k: v.to(device=self.device, dtype=self.dtype) for k, v in scene.items()}
        if not partial:
            robot, humans, agents, dmin = _start_rows_all(scene, cfg)
            humans["next_velocity"] = _human_velocity(agents, humans, cfg)
            zeros = torch.zeros(n, 1, dtype=torch.int64, device=self.device)
            state = (robot, humans, zeros, zeros.clone(), dmin)
        else:  # the fresh rows alone, merged into new tensors (earlier outputs share the old ones)
            rows_vary(idx, *scene.values(), dim=0)
            robot, humans, agents, dmin = _start_rows_any(scene, cfg)
            humans["next_velocity"] = _human_velocity(agents, humans, cfg, varying_batch=True)
            rows_vary(*robot.values(), *humans.values(), dmin, dim=0)
            state = _merge_rows(*self._state, idx, robot, humans, dmin)
        self._state = state
        return self._output(*state, **{key: torch.zeros(n, 1, dtype=torch.bool, device=self.device)
                                       for key in ("done", "terminated", "truncated")})

    def _case_rows(self, cases: TensorDictBase, idx: Tensor) -> dict[str, Tensor]:
        """Rows ``idx`` of the ``cases`` TensorDict ``[num_envs]``, validated, as scene tensors."""
        n, h = self.num_envs, self.config.human_num
        if not isinstance(cases, TensorDictBase) or tuple(cases.batch_size) != (n,):
            got = list(cases.batch_size) if isinstance(cases, TensorDictBase) else type(cases).__name__
            raise ValueError(f"CrowdNavEnv.reset: cases must be a TensorDict with batch [{n}] (one row per env), got {got}")
        keys = set(cases.keys(include_nested=True))
        scene = {}
        for name, last, required in (("position", 2, True), ("goal", 2, True), ("radius", 1, False), ("v_pref", 1, False)):
            key = ("humans", name)
            if key not in keys:
                if required:
                    raise ValueError(f"CrowdNavEnv.reset: cases lacks {key}")
                default = self.config.human_radius if name == "radius" else self.config.human_v_pref
                scene[name] = torch.full((idx.shape[0], h, 1), default, dtype=torch.float64)
                continue
            value = cases.get(key)
            if tuple(value.shape) != (n, h, last):
                raise ValueError(f"CrowdNavEnv.reset: cases{key} must have shape [{n}, {h}, {last}], got {list(value.shape)}")
            scene[name] = value.to(self.device)[idx]
        return scene

    # -- step

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        if self._state is None:
            raise RuntimeError("CrowdNavEnv: call reset() before step()")
        robot, humans, step_count = self._state[:3]
        action = tensordict.get(("robot", "action")).to(device=self.device, dtype=self.dtype)
        robot, humans, step_count, reward, event, dmin = _transition(
            robot, humans, step_count, action, config=self.config)
        self._state = (robot, humans, step_count, event, dmin)
        return self._output(*self._state, reward=reward, done=event != RUNNING,
                            terminated=(event != RUNNING) & (event != TIMEOUT), truncated=event == TIMEOUT)


# ----------------------------------------------------------------------------- demo


def _demo(argv: list[str] | None = None) -> None:
    """One episode of CrowdNav test case ``--case`` with the ORCA robot; optionally an animation."""
    parser = argparse.ArgumentParser(prog="python -m gtfp.envs.crowd_nav", description=_demo.__doc__)
    parser.add_argument("--render", type=Path, default=None, help="write the episode to this .gif/.mp4")
    parser.add_argument("--case", type=int, default=0, help="CrowdNav test case index (seed 1000 + case)")
    parser.add_argument("--safety-space", type=float, default=0.0)
    args = parser.parse_args(argv)
    config = CrowdNavConfig()
    cases = crowdnav_cases(config.scenario, "test", args.case + 1, config=config)[args.case : args.case + 1]
    env = CrowdNavEnv(config, dtype=torch.float64)

    def policy(td: TensorDictBase) -> TensorDictBase:
        return td.set(("robot", "action"), robot_orca_action(
            td, args.safety_space, time_step=config.time_step, neighbor_dist=config.neighbor_dist,
            max_neighbors=config.max_neighbors, time_horizon=config.time_horizon))

    rollout = env.rollout(100, policy, auto_reset=False, tensordict=env.reset(cases=cases))
    last = rollout[0, -1]["next"]
    names = {0: "running", 1: "success", 2: "collision", 3: "timeout"}
    print(f"test case {args.case}: {names[int(last['event'])]} after {int(last['step_count'])} steps "
          f"({int(last['step_count']) * config.time_step:.2f} s)")
    if args.render is not None:
        from gtfp.envs.render import render_episode

        print(render_episode(rollout, args.render, batch_index=0, time_step=config.time_step))


if __name__ == "__main__":
    _demo()
