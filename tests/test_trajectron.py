"""Trajectron++-style modules: Trajectron++'s causal derivatives, constant velocity / straight line
at initialisation, masks, no future leak, symmetries, and the four losses applied unchanged."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from tensordict import TensorDict

from gtfp.data.eth_ucy import load_eth_ucy
from gtfp.keys import (
    HUMANS_FORECAST,
    HUMANS_FORECAST_SCALE,
    HUMANS_FUTURE,
    HUMANS_FUTURE_MASK,
    HUMANS_HISTORY,
    HUMANS_HISTORY_MASK,
    ROBOT_FUTURE,
    ROBOT_GOAL,
    ROBOT_HISTORY,
    ROBOT_PLAN,
)
from gtfp.modules.constant_velocity import constant_velocity_forecast
from gtfp.modules.trajectron import TrajectronConfig, TrajectronForecaster, TrajectronPlanner, agent_states
from gtfp.objectives import AdvForecasterLoss, MLEForecasterLoss, NominalPlannerLoss, SafePlannerLoss

TIGHT = dict(atol=1e-5, rtol=1e-5)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small batches on a shared 2-core CPU run several times faster on one intra-op thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def scene(batch=(3,), humans=4, th=8, tf=12, seed=0) -> TensorDict:
    """Noisy constant-velocity walkers within a few metres of the robot; each human is observed from a
    random step on and is present now."""
    g = torch.Generator().manual_seed(seed)

    def walk(*lead):
        start = torch.randn(*lead, 1, 2, generator=g) * 2.0
        velocity = torch.randn(*lead, 1, 2, generator=g) * 0.5
        noise = torch.randn(*lead, th + tf, 2, generator=g) * 0.05
        return start + (0.4 * velocity + noise).cumsum(-2)

    robot, people = walk(*batch), walk(*batch, humans)
    mask = torch.arange(th) >= torch.randint(0, th, (*batch, humans, 1), generator=g)
    return TensorDict({
        ROBOT_HISTORY: robot[..., :th, :], ROBOT_FUTURE: robot[..., th:, :], ROBOT_GOAL: robot[..., -1, :],
        HUMANS_HISTORY: people[..., :th, :], HUMANS_HISTORY_MASK: mask,
        HUMANS_FUTURE: people[..., th:, :], HUMANS_FUTURE_MASK: torch.ones(*batch, humans, tf, dtype=torch.bool),
        HUMANS_FORECAST: people[..., th:, :] + 0.1,
    }, batch_size=batch)


def perturbed(module: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """The module with every parameter moved off its initialisation (the zero head included)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
    return module


@pytest.fixture(scope="module")
def forecaster():
    torch.manual_seed(0)
    return perturbed(TrajectronForecaster()).eval()


@pytest.fixture(scope="module")
def planner():
    torch.manual_seed(1)
    return perturbed(TrajectronPlanner(), seed=1).eval()


@pytest.fixture(scope="module")
def windows(eth_ucy_root):
    return load_eth_ucy(eth_ucy_root, "hotel", "test", max_neighbors=8)[:48]


def derivative_of(x: np.ndarray, dt: float) -> np.ndarray:
    """Trajectron++ master's causal derivative of one contiguous track (``np.ediff1d``, first repeated)."""
    if len(x) < 2:
        return np.zeros_like(x)
    return np.ediff1d(x, to_begin=x[1] - x[0]) / dt


@settings(max_examples=40, deadline=None)
@given(start=st.integers(0, 7), seed=st.integers(0, 10_000))
def test_states_match_trajectron_derivatives_on_observed_steps(start, seed):
    rng = np.random.default_rng(seed)
    track = rng.normal(size=(8, 2)).cumsum(0)
    mask = np.arange(8) >= start
    garbage = track.copy()
    garbage[~mask] = rng.normal(size=(int((~mask).sum()), 2)) * 100  # unobserved: must not matter
    state = agent_states(torch.tensor(garbage), torch.tensor(mask), dt=0.4).numpy()
    seen = track[mask]
    vel = np.stack([derivative_of(seen[:, i], 0.4) for i in range(2)], -1)
    acc = np.stack([derivative_of(vel[:, i], 0.4) for i in range(2)], -1)
    np.testing.assert_allclose(state[mask], np.concatenate([seen, vel, acc], -1), atol=1e-9)
    assert (state[~mask] == 0).all()


def test_untrained_forecaster_is_constant_velocity_and_planner_the_straight_line():
    td = scene((5,), 6, seed=2)
    td[HUMANS_HISTORY_MASK][..., -2:] = True  # at least two observed points each: a velocity exists
    forecaster, planner = TrajectronForecaster(), TrajectronPlanner()
    out = forecaster(td.clone())
    expected = constant_velocity_forecast(td[HUMANS_HISTORY], 12, td[HUMANS_HISTORY_MASK])
    torch.testing.assert_close(out[HUMANS_FORECAST], expected, **TIGHT)
    plan = planner(td.clone())[ROBOT_PLAN]
    now = td[ROBOT_HISTORY][:, -1:]
    line = now + (td[ROBOT_GOAL][:, None] - now) * torch.arange(1, 13).div(12)[:, None]
    torch.testing.assert_close(plan, line, **TIGHT)


