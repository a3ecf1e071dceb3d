"""Train SARL from scratch with CrowdNav's schedule, in parallel envs; write ``run_dir/sarl.pt``.

Usage::

    python recipes/train_sarl.py [--config recipes/train_sarl.yaml] [section.field=value ...]

Schedule (CrowdNav's ``train.py`` / ``train.config``):

1. **Imitation learning.** ``il.episodes`` episodes of the ORCA robot (safety space 0.15) on
   train scenes; the transitions of successful and collided episodes go to a FIFO memory of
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
CrowdNav's 100 batches per episode (1M SGD steps) take hours on 2 cores, so the shipped YAML
keeps every other number and sets ``batches_per_episode: 15``.

Checkpoints (``run_dir/checkpoint.pt``, written atomically) hold the network, target network,
optimizer, memory, RNG state and counters: after IL collection, after every IL epoch and every
``checkpoint_interval`` RL episodes. Re-running the same command resumes from the last one
(episodes in flight at the kill are dropped and recollected).
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SamplerWithoutReplacement
from tqdm import tqdm

from gtfp.config import check_field
from gtfp.config import load_config as _load_config
from gtfp.envs.crowd_nav import SCENARIOS, CrowdNavConfig
from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.envs.transforms import joint_state_env
from gtfp.eval.closed_loop import evaluate_policy
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import SARLPolicy, SARLValueNet, sarl_checkpoint
from gtfp.objectives.value import ValueRegressionLoss, monte_carlo_returns
from gtfp.atomic import save_atomic

DEFAULT_CONFIG = Path(__file__).with_suffix(".yaml")
STATE_KEY = ("humans", "joint_state")


# ============================================================================ Config


@dataclasses.dataclass
class EnvSection:
    num_envs: int = 64
    frames_per_env: int = 8
    num_collectors: int = 1
    scenario: str = "circle_crossing"
    human_num: int = 5
    robot_visible: bool = False

    def __post_init__(self):
        for name in ("num_envs", "frames_per_env", "num_collectors", "human_num"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_field("scenario", self.scenario in SCENARIOS, f"one of {SCENARIOS}", self.scenario)


@dataclasses.dataclass
class ILSection:
    episodes: int = 3000
    safety_space: float = 0.15
    epochs: int = 50
    lr: float = 0.01
    batch_size: int = 100

    def __post_init__(self):
        for name in ("episodes", "epochs"):
            check_field(name, getattr(self, name) >= 0, ">= 0", getattr(self, name))
        check_field("safety_space", self.safety_space >= 0, ">= 0", self.safety_space)
        check_field("lr", self.lr > 0, "> 0", self.lr)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)


@dataclasses.dataclass
class RLSection:
    episodes: int = 10000
    lr: float = 0.001
    batch_size: int = 100
    batches_per_episode: float = 15.0
    epsilon_start: float = 0.5
    epsilon_end: float = 0.1
    epsilon_decay: int = 4000
    target_update_interval: int = 50
    low_precision_collection: bool = True

    def __post_init__(self):
        check_field("episodes", self.episodes >= 0, ">= 0", self.episodes)
        check_field("lr", self.lr > 0, "> 0", self.lr)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)
        check_field("batches_per_episode", self.batches_per_episode >= 0, ">= 0", self.batches_per_episode)
        for name in ("epsilon_start", "epsilon_end"):
            check_field(name, 0 <= getattr(self, name) <= 1, "in [0, 1]", getattr(self, name))
        for name in ("epsilon_decay", "target_update_interval"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))


@dataclasses.dataclass
class TrainSARLConfig:
    seed: int = 0
    run_dir: str = "runs/train_sarl"
    resume: bool = True
    num_threads: int = 1
    gamma: float = 0.9
    momentum: float = 0.9
    memory_capacity: int = 100000
    checkpoint_interval: int = 500
    val_interval: int = 1000
    val_episodes: int = 100
    test_episodes: int = 500
    progress_bar: bool = True
    wandb: bool = True
    project: str = "gtfp"
    env: EnvSection = dataclasses.field(default_factory=EnvSection)
    il: ILSection = dataclasses.field(default_factory=ILSection)
    rl: RLSection = dataclasses.field(default_factory=RLSection)

    def __post_init__(self):
        check_field("seed", self.seed >= 0, ">= 0", self.seed)
        check_field("run_dir", bool(self.run_dir), "a non-empty path", self.run_dir)
        check_field("num_threads", self.num_threads >= 1, ">= 1", self.num_threads)
        check_field("gamma", 0 < self.gamma <= 1, "in (0, 1]", self.gamma)
        check_field("momentum", 0 <= self.momentum < 1, "in [0, 1)", self.momentum)
        for name in ("memory_capacity", "checkpoint_interval", "val_interval"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_field("val_episodes", 0 <= self.val_episodes <= 100, "in [0, 100]", self.val_episodes)
        check_field("test_episodes", 0 <= self.test_episodes <= 500, "in [0, 500]", self.test_episodes)

    def env_config(self) -> CrowdNavConfig:
        return CrowdNavConfig(scenario=self.env.scenario, human_num=self.env.human_num,
                              robot_visible=self.env.robot_visible)


def load_config(path: str | Path = DEFAULT_CONFIG, overrides: Sequence[str] = ()) -> TrainSARLConfig:
    """The YAML at ``path`` with ``section.field=value`` overrides (values parsed as YAML), validated."""
    return _load_config(TrainSARLConfig, path, overrides)


# ============================================================================ Environment and collector


def make_env(cfg: TrainSARLConfig, seed: int):
    """A factory of one batched CrowdNav env on train scenes with SARL's joint state (picklable, for
    the workers of a multi-process collector)."""
    return functools.partial(joint_state_env, cfg.env_config(), cfg.env.num_envs, seed)


def make_collector(cfg: TrainSARLConfig, policy, seed: int) -> Collector:
    """A torchrl collector of ``num_envs x frames_per_env`` transitions per batch (multi-process when
    ``env.num_collectors > 1``)."""
    multi = cfg.env.num_collectors > 1
    frames = cfg.env.num_envs * cfg.env.frames_per_env * cfg.env.num_collectors
    collector = Collector(
        make_env(cfg, seed) if multi else make_env(cfg, seed)(), policy,
        frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=False,
        **(dict(num_collectors=cfg.env.num_collectors, sync=True) if multi else {}),
    )
    collector.set_seed(seed)
    return collector


class EpisodeAssembler:
    """Holds the transitions of running episodes until they end, across collector batches.

    Episodes are told apart by ``("collector", "traj_ids")`` (and the worker index of a multi
    collector). When an episode ends, all its transitions leave; those of successes and
    collisions are returned, timeouts are dropped (CrowdNav stores neither in IL nor RL).
    """

    KEYS = [STATE_KEY, ("robot", "v_pref"), "step_count", ("next", *STATE_KEY), ("next", "reward"),
            ("next", "done"), ("next", "event")]

    def __init__(self):
        self.pending: TensorDict | None = None

    def add(self, batch: TensorDict, limit: int | None = None) -> tuple[TensorDict, torch.Tensor, torch.Tensor]:
        """Add a collector batch ``[*W, N, T]``; returns the stored-kind transitions of the episodes
        that ended ``[M]`` and the ``event`` and length of each ended episode ``[K]`` (at most
        ``limit`` episodes, lowest ids first; the rest are discarded)."""
        ids = batch.get(("collector", "traj_ids"))
        if batch.batch_dims == 3:  # MultiSyncCollector stacks workers in front
            ids = ids * batch.shape[0] + torch.arange(batch.shape[0]).view(-1, 1, 1)
        flat = batch.select(*self.KEYS).reshape(-1)
        flat.set("episode", ids.reshape(-1))
        pool = flat if self.pending is None else torch.cat([self.pending, flat])
        ended = pool.get(("next", "done")).squeeze(-1)
        ended_ids, events = pool.get("episode")[ended], pool.get(("next", "event"))[ended].squeeze(-1)
        lengths = pool.get("step_count")[ended].squeeze(-1) + 1
        order = ended_ids.argsort()
        counted = order[: limit] if limit is not None else order
        keep = (events[counted] == SUCCESS) | (events[counted] == COLLISION)
        stored = torch.isin(pool.get("episode"), ended_ids[counted][keep])
        self.pending = pool[~torch.isin(pool.get("episode"), ended_ids)]
        return pool[stored], events[counted], lengths[counted]


# ============================================================================ Model, loss, memory


def make_loss(value_net: SARLValueNet, cfg: TrainSARLConfig) -> ValueRegressionLoss:
    module = TensorDictModule(value_net, in_keys=[STATE_KEY], out_keys=["state_value"])
    return ValueRegressionLoss(module, gamma=cfg.gamma, time_step=cfg.env_config().time_step)


def make_memory(cfg: TrainSARLConfig) -> TensorDictReplayBuffer:
    """CrowdNav's FIFO memory of ``(joint state [H, 13], value_target [1])``."""
    return TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.memory_capacity), batch_size=cfg.il.batch_size)


