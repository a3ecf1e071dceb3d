"""Expert demonstrations on CrowdNav: collected with a torchrl ``Collector``, cached on disk.

Four files: :mod:`gtfp.data.collection` (the config, the execution noise, this process's collector),
:mod:`gtfp.data.ray_collection` (the same episodes through Ray), this one (:func:`collect_episodes`
and the cache) and :mod:`gtfp.data.windows` (the windows and the split).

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

import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from gtfp.atomic import SEAL, DamagedArtifact, plain_directory, seal_directory, verify_directory
from gtfp.config import digest
from gtfp.data.collection import DemoConfig, collect_local
from gtfp.data.ray_collection import collect_on_ray
from gtfp.envs.config import CrowdNavConfig

__all__ = ["collect_episodes", "demonstrations_entry", "load_demonstrations"]

_FORMAT_VERSION = 1
"""The cache entry's layout version."""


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
        return collect_on_ray(policy, config, env_config, workers, worker_cpus, progress)
    return collect_local(policy, config, env_config, progress)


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
