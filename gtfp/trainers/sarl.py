"""SARL trained from scratch with CrowdNav's schedule (imitation learning, then RL), in parallel envs, resumable.

Schedule (CrowdNav's ``train.py`` / ``train.config``):

1. **Imitation learning.** ``il.episodes`` episodes of the ORCA robot (safety space 0.15) on
   train cases; the transitions of successful and collided episodes go to a FIFO memory of
   ``memory_capacity`` with their Monte-Carlo value targets (CrowdNav overflows its 100k memory
   with ~135k IL transitions, so does this). Then ``il.epochs`` shuffled passes over the memory
   with SGD (momentum 0.9) at ``il.lr``, batch ``il.batch_size``.
2. **RL.** The target network is synced to the IL model, then every ``rl.target_update_interval``
   completed episodes. Episodes run epsilon-greedy (``epsilon_start -> epsilon_end`` linearly over
   ``epsilon_decay`` episodes) with the online network; an episode's transitions are stored
   only when it ends in success or collision, with one-step TD targets from the target network
   of that moment (frozen). Validation on CrowdNav's val cases every ``val_interval`` episodes
   (episode 0 included); a final greedy test on the test cases.

Mapping "one episode, then 100 batches" onto parallel envs: the collector yields ``num_envs x
frames_per_env`` transitions; for every episode completed in that batch (any outcome, as CrowdNav
counts them) the learner owes ``rl.batches_per_episode`` minibatches and runs them before the
next collection (fractions carry over). The update-to-episode ratio is therefore exactly the
configured one; the policy acting lags by at most ``frames_per_env`` steps instead of one
episode, and epsilon and target syncs advance per batch from the completed-episode count.

Collectors (``env.backend``): ``local`` is one process, or a torchrl ``MultiSyncCollector`` of
``env.num_collectors`` processes; ``ray`` is a ``torchrl.collectors.distributed.RayCollector`` of
``env.num_collectors`` workers of ``num_threads`` CPUs each, in sync mode (a batch holds every
worker's slice, the weights go out after each), on the connected Ray cluster or a local one
(``RAY_ADDRESS`` names a running cluster). The two backends explore with different random
streams, so ``env.backend`` is a trained setting.

Resume: ``run_dir/checkpoint.pt`` (written atomically, verified against its checksum when read) holds the network, target network,
optimizer, memory, the full RNG state (Python, NumPy, torch), counters and the config; it is
written after IL collection, after every IL epoch and every ``checkpoint_interval`` RL episodes.
A new :class:`SARLTraining` on the same ``run_dir`` continues from it (episodes in flight at the
kill are dropped and recollected) after checking that every trained setting is the saved one
(``rl.episodes`` may grow: a longer schedule continues a finished run).
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import pickle
import time
import warnings
from pathlib import Path
from typing import Any, Callable, ClassVar

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SamplerWithoutReplacement
from tqdm.auto import tqdm

from gtfp.atomic import DamagedArtifact, save_atomic, save_json_atomic, verify
from gtfp.cluster import check_fits, ray_cluster, require_ray
from gtfp.config import changed_fields, check_field, check_number, config_dict
from gtfp.data.episodes import EpisodeAssembler
from gtfp.envs.config import SCENARIOS, CrowdNavConfig
from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.envs.transforms import joint_state_env
from gtfp.loggers import LoggerSection
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import SARLPolicy, SARLValueNet, not_plain_data, sarl_checkpoint
from gtfp.objectives.value import ValueRegressionLoss, monte_carlo_returns
from gtfp.trainers.checkpoint import capture_rng_state, restore_rng_state

__all__ = ["BACKENDS", "ILSection", "RLSection", "SARLConfig", "SARLEnvSection", "SARLTraining", "epsilon_at"]

STATE_KEY = ("humans", "joint_state")
BACKENDS = ("local", "ray")
"""Where the collector workers run: this machine's processes, or Ray workers (:mod:`gtfp.cluster`)."""


@dataclasses.dataclass
class SARLEnvSection:
    """The parallel training envs, the collector workers and the collector rhythm."""

    num_envs: int
    frames_per_env: int
    num_collectors: int
    backend: str
    scenario: str
    human_num: int
    robot_visible: bool

    def __post_init__(self):
        for name in ("num_envs", "frames_per_env", "num_collectors", "human_num"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_field("backend", self.backend in BACKENDS, f"one of {BACKENDS}", self.backend)
        check_field("scenario", self.scenario in SCENARIOS, f"one of {SCENARIOS}", self.scenario)


@dataclasses.dataclass
class ILSection:
    """Imitation learning from the ORCA robot."""

    episodes: int
    safety_space: float
    epochs: int
    lr: float
    batch_size: int

    def __post_init__(self):
        for name in ("episodes", "epochs"):
            check_field(name, getattr(self, name) >= 0, ">= 0", getattr(self, name))
        check_number("safety_space", self.safety_space, low=0)
        check_number("lr", self.lr, low=0, low_open=True)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)


