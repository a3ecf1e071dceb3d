"""The batched CrowdNav env and the ORCA / linear robot baselines against CrowdNav's behaviour.

References: the test vectors and ORCA-robot numbers measured on the unmodified CrowdNav code
(``crowdnav.md`` §2.5, §5.3), and pyrvo (RVO2 2.0.3, bit-equal to Python-RVO2) driven the way
CrowdNav drives it, one simulator per agent.
"""
from __future__ import annotations

import inspect
import re

import numpy as np
import pyrvo
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from tensordict import TensorDict
from torchrl.data import Bounded, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

import gtfp.envs.crowd_nav as crowd_nav
from gtfp._compile import compile_enabled, compiling
from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases
from gtfp.envs.crowd_nav import MAGNITUDE_LIMIT
from gtfp.envs.orca import orca_agent_major
from gtfp.envs.scenarios import scenario_cases
from gtfp.envs.cases import sample_cases
from gtfp.envs.transition import _agent_major_inputs, orca_inputs, robot_orca_action
from gtfp.modules.robot_policies import LinearRobotPolicy, ORCARobotPolicy

FAR = [(10.0 + 2 * i, 10.0) for i in range(5)]
"""Human spots beyond reach of the robot's course; a human whose goal is its start stands still."""


def _cases(positions, goals=None, n_envs=1) -> TensorDict:
    """A ``[n_envs]`` cases TensorDict with the same hand-placed humans in every row."""
    pos = torch.tensor(positions, dtype=torch.float64).expand(n_envs, -1, 2)
    goal = pos if goals is None else torch.tensor(goals, dtype=torch.float64).expand(n_envs, -1, 2)
    return TensorDict({("humans", "position"): pos.clone(), ("humans", "goal"): goal.clone()}, [n_envs])


def _act(td, action) -> TensorDict:
    pos = td["robot", "position"]
    td["robot", "action"] = torch.as_tensor(action, dtype=pos.dtype).expand_as(pos).clone()
    return td


# ----------------------------------------------------------------------------- pyrvo references


def _rvo_step(agents, time_step=0.25):
    """One RVO2 step; ``agents`` is a list of ``(pos, vel, pref, radius, max_speed)``; agent 0's velocity."""
    sim = pyrvo.RVOSimulator(time_step, 10, 10, 5, 5, 0.3, 1)
    for pos, vel, _, radius, max_speed in agents:
        sim.add_agent(tuple(pos), 10, 10, 5, 5, radius, max_speed, tuple(vel))
    for i, (_, _, pref, _, _) in enumerate(agents):
        sim.set_agent_pref_velocity(i, tuple(pref))
    sim.do_step()
    return np.array(sim.get_agent_velocity(0).to_tuple())


def _pref(pos, goal):
    d = np.asarray(goal, float) - np.asarray(pos, float)
    s = np.linalg.norm(d)
    return d / s if s > 1 else d


def _crowdnav_human_velocities(td, k, visible):
    """CrowdNav's loop for scene ``k``: one RVO2 sim per human (self first, the others, the robot last if visible)."""
    hp, hv, hg = (td["humans", key][k].double().numpy() for key in ("position", "velocity", "goal"))
    hr, hs = td["humans", "radius"][k, :, 0].double().numpy(), td["humans", "v_pref"][k, :, 0].double().numpy()
    rp, rv = (td["robot", key][k].double().numpy() for key in ("position", "velocity"))
    rr = float(td["robot", "radius"][k])
    out = []
    for i in range(len(hp)):
        agents = [(hp[i], hv[i], _pref(hp[i], hg[i]), hr[i] + 0.01, hs[i])]
        agents += [(hp[j], hv[j], (0, 0), hr[j] + 0.01, 1.0) for j in range(len(hp)) if j != i]
        if visible:
            agents.append((rp, rv, (0, 0), rr + 0.01, 1.0))
        out.append(_rvo_step(agents))
    return np.stack(out)


def _crowdnav_robot_velocity(td, k, safety):
    """CrowdNav's ORCA robot for scene ``k``: self at index 0 with ``v_pref``, humans after it."""
    get = lambda g, key: td[g, key][k].double().numpy()  # noqa: E731
    agents = [(get("robot", "position"), get("robot", "velocity"), _pref(get("robot", "position"), get("robot", "goal")),
               float(td["robot", "radius"][k]) + 0.01 + safety, float(td["robot", "v_pref"][k]))]
    agents += [(p, v, (0, 0), float(r) + 0.01 + safety, 1.0) for p, v, r in
               zip(get("humans", "position"), get("humans", "velocity"), get("humans", "radius")[:, 0])]
    return _rvo_step(agents)


# ----------------------------------------------------------------------------- fixed cases


def test_crowdnav_cases_reproduce_the_reference_vectors():
    test = crowdnav_cases("circle_crossing", "test", 2)
    expected0 = [(-2.662556, -2.837985), (-3.602511, 0.158978), (3.767053, 0.745156),
                 (1.887199, -3.111199), (-3.434023, 2.751288)]
    np.testing.assert_allclose(test["humans", "position"][0].numpy(), expected0, atol=5e-7)
    np.testing.assert_allclose(test["humans", "goal"][0].numpy(), -np.array(expected0), atol=5e-7)
    np.testing.assert_allclose(test["humans", "position"][1, :2].numpy(),
                               [(-1.618984, 3.448980), (-4.101756, 1.387031)], atol=5e-7)
    assert test["seed"].tolist() == [1000, 1001]
    for split, first in (("val", (-3.598146, -1.104910)), ("train", (-3.549225, -1.726430))):
        np.testing.assert_allclose(crowdnav_cases("circle_crossing", split, 1)["humans", "position"][0, 0].numpy(), first, atol=5e-7)
    assert crowdnav_cases(split="test").batch_size == torch.Size([500])
    assert crowdnav_cases(split="val").batch_size == torch.Size([100])


