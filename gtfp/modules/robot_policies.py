"""CrowdNav's non-learned robot baselines as TensorDict modules on :class:`~gtfp.envs.CrowdNavEnv` keys.

Both read the env's observation keys and write ``("robot", "action")``, a holonomic velocity
``[*B, 2]``, so they drop into ``env.rollout(steps, policy)`` or a collector.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gtfp.envs.transition import robot_orca_action

__all__ = ["LinearRobotPolicy", "ORCARobotPolicy"]

_ROBOT = ("position", "velocity", "goal", "radius", "v_pref")
_HUMANS = ("position", "velocity", "radius", "v_pref")


class ORCARobotPolicy(TensorDictModuleBase):
    """The robot steered by ORCA toward its goal, exactly as CrowdNav's ``ORCA`` robot policy.

    The robot sees the humans (positions and current velocities); whether the humans see it is
    the env's business. One RVO2 step over ``[robot] + humans`` with every radius
    ``r + 0.01 + safety_space``, the robot's ``maxSpeed = v_pref`` and its preferred velocity
    ``g - p`` clipped to unit length; agent 0's new velocity is the action (the humans'
    preferred velocities do not affect it). CrowdNav's test script uses ``safety_space = 0``; its
    imitation-learning demonstrator uses 0.15 when the robot is invisible.

    Args:
        safety_space: extra radius (m) on every agent.
        time_step, neighbor_dist, max_neighbors, time_horizon: RVO2 parameters (CrowdNav's
            hard-coded values; ``time_step`` should be the env's).

    Example:
        >>> from gtfp.envs import CrowdNavEnv
        >>> env = CrowdNavEnv(num_envs=2, seed=0)
        >>> td = ORCARobotPolicy()(env.reset())
        >>> bool((td["robot", "action"].norm(dim=-1) <= 1 + 1e-6).all())
        True
    """

    in_keys = [("robot", k) for k in _ROBOT] + [("humans", k) for k in _HUMANS]
    out_keys = [("robot", "action")]

    def __init__(self, safety_space: float = 0.0, *, time_step: float = 0.25, neighbor_dist: float = 10.0,
                 max_neighbors: int = 10, time_horizon: float = 5.0):
        super().__init__()
        if not safety_space >= 0:
            raise ValueError(f"ORCARobotPolicy: safety_space must be >= 0, got {safety_space!r}")
        self.safety_space = float(safety_space)
        self.orca = dict(time_step=time_step, neighbor_dist=neighbor_dist, max_neighbors=max_neighbors,
                         time_horizon=time_horizon)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(("robot", "action"), robot_orca_action(tensordict, self.safety_space, **self.orca))
        return tensordict


class LinearRobotPolicy(TensorDictModuleBase):
    """Straight at the goal at ``v_pref``, as CrowdNav's ``Linear`` policy (heading via atan2).

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("robot", "position"): torch.zeros(1, 2), ("robot", "goal"): torch.tensor([[0.0, 4.0]]),
        ...                  ("robot", "v_pref"): torch.ones(1, 1)}, [1])
        >>> torch.allclose(LinearRobotPolicy()(td)["robot", "action"], torch.tensor([[0.0, 1.0]]), atol=1e-6)
        True
    """

    in_keys = [("robot", "position"), ("robot", "goal"), ("robot", "v_pref")]
    out_keys = [("robot", "action")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        d = tensordict.get(("robot", "goal")) - tensordict.get(("robot", "position"))
        theta = torch.atan2(d[..., 1], d[..., 0])
        heading = torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1)
        tensordict.set(("robot", "action"), heading * tensordict.get(("robot", "v_pref")))
        return tensordict
