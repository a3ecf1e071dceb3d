"""The on-policy rounds: expert labels, the aggregated replay buffer, and a resume after a kill."""
from __future__ import annotations

import json

import pytest
import torch

from gtfp.data import DemoConfig, collect_episodes, make_windows, split_episodes
from gtfp.data.onpolicy import expert_continuation, relabelled_windows, rollout, visited_states
from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.planner import Planner
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.pipeline import online
from gtfp.pipeline.config import GameSection, OnlineSection
from gtfp.pipeline.training import StageContext, TrainedGame
from gtfp.trainers import GameTrainer

ENV = CrowdNavConfig(time_limit=8.0)  # short episodes keep the rounds cheap
EXPERT = ORCARobotPolicy(0.15, time_step=ENV.time_step)
TH, TF = 8, 8


@pytest.fixture(scope="module")
def data():
    episodes = collect_episodes(EXPERT, DemoConfig(episodes=30, num_envs=30, noise=0.2, seed=3), ENV, progress=False)
    ids = split_episodes(30, (0.6, 0.2, 0.2), seed=0)
    return {k: make_windows(episodes, v, history=TH, horizon=TF, keep_failed=True) for k, v in ids.items()}


def test_a_label_is_the_experts_own_rollout_from_that_state():
    env = CrowdNavEnv(num_envs=6, seed=0, compile_step=False)
    td, frames = env.reset(cases=crowdnav_cases("circle_crossing", "test", 6)), []
    for _ in range(24):
        td = env.step(EXPERT(td))
        frames.append(td["next"].clone())
        td = td["next"]
    episode = torch.stack(frames, 1)
    start = episode[:, 10].clone()
    start["robot", "history"] = episode[:, 3:11]["robot", "position"]
    start["humans", "history"] = episode[:, 3:11]["humans", "position"].transpose(1, 2)
    label = expert_continuation(start, EXPERT, ENV, TF)
    running = episode[:, 10 + TF]["event"].squeeze(-1) == 0
    assert running.any()
    assert torch.equal(label["robot", "position"][running], episode[running, 11:11 + TF]["robot", "position"])
    assert torch.equal(label["humans", "position"], episode[:, 11:11 + TF]["humans", "position"])
    windows = relabelled_windows(start, label, episode=-1)
    assert torch.equal(windows["robot", "future"][running], episode[running, 11:11 + TF]["robot", "position"])
    assert windows["robot", "future_mask"][running].all()


def test_rollout_windows_have_the_demonstrations_keys_and_masks(data):
    policy = PlanningPolicy(Forecaster(history=TH, horizon=TF), Planner(history=TH, horizon=TF))
    batch = rollout(policy, ENV, num_envs=4, seed=5, history=TH)
    states = visited_states(batch, 40, torch.Generator().manual_seed(0))
    windows = relabelled_windows(states, expert_continuation(states, EXPERT, ENV, TF), episode=-2)
    assert set(windows.keys(True, True)) == set(data["train"].keys(True, True))
    for key in windows.keys(True, True):
        assert windows[key].dtype == data["train"][key].dtype and windows[key].shape[1:] == data["train"][key].shape[1:], key
    step = windows["t"]
    assert torch.equal(windows["humans", "history_mask"][:, 0].sum(-1), (step + 1).clamp(max=TH))
    ended = ~windows["robot", "future_mask"]
    assert torch.equal(windows["humans", "future_mask"], ~ended.unsqueeze(1).expand_as(windows["humans", "future_mask"]))


SECTION = OnlineSection(rounds=2, num_envs=3, states=30, epochs=1, val_episodes=3)
GAME = GameSection(epochs=1, batch_size=32, lr=1e-3, scheduler="none", lr_decay=1.0, planner_lr=1e-3, cost_coeff=0.1,
                   forecaster_cost_coeff=0.1, mle_coeff=1.0, mle_loss="mse", objective="paper", through_planner=True,
                   constraint_tolerance=0.1)


def _run(data, run_dir):
    from gtfp.pipeline.config import CostSection

    torch.manual_seed(0)
    f, p = Forecaster(history=TH, horizon=TF, hidden=16), Planner(history=TH, horizon=TF, hidden=16)
    ctx = StageContext(seed=1, logger=lambda s, d: None, eval_batch_size=256, progress_bar=False)
    game = TrainedGame("paper", "game", mle=f, nom=p, cost=p, adv=f, safe=p, selected_epoch={})
    return online.train_online("safe_planner", game, SECTION, GAME, CostSection(0.6, 0.2, "mean", 0.2), data, run_dir, ctx,
                               expert=EXPERT, env=ENV, history=TH, horizon=TF)


def test_the_buffer_aggregates_every_round_and_a_killed_run_resumes_into_the_same_result(data, tmp_path, monkeypatch):
    f, p, record = _run(data, tmp_path / "whole")
    rounds = record["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2]
    assert rounds[1]["windows"] == data["train"].shape[0] + 30 and rounds[2]["windows"] == rounds[1]["windows"] + 30
    assert json.loads((tmp_path / "whole" / "buffer_ckpt" / "rounds.json").read_text()) == {"rounds": 2}

    real_fit = GameTrainer.fit
    calls = {"n": 0}

    def killed(self):
        calls["n"] += 1
        if calls["n"] == 2:  # round 2's training, after its windows joined the buffer
            raise KeyboardInterrupt("killed")
        return real_fit(self)

    monkeypatch.setattr(GameTrainer, "fit", killed)
    with pytest.raises(KeyboardInterrupt):
        _run(data, tmp_path / "killed")
    monkeypatch.setattr(GameTrainer, "fit", real_fit)
    f2, p2, record2 = _run(data, tmp_path / "killed")
    assert [r["val"] for r in record2["rounds"]] == [r["val"] for r in rounds]
    assert record2["selected_round"] == record["selected_round"]
    assert all(torch.equal(a, b) for a, b in zip([*f.parameters(), *p.parameters()], [*f2.parameters(), *p2.parameters()]))

    torch.manual_seed(0)  # a finished stage's selected round, loaded onto the offline modules it started from
    f3, p3 = Forecaster(history=TH, horizon=TF, hidden=16), Planner(history=TH, horizon=TF, hidden=16)
    assert online.load_selected("safe_planner", f3, p3, tmp_path / "whole", SECTION.rounds) == record["selected_round"]
    assert all(torch.equal(a, b) for a, b in zip([*f.parameters(), *p.parameters()], [*f3.parameters(), *p3.parameters()]))
    with pytest.raises(FileNotFoundError, match="holds 2 of the 3 on-policy rounds"):
        online.load_selected("safe_planner", f3, p3, tmp_path / "whole", 3)