@pytest.mark.parametrize("kwargs, match", [
    (dict(split="dev"), "split"), (dict(scenario="mixed"), "scenario"), (dict(split="val", count=101), "count"),
    (dict(split="train"), "count"),
])
def test_crowdnav_cases_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        crowdnav_cases(**kwargs)


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize("field, value", [
    ("time_step", 0.0), ("time_limit", 1.0), ("human_num", 0), ("human_num", 2.5), ("human_radius", -0.3),
    ("robot_v_pref", float("nan")), ("scenario", "mixed"), ("circle_radius", 0), ("robot_start", (0.0,)),
    ("robot_goal", "up"), ("discomfort_dist", -0.1), ("max_neighbors", 0), ("time_horizon", 0.0),
    ("robot_visible", 1), ("collision_penalty", float("inf")),
])
def test_config_rejects_invalid_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"CrowdNavConfig.{field}"):
        CrowdNavConfig(**{field: value})


def test_config_from_dict_names_unknown_fields():
    assert CrowdNavConfig.from_dict({"human_num": 3}).human_num == 3
    with pytest.raises(ValueError, match="humans_num"):
        CrowdNavConfig.from_dict({"humans_num": 3})


# ----------------------------------------------------------------------------- TorchRL contract


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", [CrowdNavConfig(), CrowdNavConfig(clip_action=False),
                                    CrowdNavConfig(scenario="square_crossing", robot_visible=True, human_num=3)])
def test_check_env_specs(config, dtype):
    env = CrowdNavEnv(config, num_envs=3, seed=0, dtype=dtype)
    check_env_specs(env)
    td = env.reset()
    assert td["humans", "next_velocity"].shape == (3, config.human_num, 2)
    assert td["humans", "position"].dtype == dtype and td["episode_step"].dtype == torch.int64


def test_env_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_envs"):
        CrowdNavEnv(num_envs=0)
    with pytest.raises(ValueError, match="dtype"):
        CrowdNavEnv(dtype=torch.float16)
    env = CrowdNavEnv(num_envs=2, seed=0)
    with pytest.raises(ValueError, match=r"batch \[2\]"):
        env.reset(cases=crowdnav_cases(count=3))
    with pytest.raises(ValueError, match="goal"):
        env.reset(cases=crowdnav_cases(count=2).exclude(("humans", "goal")))


