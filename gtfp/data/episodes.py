"""Whole episodes out of a stream of collector batches: what CrowdNav's value learning stores.

A torchrl collector hands over ``[N, T]`` slices of running episodes; CrowdNav's IL and RL store
an episode's transitions only once it has ended, and only if it ended in success or collision.
:class:`EpisodeAssembler` holds the unfinished ones across batches and releases each episode whole.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict

from gtfp.envs.outcome import COLLISION, SUCCESS

__all__ = ["EpisodeAssembler"]


class EpisodeAssembler:
    """Holds the transitions of running episodes until they end, across collector batches.

    Episodes are told apart by ``("collector", "traj_ids")`` (and the worker index of a multi
    collector, whose workers count trajectories from 0 each). When an episode ends, all its
    transitions leave; those of successes and collisions are returned, timeouts are dropped
    (CrowdNav stores neither in IL nor RL).

    Args:
        keys: the transition entries to keep (the collector's batch has more).
    """

    def __init__(self, keys: list) -> None:
        self.keys = [*keys, ("next", "done"), ("next", "event"), "episode_step"]
        self.pending: TensorDict | None = None

    def add(self, batch: TensorDict, limit: int | None = None) -> tuple[TensorDict, torch.Tensor, torch.Tensor]:
        """Add a collector batch ``[*W, N, T]``; return the stored-kind transitions of the episodes that
        ended ``[M]`` (with their ``"episode"`` id) and the ``event`` and length of each ended episode
        ``[K]``: at most ``limit`` episodes, lowest ids first; the rest are discarded."""
        ids = batch.get(("collector", "traj_ids"))
        if batch.batch_dims == 3:  # a MultiSyncCollector stacks its workers in front
            ids = ids * batch.shape[0] + torch.arange(batch.shape[0]).view(-1, 1, 1)
        flat = batch.select(*self.keys).reshape(-1)
        flat.set("episode", ids.reshape(-1))
        pool = flat if self.pending is None else torch.cat([self.pending, flat])
        ended = pool.get(("next", "done")).squeeze(-1)
        ended_ids, events = pool.get("episode")[ended], pool.get(("next", "event"))[ended].squeeze(-1)
        lengths = pool.get("episode_step")[ended].squeeze(-1) + 1
        order = ended_ids.argsort()
        counted = order[:limit] if limit is not None else order
        keep = (events[counted] == SUCCESS) | (events[counted] == COLLISION)
        stored = torch.isin(pool.get("episode"), ended_ids[counted][keep])
        self.pending = pool[~torch.isin(pool.get("episode"), ended_ids)]
        return pool[stored], events[counted], lengths[counted]
