"""SARL: network size, action layout, batched look-ahead vs CrowdNav's loop, exploration, checkpoints, training."""
from __future__ import annotations

import importlib.util
import json
import math
import re
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from gtfp.atomic import DamagedArtifact
from gtfp.config import load_config
from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases
from gtfp.eval.closed_loop import policy_evaluator
from gtfp.loggers import make_logger
from gtfp.modules.sarl import BLOCK_ENVS, CHUNK_ENVS, EXPERT_WEIGHTS, SARLPolicy, SARLValueNet, holonomic_action_space, sarl_checkpoint
from gtfp.pipeline.sarl import SARLTraining
from gtfp.trainers.sarl_config import SARLConfig

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


bench = _load("sarl_decisions_bench", ROOT / "benchmarks" / "sarl_decisions.py")


def test_param_count():
    assert sum(p.numel() for p in SARLValueNet().parameters()) == 96502


def test_action_space_layout():
    v_pref = torch.tensor([[1.0], [0.5]])
    a = holonomic_action_space(v_pref)
    assert a.shape == (2, 81, 2)
    assert (a[:, 0] == 0).all()
    speeds = [(math.exp((j + 1) / 5) - 1) / (math.e - 1) for j in range(5)]
    for k in range(16):
        heading = 2 * math.pi * k / 16
        for j in range(5):
            expected = torch.tensor([speeds[j] * math.cos(heading), speeds[j] * math.sin(heading)])
            torch.testing.assert_close(a[0, 1 + 5 * k + j], expected)
            torch.testing.assert_close(a[1, 1 + 5 * k + j], 0.5 * expected)
    # the same table CrowdNav builds
    torch.testing.assert_close(a[0], torch.tensor(bench.crowdnav_action_space(1.0), dtype=torch.float32))


@pytest.mark.parametrize("privileged", [True, False])
def test_batched_scoring_equals_crowdnav_loop(privileged):
    torch.manual_seed(0)
    policy = SARLPolicy(SARLValueNet(), privileged=privileged)
    td = bench.scenes(2, steps=5)
    # env 1 just ahead of a walking human, so collision and discomfort rewards take part
    heading = td["humans", "velocity"][1, 0] / td["humans", "velocity"][1, 0].norm()
    td["robot", "position"][1] = td["humans", "position"][1, 0] + 0.65 * heading
    values, _ = policy.action_values(td)
    for i in range(2):
        with torch.no_grad():
            torch.testing.assert_close(values[i], bench.crowdnav_action_values(policy, td, i), atol=2e-5, rtol=1e-5)
    cfg = policy.config
    actions = holonomic_action_space(td["robot", "v_pref"][1])
    from gtfp.envs.outcome import step_outcome

    reward, event, _ = step_outcome(
        td["robot", "position"][1], actions, td["robot", "radius"][1], td["robot", "goal"][1], td["humans", "position"][1],
        td["humans", "velocity"][1], td["humans", "radius"][1].squeeze(-1), td["episode_step"][1], time_step=0.25,
        time_limit=cfg.time_limit, success_reward=1.0, collision_penalty=-0.25, discomfort_dist=0.2,
        discomfort_penalty_factor=0.5)
    assert (event == 2).any() and (reward < 0).sum() > (event == 2).sum()  # collisions and discomfort both scored


def _zero_value_net() -> SARLValueNet:
    """V = 0 everywhere (zero output layer; the attention stays random, as all-zero scores are NaN in CrowdNav)."""
    net = SARLValueNet()
    torch.nn.init.zeros_(net.mlp3[-1].weight)
    torch.nn.init.zeros_(net.mlp3[-1].bias)
    return net