def test_cases_out_of_range_are_rejected_naming_the_envs():
    env = CrowdNavEnv(num_envs=3, seed=0)
    cases = crowdnav_cases(count=3)
    cases["humans", "position"][2, 1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"cases\('humans', 'position'\) must be in .* env\(s\) \[2\]"):
        env.reset(cases=cases)
    cases = crowdnav_cases(count=3).set(("humans", "radius"), torch.full((3, 5, 1), -0.3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"cases\('humans', 'radius'\) must be in \[0, .* env\(s\) \[0, 1, 2\]"):
        env.reset(cases=cases)


@pytest.mark.parametrize("key, value, match", [
    (("robot", "radius"), 0.0, r"states\('robot', 'radius'\) must be in \(0, .*got 0.0 in env\(s\) \[1\]"),
    (("humans", "radius"), -0.3, r"states\('humans', 'radius'\) must be in \(0, .*got -0.3"),
    (("robot", "v_pref"), 0.0, r"states\('robot', 'v_pref'\) must be in \(0, "),
    (("humans", "v_pref"), float("nan"), r"states\('humans', 'v_pref'\) must be in \(0, .*got nan"),
    (("humans", "next_velocity"), float("inf"), r"states\('humans', 'next_velocity'\) must be finite"),
    (("robot", "goal"), 1e10, r"states\('robot', 'goal'\) must be finite, \|x\| <= 4.29e\+09, got 10000000000.0"),
    ("episode_step", -1, r"states\('episode_step'\) must be a whole number in \[0, 2\*\*62\], got -1 in env\(s\) \[1\]"),
    ("episode_step", 2.5, r"states\('episode_step'\) must be a whole number .*got 2.5"),
    ("dmin", float("nan"), r"states\('dmin'\) must be finite"),
])
def test_reset_states_rejects_bad_fields_naming_them(key, value, match):
    """``reset(states=)`` names the bad field, the rule, the value and the envs, and keeps the state it had."""
    env = CrowdNavEnv(num_envs=3, seed=0)
    states = env.step(_act(env.reset(), [0.0, 1.0]))["next"]
    bad = states.clone()
    if isinstance(value, float) and key == "episode_step":
        bad["episode_step"] = bad["episode_step"].double()
    bad.get(key)[1] = value
    with pytest.raises(ValueError, match=match):
        env.reset(states=bad)
    assert env.step(_act(states, [0.0, 1.0]))["next", "episode_step"].squeeze(-1).tolist() == [2, 2, 2]
    good = states.clone().set("episode_step", states["episode_step"].double())  # a whole float is taken
    assert env.reset(states=good)["episode_step"].dtype == torch.int64


def test_torchrl_step_counter_runs_beside_the_episode_step():
    """``"episode_step"`` leaves TorchRL's ``StepCounter`` its default ``"step_count"``; both count alike."""
    env = TransformedEnv(CrowdNavEnv(num_envs=3, seed=0), StepCounter())
    check_env_specs(env)
    r = env.rollout(40, LinearRobotPolicy(), break_when_any_done=False)  # episodes end and auto-reset
    assert r["next", "done"].any() and (r["next", "episode_step"] < 40).all()
    assert torch.equal(r["step_count"], r["episode_step"])
    assert torch.equal(r["next", "step_count"], r["next", "episode_step"])


# ----------------------------------------------------------------------------- the robot's action


def test_action_spec_and_norm_clipping():
    """The norm is clipped to v_pref, not each component; unclipped actions are applied as given."""
    clipped, free = CrowdNavEnv(num_envs=1, seed=0), CrowdNavEnv(CrowdNavConfig(clip_action=False), num_envs=1, seed=0)
    spec = clipped.full_action_spec["robot", "action"]
    assert isinstance(spec, Bounded) and spec.space.low.min() == -1 and spec.space.high.max() == 1
    assert isinstance(free.full_action_spec["robot", "action"], Unbounded)
    for env, velocity in ((clipped, [0.6, 0.8]), (free, [3.0, 4.0])):
        out = env.step(_act(env.reset(), [3.0, 4.0]))["next"]
        torch.testing.assert_close(out["robot", "velocity"][0], torch.tensor(velocity))


def test_huge_actions_keep_their_direction_at_norm_v_pref():
    """Squaring 1e20 overflows float32; the clip must not turn such an action into 0 or NaN."""
    for dtype, big in ((torch.float32, [1e20, 3.4e38, 1.9e19]), (torch.float64, [1e160, 1.7e308, 1e154])):
        action = torch.tensor([[big[0], big[0]], [big[1], -big[1]], [-big[2], 2 * big[2] / 3], [0.0, big[1]]], dtype=dtype)
        env = CrowdNavEnv(num_envs=4, seed=0, dtype=dtype)
        velocity = env.step(env.reset().set(("robot", "action"), action))["next", "robot", "velocity"]
        direction = action / action.abs().amax(-1, keepdim=True)
        torch.testing.assert_close(velocity, direction / direction.norm(dim=-1, keepdim=True))


def test_bad_actions_raise_naming_the_envs_and_leave_the_state():
    env, ref = CrowdNavEnv(num_envs=4, seed=2), CrowdNavEnv(num_envs=4, seed=2)
    td, good = env.reset(), torch.tensor([[0.0, 1.0]]).expand(4, 2)
    action = good.clone()
    action[1, 0], action[3, 1] = float("nan"), float("-inf")
    with pytest.raises(ValueError, match=re.escape('("robot", "action") is not finite in env(s) [1, 3]')):
        env.step(td.clone().set(("robot", "action"), action))
    with pytest.raises(KeyError, match=re.escape('("robot", "action")')):
        env.step(td.clone())
    for shape in ((4, 3), (4, 1)):
        with pytest.raises(ValueError, match=re.escape(f"must have shape [num_envs, 2] = [4, 2], got {list(shape)}")):
            env.step(td.clone().set(("robot", "action"), torch.zeros(shape)))
    free = CrowdNavEnv(CrowdNavConfig(clip_action=False), num_envs=2, seed=0)
    far = torch.tensor([[0.0, 1.0], [2 * MAGNITUDE_LIMIT, 0.0]])
    with pytest.raises(ValueError, match=re.escape("exceeds 4.29e+09 in env(s) [1] (clip_action=False")):
        free.step(free.reset().set(("robot", "action"), far))
    after = env.step(td.set(("robot", "action"), good))["next"]
    assert (after == ref.step(ref.reset().set(("robot", "action"), good))["next"]).all()


_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [0.0, 1.0, -3.0, 1e19, -1e20, 3.4e38, 4.2e9, -4.3e9, 1e300, 1e-40])


@settings(max_examples=60, deadline=None)
@given(actions=hnp.arrays(np.float64, (4, 3, 2), elements=_ANY_FLOAT), clip=st.booleans(),
       dtype=st.sampled_from([torch.float32, torch.float64]))
def test_any_action_gives_a_finite_step_or_raises(actions, clip, dtype):
    """Finite actions (within the limit when unclipped) give finite outputs; any other raises, naming
    the envs, and the env goes on from the state before."""
    env = CrowdNavEnv(CrowdNavConfig(clip_action=clip), num_envs=3, seed=0, dtype=dtype)
    td = env.reset()
    for action in torch.from_numpy(actions).to(dtype):
        position = td["robot", "position"]
        finite = action.isfinite().all(-1)
        ok = finite if clip else ((action.abs() <= MAGNITUDE_LIMIT)
                                  & ((position + action * 0.25).abs() <= MAGNITUDE_LIMIT)).all(-1)
        td["robot", "action"] = action
        if not ok.all():
            bad = (~finite if not finite.all() else ~ok).nonzero().squeeze(-1).tolist()
            with pytest.raises(ValueError, match=re.escape(f"in env(s) {bad}")):
                env.step(td)
            continue
        out = env.step(td)["next"]
        assert all(v.isfinite().all() for v in out.values(True, True) if v.is_floating_point())
        velocity, ended = out["robot", "velocity"], td["event"].squeeze(-1) != 0  # an ended env keeps its state
        assert torch.equal(velocity[ended], td["robot", "velocity"][ended])
        if clip:
            assert (velocity.norm(dim=-1) <= 1 + 1e-6).all()
        else:
            assert torch.equal(velocity[~ended], action[~ended])
        td = out


