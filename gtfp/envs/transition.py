"""One CrowdNav transition on ``[N]`` cases, and the ORCA glue it shares with the ORCA robot.

The env's step is :func:`transition`: the outcome of the robot's action
(:func:`~gtfp.envs.outcome.step_outcome`), every agent's move, then the humans' next ORCA
velocities, which depend only on the new state, never on the next robot action; an ended
episode stays as it ended until its reset. Resets build
fresh rows with :func:`start_rows` and merge them with :func:`merge_rows`. What CrowdNav hands
RVO2 (:func:`orca_inputs`: preferred velocity ``g - p`` clipped to unit length, every radius
``+ 0.01``, float32) is formed once here for the humans and for CrowdNav's ORCA robot
(:func:`robot_orca_action`).

The hot paths are compiled graphs (:mod:`gtfp._compile`) fed agent-major: ``[A, N]`` planes
with the long env dim innermost. Their inputs are the env's own validated state, so they are
not checked again here.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from gtfp._compile import maybe_compile, own_code
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.orca import exact_sqrt, orca_lines, orca_parameters, orca_resolve, rows_vary
from gtfp.envs.outcome import RUNNING, step_outcome

__all__ = [
    "ORCA_RADIUS_PAD",
    "human_orca_agents",
    "human_velocity",
    "merge_rows",
    "orca_inputs",
    "preferred_velocity",
    "robot_orca_action",
    "start_rows",
    "transition",
]

ORCA_RADIUS_PAD = 0.01
"""CrowdNav adds 0.01 m to every radius it hands to RVO2."""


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
    agent 0, so they are set to zero. The RVO2 parameters are
    :func:`~gtfp.envs.orca.orca_velocities`'. Runs every step on an env state, so unlike
    :func:`~gtfp.envs.orca.orca_velocities` it does not check the values it reads.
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


def human_orca_agents(robot: dict[str, Tensor], humans: dict[str, Tensor], robot_visible: bool) -> tuple:
    """:func:`~gtfp.envs.orca.orca_agent_major` of the humans' shared RVO2 step (with the robot
    first, and its last velocity, when visible)."""
    return _agent_major_inputs([robot, humans] if robot_visible else [humans])


def human_velocity(agents: tuple, humans: dict[str, Tensor], config: CrowdNavConfig,
                   varying_batch: bool = False) -> Tensor:
    """The humans' new velocities ``[N, H, 2]`` in the state dtype from :func:`human_orca_agents`."""
    visible = config.robot_visible
    k, *consts = _orca_params(config, visible)
    position = humans["position"]
    lines = orca_lines(*agents, k, position.shape[-2] + int(visible), *consts, varying_batch=varying_batch)
    new = orca_resolve(*lines).reshape(*position.shape[:-2], -1, 2)
    if visible:
        new = new[..., 1:, :]
    return new.to(position.dtype)


# ----------------------------------------------------------------------------- the step


def _transition_agents(robot: dict[str, Tensor], humans: dict[str, Tensor], episode_step: Tensor, event: Tensor,
                       dmin: Tensor, action: Tensor, config: CrowdNavConfig):
    """Everything of one step up to the humans' ORCA solve: outcome of ``action``, the moves (an
    ended env's state kept), and the humans' :func:`~gtfp.envs.orca.orca_agent_major` inputs. One
    compiled graph per batch size."""
    if config.clip_action:
        action = _clip_speed(action, robot["v_pref"])
    reward, new_event, new_dmin = step_outcome(
        robot["position"], action, robot["radius"].squeeze(-1), robot["goal"],
        humans["position"], humans["velocity"], humans["radius"].squeeze(-1), episode_step.squeeze(-1),
        time_step=config.time_step, time_limit=config.time_limit, success_reward=config.success_reward,
        collision_penalty=config.collision_penalty, discomfort_dist=config.discomfort_dist,
        discomfort_penalty_factor=config.discomfort_penalty_factor,
    )
    ended = event != RUNNING  # [N, 1]
    held = ended.unsqueeze(-1)  # [N, 1, 1], against the humans' [N, H, 2]
    dt = config.time_step
    moved = humans["next_velocity"]
    robot = dict(robot, position=torch.where(ended, robot["position"], robot["position"] + action * dt),
                 velocity=torch.where(ended, robot["velocity"], action))
    humans = dict(humans, position=torch.where(held, humans["position"], humans["position"] + moved * dt),
                  velocity=torch.where(held, humans["velocity"], moved))
    agents = human_orca_agents(robot, humans, config.robot_visible)
    reward = torch.where(ended, torch.zeros_like(dmin), reward.unsqueeze(-1))
    return (robot, humans, torch.where(ended, episode_step, episode_step + 1), reward,
            torch.where(ended, event, new_event.unsqueeze(-1)), torch.where(ended, dmin, new_dmin.unsqueeze(-1)),
            agents, ended)


