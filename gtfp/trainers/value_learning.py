"""The generic part of SARL's training: a value network learnt from a replay memory, resumable, fed by collectors."""
from __future__ import annotations

import functools
import pickle
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from gtfp.atomic import DamagedArtifact, save_atomic, verify
from gtfp.cluster import check_fits, require_ray
from gtfp.config import changed_fields
from gtfp.data.episodes import EpisodeAssembler
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.transforms import joint_state_env
from gtfp.modules.sarl import SARLPolicy, SARLValueNet, not_plain_data, sarl_checkpoint
from gtfp.objectives.value import ValueRegressionLoss
from gtfp.trainers.sarl_config import SARLConfig
from gtfp.trainers.checkpoint import capture_rng_state, restore_rng_state

__all__ = ["STATE_KEY", "ValueLearner", "sgd_step"]

STATE_KEY = ("humans", "joint_state")
"""The joint state the value network reads (:class:`~gtfp.envs.transforms.JointStateTransform`)."""


def _worker_env(config: CrowdNavConfig, num_envs: int, seed: int, threads: int):
    """One Ray worker's training envs, with as many torch threads as it holds CPUs."""
    torch.set_num_threads(threads)
    return joint_state_env(config, num_envs, seed)


def sgd_step(loss: ValueRegressionLoss, optimizer: torch.optim.Optimizer, batch: TensorDict) -> float:
    """One optimizer step on the loss's ``loss_value``; its value."""
    value = loss(batch)["loss_value"]
    optimizer.zero_grad()
    value.backward()
    optimizer.step()
    return value.detach().item()