# ----------------------------------------------------------------------------- compile switch


def test_compile_keyword_auto_rule_and_signature(monkeypatch):
    monkeypatch.delenv("GTFP_COMPILE")
    monkeypatch.setattr(crowd_nav, "AUTO_COMPILE_AFTER_S", 0.05)
    env = CrowdNavEnv(num_envs=2, seed=0)  # "auto": eager until 0.05 s of eager steps, then compiled
    assert not env.compiled
    td, steps = env.reset(), 0
    while not env.compiled:  # the loop ends once the eager time is spent; nothing compiles here
        td = env.step(td.set(("robot", "action"), torch.zeros(2, 2)))["next"]
        steps += 1
    assert steps >= 1 and env._eager_s >= 0.05
    assert CrowdNavEnv(compile_step=True).compiled and not CrowdNavEnv(num_envs=8, compile_step=False).compiled
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="compile_step must be True, False or 'auto'"):
            CrowdNavEnv(compile_step=bad)
    for forced, expected in (("0", False), ("1", True)):
        monkeypatch.setenv("GTFP_COMPILE", forced)
        assert CrowdNavEnv(compile_step=not expected).compiled is expected
    params = inspect.signature(CrowdNavEnv).parameters
    assert list(params) == ["config", "num_envs", "device", "seed", "dtype", "scripted", "first_index", "compile_step"]
    assert params["compile_step"].default == "auto" and type(CrowdNavEnv) is type(EnvBase)  # no metaclass of its own


def test_steps_and_resets_run_under_the_envs_own_switch(monkeypatch):
    """Not the caller's: an eager env called from compiled code stays eager, and the other way round."""
    monkeypatch.delenv("GTFP_COMPILE")
    seen = []

    def spy(real):
        def run(*args, **kwargs):
            seen.append(compile_enabled())
            with compiling(False):  # note the switch, then run eagerly
                return real(*args, **kwargs)
        return run

    monkeypatch.setattr(crowd_nav, "transition", spy(crowd_nav.transition))
    monkeypatch.setattr(crowd_nav, "start_rows", spy(crowd_nav.start_rows))
    for compile in (True, False):
        env = CrowdNavEnv(num_envs=2, seed=0, compile_step=compile)
        with compiling(not compile):
            env.step(_act(env.reset(), [0.0, 1.0]))
        assert seen == [compile, compile]
        seen.clear()


def test_partial_reset_leaves_other_envs_untouched():
    env = CrowdNavEnv(num_envs=4, seed=1)
    td = env.reset()
    for _ in range(3):
        td = env.step(_act(td, [0.0, 1.0]))["next"]
    before = td.clone()
    td["_reset"] = torch.tensor([[False], [True], [False], [True]])
    after = env.reset(td)
    keep, redo = torch.tensor([0, 2]), torch.tensor([1, 3])
    assert (after[keep] == before[keep].select(*after.keys(True, True))).all()
    assert (after["episode_step"][redo] == 0).all()
    assert not torch.equal(after["humans", "position"][redo], before["humans", "position"][redo])
    nxt = env.step(_act(after, [0.0, 1.0]))["next"]  # the state the env continues from is the merged one
    assert nxt["episode_step"].squeeze(-1).tolist() == [4, 1, 4, 1]
    torch.testing.assert_close(nxt["robot", "position"][keep], before["robot", "position"][keep] + torch.tensor([0.0, 0.25]))


def test_partial_reset_onto_cases_reads_only_the_rows_being_reset():
    env = CrowdNavEnv(num_envs=3, seed=0, dtype=torch.float64)
    td = env.reset()
    cases = crowdnav_cases(count=3)
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td, cases=cases)
    assert torch.equal(out["humans", "position"][1], cases["humans", "position"][1])
    assert torch.equal(out["humans", "position"][[0, 2]], td["humans", "position"][[0, 2]])


def test_terminal_observations_survive_auto_reset_in_rollouts():
    env = CrowdNavEnv(num_envs=8, seed=3)
    r = env.rollout(60, ORCARobotPolicy(), break_when_any_done=False)
    done = r["next", "done"].squeeze(-1)
    assert done.any()
    assert (r["next", "event"].squeeze(-1)[done] != 0).all()  # the terminal step's own state, not the reset one
    after = torch.zeros_like(done)
    after[:, 1:] = done[:, :-1]
    assert (r["episode_step"].squeeze(-1)[after] == 0).all()  # and the next step starts a fresh episode


# ----------------------------------------------------------------------------- seeding