_transition_agents_compiled = maybe_compile(_transition_agents, dynamic=False)


def transition(robot: dict[str, Tensor], humans: dict[str, Tensor], episode_step: Tensor, event: Tensor,
               dmin: Tensor, action: Tensor, *, config: CrowdNavConfig) -> tuple[dict, dict, Tensor, Tensor, Tensor, Tensor]:
    """One CrowdNav step on ``[N]`` cases in state ``(robot, humans, episode_step, event, dmin)``
    (``event, dmin [N, 1]``): outcome of ``action [N, 2]`` (finite; its norm clipped to ``v_pref``
    when the config says so), then move every agent.

    An env whose episode has ended (``event`` not running) and was not reset stays terminal: its
    state, event and ``dmin`` are kept and its reward is 0, so a batch can step all its envs while
    some wait for their reset (TorchRL's collectors reset them first; an evaluation steps the whole
    batch until every episode has ended). Every row is computed either way, with no sync: the
    running rows come out bit for bit as without the latch.

    Returns the new robot and human states (with the humans' next ORCA velocities), the new
    episode step ``[N, 1]`` and ``reward, event, dmin`` ``[N, 1]``.
    """
    robot, humans, episode_step, reward, event, dmin, agents, ended = _transition_agents_compiled(
        robot, humans, episode_step, event, dmin, action, config)
    humans["next_velocity"] = torch.where(ended.unsqueeze(-1), humans["next_velocity"],
                                          human_velocity(agents, humans, config))
    return robot, humans, episode_step, reward, event, dmin


def _orca_params(config: CrowdNavConfig, robot_visible: bool) -> tuple[int, float, float, float]:
    """:func:`~gtfp.envs.orca.orca_parameters` of the humans' shared ORCA step."""
    return orca_parameters(config.max_neighbors, config.human_num + int(robot_visible), config.time_step,
                           config.time_horizon, config.neighbor_dist, torch.float32)


def _clip_speed(action: Tensor, v_pref: Tensor) -> Tensor:
    """Finite ``action [N, 2]`` scaled down to norm ``v_pref [N, 1]`` when longer, else unchanged.

    Squaring a component from about ``sqrt(finfo.max)`` on (1.8e19 in float32) overflows the norm
    to inf, which would scale the action to 0; such rows are divided by their largest component
    first, so they keep their direction. All other rows take the plain formula, as CrowdNav does.
    """
    speed = exact_sqrt(action[..., 0] * action[..., 0] + action[..., 1] * action[..., 1]).unsqueeze(-1)
    unit = action / action.abs().amax(-1, keepdim=True)
    unit_speed = exact_sqrt(unit[..., 0] * unit[..., 0] + unit[..., 1] * unit[..., 1]).unsqueeze(-1)
    clipped = torch.where(speed.isinf(), unit * (v_pref / unit_speed), action * (v_pref / speed))
    return torch.where(speed > v_pref, clipped, action)


