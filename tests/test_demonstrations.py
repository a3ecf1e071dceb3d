"""Demonstrations: collection vs the env's dynamics, the on-disk cache, episode splits and windows."""
from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from gtfp import keys
from gtfp.data import demonstrations
from gtfp.data import DemoConfig, collect_episodes, load_demonstrations, make_windows, split_episodes
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.modules.robot_policies import ORCARobotPolicy

SMALL = DemoConfig(episodes=8, num_envs=8, noise=0.2, seed=3)
DT = CrowdNavConfig().time_step


@pytest.fixture(scope="module")
def episodes() -> TensorDict:
    return collect_episodes(ORCARobotPolicy(0.15), SMALL, progress=False)


def test_collected_episodes_follow_the_dynamics(episodes):
    length = episodes["length"]
    assert episodes.batch_size == (SMALL.episodes,)
    assert set(episodes["event"].tolist()) <= {SUCCESS, COLLISION, TIMEOUT}
    steps = episodes["robot", "action"].shape[1]
    live = torch.arange(steps) < length.unsqueeze(1)  # [E, L]: steps the robot acted
    # The robot moves by the executed action, which the env clips to v_pref after the noise.
    action = episodes["robot", "action"]
    speed = action.norm(dim=-1, keepdim=True)
    executed = torch.where(speed > 1.0, action / speed, action)
    pos = episodes["robot", "position"]
    torch.testing.assert_close((pos[:, 1:] - pos[:, :-1])[live], executed[live] * DT, atol=1e-5, rtol=0)
    torch.testing.assert_close(episodes["robot", "velocity"][:, 1:][live], executed[live], atol=1e-6, rtol=0)
    # The noise is what separates the executed action from the clean expert one, within +-0.2 per axis.
    noise = (action - episodes["robot", "expert_action"])[live]
    assert noise.abs().max() <= SMALL.noise + 1e-6 and noise.abs().max() > SMALL.noise / 2
    # Humans move by their next velocity; states past the end repeat the final one.
    hpos = episodes["humans", "position"]
    torch.testing.assert_close((hpos[:, 1:] - hpos[:, :-1])[live], episodes["humans", "velocity"][:, 1:][live] * DT,
                               atol=1e-5, rtol=0)
    final = pos[torch.arange(len(length)), length]
    after = torch.arange(steps + 1) >= length.unsqueeze(1)
    assert torch.equal(pos[after], final.unsqueeze(1).expand_as(pos)[after])
    assert torch.equal(episodes["robot", "goal"], torch.tensor([[0.0, 4.0]]).expand(SMALL.episodes, 2))


@pytest.fixture
def collections(episodes, monkeypatch) -> list:
    """Collection replaced by a copy of the module's episodes; the list records each call's config."""
    calls = []

    def collect(policy, config, env_config=None, *, progress=True, workers=0):
        calls.append(config)
        return episodes.clone()

    monkeypatch.setattr(demonstrations, "collect_episodes", collect)
    return calls


def test_cache_is_reused_and_keyed_by_config(tmp_path, episodes, collections):
    policy = ORCARobotPolicy(0.15)
    first = load_demonstrations(policy, "orca", SMALL, cache_dir=tmp_path, progress=False)
    entries = sorted(p.name for p in tmp_path.iterdir())
    assert len(entries) == 1 and entries[0].startswith("demos-") and len(collections) == 1
    again = load_demonstrations(policy, "orca", SMALL, cache_dir=tmp_path, progress=False)
    assert len(collections) == 1 and (again == first).all() and (again == episodes).all()
    load_demonstrations(policy, "orca-other", SMALL, cache_dir=tmp_path, progress=False)
    other = DemoConfig(episodes=8, num_envs=8, noise=0.1, seed=3)
    load_demonstrations(policy, "orca", other, cache_dir=tmp_path, progress=False)
    load_demonstrations(policy, "orca", SMALL, CrowdNavConfig(human_num=4), cache_dir=tmp_path, progress=False)
    assert collections[1:] == [SMALL, other, SMALL] and len(list(tmp_path.iterdir())) == 4


