"""The typed config of SARL training (``recipes/train_sarl.yaml``): the envs and collectors, imitation learning, RL.

Each section checks its own fields; :class:`SARLConfig` names what a resumed run must share with the
saved one (:meth:`SARLConfig.trained_settings`). The schedule they configure is :mod:`gtfp.pipeline.sarl`'s.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar


from gtfp.config import check_field, check_number, config_dict
from gtfp.envs.config import SCENARIOS, CrowdNavConfig
from gtfp.loggers import LoggerSection

__all__ = ["BACKENDS", "ILSection", "RLSection", "SARLConfig", "SARLEnvSection", "epsilon_at"]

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
