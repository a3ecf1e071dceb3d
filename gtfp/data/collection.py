"""Collecting a robot policy's CrowdNav episodes in this process: the demonstration config, the execution
noise, and the packing of collector steps into padded episodes (layout: :mod:`gtfp.data.demonstrations`)."""
from __future__ import annotations


import math
from dataclasses import dataclass, field, replace

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from tqdm.auto import tqdm

from gtfp.config import check_field, check_number
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv

__all__ = ["DEMO_SEED_LIMIT", "DemoConfig", "ExecutionNoise", "KEPT", "STATE_KEYS", "collect_local", "pack_episodes",
           "step_bound"]

STATE_KEYS = [
    ("robot", "position"),
    ("robot", "velocity"),
    ("humans", "position"),
    ("humans", "velocity"),
]
"""The state keys an episode holds at every step (and the next step's)."""


class ExecutionNoise(TensorDictModuleBase):
    """Adds uniform noise ``U(-scale, scale)`` per axis to the executed robot action.

    The clean action is kept as ``("robot", "expert_action")``, as in the paper's released data:
    targets follow the noisy executed motion while the recorded action stays the expert's.
    With ``rows=(start, stop, total)`` the actions ``[stop - start, 2]`` are rows ``[start, stop)``
    of a ``total``-row batch split over workers: each call draws the whole batch's noise
    ``[total, 2]`` from ``generator`` and keeps those rows, so the split batch is noised as the
    unsplit one.
    """

    in_keys = [("robot", "action")]
    out_keys = [("robot", "action"), ("robot", "expert_action")]

    def __init__(self, scale: float, generator: torch.Generator | None = None, *,
                 rows: tuple[int, int, int] | None = None):
        super().__init__()
        if scale < 0:
            raise ValueError(f"ExecutionNoise: scale must be >= 0, got {scale}")
        if rows is not None and not 0 <= rows[0] < rows[1] <= rows[2]:
            raise ValueError(f"ExecutionNoise: rows must be (start, stop, total) with 0 <= start < stop <= total, "
                             f"got {rows}")
        self.scale = scale
        self.generator = generator
        self.rows = rows

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(("robot", "action"))
        tensordict.set(("robot", "expert_action"), action)
        if self.scale > 0:
            shape = action.shape if self.rows is None else (self.rows[2], *action.shape[1:])
            noise = torch.rand(shape, generator=self.generator, dtype=action.dtype)
            if self.rows is not None:
                noise = noise[self.rows[0]:self.rows[1]]
            action = action + (2 * noise.to(action.device) - 1) * self.scale
        tensordict.set(("robot", "action"), action)
        return tensordict