def test_same_seed_same_episodes_independent_of_other_envs_resets():
    a, b = CrowdNavEnv(num_envs=3, seed=7), CrowdNavEnv(num_envs=3, seed=7)
    first_a, first_b = a.reset(), b.reset()
    assert torch.equal(first_a["humans", "position"], first_b["humans", "position"])
    assert not torch.equal(first_a["humans", "position"][0], first_a["humans", "position"][1])
    # env 0 of `a` is reset twice alone, env 0 of `b` twice together with the others: same episodes
    only0 = first_a.clone().set("_reset", torch.tensor([[True], [False], [False]]))
    a.reset(only0.clone())
    second_a = a.reset(only0.clone())
    b.reset()
    second_b = b.reset()
    assert torch.equal(second_a["humans", "position"][0], second_b["humans", "position"][0])
    assert torch.equal(second_a["humans", "position"][1:], first_a["humans", "position"][1:])
    assert not torch.equal(second_b["humans", "position"][1], first_b["humans", "position"][1])
    c = CrowdNavEnv(num_envs=3, seed=8)
    assert not torch.equal(c.reset()["humans", "position"], first_a["humans", "position"])
    c.set_seed(7)
    assert torch.equal(c.reset()["humans", "position"], first_a["humans", "position"])


# ----------------------------------------------------------------------------- training scenes


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**63 - 1), episode=st.integers(0, 2**40), square=st.booleans(), randomize=st.booleans())
def test_sampled_scenes_obey_crowdnav_rejection_rules(seed, episode, square, randomize):
    cfg = CrowdNavConfig(scenario="square_crossing" if square else "circle_crossing", randomize_attributes=randomize)
    m = 64
    s = sample_cases(cfg, seed, torch.arange(m), torch.full((m,), episode))
    pos = torch.cat([torch.tensor(cfg.robot_start, dtype=torch.float64).expand(m, 1, 2), s["position"]], 1)
    goal = torch.cat([torch.tensor(cfg.robot_goal, dtype=torch.float64).expand(m, 1, 2), s["goal"]], 1)
    r = torch.cat([torch.full((m, 1), cfg.robot_radius, dtype=torch.float64), s["radius"][..., 0]], 1)
    need = r[:, :, None] + r[:, None, :] + cfg.discomfort_dist
    apart = ~torch.eye(6, dtype=torch.bool)
    assert ((pos[:, :, None] - pos[:, None]).norm(dim=-1) >= need)[:, apart].all()
    assert ((goal[:, :, None] - goal[:, None]).norm(dim=-1) >= need)[:, apart].all()
    if square:
        assert ((s["position"][..., 0] > 0) != (s["goal"][..., 0] > 0)).all()  # goal on the other side
        assert (s["position"].abs() <= cfg.square_width / 2).all()
    else:  # starts are also kept off every earlier agent's goal (with goal = -start, off every goal)
        assert torch.equal(s["goal"], -s["position"])
        assert ((pos[:, :, None] - goal[:, None]).norm(dim=-1) >= need)[:, apart].all()
        off_ring = (s["position"].norm(dim=-1) - cfg.circle_radius).abs()  # noise is U(-0.5, 0.5) * v_pref per axis
        assert (off_ring <= 0.5 * s["v_pref"][..., 0] * 2**0.5).all()
    if randomize:
        assert ((s["radius"] >= 0.3) & (s["radius"] < 0.5)).all() and ((s["v_pref"] >= 0.5) & (s["v_pref"] < 1.5)).all()
    else:
        assert (s["radius"] == cfg.human_radius).all() and (s["v_pref"] == cfg.human_v_pref).all()


def _ks(a: torch.Tensor, b: torch.Tensor) -> float:
    """Two-sample Kolmogorov-Smirnov statistic."""
    grid = torch.cat([a, b]).sort().values
    cdf = lambda x: torch.searchsorted(x.sort().values, grid, right=True) / x.numel()  # noqa: E731
    return float((cdf(a) - cdf(b)).abs().max())


@pytest.mark.parametrize("scenario", ["circle_crossing", "square_crossing"])
def test_sampled_scenes_follow_crowdnav_distribution(scenario):
    """Torch training scenes vs CrowdNav's own generator: per-human start angle/x and the crowding."""
    cfg = CrowdNavConfig(scenario=scenario)
    ref = crowdnav_cases(scenario, "train", 1500, config=cfg)
    ours = sample_cases(cfg, 11, torch.arange(3000), torch.zeros(3000, dtype=torch.int64))
    crit = 1.95 * ((1500 + 3000) / (1500 * 3000)) ** 0.5  # alpha = 0.001
    for name, stat in [
        ("angle", lambda p, g: torch.atan2(p[..., 1], p[..., 0])),
        ("x", lambda p, g: p[..., 0]),
        ("goal y", lambda p, g: g[..., 1]),
        ("nearest start", lambda p, g: ((p[:, :, None] - p[:, None]).norm(dim=-1) + 1e9 * torch.eye(p.shape[1])).amin(-1)),
    ]:
        a, b = stat(ref["humans", "position"], ref["humans", "goal"]), stat(ours["position"], ours["goal"])
        for h in (0, cfg.human_num - 1):  # the first human and the most constrained one
            assert _ks(a[:, h], b[:, h]) < crit, (name, h)


# ----------------------------------------------------------------------------- step semantics


