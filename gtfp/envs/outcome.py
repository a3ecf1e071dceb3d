"""The outcome of one CrowdNav step (reward, event, closest clearance) as a pure function.

The env's ``_step`` and SARL's one-step look-ahead over all candidate actions share it, so both
score an action exactly as CrowdNav's ``CrowdSim.step`` / ``onestep_lookahead`` do: a continuous
robot-human check over the step that uses each human's *old* velocity and the robot's *new*
action, the goal tested on the end position only, and the precedence
Timeout > Collision > Goal > Danger, with the timeout tested before time advances.
"""
from __future__ import annotations

import torch
from torch import Tensor

from gtfp.envs.orca import exact_sqrt

__all__ = ["COLLISION", "RUNNING", "SUCCESS", "TIMEOUT", "segment_point_distance", "step_outcome"]

RUNNING, SUCCESS, COLLISION, TIMEOUT = 0, 1, 2, 3


def segment_point_distance(start: Tensor, end: Tensor) -> Tensor:
    """Distance from the origin to the segment ``start -> end``; ``[..., 2] -> [...]``.

    A zero-length segment gives the distance to ``start`` (as CrowdNav's
    ``point_to_segment_dist``).
    """
    seg = end - start
    seg_sq = (seg * seg).sum(-1)
    u = (-(start * seg).sum(-1) / seg_sq.clamp_min(torch.finfo(seg.dtype).tiny)).clamp(0.0, 1.0)
    u = torch.where(seg_sq > 0, u, torch.zeros_like(u))
    closest = start + u.unsqueeze(-1) * seg
    return _norm(closest)


def _norm(v: Tensor) -> Tensor:
    """``|v|`` over the last dim of 2, rounded alike eager and compiled."""
    return exact_sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def step_outcome(
    robot_position: Tensor,
    robot_action: Tensor,
    robot_radius: Tensor,
    robot_goal: Tensor,
    human_position: Tensor,
    human_velocity: Tensor,
    human_radius: Tensor,
    step_count: Tensor,
    *,
    time_step: float,
    time_limit: float,
    success_reward: float,
    collision_penalty: float,
    discomfort_dist: float,
    discomfort_penalty_factor: float,
    human_mask: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Reward, event and closest clearance of a robot action, broadcasting over leading dims.

    Args:
        robot_position, robot_goal: ``[*B, 2]``.
        robot_action: ``[*B, 2]`` holonomic velocity; extra leading dims broadcast, e.g.
            ``[*B, A, 2]`` against ``robot_position[..., None, :]`` scores ``A`` candidates.
        robot_radius: ``[*B]``.
        human_position, human_velocity: ``[*B, H, 2]``; the velocity is the one *stored*
            before the step (last step's action), as in CrowdNav's collision check.
        human_radius: ``[*B, H]``.
        step_count: ``[*B]`` integer steps taken so far (global time = step_count * dt).
        human_mask: optional ``[*B, H]`` bool of humans that exist.

    Returns:
        ``reward [*B]``, ``event [*B]`` (int64: 0 running, 1 success, 2 collision,
        3 timeout) and ``dmin [*B]``, the smallest boundary clearance over the step
        (``inf`` with no humans).
    """
    rel_start = human_position - robot_position.unsqueeze(-2)
    rel_vel = human_velocity - robot_action.unsqueeze(-2)
    clearance = (
        segment_point_distance(rel_start, rel_start + rel_vel * time_step)
        - human_radius
        - robot_radius.unsqueeze(-1)
    )
    if human_mask is not None:
        clearance = clearance.masked_fill(~human_mask, float("inf"))
    dmin = clearance.min(dim=-1).values if clearance.shape[-1] > 0 else clearance.sum(-1) + float("inf")
    collision = dmin < 0
    end = robot_position + robot_action * time_step
    reached = _norm(end - robot_goal) < robot_radius
    timeout = step_count * time_step >= time_limit - 1
    danger = dmin < discomfort_dist

    zero = torch.zeros_like(dmin)
    reward = torch.where(danger, (dmin - discomfort_dist) * discomfort_penalty_factor * time_step, zero)
    reward = torch.where(reached, zero + success_reward, reward)
    reward = torch.where(collision, zero + collision_penalty, reward)
    reward = torch.where(timeout, zero, reward)

    event = torch.full_like(dmin, RUNNING, dtype=torch.int64)
    event = torch.where(reached, torch.full_like(event, SUCCESS), event)
    event = torch.where(collision, torch.full_like(event, COLLISION), event)
    event = torch.where(timeout, torch.full_like(event, TIMEOUT), event)
    return reward, event, dmin