def make_optimizer(loss: ValueRegressionLoss, lr: float, momentum: float) -> torch.optim.SGD:
    """A fresh SGD, as CrowdNav creates one whenever it sets a learning rate."""
    return torch.optim.SGD(list(loss.value_network_params.flatten_keys().values()), lr=lr, momentum=momentum)


def make_logger(cfg: TrainSARLConfig, run_dir: Path):
    if not cfg.wandb:
        return None
    from torchrl.record.loggers import WandbLogger

    logger = WandbLogger(exp_name="train_sarl", offline=True, save_dir=str(run_dir), project=cfg.project,
                         log_env_packages=False)
    logger.log_hparams(dataclasses.asdict(cfg))
    return logger


def epsilon_at(cfg: TrainSARLConfig, episode: int) -> float:
    """CrowdNav's linear epsilon decay over ``epsilon_decay`` episodes, then constant."""
    rl = cfg.rl
    if episode < rl.epsilon_decay:
        return rl.epsilon_start + (rl.epsilon_end - rl.epsilon_start) * episode / rl.epsilon_decay
    return rl.epsilon_end


def sgd_step(loss: ValueRegressionLoss, optimizer: torch.optim.Optimizer, batch: TensorDict) -> float:
    value = loss(batch)["loss_value"]
    optimizer.zero_grad()
    value.backward()
    optimizer.step()
    return value.detach().item()


