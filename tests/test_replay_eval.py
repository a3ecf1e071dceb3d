"""Closed loop among replayed pedestrians: the metrics on episodes with known answers, the baselines, the planners' feed."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase

from gtfp.data.replay_tracks import replay_episodes
from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.envs.render import episode_frames, render_episode, scene_limits
from gtfp.envs.replay import ABSENT_POSITION, ReplayConfig
from gtfp.eval.attribution import encode_events
from gtfp.eval.replay import evaluate_replay, replay_baselines, replay_metrics, replay_transform
from gtfp.modules.constant_velocity import ConstantVelocityForecaster
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.replay_policies import RecordedPedestrian, StraightPlanner, StraightToGoal, WindowPlanningPolicy
from gtfp.pipeline.eth_ucy import REPORTED, combine_scenes, replay_paired

DT = 0.4


def _v_episode(human=(0.35, 2.0)) -> TensorDict:
    """One episode: the recorded pedestrian walks a V from (0, 0) via (1.5, 2) to the goal (0, 4), 0.25 m a step
    (20 steps, 5 m), budget 30; one human stands at ``human``, beside the straight line (None: nobody)."""
    k = torch.arange(11, dtype=torch.float64) / 10
    leg = torch.stack([1.5 * k, 2.0 * k], -1)  # (0, 0) -> (1.5, 2), 2.5 m in 10 steps
    path = torch.cat([leg, leg[:-1].flip(0) * torch.tensor([1.0, -1.0]) + torch.tensor([0.0, 4.0])])  # [21, 2]
    path = torch.cat([path, path[-1:].expand(10, 2)])  # [31, 2], the goal after the track
    mask = torch.arange(31) <= 20
    humans = torch.tensor(human or (0.0, 0.0), dtype=torch.float64).expand(1, 31, 1, 2).clone()
    return TensorDict({"robot": {"start": path[:1].clone(), "goal": path[20:21].clone(), "path": path.unsqueeze(0),
                                 "path_mask": mask.unsqueeze(0)},
                       "humans": {"path": humans, "path_mask": torch.full((1, 31, 1), human is not None)},
                       "budget": torch.tensor([30]), "recorded_steps": torch.tensor([20])}, batch_size=[1])


def test_the_straight_line_past_a_standing_human_by_hand():
    episode = _v_episode()
    config = ReplayConfig()
    metrics, outcomes = evaluate_replay(StraightToGoal(time_step=DT), episode, config=config, dtype=torch.float64)
    # 4 m at 0.4 m a step: the 10th step lands on the goal; the recorded pedestrian took 20 steps and 5 m.
    assert outcomes["event"].tolist() == [SUCCESS] and outcomes["steps"].tolist() == [10]
    assert outcomes["reference_steps"].tolist() == [20] and outcomes["reference_length"].item() == pytest.approx(5.0)
    assert metrics.time_to_goal == pytest.approx(4.0) and metrics.path_length == pytest.approx(4.0)
    assert metrics.time_ratio == pytest.approx(0.5) and metrics.path_ratio == pytest.approx(0.8)
    # The human 0.35 m beside (0, 2): clearance 0.35 - 0.2 on the steps ending and starting there, 2 of 10.
    assert metrics.min_clearance == pytest.approx(0.15) and metrics.discomfort_frac == pytest.approx(0.2)
    assert metrics.jerk == pytest.approx(0.0, abs=1e-9) and outcomes["jerk_steps"].tolist() == [8]
    assert (metrics.success_rate, metrics.collision_rate, metrics.timeout_rate, metrics.episodes) == (1.0, 0.0, 0.0, 1)


def test_the_recorded_pedestrian_is_its_own_reference():
    episode = _v_episode(human=None)
    policy = RecordedPedestrian(episode["robot", "path"], time_step=DT)
    metrics, outcomes = evaluate_replay(policy, episode, config=ReplayConfig(clip_action=False), dtype=torch.float64)
    assert outcomes["steps"].tolist() == [20] and metrics.time_ratio == 1.0
    assert metrics.path_ratio == pytest.approx(1.0) and metrics.path_length == pytest.approx(5.0)
    assert math.isnan(metrics.min_clearance) and metrics.to_json()["min_clearance"] is None  # nobody met
    assert metrics.jerk > 0  # the V's corner


def test_a_recorded_rollout_holds_the_episode_and_animates_it(tmp_path):
    """``record=True``: the rollout's positions are the ones the metrics measured, its plans and forecasts the
    policy's while it runs, and the GIF shows the episode with an absent pedestrian kept out of the frame."""
    episode = _v_episode()
    episode["humans", "path"] = torch.cat([episode["humans", "path"], episode["humans", "path"]], dim=2)
    episode["humans", "path_mask"] = torch.cat([episode["humans", "path_mask"],
                                                torch.zeros_like(episode["humans", "path_mask"])], dim=2)
    policy = WindowPlanningPolicy(ConstantVelocityForecaster(12), StraightPlanner(horizon=12, time_step=DT),
                                  time_step=DT)
    metrics, outcomes, rollout = evaluate_replay(policy, episode, transform=replay_transform(), record=True)
    steps = int(outcomes["steps"])
    assert rollout.batch_size == (1, steps) and rollout["next", "done"][0, :, 0].tolist() == [False] * (steps - 1) + [True]
    walked = torch.cat([rollout["robot", "position"][0], rollout["next", "robot", "position"][0, -1:]]).double()
    assert walked[:, None].sub(walked[None]).norm(dim=-1).diagonal(1).sum().item() == pytest.approx(
        metrics.path_length, rel=1e-5)
    assert rollout["robot", "plan"].isfinite().all() and rollout["humans", "forecast"][0, :, 0].isfinite().all()
    assert rollout["humans", "forecast"][0, :, 1].isnan().all()  # the absent one is never forecast
    frames = episode_frames(rollout, batch_index=0)
    assert len(frames) == steps + 1 and max(abs(v) for lim in scene_limits(frames) for v in lim) < 10
    gif = render_episode(rollout, tmp_path / "episode.gif", batch_index=0, time_step=DT,
                         plans=rollout["robot", "plan"][0], forecasts=rollout["humans", "forecast"][0])
    with Image.open(gif) as image:
        assert image.n_frames == steps + 1