def test_cache_write_is_atomic(tmp_path, collections, monkeypatch):
    policy = ORCARobotPolicy(0.15)

    def crash(self, prefix, *args, **kwargs):
        (prefix / "partial").mkdir(parents=True)
        raise OSError("disk full")

    monkeypatch.setattr(TensorDict, "memmap", crash)
    with pytest.raises(OSError, match="disk full"):
        load_demonstrations(policy, "orca", SMALL, cache_dir=tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither an entry nor a temporary directory is left behind


def test_concurrent_writer_of_the_same_entry(tmp_path, collections, monkeypatch):
    """A second process that finishes the same entry first wins; this one keeps going."""
    policy = ORCARobotPolicy(0.15)
    collect = demonstrations.collect_episodes

    def collect_while_another_writes(*args, **kwargs):
        monkeypatch.setattr(demonstrations, "collect_episodes", collect)
        load_demonstrations(policy, "orca", SMALL, cache_dir=tmp_path, progress=False)  # the other writer
        return collect(*args, **kwargs)

    monkeypatch.setattr(demonstrations, "collect_episodes", collect_while_another_writes)
    ours = load_demonstrations(policy, "orca", SMALL, cache_dir=tmp_path, progress=False)
    entries = [p for p in tmp_path.iterdir()]
    assert len(entries) == 1
    assert (TensorDict.load_memmap(entries[0]).to_tensordict() == ours).all()


def test_split_by_episode():
    split = split_episodes(101, (0.4, 0.1, 0.5), seed=1)
    sizes = {k: len(v) for k, v in split.items()}
    assert sizes == {"train": 40, "val": 10, "test": 51}
    assert torch.equal(torch.cat(list(split.values())).sort().values, torch.arange(101))
    assert all(torch.equal(v, split_episodes(101, (0.4, 0.1, 0.5), seed=1)[k]) for k, v in split.items())
    assert not torch.equal(split["test"], split_episodes(101, (0.4, 0.1, 0.5), seed=2)["test"])
    with pytest.raises(ValueError, match="summing to 1"):
        split_episodes(10, (0.5, 0.5, 0.5))


def _synthetic_episodes(lengths: list[int], events: list[int], humans: int) -> TensorDict:
    """Robot at (k, e) at step k of episode e, human h at (k, 100 e + h); padded by the final state."""
    n, horizon = len(lengths), max(lengths)
    length = torch.tensor(lengths)
    k = torch.minimum(torch.arange(horizon + 1).unsqueeze(0), length.unsqueeze(1)).float()  # [E, L+1]
    e = torch.arange(n).float().unsqueeze(1).expand_as(k)
    robot = torch.stack([k, e], -1)
    h = torch.arange(humans).float()
    human = torch.stack([k.unsqueeze(-1).expand(-1, -1, humans), 100 * e.unsqueeze(-1) + h], -1)  # [E, L+1, H, 2]
    return TensorDict({
        ("robot", "position"): robot, ("robot", "velocity"): torch.zeros_like(robot),
        ("humans", "position"): human, ("humans", "velocity"): torch.zeros_like(human),
        ("robot", "goal"): torch.zeros(n, 2), ("humans", "goal"): torch.zeros(n, humans, 2),
        ("robot", "action"): torch.zeros(n, horizon, 2), ("robot", "expert_action"): torch.zeros(n, horizon, 2),
        "length": length, "event": torch.tensor(events),
    }, batch_size=[n])


@settings(max_examples=30, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 20), min_size=1, max_size=5),
    failed=st.lists(st.booleans(), min_size=5, max_size=5),
    humans=st.integers(1, 4),
    history=st.integers(1, 9),
    horizon=st.integers(1, 9),
    keep_failed=st.booleans(),
)
def test_windows_and_masks(lengths, failed, humans, history, horizon, keep_failed):
    events = [COLLISION if f else SUCCESS for f in failed[: len(lengths)]]
    eps = _synthetic_episodes(lengths, events, humans)
    w = make_windows(eps, history=history, horizon=horizon, keep_failed=keep_failed)
    kept = [e for e in range(len(lengths)) if keep_failed or events[e] == SUCCESS]
    assert w.batch_size == (sum(lengths[e] for e in kept),)
    # One window per frame t < length of every kept episode, in episode order.
    expected = torch.tensor([(e, t) for e in kept for t in range(lengths[e])]).reshape(-1, 2)
    assert torch.equal(torch.stack([w["episode"], w["t"]], -1), expected)
    if not kept:
        return
    ep, t = w["episode"].float(), w["t"]
    last = torch.tensor(lengths)[w["episode"]]
    # History: steps t-history+1..t, padded by the first position and masked where before the start.
    hist_steps = t.unsqueeze(1) + torch.arange(-history + 1, 1)
    assert torch.equal(w[keys.HUMANS_HISTORY_MASK], (hist_steps >= 0).unsqueeze(1).expand(-1, humans, -1))
    assert torch.equal(w[keys.ROBOT_HISTORY][..., 0], hist_steps.clamp_min(0).float())
    assert torch.equal(w[keys.ROBOT_HISTORY][..., 1], ep.unsqueeze(1).expand(-1, history))
    # Future: steps t+1..t+horizon; every step past the episode's end is masked for every human and the robot.
    fut_steps = t.unsqueeze(1) + torch.arange(1, horizon + 1)
    exists = fut_steps <= last.unsqueeze(1)
    assert torch.equal(w[keys.HUMANS_FUTURE_MASK], exists.unsqueeze(1).expand(-1, humans, -1))
    assert torch.equal(w["robot", "future_mask"], exists)
    assert torch.equal(w[keys.ROBOT_FUTURE][..., 0], torch.minimum(fut_steps, last.unsqueeze(1)).float())
    fx = w[keys.HUMANS_FUTURE]
    clamped = torch.minimum(fut_steps, last.unsqueeze(1)).float()
    assert torch.equal(fx[..., 0], clamped.unsqueeze(1).expand(-1, humans, -1))
    ids = 100 * ep[:, None, None] + torch.arange(humans).float()[None, :, None]
    assert torch.equal(fx[..., 1], ids.expand(-1, -1, horizon))
    assert torch.equal(w["event"], torch.tensor(events)[w["episode"]])


def test_windows_of_collected_episodes_chain(episodes):
    """Consecutive windows of an episode overlap exactly: the next history ends where this future starts."""
    w = make_windows(episodes)
    same = (w["episode"][1:] == w["episode"][:-1]) & (w["t"][1:] == w["t"][:-1] + 1)
    assert bool(same.any())
    torch.testing.assert_close(w[keys.ROBOT_HISTORY][1:][same][:, -1], w[keys.ROBOT_FUTURE][:-1][same][:, 0])
    torch.testing.assert_close(w[keys.HUMANS_HISTORY][1:][same][..., -1, :],
                               w[keys.HUMANS_FUTURE][:-1][same][..., 0, :])
    assert bool((w["event"] == SUCCESS).all())