def test_collision_check_is_continuous_over_the_step():
    """Both ends of the step are clear (0.603 m centre distance, 0.6 needed) but the path grazes the human."""
    cfg = CrowdNavConfig(robot_start=(0.0, 0.0), robot_goal=(5.0, 5.0))
    env = CrowdNavEnv(cfg, num_envs=2, dtype=torch.float64)
    td = env.reset(cases=_cases([(0.125, 0.59)] + FAR[1:], n_envs=2))
    td["robot", "action"] = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    out = env.step(td)["next"]
    assert out["event"].squeeze(-1).tolist() == [2, 0]
    assert out["reward"][0].item() == -0.25 and out["done"].squeeze(-1).tolist() == [True, False]
    start_clearance = (0.125**2 + 0.59**2) ** 0.5 - 0.6
    assert out["dmin"][1].item() == pytest.approx(start_clearance)  # moving away: closest at the start
    assert out["reward"][1].item() == pytest.approx((start_clearance - 0.2) * 0.5 * 0.25)
    torch.testing.assert_close(out["robot", "position"][0], torch.tensor([0.25, 0.0], dtype=torch.float64))  # moved anyway


def test_standing_robot_times_out_after_97_steps_and_timeout_beats_goal():
    cfg = CrowdNavConfig(robot_start=(0.0, 3.5), robot_goal=(0.0, 4.0))
    env = CrowdNavEnv(cfg, num_envs=1)
    td = env.reset(cases=_cases(FAR))
    events = []
    for t in range(97):
        td = env.step(_act(td, [0.0, 1.0] if t == 96 else [0.0, 0.0]))  # step 97 would end inside the goal
        events.append(int(td["next", "event"]))
        td = td["next"]
    assert events[:96] == [0] * 96 and events[96] == 3
    assert td["truncated"].item() and td["done"].item() and not td["terminated"].item()
    assert td["reward"].item() == 0 and td["episode_step"].item() == 97


def test_straight_run_reaches_the_goal_in_31_steps():
    env = CrowdNavEnv(num_envs=2, dtype=torch.float64)
    r = env.rollout(100, LinearRobotPolicy(), tensordict=env.reset(cases=_cases(FAR, n_envs=2)), auto_reset=False)
    assert r.shape == (2, 31)
    last = r[:, -1]["next"]
    assert (last["event"] == 1).all() and (last["reward"] == 1).all() and last["terminated"].all()
    assert (r["next", "reward"][:, :-1] == 0).all()


def test_discomfort_penalty_and_dmin():
    env = CrowdNavEnv(num_envs=1, dtype=torch.float64)
    td = env.reset(cases=_cases([(0.7, -4.0)] + FAR[1:]))  # 0.1 m clearance, standing still
    for _ in range(3):
        td = env.step(_act(td, [0.0, 0.0]))["next"]
        assert td["dmin"].item() == pytest.approx(0.1)
        assert td["reward"].item() == pytest.approx((0.1 - 0.2) * 0.5 * 0.25)
        assert td["event"].item() == 0


def test_collision_beats_goal_on_the_same_step():
    cfg = CrowdNavConfig(robot_start=(0.0, 3.8), robot_goal=(0.0, 4.0))
    env = CrowdNavEnv(cfg, num_envs=1, dtype=torch.float64)
    td = env.reset(cases=_cases([(0.0, 4.61)] + FAR[1:]))  # 0.81 apart; the step to the goal hits it
    out = env.step(_act(td, [0.0, 1.0]))["next"]
    assert out["event"].item() == 2


def _assert_latched(frames: list[TensorDict]) -> int:
    """Each env of the step outputs ``frames`` (``[N]`` each) ends once: every frame after its first done
    equals that done frame but for reward 0 (a collision never becomes a success). Returns the envs stepped
    after their end."""
    event = torch.stack([f["event"].squeeze(-1) for f in frames])  # [T, N]
    done = event != 0
    first = torch.where(done.any(0), done.to(torch.int64).argmax(0), len(frames))
    later = 0
    for k, d in enumerate(first.tolist()):
        for f in frames[d + 1:]:
            assert (f[k].exclude("reward") == frames[d][k].exclude("reward")).all()
            assert f[k]["reward"].item() == 0 and f[k]["done"].item()
        later += d + 1 < len(frames)
    return later