def _clearance(robot: dict[str, Tensor], humans: dict[str, Tensor]) -> Tensor:
    """Smallest robot-human boundary distance now, ``[N, 1]``."""
    d = humans["position"] - robot["position"].unsqueeze(-2)
    d = exact_sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    return (d - humans["radius"].squeeze(-1) - robot["radius"]).amin(-1, keepdim=True)


# ----------------------------------------------------------------------------- resets


def _start_rows(case: dict[str, Tensor], config: CrowdNavConfig):
    """Start states of ``M`` envs, and the humans' :func:`~gtfp.envs.orca.orca_agent_major` inputs
    (:func:`start_rows` without the ORCA solve)."""
    position = case["position"]
    m, dtype, device = position.shape[0], position.dtype, position.device
    humans = dict(case, velocity=torch.zeros_like(position))
    robot = dict(
        position=torch.tensor(config.robot_start, dtype=dtype, device=device).expand(m, 2).clone(),
        velocity=torch.zeros(m, 2, dtype=dtype, device=device),
        goal=torch.tensor(config.robot_goal, dtype=dtype, device=device).expand(m, 2).clone(),
        radius=torch.full((m, 1), config.robot_radius, dtype=dtype, device=device),
        v_pref=torch.full((m, 1), config.robot_v_pref, dtype=dtype, device=device),
    )
    return robot, humans, human_orca_agents(robot, humans, config.robot_visible), _clearance(robot, humans)


_start_rows_all = maybe_compile(_start_rows, dynamic=False)
_start_rows_any = maybe_compile(own_code(_start_rows, "_start_rows_any_rows"))  # generic in the rows, cached apart


def start_rows(case: dict[str, Tensor], config: CrowdNavConfig, *,
               varying_rows: bool = False) -> tuple[dict[str, Tensor], dict[str, Tensor], Tensor]:
    """Start states of ``M`` envs from their human cases (``position, goal [M, H, 2]``, ``radius,
    v_pref [M, H, 1]``, in the state dtype): the robot at its start, everyone at rest, the
    humans' first ORCA velocities as ``"next_velocity"``.

    Returns the robot and human dicts and the robot's clearance ``dmin [M, 1]``. ``varying_rows``:
    ``M`` changes from call to call (the rows of partial resets), so compile generic in it; the
    outputs are marked the same way for :func:`merge_rows`.
    """
    if varying_rows:
        rows_vary(*case.values(), dim=0)
    robot, humans, agents, dmin = (_start_rows_any if varying_rows else _start_rows_all)(case, config)
    humans["next_velocity"] = human_velocity(agents, humans, config, varying_batch=varying_rows)
    if varying_rows:
        rows_vary(*robot.values(), *humans.values(), dmin, dim=0)
    return robot, humans, dmin


def _merge_rows(robot: dict, humans: dict, episode_step: Tensor, event: Tensor, dmin: Tensor, idx: Tensor,
                new_robot: dict, new_humans: dict, new_dmin: Tensor):
    def put(old: Tensor, new: Tensor) -> Tensor:
        return old.index_put((idx,), new)

    zero = torch.zeros((), dtype=episode_step.dtype, device=episode_step.device)
    return ({k: put(v, new_robot[k]) for k, v in robot.items()},
            {k: put(v, new_humans[k]) for k, v in humans.items()},
            episode_step.index_put((idx,), zero), event.index_put((idx,), zero), put(dmin, new_dmin))


_merge_rows_compiled = maybe_compile(_merge_rows)


def merge_rows(robot: dict, humans: dict, episode_step: Tensor, event: Tensor, dmin: Tensor, idx: Tensor,
               new_robot: dict, new_humans: dict, new_dmin: Tensor):
    """The state ``(robot, humans, episode_step, event, dmin)`` with rows ``idx [M]`` replaced by
    :func:`start_rows` output (step 0, running), as new tensors: earlier outputs share the old ones."""
    rows_vary(idx, dim=0)
    return _merge_rows_compiled(robot, humans, episode_step, event, dmin, idx, new_robot, new_humans, new_dmin)