def test_greedy_ties_go_to_stop_and_at_goal_stops():
    net = _zero_value_net()  # every action is worth its reward: 0 far from everything
    td = bench.scenes(2, steps=0)
    td["robot", "position"] = torch.tensor([[0.0, -4.0], [0.0, 3.9]])
    td["humans", "position"] = td["humans", "position"] + 20.0
    out = SARLPolicy(net)(td)
    assert out["robot", "action_index"][0].item() == 0  # all tie at 0: stop
    assert (out["robot", "action"][0] == 0).all()
    assert out["robot", "action_index"][1].item() == 0  # within the goal radius: stop


def test_greedy_reaches_for_the_goal_reward():
    net = _zero_value_net()
    td = bench.scenes(1, steps=0)
    td["robot", "position"] = torch.tensor([[0.0, 3.5]])
    td["humans", "position"] = td["humans", "position"] + 20.0
    out = SARLPolicy(net)(td)
    # ends within 0.3 m of (0, 4): the first such action in index order is the one chosen
    actions = holonomic_action_space(torch.ones(1, 1))[0]
    reach = ((torch.tensor([0.0, 3.5]) + actions * 0.25 - torch.tensor([0.0, 4.0])).norm(dim=-1) < 0.3).nonzero()
    assert out["robot", "action_index"].item() == reach[0].item()
    assert out["robot", "action_value"].item() == pytest.approx(1.0)


def test_epsilon_greedy_uses_generator():
    td = bench.scenes(32, steps=1)
    net = SARLValueNet()
    greedy = SARLPolicy(net)(td.clone())["robot", "action_index"]
    draws = [SARLPolicy(net, epsilon=1.0, generator=torch.Generator().manual_seed(7))(td.clone())["robot", "action_index"]
             for _ in range(2)]
    assert (draws[0] == draws[1]).all()
    assert draws[0].unique().numel() > 12
    half = SARLPolicy(net, epsilon=0.5, generator=torch.Generator().manual_seed(1))(td.clone())["robot", "action_index"]
    assert 0 < (half != greedy).sum() < 32
    with pytest.raises(ValueError, match="epsilon"):
        SARLPolicy(net, epsilon=1.5)


def test_checkpoint_round_trip(tmp_path):
    config = CrowdNavConfig(discomfort_penalty_factor=0.0)
    policy = SARLPolicy(SARLValueNet(), privileged=False, gamma=0.8, config=config)
    torch.save(sarl_checkpoint(policy, note="x"), tmp_path / "a.pt")
    loaded = SARLPolicy.from_checkpoint(tmp_path / "a.pt")
    assert not loaded.privileged and loaded.gamma == 0.8 and loaded.config == config
    td = bench.scenes(4, steps=2)
    torch.testing.assert_close(loaded.action_values(td)[0], policy.action_values(td)[0])
    torch.save({"format": "other"}, tmp_path / "b.pt")
    with pytest.raises(ValueError, match="not a SARL checkpoint"):
        SARLPolicy.from_checkpoint(tmp_path / "b.pt")
    with pytest.raises(FileNotFoundError):
        SARLPolicy.from_checkpoint(tmp_path / "missing.pt")


def test_a_batch_scored_in_chunks_on_any_threads_chooses_the_one_pass_actions_and_skips_ended_chunks():
    """The chunked look-ahead (:data:`CHUNK_ENVS` envs a pass, blocks shared among threads) is the one pass on
    CrowdNav's 500 test cases at their first three steps: the same actions, the values within float32
    rounding (bit for bit on the machines measured), on one thread or two."""
    policy = SARLPolicy.from_checkpoint(EXPERT_WEIGHTS)
    pooled = SARLPolicy.from_checkpoint(EXPERT_WEIGHTS, threads=2)
    env = CrowdNavEnv(num_envs=500, seed=0, compile_step=False)
    td = env.reset(cases=crowdnav_cases("circle_crossing", "test"))
    for step in range(3):
        with torch.no_grad():
            one, _ = policy._action_values(td)
            for scored in (policy, pooled):
                chunked, _ = scored.action_values(td)
                torch.testing.assert_close(chunked, one, rtol=0, atol=1e-5)
                assert torch.equal(chunked.argmax(-1), one.argmax(-1)), step
        td = env.step(policy(td))["next"]
    ended = td.clone()
    ended["event"][:CHUNK_ENVS] = 1  # the first chunk's episodes are over: not scored
    ended["event"][BLOCK_ENVS:BLOCK_ENVS + 2] = 1  # half of a chunk: scored
    with torch.no_grad():
        values, _ = pooled.action_values(ended)
        live, _ = policy.action_values(td)
    assert values[:CHUNK_ENVS].eq(0).all() and torch.equal(values[CHUNK_ENVS:], live[CHUNK_ENVS:])
    with pytest.raises(ValueError, match="threads"):
        SARLPolicy(SARLValueNet(), threads=0)


