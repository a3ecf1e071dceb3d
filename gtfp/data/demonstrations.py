"""Expert demonstrations on CrowdNav: collected with a torchrl ``Collector``, cached on disk.

The paper trains its forecaster and planner offline on frames of an expert (SARL) crossing a
crowd of ORCA humans. :func:`collect_episodes` rolls any robot policy out in the batched
:class:`~gtfp.envs.CrowdNavEnv` and packs the steps into padded episodes; :func:`load_demonstrations`
caches that on disk as a TensorDict memmap keyed by a hash of everything that determines it, so a
second run reuses it; :func:`make_windows` cuts episodes into the history/future windows of the
key contract (:mod:`gtfp.keys`), and :func:`split_episodes` splits by episode, never through one.

``collect_episodes(..., workers=n)`` collects through ``torchrl.collectors.distributed.RayCollector``
instead: worker ``w`` runs envs ``[a_w, b_w)`` of the batch as one ``CrowdNavEnv(first_index=a_w)``
and draws the whole batch's execution noise, keeping its rows, so every env replays exactly the
episodes it has in the one-process collector; the driver numbers the trajectories as that
collector would (by start step, then env index) and keeps the same first ``episodes``. The result
is bit-equal to the local collector's as long as the policy's per-env output does not depend on
the rows batched with it (true of SARL and ORCA at 1 torch thread, ``tests/test_ray.py``).

Episode layout (``E`` episodes, ``L`` = the longest episode's steps, ``H`` humans):

=====================================  ==================  =====================================
key                                    shape               meaning
=====================================  ==================  =====================================
``("robot", "position"|"velocity")``   ``[E, L+1, 2]``     state at steps 0..L (padded by the last)
``("humans", "position"|"velocity")``  ``[E, L+1, H, 2]``  idem for every human
``("robot", "goal")``                  ``[E, 2]``          the robot's goal
``("humans", "goal")``                 ``[E, H, 2]``       each human's goal
``("robot", "action")``                ``[E, L, 2]``       commanded action (expert + noise; the env clips it to v_pref)
``("robot", "expert_action")``         ``[E, L, 2]``       clean expert action
``"length"``                           ``[E]``             steps taken (states 0..length exist)
``"event"``                            ``[E]``             1 success, 2 collision, 3 timeout
=====================================  ==================  =====================================
"""
from __future__ import annotations

import functools
import json
import math
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from tqdm.auto import tqdm

from gtfp import keys
from gtfp.atomic import SEAL, DamagedArtifact, plain_directory, seal_directory, verify_directory
from gtfp.cluster import check_fits, ray_cluster, require_ray
from gtfp.config import check_field, check_number, digest
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv
from gtfp.envs.outcome import SUCCESS

__all__ = ["DemoConfig", "ExecutionNoise", "collect_episodes", "demonstrations_entry", "load_demonstrations",
           "make_windows", "split_episodes"]