def test_standing_times_out_and_walking_into_a_human_collides():
    stay = TensorDictModule(lambda p: torch.zeros_like(p), in_keys=[("robot", "position")], out_keys=[("robot", "action")])
    metrics, outcomes = evaluate_replay(stay, _v_episode(), dtype=torch.float64)
    assert outcomes["event"].tolist() == [TIMEOUT] and outcomes["steps"].tolist() == [30]
    assert math.isnan(metrics.time_to_goal) and math.isnan(metrics.path_ratio) and metrics.timeout_rate == 1.0
    metrics, outcomes = evaluate_replay(StraightToGoal(time_step=DT), _v_episode(human=(0.05, 2.0)),
                                        dtype=torch.float64)
    assert outcomes["event"].tolist() == [COLLISION] and metrics.min_clearance < 0 and metrics.collision_rate == 1.0


def test_metrics_by_hand():
    outcomes = TensorDict({
        "event": torch.tensor([SUCCESS, SUCCESS, COLLISION, TIMEOUT]), "steps": torch.tensor([10, 30, 4, 40]),
        "path_length": torch.tensor([4.0, 9.0, 1.0, 2.0], dtype=torch.float64),
        "reference_steps": torch.tensor([20, 20, 10, 20]),
        "reference_length": torch.tensor([5.0, 9.0, 3.0, 3.0], dtype=torch.float64),
        "min_clearance": torch.tensor([0.3, math.inf, -0.1, 0.5], dtype=torch.float64),
        "discomfort_steps": torch.tensor([2, 0, 2, 0]),
        "jerk_sum": torch.tensor([1.0, 2.0, 0.0, 3.0], dtype=torch.float64), "jerk_steps": torch.tensor([8, 28, 2, 38]),
    }, batch_size=[4])
    m = replay_metrics(outcomes, DT)
    assert (m.success_rate, m.collision_rate, m.timeout_rate, m.episodes) == (0.5, 0.25, 0.25, 4)
    assert m.time_to_goal == pytest.approx(8.0) and m.time_ratio == pytest.approx((0.5 + 1.5) / 2)
    assert m.path_length == pytest.approx(6.5) and m.path_ratio == pytest.approx((0.8 + 1.0) / 2)
    assert m.min_clearance == pytest.approx(0.7 / 3)  # the episode that met nobody left out
    assert m.discomfort_frac == pytest.approx(4 / 84) and m.jerk == pytest.approx(6 / 76)
    with pytest.raises(ValueError, match="1 episodes did not end"):
        replay_metrics(outcomes.set("event", torch.tensor([SUCCESS, 0, COLLISION, TIMEOUT])), DT)


@pytest.fixture(scope="module")
def zara1(eth_ucy_root):
    return replay_episodes(eth_ucy_root, "zara1", "test", count=12, seed=0).episodes