def test_committed_expert_loads():
    policy = SARLPolicy.from_checkpoint(EXPERT_WEIGHTS)
    assert policy.privileged and sum(p.numel() for p in policy.value_net.parameters()) == 96502
    td = policy(bench.scenes(2, steps=0))
    assert td["robot", "action"].norm(dim=-1).max() <= 1.0 + 1e-6


# ---------------------------------------------------------------------------- training (gtfp.pipeline.sarl)

TINY = ["il.episodes=12", "il.epochs=6", "rl.episodes=8", "rl.batches_per_episode=3", "env.num_envs=6",
        "env.frames_per_env=6", "val_episodes=4", "val_interval=4", "test_episodes=4", "checkpoint_interval=4",
        "progress_bar=false", "logger.backend=csv"]


def _training(*overrides: str) -> SARLTraining:
    cfg = load_config(SARLConfig, ROOT / "recipes" / "train_sarl.yaml", [*TINY, *overrides])
    logger = make_logger(cfg.logger, cfg.run_dir, exp_name="train_sarl", group="test", job_type="sarl")
    return SARLTraining(cfg, evaluate=policy_evaluator(cfg.env_config()), logger=logger)


def test_config_rejects_bad_values():
    for override, named in (("rl.lr=-1", "rl.lr"), ("rl.foo=1", "rl.foo"), ("env.num_envs=many", "env.num_envs"),
                            ("env.scenario=mixed", "env.scenario"), ("gamma=inf", "gamma")):
        with pytest.raises(ValueError, match=re.escape(named)):
            load_config(SARLConfig, ROOT / "recipes" / "train_sarl.yaml", [override])


