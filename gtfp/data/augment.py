"""Training augmentation of windows: a random rotation per window and history jitter.

Both act on the :mod:`gtfp.keys` contract, so they apply to ETH-UCY and CrowdNav windows alike,
and both draw from the global RNG (or a given generator), which the epoch trainers save and
restore, so an augmented run resumes bitwise.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from gtfp.keys import (
    HUMANS,
    HUMANS_FORECAST,
    HUMANS_FUTURE,
    HUMANS_HISTORY,
    ROBOT,
    ROBOT_FUTURE,
    ROBOT_GOAL,
    ROBOT_HISTORY,
    ROBOT_PLAN,
)

__all__ = ["POSITION_KEYS", "VELOCITY_KEYS", "augment", "jitter_histories", "random_rotation"]

ROBOT_VELOCITY = (ROBOT, "velocity")
HUMANS_VELOCITY = (HUMANS, "velocity")
POSITION_KEYS = (ROBOT_HISTORY, ROBOT_FUTURE, ROBOT_GOAL, ROBOT_PLAN, HUMANS_HISTORY, HUMANS_FUTURE, HUMANS_FORECAST)
"""Keys :func:`random_rotation` rotates about the robot's current position."""
VELOCITY_KEYS = (ROBOT_VELOCITY, HUMANS_VELOCITY)
"""Keys :func:`random_rotation` rotates as free vectors."""


def random_rotation(td: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
    """Rotate each window about the robot's current position by its own uniform random angle.

    Positions in :data:`POSITION_KEYS` turn about ``("robot", "history")[..., -1, :]`` and vectors
    in :data:`VELOCITY_KEYS` turn with them, so distances, speeds and the backward-difference
    velocities stay consistent (the Trajectron++ rotation augmentation, drawn per window). Keys
    absent from ``td`` are skipped; masks and metadata are untouched. Returns a new TensorDict.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"robot": {"history": torch.tensor([[[0.0, 0.0], [1.0, 0.0]]]),
    ...                            "goal": torch.tensor([[2.0, 0.0]])}}, batch_size=[1])
    >>> out = random_rotation(td, torch.Generator().manual_seed(0))
    >>> out["robot", "history"][:, -1]  # the pivot stays, the goal is still 1 m from it
    tensor([[1., 0.]])
    >>> torch.linalg.norm(out["robot", "goal"] - out["robot", "history"][:, -1], dim=-1).round(decimals=4)
    tensor([1.])
    """
    center = td.get(ROBOT_HISTORY)[..., -1, :]
    angle = 2 * math.pi * torch.rand(td.batch_size, generator=generator, dtype=center.dtype)
    angle = angle.to(center.device)
    cos, sin = angle.cos(), angle.sin()
    batch_dims = len(td.batch_size)
    out = td.copy()

    def turn(vec: torch.Tensor) -> torch.Tensor:
        shape = (*td.batch_size, *([1] * (vec.ndim - batch_dims - 1)))
        c, s = cos.reshape(shape), sin.reshape(shape)
        return torch.stack((c * vec[..., 0] - s * vec[..., 1], s * vec[..., 0] + c * vec[..., 1]), dim=-1)

    for key in POSITION_KEYS:
        value = td.get(key, None)
        if value is not None:
            anchor = center.reshape(*td.batch_size, *([1] * (value.ndim - batch_dims - 1)), 2)
            out.set(key, turn(value - anchor) + anchor)
    for key in VELOCITY_KEYS:
        value = td.get(key, None)
        if value is not None:
            out.set(key, turn(value))
    return out


def jitter_histories(batch: TensorDictBase, jitter: float) -> TensorDictBase:
    """Gaussian noise on every history position, its std drawn per window from ``U(0, jitter)`` (m).

    Only the histories move (the robot's and the humans'); futures and goals stay, so a model
    learns not to over-trust the last displacement of a noisy track. Modifies ``batch``.
    """
    std = jitter * torch.rand(batch.shape)
    for key in (ROBOT_HISTORY, HUMANS_HISTORY):
        value = batch.get(key)
        batch.set(key, value + std.reshape(-1, *[1] * (value.ndim - 1)) * torch.randn_like(value))
    return batch


def augment(batch: TensorDictBase, *, rotation: bool, jitter: float) -> TensorDictBase:
    """A trainer ``batch`` hook: :func:`random_rotation` when ``rotation``, then :func:`jitter_histories`
    when ``jitter > 0``, drawing from the global RNG."""
    if rotation:
        batch = random_rotation(batch)
    if jitter > 0:
        batch = jitter_histories(batch, jitter)
    return batch