def test_the_batch_equals_each_episode_alone_and_the_recorded_ratios_are_one(zara1):
    """Policies see only the running rows, each row knowing its episode: the batch gives every episode's own run."""
    config = ReplayConfig()
    baselines = replay_baselines(zara1, config, refiner=None)
    recorded, unclipped = baselines["recorded"]
    _, together = evaluate_replay(recorded, zara1, config=unclipped, dtype=torch.float64)
    success = together["event"] == SUCCESS
    assert bool(success.any()) and torch.equal(together["steps"][success], together["reference_steps"][success])
    torch.testing.assert_close(together["path_length"][success], together["reference_length"][success])
    _, straight = evaluate_replay(StraightToGoal(time_step=DT), zara1, config=config)
    for k in (0, 5):
        _, alone = evaluate_replay(RecordedPedestrian(zara1[k:k + 1]["robot", "path"], time_step=DT), zara1[k:k + 1],
                                   config=unclipped, dtype=torch.float64)
        assert alone["event"].item() == together["event"][k].item() and alone["steps"].item() == together["steps"][k]
        _, alone = evaluate_replay(StraightToGoal(time_step=DT), zara1[k:k + 1], config=config)
        assert encode_events(alone["event"]) == encode_events(straight["event"][k:k + 1])


def test_every_baseline_runs_and_orca_ignores_the_absent(zara1):
    from gtfp.modules.plan_refiner import PlanRefiner

    policies = replay_baselines(zara1[:4], ReplayConfig(), refiner=PlanRefiner(radius_sum=0.6))
    assert list(policies) == ["recorded", "straight", "orca", "cv_refined"]
    for name, (policy, config) in policies.items():
        metrics, outcomes = evaluate_replay(policy, zara1[:4], config=config, transform=replay_transform(8))
        assert metrics.episodes == 4 and len(encode_events(outcomes["event"])) == 4, name
    orca = policies["orca"][0]
    far = zara1[:1].clone()
    far["humans", "path_mask"] = torch.zeros_like(far["humans", "path_mask"])  # everyone at ABSENT_POSITION
    distant = far.clone()  # one human present 900 m away instead, as far beyond ORCA's 10 m as the absent
    distant["humans", "path"][:, :, 0] = 900.0
    distant["humans", "path_mask"][:, :, 0] = True
    _, alone = evaluate_replay(orca, far)
    _, beside = evaluate_replay(orca, distant)
    assert alone["event"].tolist() == [SUCCESS] and torch.equal(alone["path_length"], beside["path_length"])


class _Spy(TensorDictModuleBase):
    """A forecaster that keeps what it read: constant velocity on the history and mask it is given."""

    def __init__(self):
        super().__init__()
        self.cv, self.seen = ConstantVelocityForecaster(12), []
        self.in_keys, self.out_keys = self.cv.in_keys, self.cv.out_keys

    def forward(self, td):
        self.seen.append(td.select(*self.in_keys).clone())
        return self.cv(td)


def _observation(human_positions, present, goal=(10.0, 0.0)):
    """A replay observation with ``H`` humans standing still for 8 steps, the robot at the origin."""
    h = len(human_positions)
    positions = torch.tensor(human_positions).view(1, h, 1, 2).expand(1, h, 8, 2).clone()
    presence = torch.tensor(present).view(1, h, 1).expand(1, h, 8).clone()
    positions[~presence] = ABSENT_POSITION
    return TensorDict({"robot": {"history": torch.zeros(1, 8, 2), "position": torch.zeros(1, 2),
                                 "goal": torch.tensor([goal]), "v_pref": torch.ones(1, 1), "radius": torch.full((1, 1), 0.1)},
                       "humans": TensorDict({"history": positions, "presence": presence,
                                             "radius": torch.full((1, h, 1), 0.1)}, [1, h]),
                       "episode_step": torch.tensor([[10]])}, [1])


class _GoalPlanner(TensorDictModuleBase):
    """A planner that keeps the goal it was given and plans to stand on it."""

    in_keys, out_keys = [("robot", "goal")], [("robot", "plan")]

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, td):
        goal = td.get(("robot", "goal"))
        self.seen.append(goal.clone())
        td.set(("robot", "plan"), goal.unsqueeze(-2).expand(*goal.shape[:-1], 12, 2))
        return td