def test_tiny_training_run_and_resume(tmp_path, monkeypatch):
    run = tmp_path / "run"
    args = [f"run_dir={run}", "checkpoint_interval=3", "val_interval=6"]
    validate = SARLTraining.validate

    def killed(self, episode):
        if episode >= 6:
            raise KeyboardInterrupt("killed")
        validate(self, episode)

    monkeypatch.setattr(SARLTraining, "validate", killed)
    with pytest.raises(KeyboardInterrupt):
        _training(*args).run()
    saved = torch.load(run / "checkpoint.pt", weights_only=True)["train"]
    assert saved["phase"] == "rl" and 3 <= saved["rl_episodes"] < 6
    assert set(saved["rng"]) >= {"python", "numpy", "torch"}
    monkeypatch.setattr(SARLTraining, "validate", validate)

    summary = _training(*args).run()  # the same command resumes from the last checkpoint
    losses = summary["history"]["il_loss"]
    assert len(losses) == 6 and losses[-1] < losses[0]
    assert summary["wall_s"]["il_collect"] == saved["wall"]["il_collect"] and losses == saved["history"]["il_loss"]
    rl_loss = summary["history"]["rl_loss"]
    assert rl_loss[: len(saved["history"]["rl_loss"])] == saved["history"]["rl_loss"] and rl_loss[-1][0] >= 8
    assert summary["test"]["episodes"] == 4
    assert json.loads((run / "metrics.json").read_text())["test"] == summary["test"]
    assert (run / "sarl.pt").is_file() and list((run / "train_sarl" / "scalars" / "rl").glob("loss.csv"))
    scalars = run / "train_sarl" / "scalars"

    def logged_steps(name: str) -> list[int]:
        return [int(line.split(",")[0]) for line in (scalars / name).read_text().splitlines()]

    assert logged_steps("il/loss.csv") == list(range(1, 7))  # one step for the run: IL epochs, then RL episodes
    assert min(logged_steps("rl/loss.csv")) > 6 and min(logged_steps("val/success_rate.csv")) >= 6
    policy = SARLPolicy.from_checkpoint(run / "sarl.pt")
    final = torch.load(run / "checkpoint.pt", weights_only=True)
    assert final["train"]["phase"] == "done"
    torch.testing.assert_close(policy.value_net.state_dict()["mlp3.6.weight"], final["value_net"]["mlp3.6.weight"])

    longer = _training(*args, "rl.episodes=10").run()  # a longer schedule continues the finished run
    assert longer["history"]["rl_loss"][: len(rl_loss)] == rl_loss and longer["history"]["rl_loss"][-1][0] >= 10
    with pytest.raises(ValueError, match=r"trained settings differ from the saved run: il\.lr \(saved 0\.01, now 0\.5\)"):
        _training(*args, "il.lr=0.5")
    (run / "checkpoint.pt").write_bytes((run / "checkpoint.pt").read_bytes()[:1000])
    with pytest.raises(DamagedArtifact, match=r"checkpoint\.pt is damaged.*delete .*checkpoint\.pt to train from scratch"):
        _training(*args)


@pytest.mark.slow
def test_tiny_training_run_with_a_multi_process_collector(tmp_path):
    """``env.num_collectors=2`` collects through torchrl's MultiSyncCollector (two worker processes)."""
    summary = _training(f"run_dir={tmp_path / 'multi'}", "env.num_collectors=2", "logger.backend=none").run()
    assert summary["demos"]["episodes"] == 12 and summary["test"]["episodes"] == 4
    assert summary["history"]["rl_loss"][-1][0] >= 8


def test_value_loss_targets_by_hand():
    from tensordict.nn import TensorDictModule

    from gtfp.objectives.value import ValueRegressionLoss, monte_carlo_returns

    net = _zero_value_net()
    torch.nn.init.constant_(net.mlp3[-1].bias, 0.5)  # V = 0.5 everywhere
    loss = ValueRegressionLoss(TensorDictModule(net, in_keys=[("humans", "joint_state")], out_keys=["state_value"]))
    loss.sync_target()
    with torch.no_grad():
        net.mlp3[-1].bias.fill_(2.0)  # the online net moves on; targets still use the synced copy
    data = TensorDict({("humans", "joint_state"): torch.randn(2, 5, 13), ("robot", "v_pref"): torch.tensor([[1.0], [2.0]]),
                       ("next", "humans", "joint_state"): torch.randn(2, 5, 13), ("next", "reward"): torch.tensor([[0.1], [1.0]]),
                       ("next", "done"): torch.tensor([[False], [True]])}, [2])
    torch.testing.assert_close(loss.td_targets(data), torch.tensor([[0.1 + 0.9 ** 0.25 * 0.5], [1.0]]))
    data["value_target"] = torch.tensor([[1.0], [3.0]])
    assert loss(data)["loss_value"].item() == pytest.approx((1.0 + 1.0) / 2)
    # two interleaved episodes, discount 0.5: returns-to-go per episode
    g = monte_carlo_returns(torch.tensor([0.0, 1.0, 0.0, 4.0, -1.0]), torch.full((5,), 0.5),
                            torch.tensor([3, 3, 9, 3, 9]), torch.tensor([0, 1, 0, 2, 1]))
    torch.testing.assert_close(g, torch.tensor([0.5 + 1.0, 1.0 + 2.0, -0.5, 4.0, -1.0]))