def test_an_ended_episode_stays_ended_until_reset():
    """A collision stepped on without a reset never turns into running or success, pays nothing more, and
    leaves the env's other rows bit for bit as they are alone; a reset restarts it."""
    cases = TensorDict({("humans", "position"): torch.tensor([[(0.0, -3.0)] + FAR[1:], FAR], dtype=torch.float64),
                        ("humans", "goal"): torch.tensor([[(0.0, -3.0)] + FAR[1:], FAR], dtype=torch.float64)}, [2])
    env, alone = CrowdNavEnv(num_envs=2, dtype=torch.float64), CrowdNavEnv(num_envs=1, dtype=torch.float64)
    td, solo = env.reset(cases=cases), alone.reset(cases=cases[1:])
    frames = []
    for _ in range(40):  # env 0 hits the standing human at step 2; on its own it would reach the goal
        td = env.step(_act(td, [0.0, 1.0]))
        solo = alone.step(_act(solo, [0.0, 1.0]))
        frames.append(td["next"].clone())
        assert (td["next"][1:] == solo["next"]).all()
        td, solo = td["next"], solo["next"]
        if solo["done"].item():
            break
    assert [int(f["event"][0]) for f in frames[:3]] == [0, 2, 2] and int(frames[-1]["event"][1]) == 1
    assert _assert_latched(frames) == 1
    assert frames[-1]["robot", "position"][0].tolist() == [0.0, -3.5]
    td["_reset"] = torch.tensor([[False], [True]])
    assert env.reset(td, cases=cases)["done"].squeeze(-1).tolist() == [True, False]  # left out of the reset
    td = env.reset(cases=cases)
    assert env.step(_act(td, [0.0, 1.0]))["next", "event"].squeeze(-1).tolist() == [0, 0]


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**32), speed=st.floats(0.2, 3.0), scripted=st.booleans())
def test_random_rollouts_without_resets_end_once(seed, speed, scripted):
    """Random actions, never a reset: every env (scripted ones included) ends once and stays as it ended."""
    gen = torch.Generator().manual_seed(seed)
    cases = scenario_cases("goal_change", "test", 4) if scripted else crowdnav_cases(count=4)
    env = CrowdNavEnv(num_envs=4, seed=seed, scripted=scripted)
    td, frames = env.reset(cases=cases), []
    for _ in range(100):
        td["robot", "action"] = (torch.rand(4, 2, generator=gen) - 0.5) * 2 * speed
        td = env.step(td)["next"]
        frames.append(td.clone())
    assert all(f["done"].all() for f in frames[97:])  # every episode has ended by its 97th step
    _assert_latched(frames)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32), visible=st.booleans(), square=st.booleans())
def test_dynamics_match_crowdnav_loop(seed, visible, square):
    """Random actions on random scenes: humans move by the pre-step ORCA velocities (same for any robot
    action), those equal CrowdNav's one-RVO2-sim-per-human loop, and dmin uses the humans' old velocity."""
    cfg = CrowdNavConfig(robot_visible=visible, scenario="square_crossing" if square else "circle_crossing")
    env = CrowdNavEnv(cfg, num_envs=4, seed=seed, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    for _ in range(6):
        for k in range(4):
            np.testing.assert_allclose(td["humans", "next_velocity"][k].numpy(),
                                       _crowdnav_human_velocities(td, k, visible), atol=1e-5)
        action = (torch.rand(4, 2, generator=gen, dtype=torch.float64) - 0.5) * 1.4
        td["robot", "action"] = action
        out = env.step(td)["next"]
        torch.testing.assert_close(out["humans", "position"], td["humans", "position"] + 0.25 * td["humans", "next_velocity"])
        torch.testing.assert_close(out["humans", "velocity"], td["humans", "next_velocity"])
        torch.testing.assert_close(out["robot", "position"], td["robot", "position"] + 0.25 * action)
        rel = (td["humans", "position"] - td["robot", "position"][:, None]).numpy()
        vel = (td["humans", "velocity"] - action[:, None]).numpy()
        for k in range(4):
            clear = [_segment_origin_distance(p, p + v * 0.25) - 0.6 for p, v in zip(rel[k], vel[k])]
            assert out["dmin"][k].item() == pytest.approx(min(clear), abs=1e-12)
        td = out
        if out["done"].any():
            break


def _segment_origin_distance(a, b):
    d = b - a
    if not d.any():
        return float(np.linalg.norm(a))
    u = min(max(-(a @ d) / (d @ d), 0.0), 1.0)
    return float(np.linalg.norm(a + u * d))


# ----------------------------------------------------------------------------- robot baselines


@pytest.mark.parametrize("safety", [0.0, 0.15])
def test_orca_robot_policy_matches_crowdnav_orca(safety):
    env = CrowdNavEnv(num_envs=6, seed=4, dtype=torch.float64)
    policy = ORCARobotPolicy(safety)
    td = env.reset()
    for _ in range(8):
        td = policy(td)
        for k in range(6):
            np.testing.assert_allclose(td["robot", "action"][k].numpy(), _crowdnav_robot_velocity(td, k, safety), atol=1e-5)
        td = env.step_and_maybe_reset(td)[1]


def test_orca_policy_rejects_negative_safety_space():
    with pytest.raises(ValueError, match="safety_space"):
        ORCARobotPolicy(-0.1)


def test_first_step_human_velocities_of_test_case_0():
    env = CrowdNavEnv(num_envs=1)
    td = env.reset(cases=crowdnav_cases(count=1))
    expected = [(0.418247, 0.395376), (0.678502, 0.011577), (-0.673043, -0.080211),
                (-0.331984, 0.570130), (0.644746, -0.240101)]
    np.testing.assert_allclose(td["humans", "next_velocity"][0].numpy(), expected, atol=2e-6)
    out = env.step(_act(td, [0.0, 0.0]))["next"]
    np.testing.assert_allclose(out["humans", "velocity"][0].numpy(), expected, atol=2e-6)


def test_orca_robot_parity_on_the_500_test_cases():
    """CrowdNav's ORCA row (invisible, circle crossing, safety 0): 0.43 / 0.57 / 10.86 s, timeouts 118, 168, 224."""
    cases = crowdnav_cases("circle_crossing", "test")
    env = CrowdNavEnv(num_envs=500)
    r = env.rollout(100, ORCARobotPolicy(), tensordict=env.reset(cases=cases), auto_reset=False,
                    break_when_any_done=False, break_when_all_done=True)
    done = r["next", "done"].squeeze(-1)
    assert done.any(-1).all()
    end = done.to(torch.int8).argmax(-1)
    rows = torch.arange(500)
    event = r["next", "event"].squeeze(-1)[rows, end]
    nav_time = r["next", "episode_step"].squeeze(-1)[rows, end][event == 1].double() * 0.25
    assert round((event == 1).double().mean().item(), 2) == 0.43
    assert round((event == 2).double().mean().item(), 2) == 0.57
    assert (event == 3).nonzero().squeeze(-1).tolist() == [118, 168, 224]
    assert round(nav_time.mean().item(), 2) == 10.86


def test_compiled_env_with_partial_resets_equals_eager(monkeypatch):
    """The fused path the benchmarks time (static step kernels, a shape-generic kernel for the rows of
    partial resets, the robot's ORCA for agent 0 only, huge actions clipped), switched on by the
    ``compile`` keyword, gives the eager env's states bit for bit, ended envs left unreset for a step included."""
    monkeypatch.delenv("GTFP_COMPILE")
    cases = crowdnav_cases("circle_crossing", "test", 48)
    cases = cases[torch.arange(64) % 48]
    huge = torch.tensor([[1e20, -1e20], [3e38, 1.0], [-1e30, 2e30], [0.0, 5e19]])
    frames, breaks = torch._dynamo.utils.counters["frames"], torch._dynamo.utils.counters["graph_break"]

    def run(compile):
        compiled_before, breaks_before = frames["ok"], sum(breaks.values())
        env, policy = CrowdNavEnv(num_envs=64, seed=3, compile_step=compile), ORCARobotPolicy()
        td, states, resets, latched = env.reset(cases=cases), [], 0, 0
        with compiling(compile):  # the robot's ORCA, outside the env
            for t in range(45):
                td = policy(td)
                if t % 7 == 3:
                    td["robot", "action"][:4] = huge
                latched += int(td["done"].sum())
                td = env.step(td)["next"]
                states.append(td.exclude("robot", "action").clone())
                if td["done"].any() and t % 2 == 0:  # after an odd step the ended envs wait one step
                    resets += 1
                    td["_reset"] = td["done"]
                    td = env.reset(td, cases=cases)
        assert sum(breaks.values()) == breaks_before, dict(breaks)  # each kernel one graph, none nested in another
        return torch.stack(states), resets, latched, frames["ok"] - compiled_before

    eager, resets, latched, eager_graphs = run(False)
    compiled, _, _, compiled_graphs = run(True)
    assert eager_graphs == 0 and compiled_graphs > 0
    assert resets >= 3 and latched >= 3  # several partial resets of different sizes, ended envs stepped
    assert (compiled == eager).all()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.sampled_from([torch.float32, torch.float64]),
       st.floats(0.0, 0.3))
