"""Collecting the demonstrations through a ``torchrl.collectors.distributed.RayCollector``, into the very
episodes the one-process collector gives (how: :mod:`gtfp.data.demonstrations`)."""
from __future__ import annotations

import copy
import functools
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tqdm.auto import tqdm

from gtfp.cluster import check_fits, ray_cluster, require_ray
from gtfp.data.collection import KEPT, DemoConfig, ExecutionNoise, pack_episodes, step_bound
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv

__all__ = ["collect_on_ray"]


class _EnvRows(TensorDictModuleBase):
    """Writes ``"env_index"`` ``[stop - start]``, each row's env in the unsplit batch: it tells the
    workers' trajectories apart on the driver, where their traj ids (counted per worker) cannot."""

    in_keys: list = []
    out_keys = ["env_index"]

    def __init__(self, start: int, stop: int):
        super().__init__()
        self.start, self.stop = start, stop

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("env_index", torch.arange(self.start, self.stop))
        return tensordict


def _worker_env(env_config: CrowdNavConfig, seed: int, start: int, stop: int, threads: int) -> CrowdNavEnv:
    """Envs ``[start, stop)`` of the batch, in a Ray worker holding ``threads`` CPUs."""
    torch.set_num_threads(threads)
    return CrowdNavEnv(env_config, num_envs=stop - start, seed=seed, first_index=start)


def _worker_actor(policy: TensorDictModuleBase, noise: float, seed: int, start: int, stop: int,
                  total: int) -> TensorDictSequential:
    """The expert of envs ``[start, stop)``, noised as rows ``[start, stop)`` of the unsplit batch; a SARL expert
    scores its look-ahead on the worker's own CPUs (its ``threads`` unset: torch's, which the worker's env set)."""
    if getattr(policy, "threads", None) is not None:
        policy = copy.copy(policy)
        policy.threads = None
    return TensorDictSequential(policy, ExecutionNoise(noise, torch.Generator().manual_seed(seed),
                                                       rows=(start, stop, total)), _EnvRows(start, stop))


class _FirstStarted:
    """The one-process collector's first ``episodes`` trajectories, out of the workers' batches.

    That collector numbers trajectories in the order they start, ties by env index; each worker
    steps its envs in the same lockstep, so a trajectory's start step in its worker is its start
    step there. The first ``episodes`` are settled once every worker has passed the step the last
    of them started at, and complete once each of them is done.
    """

    def __init__(self, episodes: int, bounds: list[tuple[int, int]]):
        self.episodes = episodes
        self.worker_of = {start: w for w, (start, _) in enumerate(bounds)}
        self.steps = [0] * len(bounds)  # steps each worker has delivered
        self.started: dict[tuple[int, int], tuple[int, int]] = {}  # (worker, traj id) -> (start step, env)
        self.done: set[tuple[int, int]] = set()
        self.chunks: list[TensorDict] = []

    def add(self, batch: TensorDictBase) -> None:
        """One worker's batch ``[n, T]``."""
        worker = self.worker_of[int(batch.get("env_index")[0, 0])]
        n, steps = batch.shape
        flat = batch.reshape(-1)
        ids, env = flat.get(("collector", "traj_ids")), flat.get("env_index")
        step = (self.steps[worker] + torch.arange(steps)).expand(n, steps).reshape(-1)
        new = flat.get("episode_step").reshape(-1) == 0
        for traj, start, row in zip(ids[new].tolist(), step[new].tolist(), env[new].tolist()):
            self.started[(worker, traj)] = (start, row)
        self.done.update((worker, traj) for traj in ids[flat.get(("next", "done")).reshape(-1)].tolist())
        kept = flat.select(*KEPT)
        kept.set("worker", torch.full((kept.shape[0],), worker))
        self.chunks.append(kept)
        self.steps[worker] += steps

    def first(self) -> tuple[list[tuple[int, int]], int]:
        """The first ``episodes`` trajectories known so far, in order, and how many of them are done."""
        horizon = min(self.steps)
        known = sorted((start, row, key) for key, (start, row) in self.started.items() if start < horizon)
        first = [key for *_, key in known[:self.episodes]]
        return first, sum(key in self.done for key in first)

    def steps_of(self, first: list[tuple[int, int]]) -> TensorDict:
        """The flat steps ``[S]`` of ``first``, their traj ids renumbered to their place in it."""
        steps = torch.cat(self.chunks)
        worker, traj = steps.get("worker"), steps.get(("collector", "traj_ids"))
        number = torch.full((len(self.steps), int(traj.max()) + 1), -1, dtype=torch.long)
        for place, (w, t) in enumerate(first):
            number[w, t] = place
        place = number[worker, traj]
        steps = steps[place >= 0].exclude("worker")
        steps.set(("collector", "traj_ids"), place[place >= 0])
        return steps


def collect_on_ray(policy: TensorDictModuleBase, config: DemoConfig, env_config: CrowdNavConfig, workers: int,
                    worker_cpus: int, progress: bool) -> TensorDict:
    """:func:`collect_episodes` through a ``RayCollector`` over ``workers`` contiguous slices of the envs."""
    require_ray("collect_episodes(workers=...)")
    from torchrl.collectors.distributed import RayCollector

    num_envs = min(config.num_envs, config.episodes)
    if not 1 <= workers <= num_envs:
        raise ValueError(f"collect_episodes: workers must be in [1, {num_envs}] (one env each at least), got {workers}")
    bounds = [(num_envs * w // workers, num_envs * (w + 1) // workers) for w in range(workers)]
    max_steps = step_bound(env_config)
    selection = _FirstStarted(config.episodes, bounds)
    bar = tqdm(total=config.episodes, desc=f"demonstrations ({workers} Ray workers)", unit="ep", disable=not progress)
    with ray_cluster(what="collect_episodes(workers=...)"), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*weight", category=UserWarning)  # a fixed policy: nothing to sync
        check_fits(worker_cpus, workers, f"collect_episodes(workers={workers}, worker_cpus={worker_cpus})")
        collector = RayCollector(
            [functools.partial(_worker_env, env_config, config.seed, a, b, worker_cpus) for a, b in bounds],
            policy_factory=[functools.partial(_worker_actor, policy, config.noise, config.seed, a, b, num_envs)
                            for a, b in bounds],
            frames_per_batch=max(b - a for a, b in bounds) * max_steps, total_frames=2**62,
            num_collectors=workers, sync=False, remote_configs={"num_cpus": worker_cpus},
            collector_kwargs=[{"auto_register_policy_transforms": False} for _ in bounds])
        try:
            for batch in collector:
                selection.add(batch)
                first, finished = selection.first()
                bar.update(finished - bar.n)
                if finished == config.episodes:
                    break
        finally:
            bar.close()
            collector.shutdown()
    return pack_episodes(selection.steps_of(first), config.episodes, max_steps)