@dataclass
class DemoConfig:
    """The demonstration episodes and their split by episode into train / val / test (the pipelines' ``demo``
    section). The first four fields determine the episodes (:meth:`collection`, whose hash names the cache
    entry); the split only cuts them.

    Attributes:
        episodes: number of episodes to collect (the paper: 5000).
        num_envs: parallel envs of the collector.
        noise: execution noise per axis, m/s (the released data: 0.2); 0 disables it.
        seed: env seed (episode ``k`` of env ``i`` is fixed by it) and noise seed, in [0, 2**64).
        split: train / val / test fractions of the episodes (:func:`split_episodes`).
        split_seed: the permutation of that split.
        keep_failed: cut windows from episodes that did not reach the goal too.
        per_seed: every pipeline seed ``s`` draws its own episodes, with env / noise seed ``seed + s``
            (:meth:`for_seed`), so that an interval over seeds covers the data's noise too, not only the
            training's; False (the default): every seed trains on the same episodes.
    """

    episodes: int = 5000
    num_envs: int = 500
    noise: float = 0.2
    seed: int = 0
    split: list[float] = field(default_factory=lambda: [0.8, 0.1, 0.1])
    split_seed: int = 0
    keep_failed: bool = False
    per_seed: bool = False

    def __post_init__(self):
        for name in ("episodes", "num_envs"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_number("noise", self.noise, low=0)
        for name in ("seed", "split_seed"):
            check_field(name, 0 <= getattr(self, name) < DEMO_SEED_LIMIT, "in [0, 2**64)", getattr(self, name))
        check_field("split", len(self.split) == 3 and all(math.isfinite(f) and f > 0 for f in self.split)
                    and abs(sum(self.split) - 1) < 1e-6, "three fractions > 0 summing to 1 (train, val, test)",
                    self.split)

    def collection(self) -> dict:
        """The fields that determine the episodes: the cache key's."""
        return {name: getattr(self, name) for name in ("episodes", "num_envs", "noise", "seed")}

    def for_seed(self, seed: int) -> "DemoConfig":
        """The episodes pipeline seed ``seed`` trains on: these, or with ``per_seed`` its own (``seed + self.seed``).

        >>> DemoConfig(seed=7).for_seed(3).seed, DemoConfig(seed=7, per_seed=True).for_seed(3).seed
        (7, 10)
        """
        if not self.per_seed:
            return self
        check_field("seed", self.seed + seed < DEMO_SEED_LIMIT, "with the pipeline seed added, below 2**64",
                    self.seed + seed)
        return replace(self, seed=self.seed + seed)


DEMO_SEED_LIMIT = 2**64
"""The demonstration seeds are below it: they seed torch generators and the CrowdNav cases, which take [0, 2**64)."""


KEPT = (*STATE_KEYS, ("robot", "action"), ("robot", "expert_action"), ("robot", "goal"), ("humans", "goal"),
         "episode_step", ("collector", "traj_ids"), *[("next", k) for k in STATE_KEYS], ("next", "event"),
         ("next", "done"))
"""The collector entries an episode is packed from."""
"""What a collector step keeps."""


def step_bound(env_config: CrowdNavConfig) -> int:
    """The most steps an episode can take (CrowdNav tests its timeout before time advances): the collectors'
    batch length and the packing's bound."""
    return math.ceil((env_config.time_limit - 1) / env_config.time_step) + 1


def collect_local(policy: TensorDictModuleBase, config: DemoConfig, env_config: CrowdNavConfig,
                  progress: bool = True) -> TensorDict:
    """:func:`~gtfp.data.demonstrations.collect_episodes` in this process: one ``Collector`` over one
    ``CrowdNavEnv`` of ``min(num_envs, episodes)`` envs."""
    num_envs = min(config.num_envs, config.episodes)
    env = CrowdNavEnv(env_config, num_envs=num_envs, seed=config.seed)
    max_steps = step_bound(env_config)
    generator = torch.Generator().manual_seed(config.seed)
    actor = TensorDictSequential(policy, ExecutionNoise(config.noise, generator))
    collector = Collector(
        env,
        actor,
        frames_per_batch=num_envs * max_steps,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    chunks = []
    finished = torch.zeros(config.episodes, dtype=torch.bool)
    bar = tqdm(total=config.episodes, desc="demonstrations", unit="ep", disable=not progress)
    try:
        for batch in collector:
            flat = batch.reshape(-1)
            traj = flat.get(("collector", "traj_ids"))
            keep = traj < config.episodes
            flat = flat[keep]
            chunks.append(flat.select(*KEPT))
            done_ids = flat.get(("collector", "traj_ids"))[flat.get(("next", "done")).reshape(-1)]
            newly = (~finished[done_ids]).sum().item()
            finished[done_ids] = True
            bar.update(newly)
            if finished.all():
                break
    finally:
        bar.close()
        collector.shutdown()
    steps = torch.cat(chunks)
    return pack_episodes(steps, config.episodes, max_steps)


def pack_episodes(steps: TensorDict, episodes: int, max_steps: int) -> TensorDict:
    """Scatter flat collector steps ``[S]`` into padded episodes ``[E, L(+1)]``."""
    traj = steps.get(("collector", "traj_ids"))
    t = steps.get("episode_step").reshape(-1)
    done = steps.get(("next", "done")).reshape(-1)
    length = torch.zeros(episodes, dtype=torch.long)
    length.scatter_reduce_(0, traj, t + 1, reduce="amax")
    event = torch.zeros(episodes, dtype=torch.long)
    event[traj[done]] = steps.get(("next", "event")).reshape(-1)[done]
    horizon = int(length.max())
    out = TensorDict(batch_size=[episodes])
    for key in STATE_KEYS:
        now, nxt = steps.get(key), steps.get(("next", key))
        padded = torch.zeros(episodes, horizon + 1, *now.shape[1:], dtype=now.dtype)
        padded[traj, t] = now
        padded[traj, t + 1] = nxt
        # Hold the final state past the end so gathers never read zeros.
        idx = torch.minimum(torch.arange(horizon + 1).unsqueeze(0), length.unsqueeze(1))
        padded = padded.gather(1, idx.view(*idx.shape, *([1] * (now.dim() - 1))).expand_as(padded))
        out.set(key, padded)
    for key in (("robot", "action"), ("robot", "expert_action")):
        value = steps.get(key)
        padded = torch.zeros(episodes, horizon, *value.shape[1:], dtype=value.dtype)
        padded[traj, t] = value
        out.set(key, padded)
    first = torch.zeros(episodes, dtype=torch.long)
    first.scatter_reduce_(0, traj, torch.arange(len(traj)), reduce="amin", include_self=False)
    out.set(("robot", "goal"), steps.get(("robot", "goal"))[first])
    out.set(("humans", "goal"), steps.get(("humans", "goal"))[first])
    out.set("length", length)
    out.set("event", event)
    if (length > max_steps).any() or (event == 0).any():
        raise RuntimeError("collect_episodes: an episode did not end within the env's time limit")
    return out