@dataclasses.dataclass
class RLSection:
    """Epsilon-greedy RL with one-step TD targets from a periodically synced target network."""

    episodes: int
    lr: float
    batch_size: int
    batches_per_episode: float
    epsilon_start: float
    epsilon_end: float
    epsilon_decay: int
    target_update_interval: int
    low_precision_collection: bool

    def __post_init__(self):
        check_field("episodes", self.episodes >= 0, ">= 0", self.episodes)
        check_number("lr", self.lr, low=0, low_open=True)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)
        check_number("batches_per_episode", self.batches_per_episode, low=0)
        for name in ("epsilon_start", "epsilon_end"):
            check_number(name, getattr(self, name), low=0, high=1)
        for name in ("epsilon_decay", "target_update_interval"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))


@dataclasses.dataclass
class SARLConfig:
    """``recipes/train_sarl.yaml``."""

    seed: int
    run_dir: str
    resume: bool
    num_threads: int
    gamma: float
    momentum: float
    memory_capacity: int
    checkpoint_interval: int
    val_interval: int
    val_episodes: int
    test_episodes: int
    progress_bar: bool
    env: SARLEnvSection
    il: ILSection
    rl: RLSection
    logger: LoggerSection

    RUN_LOCAL: ClassVar[tuple[str, ...]] = ("run_dir", "resume", "num_threads", "progress_bar", "checkpoint_interval",
                                            "val_interval", "val_episodes", "test_episodes", "logger")
    """Fields a resumed run may change: none of them changes what is trained."""

    def __post_init__(self):
        check_field("seed", self.seed >= 0, ">= 0", self.seed)
        check_field("run_dir", bool(self.run_dir), "a non-empty path", self.run_dir)
        check_field("num_threads", self.num_threads >= 1, ">= 1", self.num_threads)
        check_number("gamma", self.gamma, low=0, high=1, low_open=True)
        check_number("momentum", self.momentum, low=0, high=1, high_open=True)
        for name in ("memory_capacity", "checkpoint_interval", "val_interval"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_field("val_episodes", 0 <= self.val_episodes <= 100, "in [0, 100]", self.val_episodes)
        check_field("test_episodes", 0 <= self.test_episodes <= 500, "in [0, 500]", self.test_episodes)

    def env_config(self) -> CrowdNavConfig:
        return CrowdNavConfig(scenario=self.env.scenario, human_num=self.env.human_num,
                              robot_visible=self.env.robot_visible)

    def trained_settings(self) -> dict:
        """What a resumed run must share with the saved one (``rl.episodes`` may grow, so it is left out;
        ``env.backend`` only when not ``local``, so that runs saved before it existed still resume)."""
        values = {k: v for k, v in config_dict(self).items() if k not in self.RUN_LOCAL}
        values["rl"] = {k: v for k, v in values["rl"].items() if k != "episodes"}
        if values["env"]["backend"] == "local":
            del values["env"]["backend"]
        return values


def epsilon_at(rl: RLSection, episode: int) -> float:
    """CrowdNav's linear epsilon decay over ``epsilon_decay`` episodes, then constant."""
    if episode < rl.epsilon_decay:
        return rl.epsilon_start + (rl.epsilon_end - rl.epsilon_start) * episode / rl.epsilon_decay
    return rl.epsilon_end


def _worker_env(config: CrowdNavConfig, num_envs: int, seed: int, threads: int):
    """One Ray worker's training envs, with as many torch threads as it holds CPUs."""
    torch.set_num_threads(threads)
    return joint_state_env(config, num_envs, seed)


def _sgd_step(loss: ValueRegressionLoss, optimizer: torch.optim.Optimizer, batch: TensorDict) -> float:
    value = loss(batch)["loss_value"]
    optimizer.zero_grad()
    value.backward()
    optimizer.step()
    return value.detach().item()


class SARLTraining:
    """The run's state (network, target, memory, counters) and its three phases; resumable.

    Args:
        cfg: the training config.
        evaluate: ``(policy, phase, episodes) -> metrics`` on CrowdNav's fixed ``"val"`` / ``"test"``
            cases (e.g. :func:`gtfp.eval.closed_loop.policy_evaluator`); the metrics have ``to_json()``
            and ``summary(phase)``.
        logger: a torchrl ``Logger`` (e.g. :func:`gtfp.loggers.make_logger`) or None.

    ``run()`` writes ``run_dir/sarl.pt`` (the greedy policy) and ``run_dir/metrics.json`` and
    returns the summary; ``SARLPolicy.from_checkpoint`` loads the weights.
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

    def _log(self, values: dict[str, float], step: int) -> None:
        if self.logger is not None:
            self.logger.log_metrics(values, step=step)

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

    # -- phases

    def collect_demonstrations(self) -> None:
        """IL data: ORCA-robot episodes, Monte-Carlo targets, pushed in completion order."""
        cfg, start = self.cfg, time.perf_counter()
        policy = ORCARobotPolicy(cfg.il.safety_space, time_step=self.env_config.time_step)
        collector = self._collector(policy, seed=int(torch.randint(0, 2**31, ())))
        assembler, events, lengths = self._assembler(), [], []
        bar = tqdm(total=cfg.il.episodes, desc="IL demos", disable=not cfg.progress_bar, unit="ep")
        done = 0
        for batch in collector:
            stored, ev, ln = assembler.add(batch, limit=cfg.il.episodes - done)
            if stored.shape[0]:
                discount = self.loss.discount(stored.get(("robot", "v_pref"))).squeeze(-1)
                target = monte_carlo_returns(stored.get(("next", "reward")).squeeze(-1), discount,
                                             stored.get("episode"), stored.get("episode_step").squeeze(-1))
                self.memory.extend(TensorDict({STATE_KEY: stored.get(STATE_KEY), "value_target": target.unsqueeze(-1)},
                                              batch_size=stored.batch_size))
            events.append(ev)
            lengths.append(ln)
            done += ev.numel()
            bar.update(ev.numel())
            if done >= cfg.il.episodes:
                break
        collector.shutdown()
        bar.close()
        events, lengths = torch.cat(events), torch.cat(lengths)
        success = events == SUCCESS
        demos = dict(episodes=done, success_rate=success.double().mean().item(),
                     collision_rate=(events == COLLISION).double().mean().item(),
                     timeout_rate=(events == TIMEOUT).double().mean().item(),
                     nav_time=lengths[success].double().mean().item() * self.env_config.time_step
                     if success.any() else self.env_config.time_limit,
                     memory=len(self.memory))
        print(f"IL demonstrations: {demos}")
        self._log({f"il/demo_{k}": v for k, v in demos.items()}, step=0)
        self.state.update(phase="il_train", demos=demos)
        self._timed("il_collect", start)
        self.save()

    def imitation_learning(self) -> None:
        """``il.epochs`` shuffled passes over the memory at ``il.lr``."""
        cfg = self.cfg
        if len(self.memory) == 0 and cfg.il.epochs:
            raise RuntimeError("imitation learning: the memory is empty (no successful or collided demonstration)")
        self.optimizer = self._optimizer(cfg.il.lr)
        self.memory.set_sampler(SamplerWithoutReplacement(drop_last=False))
        bar = tqdm(total=cfg.il.epochs, initial=self.state["il_epoch"], desc="IL epochs",
                   disable=not cfg.progress_bar, unit="epoch")
        while self.state["il_epoch"] < cfg.il.epochs:
            start = time.perf_counter()
            losses = [_sgd_step(self.loss, self.optimizer, batch) for batch in self.memory]
            epoch_loss = sum(losses) / len(losses)
            self.state["il_epoch"] += 1
            self.state["history"]["il_loss"].append(epoch_loss)
            self._log({"il/loss": epoch_loss}, step=self.state["il_epoch"])
            bar.update(1)
            bar.set_postfix(loss=f"{epoch_loss:.4g}")
            self._timed("il_train", start)
            self.save()
        bar.close()
        self.loss.sync_target()
        self.optimizer = None
        self.state.update(phase="rl")
        self.save()

    def validate(self, episode: int) -> None:
        if not self.cfg.val_episodes:
            return
        metrics = self.evaluate(self.greedy, "val", self.cfg.val_episodes)
        self.state["history"]["val"].append(dict(episode=episode, **metrics.to_json()))
        self._log({f"val/{k}": v for k, v in metrics.to_json().items() if v is not None}, step=episode)
        tqdm.write(f"episode {episode}: " + metrics.summary("VAL").replace("\n", "; "))

    def reinforcement_learning(self) -> None:
        """Epsilon-greedy episodes in parallel envs, ``batches_per_episode`` SGD steps per completed episode."""
        cfg, rl = self.cfg, self.cfg.rl
        self.optimizer = self._optimizer(rl.lr)
        self.memory.set_sampler(RandomSampler())
        actor = SARLPolicy(self.value_net, gamma=cfg.gamma, config=self.env_config,
                           epsilon=epsilon_at(rl, self.state["rl_episodes"]), low_precision=rl.low_precision_collection)
        collector = self._collector(actor, seed=int(torch.randint(0, 2**31, ())))
        assembler = self._assembler()
        bar = tqdm(total=rl.episodes, initial=self.state["rl_episodes"], desc="RL", disable=not cfg.progress_bar,
                   unit="ep")
        start = time.perf_counter()
        if self.state["rl_episodes"] == 0:
            self.validate(0)
        next_val = (self.state["rl_episodes"] // cfg.val_interval + 1) * cfg.val_interval
        next_ckpt = (self.state["rl_episodes"] // cfg.checkpoint_interval + 1) * cfg.checkpoint_interval
        for batch in collector:
            episodes = self.state["rl_episodes"]
            stored, events, _ = assembler.add(batch, limit=rl.episodes - episodes)
            if stored.shape[0]:
                target = self.loss.td_targets(stored)
                self.memory.extend(TensorDict({STATE_KEY: stored.get(STATE_KEY), "value_target": target},
                                              batch_size=stored.batch_size))
            episodes += events.numel()
            self.state["credit"] += rl.batches_per_episode * events.numel()
            steps = int(self.state["credit"])
            self.state["credit"] -= steps
            if not len(self.memory):
                steps = 0
            losses = [_sgd_step(self.loss, self.optimizer, self.memory.sample(rl.batch_size)) for _ in range(steps)]
            if episodes // rl.target_update_interval > self.state["last_sync"] // rl.target_update_interval:
                self.loss.sync_target()
                self.state["last_sync"] = episodes
            self.state["rl_episodes"] = episodes
            actor.epsilon = epsilon_at(rl, episodes)
            collector.update_policy_weights_()
            if losses:
                mean = sum(losses) / len(losses)
                self.state["history"]["rl_loss"].append((episodes, mean))
                self._log({"rl/loss": mean, "rl/epsilon": actor.epsilon, "rl/memory": len(self.memory),
                           "rl/success_rate": (events == SUCCESS).double().mean().item()}, step=episodes)
                bar.set_postfix(loss=f"{mean:.3g}", eps=f"{actor.epsilon:.2f}")
            bar.update(events.numel())
            if episodes >= next_val or episodes >= rl.episodes:
                self.validate(episodes)
                next_val += cfg.val_interval
            if episodes >= next_ckpt or episodes >= rl.episodes:
                self._timed("rl", start)
                start = time.perf_counter()
                self.save()
                next_ckpt += cfg.checkpoint_interval
            if episodes >= rl.episodes:
                break
        collector.shutdown()
        bar.close()
        self._timed("rl", start)
        self.optimizer = None
        self.state.update(phase="done")
        self.save()

    def run(self) -> dict[str, Any]:
        """Run (or finish) every phase; write ``sarl.pt`` and ``metrics.json`` atomically; return the summary."""
        with ray_cluster(what="env.backend=ray") if self.cfg.env.backend == "ray" else contextlib.nullcontext():
            if self.state["phase"] == "il_collect":
                self.collect_demonstrations()
            if self.state["phase"] == "il_train":
                self.imitation_learning()
            if self.state["phase"] == "done" and self.cfg.rl.episodes > self.state["rl_episodes"]:
                self.state["phase"] = "rl"  # a longer schedule continues a finished run
            if self.state["phase"] == "rl" and self.cfg.rl.episodes > self.state["rl_episodes"]:
                self.reinforcement_learning()
        self.state["phase"] = "done"
        weights = self.run_dir / "sarl.pt"
        save_atomic(sarl_checkpoint(self.greedy, trained_with=config_dict(self.cfg)), weights)
        summary: dict[str, Any] = dict(weights=str(weights), demos=self.state["demos"], wall_s=self.state["wall"],
                                       history=self.state["history"])
        if self.cfg.test_episodes:
            metrics = self.evaluate(self.greedy, "test", self.cfg.test_episodes)
            print(metrics.summary("TEST"))
            summary["test"] = metrics.to_json()
            self._log({f"test/{k}": v for k, v in metrics.to_json().items() if v is not None},
                      step=self.state["rl_episodes"])
        save_json_atomic(summary, self.run_dir / "metrics.json")
        return summary
