"""Demonstration episodes cut into the history / future windows of the key contract (:mod:`gtfp.keys`), split
by episode (never through one)."""
from __future__ import annotations


import torch
from tensordict import TensorDict

from gtfp import keys
from gtfp.envs.outcome import SUCCESS

__all__ = ["make_windows", "split_episodes"]


def split_episodes(
    num_episodes: int, fractions: tuple[float, float, float] = (0.4, 0.1, 0.5), *, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Random train / val / test episode indices (the paper: half to train, half to evaluate)."""
    if len(fractions) != 3 or any(f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-6:
        raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    perm = torch.randperm(num_episodes, generator=torch.Generator().manual_seed(seed))
    n_train = round(fractions[0] * num_episodes)
    n_val = round(fractions[1] * num_episodes)
    return {
        "train": perm[:n_train].sort().values,
        "val": perm[n_train : n_train + n_val].sort().values,
        "test": perm[n_train + n_val :].sort().values,
    }


def make_windows(
    episodes: TensorDict,
    episode_ids: torch.Tensor | None = None,
    *,
    history: int = 8,
    horizon: int = 8,
    keep_failed: bool = False,
) -> TensorDict:
    """History/future windows of every frame of the chosen episodes, in the key contract.

    A window at frame ``t`` (``0 <= t < length``, a state where the expert acted) holds
    positions ``t-history+1 .. t`` (earlier steps repeat the first position and are False in
    ``history_mask``) and ``t+1 .. t+horizon``. Future steps past the episode's end are False in
    ``("humans", "future_mask")`` and ``("robot", "future_mask")``; the robot's padded future
    holds its final position (it stays where the episode left it).

    Args:
        keep_failed: keep frames of collided / timed-out episodes (the released code kept only
            successful ones).

    Returns:
        TensorDict ``[W]`` with the :mod:`gtfp.keys` entries plus ``("robot", "velocity")``,
        ``("robot", "future_mask")``, ``("humans", "velocity")`` (current, observed),
        ``("robot", "expert_action")``, ``"episode"``, ``"t"`` and ``"event"``.
    """
    if episode_ids is None:
        episode_ids = torch.arange(episodes.batch_size[0])
    eps = episodes[episode_ids]
    if not keep_failed:
        ok = eps.get("event") == SUCCESS
        eps, episode_ids = eps[ok], episode_ids[ok]
    length = eps.get("length")
    steps = eps.get(("robot", "action")).shape[1]
    t_grid = torch.arange(steps).expand(len(eps), steps)
    frame = t_grid < length.unsqueeze(1)
    ep_idx, t = frame.nonzero(as_tuple=True)
    last = length[ep_idx]

    hist_t = t.unsqueeze(1) + torch.arange(-history + 1, 1)
    hist_mask = hist_t >= 0
    hist_t = hist_t.clamp_min(0)
    fut_t = t.unsqueeze(1) + torch.arange(1, horizon + 1)
    fut_mask = fut_t <= last.unsqueeze(1)
    fut_t = torch.minimum(fut_t, last.unsqueeze(1))

    def gather(key, times):
        value = eps.get(key)
        return value[ep_idx.unsqueeze(1), times]

    robot_pos = ("robot", "position")
    humans_pos = ("humans", "position")
    num_humans = eps.get(humans_pos).shape[2]
    human_hist = gather(humans_pos, hist_t).transpose(1, 2)
    human_fut = gather(humans_pos, fut_t).transpose(1, 2)
    out = TensorDict(
        {
            keys.ROBOT_HISTORY: gather(robot_pos, hist_t),
            keys.ROBOT_FUTURE: gather(robot_pos, fut_t),
            ("robot", "future_mask"): fut_mask,
            keys.ROBOT_GOAL: eps.get(("robot", "goal"))[ep_idx],
            ("robot", "velocity"): eps.get(("robot", "velocity"))[ep_idx, t],
            ("robot", "expert_action"): eps.get(("robot", "expert_action"))[ep_idx, t],
            keys.HUMANS_HISTORY: human_hist,
            keys.HUMANS_HISTORY_MASK: hist_mask.unsqueeze(1).expand(-1, num_humans, -1).clone(),
            keys.HUMANS_FUTURE: human_fut,
            keys.HUMANS_FUTURE_MASK: fut_mask.unsqueeze(1).expand(-1, num_humans, -1).clone(),
            ("humans", "velocity"): eps.get(("humans", "velocity"))[ep_idx, t],
            "episode": episode_ids[ep_idx],
            "t": t,
            "event": eps.get("event")[ep_idx],
        },
        batch_size=[len(t)],
    )
    return out