@pytest.mark.parametrize("batch, humans", [((4,), 1), ((2, 3), 5), ((), 7), ((3,), 0)])
def test_shapes_any_batch_and_number_of_humans(forecaster, planner, batch, humans):
    td = scene(batch, humans)
    out = forecaster(td.clone())
    assert out[HUMANS_FORECAST].shape == (*batch, humans, 12, 2)
    scale = out[HUMANS_FORECAST_SCALE]
    assert (scale > 0).all() and (scale.diff(dim=-2) >= 0).all()
    mean, std = forecaster.forecast_agents(td[HUMANS_HISTORY], td[HUMANS_HISTORY_MASK])
    assert mean.shape == std.shape == (*batch, humans, 12, 2)
    plan = planner(td.clone())[ROBOT_PLAN]
    assert plan.shape == (*batch, 12, 2) and torch.isfinite(plan).all()
    assert TrajectronForecaster(robot_history_key=None, scale_key=None).out_keys == [HUMANS_FORECAST]


@settings(max_examples=10, deadline=None)
@given(extra=st.integers(1, 3), seed=st.integers(0, 10_000), where=st.integers(0, 4))
def test_padding_absent_humans_changes_nothing(forecaster, planner, extra, seed, where):
    td = scene((3,), 4, seed=seed)
    g = torch.Generator().manual_seed(seed)
    pad = lambda x, fill: torch.cat([x[:, :where], fill, x[:, where:]], dim=1)  # noqa: E731
    padded = td.clone()
    padded[HUMANS_HISTORY] = pad(td[HUMANS_HISTORY], torch.full((3, extra, 8, 2), float("nan")))
    mask = torch.rand(3, extra, 8, generator=g) > 0.5
    mask[..., -1] = False  # absent now: a track that ended, or a slot of the loader's padding
    padded[HUMANS_HISTORY_MASK] = pad(td[HUMANS_HISTORY_MASK], mask)
    padded[HUMANS_FORECAST] = pad(td[HUMANS_FORECAST], torch.full((3, extra, 12, 2), float("nan")))
    real = [i for i in range(4 + extra) if not where <= i < where + extra]
    base, more = forecaster(td.clone()), forecaster(padded.clone())
    for key in (HUMANS_FORECAST, HUMANS_FORECAST_SCALE):
        torch.testing.assert_close(more[key][:, real], base[key], **TIGHT)
        assert torch.isfinite(more[key]).all()
    torch.testing.assert_close(planner(padded.clone())[ROBOT_PLAN], planner(td.clone())[ROBOT_PLAN], **TIGHT)


def test_no_future_leak_on_real_windows(forecaster, planner, windows):
    """Futures, and the loader's fill of unobserved history steps (taken from the future), are never read."""
    assert not {HUMANS_FUTURE, HUMANS_FUTURE_MASK, ROBOT_FUTURE} & set(forecaster.in_keys + planner.in_keys)
    td = forecaster(windows.clone())
    base_forecast, base_plan = td[HUMANS_FORECAST], planner(td.clone())[ROBOT_PLAN]
    unobserved = ~windows[HUMANS_HISTORY_MASK]
    assert unobserved.any(), "the test needs humans entering during the window"
    g = torch.Generator().manual_seed(0)
    changed = windows.clone()
    changed[HUMANS_HISTORY] = torch.where(unobserved[..., None], torch.randn(changed[HUMANS_HISTORY].shape,
                                          generator=g) * 50, windows[HUMANS_HISTORY])
    for key in (HUMANS_FUTURE, ROBOT_FUTURE, ("robot", "velocity"), ("humans", "velocity")):
        changed[key] = torch.randn(changed[key].shape, generator=g) * 50
    changed[HUMANS_FUTURE_MASK] = ~windows[HUMANS_FUTURE_MASK]
    out = forecaster(changed.clone())
    torch.testing.assert_close(out[HUMANS_FORECAST], base_forecast)
    torch.testing.assert_close(planner(out)[ROBOT_PLAN], base_plan)


def test_humans_are_exchangeable_and_frames_translate(forecaster, planner):
    td = scene((2,), 5, seed=3)
    perm = torch.tensor([3, 0, 4, 2, 1])
    shuffled = td.clone()
    for key in (HUMANS_HISTORY, HUMANS_HISTORY_MASK, HUMANS_FORECAST):
        shuffled[key] = td[key][:, perm]
    base = forecaster(td.clone())
    torch.testing.assert_close(forecaster(shuffled.clone())[HUMANS_FORECAST], base[HUMANS_FORECAST][:, perm], **TIGHT)
    torch.testing.assert_close(planner(shuffled.clone())[ROBOT_PLAN], planner(td.clone())[ROBOT_PLAN], **TIGHT)
    shift = torch.tensor([37.0, -12.5])
    moved = td.clone()
    for key in (ROBOT_HISTORY, ROBOT_GOAL, HUMANS_HISTORY, HUMANS_FORECAST):
        moved[key] = td[key] + shift
    out = forecaster(moved.clone())
    torch.testing.assert_close(out[HUMANS_FORECAST], base[HUMANS_FORECAST] + shift, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out[HUMANS_FORECAST_SCALE], base[HUMANS_FORECAST_SCALE], **TIGHT)
    torch.testing.assert_close(planner(moved.clone())[ROBOT_PLAN], planner(td.clone())[ROBOT_PLAN] + shift,
                               atol=1e-4, rtol=1e-4)