def test_fused_orca_inputs_equal_orca_inputs(seed, rows, dtype, safety):
    """The env's agent-major ORCA inputs (formed after transposing, for the compiled step) are
    bit-equal to the public ``orca_inputs`` laid out agent-major, robot first."""
    g = torch.Generator().manual_seed(seed)

    def vec(*shape):
        return (torch.randn(*shape, generator=g) * 3).to(dtype)

    robot = dict(position=vec(rows, 2), velocity=vec(rows, 2), goal=vec(rows, 2),
                 radius=vec(rows, 1).abs(), v_pref=vec(rows, 1).abs())
    humans = dict(position=vec(rows, 5, 2), velocity=vec(rows, 5, 2), goal=vec(rows, 5, 2),
                  radius=vec(rows, 5, 1).abs(), v_pref=vec(rows, 5, 1).abs())
    agents = [torch.cat([robot[k].unsqueeze(-2), humans[k]], dim=-2) for k in robot]
    expected = orca_agent_major(*orca_inputs(*agents, safety_space=safety))
    fused = _agent_major_inputs([robot, humans], safety)
    assert len(fused) == len(expected) and fused[-1] is None and expected[-1] is None
    for got, want in zip(fused[:-1], expected[:-1]):
        assert got.dtype == want.dtype == torch.float32 and torch.equal(got, want)


def test_orca_robot_action_on_a_rollout_batch_equals_step_by_step():
    """``[N, T]`` rollout data (two batch dims) gives each step's own ORCA action."""
    env, policy = CrowdNavEnv(num_envs=3, seed=6), ORCARobotPolicy()
    rollout = env.rollout(5, policy)
    batched = robot_orca_action(rollout)
    assert batched.shape == (3, 5, 2)
    for t in range(5):
        torch.testing.assert_close(batched[:, t], robot_orca_action(rollout[:, t]), rtol=0, atol=0)
        torch.testing.assert_close(batched[:, t], rollout[:, t]["robot", "action"], rtol=0, atol=0)


@pytest.mark.parametrize("kwargs, match", [(dict(time_step=0.0), "time_step"), (dict(neighbor_dist=-1.0), "neighbor_dist"),
                                           (dict(max_neighbors=2.5), "max_neighbors")])
def test_orca_robot_action_rejects_bad_rvo2_parameters(kwargs, match):
    td = CrowdNavEnv(num_envs=2, seed=0).reset()
    with pytest.raises(ValueError, match=match):
        robot_orca_action(td, **kwargs)
    with pytest.raises(TypeError):
        robot_orca_action(td, time_limit=3.0)