def test_the_window_policy_feeds_the_nearest_present_humans_and_a_goal_a_horizon_ahead():
    spy = _Spy()
    planner = _GoalPlanner()
    goal_seen = planner.seen
    policy = WindowPlanningPolicy(spy, planner, time_step=DT, max_humans=2, goal_steps=12)
    td = policy(_observation([(5.0, 5.0), (0.5, 0.0), (1.0, 1.0), (0.2, 0.0)], [True, True, True, False]))
    history = spy.seen[-1]["humans", "history"][0, :, -1]
    assert history.tolist() == [[0.5, 0.0], [1.0, 1.0]]  # the two nearest present; the absent nearer one not
    assert bool(spy.seen[-1]["humans", "history_mask"][0, :, -1].all())
    torch.testing.assert_close(goal_seen[-1], torch.tensor([[4.8, 0.0]]))  # 12 steps at 1 m/s toward (10, 0)
    torch.testing.assert_close(td["robot", "action"], torch.tensor([[1.0, 0.0]]))
    forecast = td["humans", "forecast"]  # back in the env's human order: the two forecast standing, the rest NaN
    assert forecast.shape == (1, 4, 12, 2) and forecast[0, [0, 3]].isnan().all()
    torch.testing.assert_close(forecast[0, 1:3], torch.tensor([[0.5, 0.0], [1.0, 1.0]]).view(2, 1, 2).expand(2, 12, 2))
    near = policy(_observation([(0.5, 0.0)], [True], goal=(0.3, 0.1)))  # within one step: onto the goal
    torch.testing.assert_close(goal_seen[-1], torch.tensor([[0.3, 0.1]]) / math.hypot(0.3, 0.1) * 4.8)
    torch.testing.assert_close(near["robot", "action"], torch.tensor([[0.75, 0.25]]))


class _ThreeModes(TensorDictModuleBase):
    """A K = 3 forecaster: constant velocity as its most likely mode, the same shifted 1 m either way in x."""

    in_keys = ConstantVelocityForecaster(12).in_keys
    out_keys = [("humans", "forecast"), ("humans", "forecast_modes"), ("humans", "forecast_log_prob")]

    def __init__(self):
        super().__init__()
        self.cv = ConstantVelocityForecaster(12)

    def forward(self, td):
        forecast = self.cv(td).get(("humans", "forecast"))
        shift = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0]]).view(3, 1, 2)
        td.set(("humans", "forecast_modes"), forecast.unsqueeze(-3) + shift)
        td.set(("humans", "forecast_log_prob"), torch.tensor([0.6, 0.3, 0.1]).log().expand(*forecast.shape[:-2], 3))
        return td


def test_a_k_mode_window_policy_records_every_mode_in_the_envs_order_and_the_gif_draws_them(tmp_path):
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    from gtfp.envs.render import draw_frame, recorded_modes

    policy = WindowPlanningPolicy(_ThreeModes(), _GoalPlanner(), time_step=DT, max_humans=2)
    td = policy(_observation([(5.0, 5.0), (0.5, 0.0), (1.0, 1.0), (0.2, 0.0)], [True, True, True, False]))
    modes, log_prob = td["humans", "forecast_modes"], td["humans", "forecast_log_prob"]
    assert modes.shape == (1, 4, 3, 12, 2) and modes[0, [0, 3]].isnan().all() and log_prob[0, [0, 3]].isnan().all()
    torch.testing.assert_close(modes[0, 2, :, 0], torch.tensor([[1.0, 1.0], [2.0, 1.0], [0.0, 1.0]]))
    torch.testing.assert_close(log_prob[0, 1].exp(), torch.tensor([0.6, 0.3, 0.1]))

    episode = _v_episode()
    episode["humans", "path"] = torch.cat([episode["humans", "path"], episode["humans", "path"]], dim=2)
    episode["humans", "path_mask"] = torch.cat([episode["humans", "path_mask"],
                                                torch.zeros_like(episode["humans", "path_mask"])], dim=2)
    walker = WindowPlanningPolicy(_ThreeModes(), StraightPlanner(horizon=12, time_step=DT), time_step=DT)
    _, outcomes, rollout = evaluate_replay(walker, episode, transform=replay_transform(), record=True)
    drawn = recorded_modes(rollout, "mle")
    assert set(drawn) == {"mle"} and drawn["mle"][0].shape == (int(outcomes["steps"]), 2, 3, 12, 2)
    assert drawn["mle"][0][:, 1].isnan().all() and drawn["mle"][0][:, 0].isfinite().all()  # the absent one: none
    ax = Figure().add_subplot()
    draw_frame(ax, episode_frames(rollout, batch_index=0), 0, forecast_modes={n: (m[0], p[0]) for n, (m, p) in drawn.items()})
    assert sorted(len(c.get_segments()) for c in ax.collections if isinstance(c, LineCollection))[-1] == 3
    gif = render_episode(rollout, tmp_path / "modes.gif", batch_index=0, time_step=DT,
                         forecasts=rollout["humans", "forecast"][0], forecast_modes=drawn)
    with Image.open(gif) as image:
        assert image.n_frames == int(outcomes["steps"]) + 1
    assert recorded_modes(rollout.exclude(("humans", "forecast_modes")), "mle") == {}