def test_neighbours_matter_only_inside_the_attention_radius(forecaster):
    td = scene((2,), 3, seed=4)
    td[HUMANS_HISTORY_MASK][:] = True
    td[HUMANS_HISTORY][:, 1] = td[HUMANS_HISTORY][:, 0] + torch.tensor([1.0, 0.0])  # 1 m beside human 0
    far, gone = td.clone(), td.clone()
    far[HUMANS_HISTORY][:, 1] += torch.tensor([100.0, 0.0])
    gone[HUMANS_HISTORY_MASK][:, 1] = False
    base, moved = forecaster(td.clone())[HUMANS_FORECAST], forecaster(far.clone())[HUMANS_FORECAST]
    without = forecaster(gone.clone())[HUMANS_FORECAST]
    keep = [0, 2]
    torch.testing.assert_close(moved[:, keep], without[:, keep], **TIGHT)
    assert (base[:, 0] - moved[:, 0]).abs().amax() > 1e-4


@pytest.mark.parametrize("mle", ["mse", "nll"])
def test_the_four_losses_apply_unchanged_on_eth_ucy(windows, mle):
    torch.manual_seed(0)
    forecaster, planner = TrajectronForecaster(), TrajectronPlanner()
    params = lambda m: [p for p in m.parameters()]  # noqa: E731

    def grads(loss_module, key, net):
        for p in loss_module.parameters():
            p.grad = None
        out = loss_module(windows.clone())
        assert torch.isfinite(out[key])
        out[key].backward()
        return {name: any(p.grad is not None and p.grad.abs().sum() > 0 for p in params(m)) for name, m in net.items()}

    nets = {"forecaster": forecaster, "planner": planner}
    assert grads(MLEForecasterLoss(forecaster, loss=mle), "loss_forecaster", nets) == {
        "forecaster": True, "planner": False}
    assert grads(NominalPlannerLoss(planner, forecaster), "loss_planner", nets) == {
        "forecaster": False, "planner": True}
    assert grads(SafePlannerLoss(planner, forecaster), "loss_planner", nets) == {
        "forecaster": False, "planner": True}
    adv = AdvForecasterLoss(forecaster, planner, mle_loss=mle, cost_coeff=1.0)
    assert grads(adv, "loss_forecaster", nets) == {"forecaster": True, "planner": False}
    assert set(adv(windows.clone()).keys()) >= {"regret", "cost_plan", "cost_demo"}


def test_mle_training_beats_constant_velocity_on_a_batch(windows):
    """A few Adam steps on real pedestrians move the forecaster below its constant-velocity start."""
    torch.manual_seed(0)
    forecaster = TrajectronForecaster()
    loss = MLEForecasterLoss(forecaster)
    data = windows[:16].clone()
    data[HUMANS_FUTURE_MASK] &= data[HUMANS_HISTORY_MASK][..., -1:]  # only humans seen now are forecastable
    start = loss(data.clone())["ade"].item()
    optim = torch.optim.Adam(forecaster.parameters(), lr=5e-3)
    for _ in range(20):
        optim.zero_grad()
        loss(data.clone())["loss_forecaster"].backward()
        optim.step()
    assert loss(data.clone())["ade"].item() < 0.9 * start


def test_bad_inputs_and_configs_are_rejected(forecaster, planner):
    td = scene((2,), 3, th=6)
    with pytest.raises(ValueError, match=r"\('humans', 'history'\).*history=8"):
        forecaster(td.clone())
    td = scene((2,), 3)
    td[HUMANS_HISTORY_MASK] = td[HUMANS_HISTORY_MASK].float()
    with pytest.raises(ValueError, match="history_mask.*bool"):
        forecaster(td.clone())
    td = scene((2,), 3)
    td[ROBOT_HISTORY] = torch.zeros(2, 7, 2)
    with pytest.raises(ValueError, match=r"\('robot', 'history'\)"):
        forecaster(td.clone())
    td = scene((2,), 3, tf=8)
    with pytest.raises(ValueError, match=r"\('humans', 'forecast'\).*horizon=12"):
        planner(td)
    for bad in (dict(horizon=0), dict(history=1), dict(dt=0.0), dict(attention_radius=-1.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrajectronConfig(**bad)
    with pytest.raises(TypeError):
        TrajectronForecaster(hiden=32)