class ValueLearner:
    """A value network learnt from a replay memory: the network, its greedy policy, the memory, the SGD
    optimizer, the counters and RNGs in one resumable checkpoint, and the collectors that feed it.

    Args:
        cfg: the training config (:class:`~gtfp.trainers.sarl_config.SARLConfig`).
        evaluate: ``(policy, split, episodes) -> metrics`` on CrowdNav's fixed ``"val"`` / ``"test"``
            cases (e.g. :func:`gtfp.eval.closed_loop.policy_evaluator`); the metrics have ``to_json()``
            and ``summary(split)``.
        logger: a torchrl ``Logger`` (e.g. :func:`gtfp.loggers.make_logger`) or None.

    ``run_dir/checkpoint.pt`` (written atomically, verified against its checksum when read) holds the
    network, the memory, the optimizer, the full RNG state, the counters of ``state`` and the trained
    settings; a new learner on the same ``run_dir`` continues from it after checking that every trained
    setting is the saved one. What is trained, in which order, is the schedule's
    (:class:`gtfp.pipeline.sarl.SARLTraining`).
    """

    def __init__(self, cfg: SARLConfig, *, evaluate: Callable[[SARLPolicy, str, int], Any], logger=None):
        self.cfg, self.run_dir, self.evaluate, self.logger = cfg, Path(cfg.run_dir), evaluate, logger
        if cfg.env.backend == "ray":
            require_ray("env.backend=ray")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.run_dir / "checkpoint.pt"
        torch.set_num_threads(cfg.num_threads)
        torch.manual_seed(cfg.seed)
        self.env_config = cfg.env_config()
        self.value_net = SARLValueNet()
        module = TensorDictModule(self.value_net, in_keys=[STATE_KEY], out_keys=["state_value"])
        self.loss = ValueRegressionLoss(module, gamma=cfg.gamma, time_step=self.env_config.time_step)
        self.memory = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.memory_capacity), batch_size=cfg.il.batch_size)
        self.greedy = SARLPolicy(self.value_net, gamma=cfg.gamma, config=self.env_config)
        self.optimizer: torch.optim.Optimizer | None = None
        self._saved_optimizer: tuple[str, dict | None] | None = None
        self.state = dict(phase="il_collect", il_epoch=0, rl_episodes=0, credit=0.0, last_sync=0,
                          wall={}, history={"il_loss": [], "rl_loss": [], "val": []}, demos={})
        if self.ckpt_path.is_file():
            if not cfg.resume:
                raise FileExistsError(f"{self.ckpt_path} exists; set resume=true to continue it or use a new run_dir")
            self._load()

    # -- checkpoints

    def save(self) -> None:
        train = dict(self.state, loss=self.loss.state_dict(), memory=self.memory.state_dict(),
                     optimizer=None if self.optimizer is None else self.optimizer.state_dict(),
                     optimizer_phase=self.state["phase"], rng=capture_rng_state(),
                     config=self.cfg.trained_settings())
        save_atomic(sarl_checkpoint(self.greedy, train=train), self.ckpt_path)

    def _load(self) -> None:
        remedy = f"delete {self.ckpt_path} to train from scratch"
        verify(self.ckpt_path, remedy)
        try:
            train = torch.load(self.ckpt_path, map_location="cpu", weights_only=True)["train"]
        except pickle.UnpicklingError as err:
            raise DamagedArtifact(self.ckpt_path, not_plain_data(err), remedy) from None
        except Exception as err:
            raise DamagedArtifact(self.ckpt_path, f"torch.load failed ({err})", remedy) from None
        diff = changed_fields(train["config"], self.cfg.trained_settings())
        if diff:
            raise ValueError(f"cannot resume {self.ckpt_path}: trained settings differ from the saved run: "
                             f"{'; '.join(diff)} (only rl.episodes and run-local fields may change); use a new run_dir")
        self.loss.load_state_dict(train["loss"])
        self.memory.load_state_dict(train["memory"])
        restore_rng_state(train["rng"])
        self._saved_optimizer = (train["optimizer_phase"], train["optimizer"])
        self.state = {k: train[k] for k in self.state}
        print(f"resumed from {self.ckpt_path}: phase {self.state['phase']}, IL epoch {self.state['il_epoch']}, "
              f"RL episode {self.state['rl_episodes']}")

    def _optimizer(self, lr: float) -> torch.optim.Optimizer:
        """A fresh SGD, as CrowdNav creates one whenever it sets a learning rate (restored on resume)."""
        optimizer = torch.optim.SGD(list(self.loss.value_network_params.flatten_keys().values()), lr=lr,
                                    momentum=self.cfg.momentum)
        saved = self._saved_optimizer
        if saved is not None and saved[0] == self.state["phase"] and saved[1] is not None:
            optimizer.load_state_dict(saved[1])
        self._saved_optimizer = None
        return optimizer

    def _log(self, values: dict[str, float]) -> None:
        """Log ``values`` at the run's one step: IL epochs done plus RL episodes done, which only grows across the
        phases (a logger's step must); ``il/epoch`` and ``rl/episode`` go with every record, as axes of their own."""
        if self.logger is not None:
            il_epoch, episodes = self.state["il_epoch"], self.state["rl_episodes"]
            self.logger.log_metrics({**values, "il/epoch": il_epoch, "rl/episode": episodes}, step=il_epoch + episodes)

    def _timed(self, phase: str, start: float) -> None:
        self.state["wall"][phase] = self.state["wall"].get(phase, 0.0) + time.perf_counter() - start

    def _collector(self, policy, seed: int):
        """``num_envs x frames_per_env`` transitions per worker per batch (a MultiSyncCollector when
        ``num_collectors > 1``, a RayCollector with ``env.backend=ray``)."""
        env = self.cfg.env
        if env.backend == "ray":
            return self._ray_collector(policy, seed)
        make_env = functools.partial(joint_state_env, self.env_config, env.num_envs, seed)
        multi = env.num_collectors > 1
        collector = Collector(make_env if multi else make_env(), policy,
                              frames_per_batch=env.num_envs * env.frames_per_env * env.num_collectors,
                              total_frames=-1, auto_register_policy_transforms=False,
                              **(dict(num_collectors=env.num_collectors, sync=True) if multi else {}))
        collector.set_seed(seed)
        return collector

    def _ray_collector(self, policy, seed: int):
        """A sync ``RayCollector``: ``[num_collectors, num_envs, frames_per_env]`` per batch, seeded as the
        MultiSyncCollector is (worker ``w`` continues from the seed worker ``w - 1`` returns)."""
        from torchrl.collectors.distributed import RayCollector

        env, threads = self.cfg.env, self.cfg.num_threads
        check_fits(threads, env.num_collectors, f"env.num_collectors={env.num_collectors} x num_threads={threads}")
        make_env = functools.partial(_worker_env, self.env_config, env.num_envs, seed, threads)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*weight", category=UserWarning)  # ORCA has no weights
            collector = RayCollector([make_env] * env.num_collectors, policy,
                                     frames_per_batch=env.num_envs * env.frames_per_env * env.num_collectors,
                                     total_frames=2**62, num_collectors=env.num_collectors, sync=True,
                                     remote_configs={"num_cpus": threads},
                                     collector_kwargs=[{"auto_register_policy_transforms": False}
                                                       for _ in range(env.num_collectors)])
            collector.set_seed(seed)
            collector.update_policy_weights_(policy)
        return collector

    def _assembler(self) -> EpisodeAssembler:
        return EpisodeAssembler([STATE_KEY, ("robot", "v_pref"), ("next", *STATE_KEY), ("next", "reward")])
