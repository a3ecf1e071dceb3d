"""Observation transforms for :class:`~gtfp.envs.CrowdNavEnv` and :class:`~gtfp.envs.replay.ReplayEnv`:
position and presence histories and SARL's joint state.

Both keep their output in the data rather than in the transform (torchrl's "stateless" style), so
batched envs, collectors and replay buffers carry them like any other observation.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform, TransformedEnv

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv

__all__ = ["JOINT_STATE_DIM", "JointStateTransform", "PositionHistory", "PresenceHistory", "joint_state_env",
           "robot_centric_features"]

JOINT_STATE_DIM = 13
"""SARL's per-human feature count: 6 robot features, then 7 human features (CrowdNav's ``rotate``)."""


class PositionHistory(Transform):
    """The last ``history`` positions of every agent, oldest first, ending at the current one.

    After a reset the window is the first position repeated ``history`` times (so a model always
    sees a full window); each step drops the oldest entry and appends the new position. The window
    is an observation of its own: the step reads the previous one from the input tensordict, and
    on a partial reset torchrl keeps the rows that were not reset, so no state lives here.

    Args:
        history: number of positions kept (CrowdNav's game uses 8 = 2 s).
        in_keys: position keys ``[*B, 2]`` / ``[*B, H, 2]``.
        out_keys: history keys ``[*B, history, 2]`` / ``[*B, H, history, 2]``.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from gtfp.envs import CrowdNavEnv
        >>> env = TransformedEnv(CrowdNavEnv(num_envs=2, seed=0, compile_step=False), PositionHistory(history=3))
        >>> td = env.reset()
        >>> td["robot", "history"][0].tolist()
        [[0.0, -4.0], [0.0, -4.0], [0.0, -4.0]]
        >>> td["robot", "action"] = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
        >>> env.step(td)["next", "robot", "history"][1].tolist()
        [[0.0, -4.0], [0.0, -4.0], [0.25, -4.0]]
    """

    def __init__(
        self,
        history: int = 8,
        in_keys: Sequence[NestedKey] = (("robot", "position"), ("humans", "position")),
        out_keys: Sequence[NestedKey] = (("robot", "history"), ("humans", "history")),
    ):
        if isinstance(history, bool) or not isinstance(history, int) or history < 1:
            raise ValueError(f"PositionHistory: history must be an int >= 1, got {history!r}")
        in_keys, out_keys = list(in_keys), list(out_keys)
        if len(in_keys) != len(out_keys) or not in_keys:
            raise ValueError(f"PositionHistory: need as many out_keys as in_keys (>= 1), got {in_keys} -> {out_keys}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.history = history

    def _fresh(self, position: Tensor) -> Tensor:
        """``[..., 2] -> [..., history, 2]``: the position repeated."""
        return position.unsqueeze(-2).expand(*position.shape[:-1], self.history, position.shape[-1]).clone()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            tensordict_reset.set(out_key, self._fresh(tensordict_reset.get(in_key)))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            history = tensordict.get(out_key, None)
            if history is None:
                raise KeyError(f"PositionHistory: the step input lacks {out_key}; pass the reset/previous step output")
            position = next_tensordict.get(in_key)
            next_tensordict.set(out_key, torch.cat([history[..., 1:, :], position.unsqueeze(-2)], dim=-2))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            src = observation_spec[in_key]
            observation_spec[out_key] = Unbounded(
                shape=(*src.shape[:-1], self.history, src.shape[-1]), dtype=src.dtype, device=src.device)
        return observation_spec


class PresenceHistory(Transform):
    """Which humans were present at each of the last ``history`` steps since the reset, oldest first.

    :class:`~gtfp.envs.replay.ReplayEnv`'s recorded pedestrians come and go, and an absent one is
    observed at :data:`~gtfp.envs.replay.ABSENT_POSITION`; a model reading
    :class:`PositionHistory` windows needs to know which entries are real (the ETH-UCY windows'
    ``("humans", "history_mask")``). After a reset only the current step can be True (the
    position window repeats the first position, as :class:`~gtfp.modules.plan_policy.PlanningPolicy`
    marks it); each step drops the oldest entry and appends the current presence. Stateless like
    :class:`PositionHistory`.

    Args:
        history: steps kept (the position window's).
        in_key: presence now ``[*B, H]`` bool.
        out_key: presence window ``[*B, H, history]`` bool.

    Example:
        >>> from tensordict import TensorDict
        >>> t = PresenceHistory(history=3)
        >>> now = TensorDict({("humans", "mask"): torch.tensor([[True, False]])}, [1])
        >>> window = t._reset(now, now.clone())
        >>> window["humans", "presence"][0].tolist()
        [[False, False, True], [False, False, False]]
        >>> t._step(window, TensorDict({("humans", "mask"): torch.tensor([[False, True]])}, [1]))[
        ...     "humans", "presence"][0].tolist()
        [[False, True, False], [False, False, True]]
    """

    def __init__(self, history: int = 8, in_key: NestedKey = ("humans", "mask"),
                 out_key: NestedKey = ("humans", "presence")):
        if isinstance(history, bool) or not isinstance(history, int) or history < 1:
            raise ValueError(f"PresenceHistory: history must be an int >= 1, got {history!r}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.history = history

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        now = tensordict_reset.get(self.in_keys[0])
        window = torch.zeros(*now.shape, self.history, dtype=torch.bool, device=now.device)
        window[..., -1] = now
        tensordict_reset.set(self.out_keys[0], window)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        window = tensordict.get(self.out_keys[0], None)
        if window is None:
            raise KeyError(f"PresenceHistory: the step input lacks {self.out_keys[0]}; pass the reset/previous step output")
        now = next_tensordict.get(self.in_keys[0]).to(torch.bool)
        next_tensordict.set(self.out_keys[0], torch.cat([window[..., 1:], now.unsqueeze(-1)], dim=-1))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        src = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Categorical(2, shape=(*src.shape, self.history), dtype=torch.bool,
                                                         device=src.device)
        return observation_spec


def robot_centric_features(
    robot_position: Tensor,
    robot_velocity: Tensor,
    robot_goal: Tensor,
    robot_radius: Tensor,
    robot_v_pref: Tensor,
    human_position: Tensor,
    human_velocity: Tensor,
    human_radius: Tensor,
) -> Tensor:
    """SARL's 13 robot-centric features per human (CrowdNav's ``CADRL.rotate``), holonomic robot.

    The frame has its origin at the robot and its x axis toward the goal (``atan2(0, 0) = 0`` at
    the goal). Per human, in order: ``[dg, v_pref, theta, radius, vx, vy, px1, py1, vx1, vy1,
    radius1, da, radius_sum]``, where ``theta`` is 0 for a holonomic robot, ``(vx, vy)`` is the
    robot's rotated velocity, ``(px1, py1)`` / ``(vx1, vy1)`` the human's rotated relative position
    and velocity, ``da`` the centre distance and ``radius_sum = radius + radius1``.

    Args:
        robot_position, robot_velocity, robot_goal: ``[*R, 2]``.
        robot_radius, robot_v_pref: ``[*R, 1]``.
        human_position, human_velocity: ``[*P, H, 2]`` with ``*P`` broadcastable to ``*R``
            (e.g. ``[N, 1, H, 2]`` against ``[N, A, 2]`` candidate robot states).
        human_radius: ``[*P, H, 1]``.

    Returns:
        ``[*broadcast(R, P), H, 13]``.

    Example:
        >>> one = torch.ones(1)
        >>> f = robot_centric_features(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 0.0]), torch.tensor([0.0, 2.0]),
        ...                            0.3 * one, one, torch.tensor([[1.0, 1.0]]), torch.tensor([[0.0, -1.0]]),
        ...                            0.3 * torch.ones(1, 1))
        >>> [round(x, 4) + 0.0 for x in f[0].tolist()]
        [2.0, 1.0, 0.0, 0.3, 0.0, -1.0, 1.0, -1.0, -1.0, 0.0, 0.3, 1.4142, 0.6]
    """
    batch = torch.broadcast_shapes(robot_position.shape[:-1], robot_velocity.shape[:-1], robot_goal.shape[:-1],
                                   robot_radius.shape[:-1], robot_v_pref.shape[:-1])
    robot_velocity = robot_velocity.expand(*batch, 2)
    robot_radius, robot_v_pref = robot_radius.expand(*batch, 1), robot_v_pref.expand(*batch, 1)
    to_goal = (robot_goal - robot_position).expand(*batch, 2)
    rot = torch.atan2(to_goal[..., 1], to_goal[..., 0])
    cos, sin = torch.cos(rot).unsqueeze(-1), torch.sin(rot).unsqueeze(-1)  # [*R, 1]
    dg = to_goal.norm(dim=-1, keepdim=True)
    vx = robot_velocity[..., :1] * cos + robot_velocity[..., 1:] * sin
    vy = robot_velocity[..., 1:] * cos - robot_velocity[..., :1] * sin
    own = torch.cat([dg, robot_v_pref, torch.zeros_like(dg), robot_radius, vx, vy], dim=-1)  # [*R, 6]

    cos_h, sin_h = cos.unsqueeze(-2), sin.unsqueeze(-2)  # [*R, 1, 1]
    rel = human_position - robot_position.unsqueeze(-2)  # [*, H, 2]
    px1 = rel[..., :1] * cos_h + rel[..., 1:] * sin_h
    py1 = rel[..., 1:] * cos_h - rel[..., :1] * sin_h
    vx1 = human_velocity[..., :1] * cos_h + human_velocity[..., 1:] * sin_h
    vy1 = human_velocity[..., 1:] * cos_h - human_velocity[..., :1] * sin_h
    da = rel.norm(dim=-1, keepdim=True)
    radius1 = human_radius.expand_as(da)
    radius_sum = robot_radius.unsqueeze(-2) + radius1
    other = torch.cat([px1, py1, vx1, vy1, radius1, da, radius_sum], dim=-1)  # [*, H, 7]
    return torch.cat([own.unsqueeze(-2).expand(*other.shape[:-1], 6), other], dim=-1)


_ROBOT_KEYS = tuple(("robot", k) for k in ("position", "velocity", "goal", "radius", "v_pref"))
_HUMAN_KEYS = tuple(("humans", k) for k in ("position", "velocity", "radius"))


class JointStateTransform(Transform):
    """Writes SARL's joint state ``("humans", "joint_state")`` ``[*B, H, 13]`` after every reset and step.

    It is :func:`robot_centric_features` of the current robot full state and the humans'
    observable states: exactly what CrowdNav's SARL stores in its replay memory and what its
    value network reads for a state.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from gtfp.envs import CrowdNavEnv
        >>> env = TransformedEnv(CrowdNavEnv(num_envs=2, seed=0, compile_step=False), JointStateTransform())
        >>> env.reset()["humans", "joint_state"].shape
        torch.Size([2, 5, 13])
    """

    def __init__(self, out_key: NestedKey = ("humans", "joint_state")):
        super().__init__(in_keys=[*_ROBOT_KEYS, *_HUMAN_KEYS], out_keys=[out_key])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        values = [next_tensordict.get(k) for k in self.in_keys]
        next_tensordict.set(self.out_keys[0], robot_centric_features(*values))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        src = observation_spec[_HUMAN_KEYS[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*src.shape[:-1], JOINT_STATE_DIM), dtype=src.dtype, device=src.device)
        return observation_spec


def joint_state_env(config: CrowdNavConfig, num_envs: int, seed: int) -> TransformedEnv:
    """A :class:`CrowdNavEnv` with SARL's joint state as an observation.

    A module-level factory, so ``functools.partial(joint_state_env, ...)`` pickles by reference and
    torchrl's multi-process collectors can rebuild the env in their workers.
    """
    return TransformedEnv(CrowdNavEnv(config, num_envs=num_envs, seed=seed), JointStateTransform())