# ============================================================================ Training


class SARLTraining:
    """The run's state (network, target, memory, counters) and its three phases; resumable."""

    def __init__(self, cfg: TrainSARLConfig):
        self.cfg, self.run_dir = cfg, Path(cfg.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.run_dir / "checkpoint.pt"
        torch.set_num_threads(cfg.num_threads)
        torch.manual_seed(cfg.seed)
        self.env_config = cfg.env_config()
        self.value_net = SARLValueNet()
        self.loss = make_loss(self.value_net, cfg)
        self.memory = make_memory(cfg)
        self.greedy = SARLPolicy(self.value_net, gamma=cfg.gamma, config=self.env_config)
        self.optimizer: torch.optim.Optimizer | None = None
        self._saved_optimizer: tuple[str, dict | None] | None = None
        self.state = dict(phase="il_collect", il_epoch=0, rl_episodes=0, credit=0.0, last_sync=0,
                          wall={}, history={"il_loss": [], "rl_loss": [], "val": []}, demos={})
        self.logger = None
        if cfg.resume and self.ckpt_path.is_file():
            self._load()

    # -- checkpoints

    def save(self) -> None:
        train = dict(self.state, loss=self.loss.state_dict(), memory=self.memory.state_dict(),
                     optimizer=None if self.optimizer is None else self.optimizer.state_dict(),
                     optimizer_phase=self.state["phase"], rng=torch.get_rng_state(),
                     config=dataclasses.asdict(self.cfg))
        save_atomic(sarl_checkpoint(self.greedy, train=train), self.ckpt_path)

    def _load(self) -> None:
        ckpt = torch.load(self.ckpt_path, map_location="cpu", weights_only=False)
        train = ckpt["train"]
        self.loss.load_state_dict(train["loss"])
        self.memory.load_state_dict(train["memory"])
        torch.set_rng_state(train["rng"])
        self._saved_optimizer = (train["optimizer_phase"], train["optimizer"])
        self.state = {k: train[k] for k in self.state}
        print(f"resumed from {self.ckpt_path}: phase {self.state['phase']}, IL epoch {self.state['il_epoch']}, "
              f"RL episode {self.state['rl_episodes']}")

    def _optimizer(self, lr: float) -> torch.optim.Optimizer:
        optimizer = make_optimizer(self.loss, lr, self.cfg.momentum)
        saved = self._saved_optimizer
        if saved is not None and saved[0] == self.state["phase"] and saved[1] is not None:
            optimizer.load_state_dict(saved[1])
        self._saved_optimizer = None
        return optimizer

    def _log(self, values: dict[str, float], step: int) -> None:
        if self.logger is not None:
            for name, value in values.items():
                self.logger.log_scalar(name, value, step=step)

    def _timed(self, phase: str, start: float) -> None:
        self.state["wall"][phase] = self.state["wall"].get(phase, 0.0) + time.perf_counter() - start

    # -- phases

    def collect_demonstrations(self) -> None:
        """IL data: ORCA-robot episodes, Monte-Carlo targets, pushed in completion order."""
        cfg, start = self.cfg, time.perf_counter()
        policy = ORCARobotPolicy(cfg.il.safety_space, time_step=self.env_config.time_step)
        collector = make_collector(cfg, policy, seed=int(torch.randint(0, 2**31, ())))
        assembler, events, lengths = EpisodeAssembler(), [], []
        bar = tqdm(total=cfg.il.episodes, desc="IL demos", disable=not cfg.progress_bar, unit="ep")
        done = 0
        for batch in collector:
            stored, ev, ln = assembler.add(batch, limit=cfg.il.episodes - done)
            if stored.shape[0]:
                discount = self.loss.discount(stored.get(("robot", "v_pref"))).squeeze(-1)
                target = monte_carlo_returns(stored.get(("next", "reward")).squeeze(-1), discount,
                                             stored.get("episode"), stored.get("step_count").squeeze(-1))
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
            losses = [sgd_step(self.loss, self.optimizer, batch) for batch in self.memory]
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
        metrics, _, _ = evaluate_policy(self.greedy, scenario=self.cfg.env.scenario, phase="val",
                                        episodes=self.cfg.val_episodes, robot_visible=self.cfg.env.robot_visible,
                                        config=self.env_config)
        self.state["history"]["val"].append(dict(episode=episode, **metrics.to_json()))
        self._log({f"val/{k}": v for k, v in metrics.to_json().items() if v is not None}, step=episode)
        tqdm.write(f"episode {episode}: " + metrics.summary("VAL").replace("\n", "; "))

    def reinforcement_learning(self) -> None:
        """Epsilon-greedy episodes in parallel envs, ``batches_per_episode`` SGD steps per completed episode."""
        cfg, rl = self.cfg, self.cfg.rl
        self.optimizer = self._optimizer(rl.lr)
        self.memory.set_sampler(RandomSampler())
        actor = SARLPolicy(self.value_net, gamma=cfg.gamma, config=self.env_config,
                           epsilon=epsilon_at(cfg, self.state["rl_episodes"]),
                           low_precision=rl.low_precision_collection)
        collector = make_collector(cfg, actor, seed=int(torch.randint(0, 2**31, ())))
        assembler = EpisodeAssembler()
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
            losses = [sgd_step(self.loss, self.optimizer, self.memory.sample(rl.batch_size)) for _ in range(steps)]
            if episodes // rl.target_update_interval > self.state["last_sync"] // rl.target_update_interval:
                self.loss.sync_target()
                self.state["last_sync"] = episodes
            self.state["rl_episodes"] = episodes
            actor.epsilon = epsilon_at(cfg, episodes)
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
        """Run (or finish) every phase; write ``sarl.pt`` and ``metrics.json``; return the summary."""
        self.logger = make_logger(self.cfg, self.run_dir)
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
        save_atomic(sarl_checkpoint(self.greedy, trained_with=dataclasses.asdict(self.cfg)), weights)
        summary: dict[str, Any] = dict(weights=str(weights), demos=self.state["demos"], wall_s=self.state["wall"],
                                       history=self.state["history"])
        if self.cfg.test_episodes:
            metrics, _, _ = evaluate_policy(self.greedy, scenario=self.cfg.env.scenario, phase="test",
                                            episodes=self.cfg.test_episodes, robot_visible=self.cfg.env.robot_visible,
                                            config=self.env_config)
            print(metrics.summary("TEST"))
            summary["test"] = metrics.to_json()
            self._log({f"test/{k}": v for k, v in metrics.to_json().items() if v is not None},
                      step=self.state["rl_episodes"])
        (self.run_dir / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
        if self.logger is not None:
            self.logger.experiment.finish()
        return summary


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="YAML config (train_sarl.yaml)")
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides, e.g. rl.episodes=2000")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
    except ValueError as err:
        parser.error(str(err))
    return SARLTraining(cfg).run()


if __name__ == "__main__":
    main(sys.argv[1:])