def test_the_presence_mask_reaches_the_history_mask_and_the_refiner():
    calls = []

    def refiner(plan, forecast, radii, mask=None):
        calls.append(mask)
        return plan

    policy = PlanningPolicy(ConstantVelocityForecaster(12), StraightPlanner(horizon=12, time_step=DT), time_step=DT,
                            refiner=refiner, presence_key=("humans", "presence"))
    td = _observation([(1.0, 0.0), (2.0, 0.0)], [True, False])
    td["humans", "presence"][0, 0, :5] = False  # appeared 3 steps ago
    out = policy(td)
    assert out["humans", "history_mask"][0].tolist() == [[False] * 5 + [True] * 3, [False] * 8]
    assert calls[-1].shape == (1, 2, 12) and calls[-1][0, :, 0].tolist() == [True, False]


def test_the_scene_report_averages_and_pairs_the_replay():
    def scene(collisions: dict[str, str]) -> dict:
        rows = {p: {"success_rate": 1 - c.count("C") / len(c), "collision_rate": c.count("C") / len(c),
                    "timeout_rate": 0.0, "time_ratio": None if p == "nom_planner" else 1.0, "episodes": len(c)}
                for p, c in collisions.items()}
        errors = {m: 0.4 for m in REPORTED}
        return {"ade": errors, "fde": errors, "closed_loop_replay": rows, "closed_loop_cases": {"replay": collisions},
                "replay_episodes": {"episodes": 4}}

    seeds = [combine_scenes({"hotel": scene({"nom_planner": "CCSS", "cost_planner": "CSSS", "safe_planner": "SSSS"}),
                             "univ": scene({"nom_planner": "S" * 8, "cost_planner": "S" * 8, "safe_planner": "S" * 8})})
             for _ in range(2)]
    average = seeds[0]["closed_loop_replay"]["average"]
    assert average["nom_planner"]["collision_rate"] == 0.25 and average["nom_planner"]["episodes"] == 12
    assert average["nom_planner"]["time_ratio"] is None and average["safe_planner"]["time_ratio"] == 1.0
    paired = replay_paired(seeds, ["hotel", "univ"])
    assert set(paired["hotel"]) == {"safe_minus_nom", "safe_minus_cost", "cost_minus_nom"}
    assert set(paired["hotel"]["safe_minus_nom"]) == {"raw"}
    assert paired["hotel"]["safe_minus_nom"]["raw"]["difference"] == -0.5
    assert paired["univ"]["safe_minus_cost"]["raw"]["per_seed"] == [0.0, 0.0]
    assert np.isclose(paired["hotel"]["safe_minus_cost"]["raw"]["difference"], -0.25)
    assert np.isclose(paired["all"]["safe_minus_nom"]["raw"]["difference"], -2 / 12)  # episodes pooled, not scenes
    assert "over 12 cases x 2 seeds" in paired["all"]["safe_minus_nom"]["raw"]["basis"]


def test_the_eval_command_replays_a_scene(eth_ucy_root, tmp_path, capsys):
    from gtfp.pipeline.eval_command import main

    out = main(["--replay", "hotel", "--data", str(eth_ucy_root), "--policy", "recorded", "straight", "--episodes", "5",
                "--json", str(tmp_path / "replay.json")])
    assert set(out) == {"recorded", "straight"} and out["recorded"]["hotel"]["episodes"] == 5
    assert out["recorded"]["hotel"]["time_ratio"] == pytest.approx(1.0)
    assert "hotel: 5 of 59 eligible test episodes" in capsys.readouterr().out
    for argv, message in ((["--policy", "nom"], "needs --run"), (["--policy", "sarl"], "none of"),
                          (["--scenario", "goal_change"], "--scenario is CrowdNav's"), ([], "needs --data")):
        with pytest.raises(SystemExit):
            main(["--replay", "hotel", *argv] + (["--data", str(eth_ucy_root)] if argv else []))
        assert message in capsys.readouterr().err
