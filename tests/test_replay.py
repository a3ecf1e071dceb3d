"""The ETH-UCY replay env: recorded pedestrians replay exactly, the robot's events, and the episode rules."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from gtfp.data.eth_ucy import load_eth_ucy
from gtfp.data.replay_tracks import replay_episodes
from gtfp.envs.outcome import COLLISION, RUNNING, SUCCESS
from gtfp.envs.replay import ABSENT_POSITION, ReplayConfig, ReplayEnv
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.replay import replay_transform
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.planner import Planner

DT = 0.4


@pytest.fixture(scope="module")
def zara1(eth_ucy_root):
    """All zara1 test episodes (132, loaded in ~0.1 s)."""
    return replay_episodes(eth_ucy_root, "zara1", "test")


@pytest.fixture(scope="module")
def few(zara1, eth_ucy_root):
    return replay_episodes(eth_ucy_root, "zara1", "test", count=12, seed=0).episodes


def _policy(fn, *in_keys):
    return TensorDictModule(fn, in_keys=list(in_keys), out_keys=[("robot", "action")])


def _recorded(path: torch.Tensor) -> TensorDictModule:
    """The recorded pedestrian: at step k, its recorded velocity (path[k + 1] - path[k]) / dt."""
    rows = torch.arange(path.shape[0])

    def velocity(step):
        k = step.squeeze(-1).clamp_max(path.shape[1] - 2)
        return (path[rows, k + 1] - path[rows, k]) / DT
    return _policy(velocity, "episode_step")


def _to_goal() -> TensorDictModule:
    """Straight at the goal: (goal - position) / dt, which the env clips to v_pref."""
    return _policy(lambda p, g: (g - p) / DT, ("robot", "position"), ("robot", "goal"))


def _stay() -> TensorDictModule:
    return _policy(lambda p: torch.zeros_like(p), ("robot", "position"))


def _rollout(env, policy, cases) -> TensorDict:
    """Observations ``[N, S + 1]`` from the reset until every episode has ended (ended rows stay as they ended)."""
    keys = ("robot", "humans", "episode_step", "event", "dmin")
    td = env.reset(cases=cases)
    frames = [td.select(*keys).clone()]  # the policy writes into the observation's "robot"
    while bool((td["event"] == RUNNING).any()):
        td = env.step(policy(td))
        frames.append(td["next"].select(*keys).clone())
        td = step_mdp(td)
    return torch.stack(frames, dim=1)


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
def test_the_recorded_pedestrian_as_policy_walks_its_recorded_track(few, dtype, atol):
    cases = few
    path = cases["robot", "path"].to(dtype)
    env = ReplayEnv(cases, ReplayConfig(clip_action=False), dtype=dtype)
    out = _rollout(env, _recorded(path), cases)
    end = out["episode_step"][:, -1, 0]  # the step each episode ended at
    events = out["event"][:, -1, 0]
    assert bool(((events == SUCCESS) | (events == COLLISION)).all()) and bool((events == SUCCESS).any())
    assert bool((end <= cases["recorded_steps"]).all())  # within its radius of the goal by its own last step
    steps = torch.arange(out.shape[1])
    on_track = steps <= end.unsqueeze(-1)  # [N, S + 1]
    robot = out["robot", "position"]
    recorded = path[:, : out.shape[1]]
    assert torch.allclose(robot[on_track], recorded[on_track], atol=atol, rtol=0)


def test_the_humans_move_as_recorded_whatever_the_robot_does(few):
    runs = []
    for policy in (_recorded(few["robot", "path"]), _to_goal(), _stay()):
        out = _rollout(ReplayEnv(few), policy, few)
        running = torch.arange(out.shape[1]) <= out["episode_step"][:, -1]  # [N, S + 1]
        s = out.shape[1]
        mask = few["humans", "path_mask"][:, :s]
        path = few["humans", "path"][:, :s]
        expected = torch.where(mask.unsqueeze(-1), path, torch.full_like(path, ABSENT_POSITION))
        assert torch.equal(out["humans", "mask"][running], mask[running])
        assert torch.equal(out["humans", "position"][running], expected[running])
        both = mask[:, 1:] & mask[:, :-1]
        velocity = out["humans", "velocity"][:, 1:]
        assert torch.equal(velocity[both & running[:, 1:, None]],
                           ((path[:, 1:] - path[:, :-1]) / DT)[both & running[:, 1:, None]])
        assert torch.equal(velocity[~both & running[:, 1:, None]], torch.zeros_like(velocity[~both & running[:, 1:, None]]))
        runs.append((out["humans", "position"], running))
    (a, in_a), (b, in_b) = runs[0], runs[1]
    s = min(a.shape[1], b.shape[1])
    both = in_a[:, :s] & in_b[:, :s]
    assert bool(both[:, 1:].any()) and torch.equal(a[:, :s][both], b[:, :s][both])


def test_check_env_specs(few):
    check_env_specs(ReplayEnv(few))
    check_env_specs(ReplayEnv(few, ReplayConfig(clip_action=False), dtype=torch.float64))
    check_env_specs(TransformedEnv(ReplayEnv(few), PositionHistory(history=8)))


def test_a_planning_policy_drives_it_unchanged(few):
    env = TransformedEnv(ReplayEnv(few), PositionHistory(history=8))
    policy = PlanningPolicy(Forecaster(), Planner(), time_step=DT)
    td = env.reset()
    for _ in range(3):
        td = step_mdp(env.step(policy(td)))
    assert td["robot", "history"].shape == (12, 8, 2) and bool(td["robot", "position"].isfinite().all())


def _walker(mask: list[list[bool]], budget: int = 8) -> TensorDict:
    """One case: the robot at the origin, goal 5 m up; humans in slot order walking x = -2 + 0.4 k at y = 0."""
    t = len(mask[0])
    x = -2.0 + 0.4 * torch.arange(t, dtype=torch.float64)
    walk = torch.stack([x, torch.zeros(t, dtype=torch.float64)], -1)
    return TensorDict({"robot": {"start": torch.zeros(1, 2, dtype=torch.float64),
                                 "goal": torch.tensor([[0.0, 5.0]], dtype=torch.float64)},
                       "humans": {"path": walk.unsqueeze(1).expand(t, len(mask), 2).unsqueeze(0).clone(),
                                  "path_mask": torch.tensor(mask).T.unsqueeze(0)},
                       "budget": torch.tensor([budget])}, batch_size=[1])


def _stand(env, cases) -> TensorDict:
    return _rollout(env, _stay(), cases)[:, -1]


def test_a_standing_robot_on_a_humans_path_collides():
    cases = _walker([[True] * 10])
    end = _stand(ReplayEnv(cases, dtype=torch.float64), cases)
    # Step 4 takes the human from x = -0.4 onto the robot's centre, under the 0.2 m of both radii.
    assert end["event"].item() == COLLISION and end["episode_step"].item() == 5
    assert end["dmin"].item() == pytest.approx(0.0 - 0.2)
    wide = ReplayConfig(robot_radius=0.3, human_radius=0.3)  # CrowdNav's: from x = -0.8 to -0.4, 0.4 m < 0.6 m
    end = _stand(ReplayEnv(cases, wide, dtype=torch.float64), cases)
    assert end["episode_step"].item() == 4 and end["dmin"].item() == pytest.approx(0.4 - 0.6)


def test_an_absent_human_never_collides_and_one_appearing_on_the_robot_does():
    absent = _walker([[True] * 3 + [False] * 7])  # gone before it comes near
    assert _stand(ReplayEnv(absent, dtype=torch.float64), absent)["event"].item() != COLLISION
    # Present only from step 5 on (x = 0, on the robot): the step 4 -> 5 ends in a collision.
    appearing = _walker([[False] * 5 + [True] * 5])
    end = _stand(ReplayEnv(appearing, dtype=torch.float64), appearing)
    assert end["event"].item() == COLLISION and end["episode_step"].item() == 5


def test_a_robot_standing_where_a_recorded_human_walks_collides(few):
    cases = few.clone()
    present = cases["humans", "path_mask"][:, :6].all(1)  # [N, H] present at steps 0..5
    rows = present.any(-1).nonzero().squeeze(-1)
    slot = present[rows].to(torch.int64).argmax(-1)
    cases["robot", "start"][rows] = cases["humans", "path"][rows, 5, slot]
    end = _stand(ReplayEnv(cases), cases)
    assert len(rows) > 0
    assert bool((end["event"][rows] == COLLISION).all()) and bool((end["episode_step"][rows] <= 5).all())


def test_straight_to_the_goal_on_an_empty_scene_succeeds_within_every_budget(zara1):
    cases = zara1.episodes.clone()
    cases["humans", "path_mask"] = torch.zeros_like(cases["humans", "path_mask"])
    end = _rollout(ReplayEnv(cases, dtype=torch.float64), _to_goal(), cases)[:, -1]
    assert bool((end["event"] == SUCCESS).all())
    distance = (cases["robot", "goal"].double() - cases["robot", "start"].double()).norm(dim=-1)
    expected = torch.floor((distance - 0.1) / (1.0 * DT)) + 1  # first step ending within the robot radius
    assert torch.equal(end["episode_step"].squeeze(-1), expected.to(torch.int64))
    assert bool((end["episode_step"].squeeze(-1) <= cases["budget"]).all())
    assert torch.isinf(end["dmin"]).all()


def test_partial_reset_and_new_cases(few):
    env = ReplayEnv(few[:4])
    td = env.reset()
    td = step_mdp(env.step(_to_goal()(td)))
    moved = td["robot", "position"].clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [False]])
    again = env.reset(td)
    assert torch.equal(again["robot", "position"][0], few["robot", "start"][0])
    assert torch.equal(again["robot", "position"][1:], moved[1:])
    assert again["episode_step"].squeeze(-1).tolist() == [0, 1, 1, 1]
    nxt = env.step(_stay()(again))["next"]  # from the merged state
    assert torch.equal(nxt["robot", "position"], again["robot", "position"]) and nxt["episode_step"][0].item() == 1
    other = few[4:8].clone()
    other["humans", "path"] = other["humans", "path"][:, :50]  # a shorter time axis is padded
    other["humans", "path_mask"] = other["humans", "path_mask"][:, :50]
    other["budget"] = other["budget"].clamp_max(49)
    fresh = env.reset(cases=other)
    assert torch.equal(fresh["robot", "position"], few["robot", "start"][4:8])
    assert torch.equal(fresh["humans", "mask"], few["humans", "path_mask"][4:8, 0])


def test_bad_cases_are_named(few):
    with pytest.raises(ValueError, match=r"lacks \('robot', 'goal'\)"):
        ReplayEnv(few.exclude(("robot", "goal")))
    bad = few.clone()
    bad["budget"][3] = bad["humans", "path"].shape[1]
    with pytest.raises(ValueError, match=r"cases\('budget'\) must be in \[1, T - 1\].*env\(s\) \[3\]"):
        ReplayEnv(bad)
    bad = few.clone()
    bad["humans", "path"][2, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"cases\('humans', 'path'\).*env\(s\) \[2\]"):
        ReplayEnv(bad)
    with pytest.raises(ValueError, match=r"batch \[12\]"):
        ReplayEnv(few).reset(cases=few[:3])
    with pytest.raises(ValueError, match=r"not finite in env\(s\) \[1\]"):
        env = ReplayEnv(few)
        td = env.reset()
        td["robot", "action"] = torch.zeros(12, 2).index_fill(0, torch.tensor([1]), float("inf"))
        env.step(td)


def _write(root, rows):
    (root / "toy" / "test").mkdir(parents=True)
    (root / "toy" / "test" / "walk.txt").write_text("\n".join(f"{10 * t}\t{p}\t{x:.3f}\t{y:.3f}" for t, p, x, y in rows))


def test_the_exclusion_rules_count_what_they_exclude(tmp_path):
    rows = [(t, 1, 0.5 * t, 0.0) for t in range(20)]  # 9.5 m in 19 steps; budget 29 steps = 11.6 m at 1 m/s: kept
    rows += [(t, 2, 0.7 * t, 2.0) for t in range(20)]  # 13.3 m: too fast
    rows += [(t, 3, 0.01 * (t % 2), 4.0) for t in range(30)]  # 0.29 m of path, the goal 0.01 m away: stationary
    rows += [(t, 4, 0.5 * t, 6.0) for t in range(10)]  # 10 steps present: too short, not an episode
    _write(tmp_path, rows)
    found = replay_episodes(tmp_path, "toy", "test")
    assert (found.eligible, found.too_fast, found.stationary) == (1, 1, 1)
    ep = found.episodes
    assert ep["ped_id"].tolist() == [1] and ep["budget"].tolist() == [29] and ep["recorded_steps"].tolist() == [19]
    assert ep["robot", "path"].shape == (1, 30, 2) and ep["robot", "path_mask"].sum().item() == 20
    assert ep["robot", "goal"].tolist() == [[9.5, 0.0]]
    assert torch.equal(ep["robot", "path"][0, 20:], ep["robot", "goal"].expand(10, 2))  # the goal after the track
    faster = replay_episodes(tmp_path, "toy", "test", v_pref=1.2)  # 13.3 m <= 1.2 * 11.6 m
    assert (faster.eligible, faster.too_fast, faster.stationary) == (2, 0, 1)
    with pytest.raises(ValueError, match="has 1 eligible tracks, count=2 needed"):
        replay_episodes(tmp_path, "toy", "test", count=2)


def test_episodes_starting_in_contact_are_excluded_and_counted(tmp_path):
    rows = [(t, 1, 0.5 * t, 0.0) for t in range(20)]
    rows += [(t, 2, 0.5 * t, 0.15) for t in range(20)]  # beside pedestrian 1, centres 0.15 m apart: both in contact
    rows += [(t, 3, 0.5 * t, 3.0) for t in range(20)]
    _write(tmp_path, rows)
    found = replay_episodes(tmp_path, "toy", "test")  # 0.1 + 0.1 m
    assert (found.eligible, found.in_contact) == (1, 2) and found.episodes["ped_id"].tolist() == [3]
    assert replay_episodes(tmp_path, "toy", "test", radius_sum=0.1).eligible == 3
    assert replay_episodes(tmp_path, "toy", "test", count=5, at_most=True).episodes.batch_size == (1,)
    with pytest.raises(ValueError, match="1 eligible tracks, count=5 needed.*2 in contact excluded"):
        replay_episodes(tmp_path, "toy", "test", count=5)


def test_the_presence_window_follows_who_comes_and_goes(few):
    env = TransformedEnv(ReplayEnv(few), replay_transform(8))
    check_env_specs(env)
    td = env.reset()
    masks = [td["humans", "mask"]]
    for _ in range(10):
        td = step_mdp(env.step(_stay()(td)))
        masks.append(td["humans", "mask"])
    window = torch.stack(masks[-8:], dim=-1)  # [N, H, 8], every episode still running after 10 steps
    assert bool((few["budget"] > 10).all()) and torch.equal(td["humans", "presence"], window)
    assert bool((few["humans", "path_mask"][:, 3:11] != few["humans", "path_mask"][:, 2:10]).any())  # some did


def test_slots_keep_one_pedestrian_per_run_and_hide_the_robots_own(tmp_path):
    rows = [(t, 1, 0.5 * t, 0.0) for t in range(20)]
    rows += [(t, 2, 0.5 * t, 2.0) for t in range(0, 8)]  # leaves at step 7 ...
    rows += [(t, 3, 0.5 * t, 4.0) for t in range(9, 20)]  # ... so pedestrian 3 (from step 9) may share its slot
    rows += [(t, 5, 0.5 * t, 8.0) for t in range(8, 20)]  # from step 8: one step too soon, a slot of its own
    _write(tmp_path, rows)
    ep = replay_episodes(tmp_path, "toy", "test").episodes
    mask = ep["humans", "path_mask"][0]  # [T, H], the robot is pedestrian 1
    assert mask.shape[1] == 3 and not bool(mask[:20, 0].any())  # its own slot hidden on its track
    assert mask[:, 1].tolist()[:20] == [True] * 8 + [False] + [True] * 11  # pedestrians 2 and 3, a step apart
    assert ep["humans", "path"][0, 9, 1].tolist() == [4.5, 4.0]


def test_selection_is_seeded_and_the_tracks_are_the_forecasting_windows_pedestrians(zara1, few, eth_ucy_root):
    again = replay_episodes(eth_ucy_root, "zara1", "test", count=12, seed=0).episodes
    other = replay_episodes(eth_ucy_root, "zara1", "test", count=12, seed=1).episodes
    assert torch.equal(again["ped_id"], few["ped_id"]) and not torch.equal(other["ped_id"], few["ped_id"])
    assert bool((np.diff(few["ped_id"].numpy()) > 0).all())  # one file: in pedestrian order
    windows = load_eth_ucy(eth_ucy_root, "zara1", "test", max_neighbors=0)
    pedestrians = len(set(zip(windows["scene_id"].tolist(), windows["ped_id"].tolist())))
    assert zara1.eligible + zara1.too_fast + zara1.stationary + zara1.in_contact == pedestrians
    assert zara1.episodes.batch_size == (zara1.eligible,)
