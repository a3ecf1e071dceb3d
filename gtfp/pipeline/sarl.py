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
import time
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers import RandomSampler, SamplerWithoutReplacement
from tqdm.auto import tqdm

from gtfp.atomic import save_atomic, save_json_atomic
from gtfp.cluster import ray_cluster
from gtfp.config import config_dict
from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import SARLPolicy, sarl_checkpoint
from gtfp.objectives.value import monte_carlo_returns
from gtfp.trainers.sarl_config import epsilon_at
from gtfp.trainers.value_learning import STATE_KEY, ValueLearner, sgd_step

__all__ = ["SARLTraining"]


class SARLTraining(ValueLearner):
    """CrowdNav's schedule on a :class:`~gtfp.trainers.value_learning.ValueLearner`: IL collection, IL epochs, RL
    with validation; every phase resumable (the module docstring).

    ``run()`` writes ``run_dir/sarl.pt`` (the greedy policy) and ``run_dir/metrics.json`` and
    returns the summary; ``SARLPolicy.from_checkpoint`` loads the weights.
    """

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
        self._log({f"il/demo_{k}": v for k, v in demos.items()})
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
            self._log({"il/loss": epoch_loss})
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
        self._log({f"val/{k}": v for k, v in metrics.to_json().items() if v is not None})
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
            losses = [sgd_step(self.loss, self.optimizer, self.memory.sample(rl.batch_size)) for _ in range(steps)]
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
                           "rl/success_rate": (events == SUCCESS).double().mean().item()})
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
            self._log({f"test/{k}": v for k, v in metrics.to_json().items() if v is not None})
        save_json_atomic(summary, self.run_dir / "metrics.json")
        return summary