_STATE_KEYS = [
    ("robot", "position"),
    ("robot", "velocity"),
    ("humans", "position"),
    ("humans", "velocity"),
]
_FORMAT_VERSION = 1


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
    """

    episodes: int = 5000
    num_envs: int = 500
    noise: float = 0.2
    seed: int = 0
    split: list[float] = field(default_factory=lambda: [0.8, 0.1, 0.1])
    split_seed: int = 0
    keep_failed: bool = False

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


DEMO_SEED_LIMIT = 2**64
"""The demonstration seeds are below it: they seed torch generators and the CrowdNav cases, which take [0, 2**64)."""


_KEPT = (*_STATE_KEYS, ("robot", "action"), ("robot", "expert_action"), ("robot", "goal"), ("humans", "goal"),
         "episode_step", ("collector", "traj_ids"), *[("next", k) for k in _STATE_KEYS], ("next", "event"),
         ("next", "done"))
"""The collector entries an episode is packed from."""


def _max_steps(env_config: CrowdNavConfig) -> int:
    """The most steps an episode can take (CrowdNav tests its timeout before time advances)."""
    return math.ceil((env_config.time_limit - 1) / env_config.time_step) + 1


def collect_episodes(
    policy: TensorDictModuleBase,
    config: DemoConfig,
    env_config: CrowdNavConfig | None = None,
    *,
    progress: bool = True,
    workers: int = 0,
    worker_cpus: int = 1,
) -> TensorDict:
    """Roll ``policy`` out with a torchrl ``Collector`` until ``config.episodes`` episodes end.

    Episodes are the first ``episodes`` trajectories the collector *starts* (traj ids
    ``0..episodes-1``), not the first to finish, so short episodes are not over-represented.
    Returns the padded episode TensorDict described in the module docstring.

    Args:
        workers: 0 collects in this process; ``n >= 1`` through a ``RayCollector`` of ``n`` workers
            (``worker_cpus`` CPUs and torch threads each) on the connected Ray cluster, or on a local
            one started for the call, into the same episodes (the module docstring says how).
    """
    env_config = env_config or CrowdNavConfig()
    if workers:
        return _collect_on_ray(policy, config, env_config, workers, worker_cpus, progress)
    num_envs = min(config.num_envs, config.episodes)
    env = CrowdNavEnv(env_config, num_envs=num_envs, seed=config.seed)
    max_steps = _max_steps(env_config)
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
            chunks.append(flat.select(*_KEPT))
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
    return _pack_episodes(steps, config.episodes, max_steps)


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
    """The expert of envs ``[start, stop)``, noised as rows ``[start, stop)`` of the unsplit batch."""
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
        kept = flat.select(*_KEPT)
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


def _collect_on_ray(policy: TensorDictModuleBase, config: DemoConfig, env_config: CrowdNavConfig, workers: int,
                    worker_cpus: int, progress: bool) -> TensorDict:
    """:func:`collect_episodes` through a ``RayCollector`` over ``workers`` contiguous slices of the envs."""
    require_ray("collect_episodes(workers=...)")
    from torchrl.collectors.distributed import RayCollector

    num_envs = min(config.num_envs, config.episodes)
    if not 1 <= workers <= num_envs:
        raise ValueError(f"collect_episodes: workers must be in [1, {num_envs}] (one env each at least), got {workers}")
    bounds = [(num_envs * w // workers, num_envs * (w + 1) // workers) for w in range(workers)]
    max_steps = _max_steps(env_config)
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
    return _pack_episodes(selection.steps_of(first), config.episodes, max_steps)


def _pack_episodes(steps: TensorDict, episodes: int, max_steps: int) -> TensorDict:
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
    for key in _STATE_KEYS:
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


def demonstrations_entry(cache_dir: str | os.PathLike, policy_id: str, config: DemoConfig,
                         env_config: CrowdNavConfig | None = None) -> Path:
    """The cache folder of one demonstration set: named by the digest of everything that determines it."""
    env_config = env_config or CrowdNavConfig()
    key = digest({"policy": policy_id, "demo": config.collection(), "env": asdict(env_config), "v": _FORMAT_VERSION})
    return Path(cache_dir) / f"demos-{key}"


def load_demonstrations(
    policy: TensorDictModuleBase,
    policy_id: str,
    config: DemoConfig,
    env_config: CrowdNavConfig | None = None,
    *,
    cache_dir: str | os.PathLike,
    progress: bool = True,
    workers: int = 0,
) -> TensorDict:
    """Episodes from the on-disk cache, collecting and writing them atomically on a miss.

    An entry is sealed when complete (every file's size and checksum, :func:`gtfp.atomic.seal_directory`)
    and verified when read: a truncated, altered or half-written entry is collected again, into the
    same episodes (the collection is a function of its key). Its ``gtfp.json`` records what made it
    and the seconds the collection took (``collection_s``). It is read as tensors and JSON only
    (:func:`plain_directory`, ``allow_pickle=False``): an entry that holds a pickle is refused.

    Args:
        policy_id: a string that identifies the policy's behaviour (e.g. the hash of its
            checkpoint); it is part of the cache key with both configs.
        cache_dir: where entries ``demos-<hash>`` live (:func:`demonstrations_entry`).
        workers: collect a missing entry through a ``RayCollector`` of this many workers (0: in this
            process); the episodes are the same, so the entry's name does not depend on it.
    """
    env_config = env_config or CrowdNavConfig()
    final = demonstrations_entry(cache_dir, policy_id, config, env_config)
    if final.exists():
        try:
            entry = plain_directory(verify_directory(final), f"delete {final} to collect the demonstrations again")
            return TensorDict.load_memmap(entry, allow_pickle=False).to_tensordict()
        except DamagedArtifact as err:
            print(f"{err.path} is damaged ({err.why}); collecting the demonstrations again", flush=True)
            shutil.rmtree(final)
    start = time.perf_counter()
    episodes = collect_episodes(policy, config, env_config, progress=progress, workers=workers)
    meta = {"policy": policy_id, "demo": config.collection(), "env": asdict(env_config),
            "collection_s": time.perf_counter() - start, "workers": workers}
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=".tmp-demos-"))
    try:
        episodes.memmap(tmp / "data")
        (tmp / "data" / "gtfp.json").write_text(json.dumps(meta, default=str))
        seal_directory(tmp / "data")
        try:
            os.replace(tmp / "data", final)
        except OSError:
            # Another process wrote the same entry first (renaming onto a non-empty directory
            # fails); the entry is deterministic in its key, so keep theirs.
            if not (final / SEAL).exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return episodes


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
