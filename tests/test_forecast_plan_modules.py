"""Forecaster and Planner: shapes, masking invariance, symmetries, parameter counts, input errors."""
from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from gtfp.keys import (
    HUMANS_FORECAST,
    HUMANS_FORECAST_SCALE,
    HUMANS_HISTORY,
    HUMANS_HISTORY_MASK,
    ROBOT_GOAL,
    ROBOT_HISTORY,
    ROBOT_PLAN,
)
from gtfp.modules.forecaster import Forecaster, ForecasterConfig
from gtfp.modules.planner import Planner, PlannerConfig


TIGHT = dict(atol=1e-5, rtol=1e-5)
LOOSE = dict(atol=1e-4, rtol=0.0)  # large world offsets cost float32 precision


def scene(batch=(4,), humans=3, th=8, tf=8, seed=0) -> TensorDict:
    """Random walks around the origin with a random observation mask (current step mostly seen)."""
    g = torch.Generator().manual_seed(seed)
    start = torch.randn(*batch, humans, 1, 2, generator=g) * 2
    steps = torch.randn(*batch, humans, th, 2, generator=g) * 0.2
    mask = torch.rand(*batch, humans, th, generator=g) > 0.2
    robot = torch.randn(*batch, 1, 2, generator=g) + torch.randn(*batch, th, 2, generator=g).mul(0.2).cumsum(-2)
    return TensorDict(
        {
            ROBOT_HISTORY: robot,
            ROBOT_GOAL: torch.randn(*batch, 2, generator=g) * 4,
            HUMANS_HISTORY: start + steps.cumsum(-2),
            HUMANS_HISTORY_MASK: mask,
            HUMANS_FORECAST: torch.randn(*batch, humans, tf, 2, generator=g) * 2,
        },
        batch_size=batch,
    )


@pytest.fixture(scope="module", params=[False, True], ids=["humans_only", "robot_context"])
def forecaster(request):
    torch.manual_seed(0)
    return Forecaster(gaussian=True, robot_context=request.param)


@pytest.fixture(scope="module")
def planner():
    torch.manual_seed(1)
    return Planner()


def test_parameter_counts():
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    # LSTM(5->64) 18176 + MLP 3x4160 + Q/K/V 3x4160 + head 128->2*Tf
    assert count(Forecaster()) == 45_200
    assert count(Forecaster(gaussian=True)) == 45_200 + 2_064
    assert count(Forecaster(horizon=12)) == 45_200 - 2_064 + 3_096
    # + robot LSTM(4->64) 17920, head 192->2*Tf
    assert count(Forecaster(robot_context=True)) == 45_200 + 17_920 + 1_024
    # history LSTM 18176 + forecast LSTM 17920 + human 8256 + robot 8640 + Q/K/V 12480 + head 2064
    assert count(Planner()) == 67_536
    assert count(Planner(horizon=12)) == 67_536 - 2_064 + 3_096


@pytest.mark.parametrize(
    "batch, humans, th, tf", [((4,), 1, 8, 8), ((2, 3), 5, 8, 8), ((), 7, 8, 12), ((3,), 0, 8, 12)]
)
def test_shapes_any_batch_and_number_of_humans(batch, humans, th, tf):
    td = scene(batch, humans, th, tf)
    out = Forecaster(history=th, horizon=tf, gaussian=True)(td.clone())
    assert out[HUMANS_FORECAST].shape == (*batch, humans, tf, 2)
    scale = out[HUMANS_FORECAST_SCALE]
    assert scale.shape == (*batch, humans, tf, 2)
    assert (scale > 0).all() and (scale.diff(dim=-2) >= 0).all()  # independent steps: std grows
    plan = Planner(history=th, horizon=tf)(td.clone())[ROBOT_PLAN]
    assert plan.shape == (*batch, tf, 2) and torch.isfinite(plan).all()


@settings(max_examples=10, deadline=None)
@given(extra=st.integers(1, 3), seed=st.integers(0, 10_000), where=st.integers(0, 3))
def test_padding_absent_humans_changes_nothing(forecaster, planner, extra, seed, where):
    td = scene((3,), 3, seed=seed)
    td[HUMANS_HISTORY_MASK][..., -1] = True
    padded = td.clone()
    g = torch.Generator().manual_seed(seed)
    pad = lambda x, fill: torch.cat([x[:, :where], fill, x[:, where:]], dim=1)  # noqa: E731
    history = torch.randn(3, extra, 8, 2, generator=g) * 5
    history[..., 0, :] = float("nan")  # garbage at unobserved entries must not leak
    padded[HUMANS_HISTORY] = pad(td[HUMANS_HISTORY], history)
    mask = torch.rand(3, extra, 8, generator=g) > 0.5
    mask[..., 0] = False
    mask[..., -1] = False  # absent: current step unobserved
    padded[HUMANS_HISTORY_MASK] = pad(td[HUMANS_HISTORY_MASK], mask)
    padded[HUMANS_FORECAST] = pad(td[HUMANS_FORECAST], torch.full((3, extra, 8, 2), float("nan")))

    real = [i for i in range(3 + extra) if not (where <= i < where + extra)]
    base, more = forecaster(td.clone()), forecaster(padded.clone())
    for key in (HUMANS_FORECAST, HUMANS_FORECAST_SCALE):
        torch.testing.assert_close(more[key][:, real], base[key], **TIGHT)
    assert torch.isfinite(more[HUMANS_FORECAST]).all()
    torch.testing.assert_close(planner(padded.clone())[ROBOT_PLAN], planner(td.clone())[ROBOT_PLAN], **TIGHT)


def test_humans_are_exchangeable(forecaster, planner):
    td = scene((2,), 5, seed=3)
    perm = torch.tensor([3, 0, 4, 2, 1])
    shuffled = td.clone()
    for key in (HUMANS_HISTORY, HUMANS_HISTORY_MASK, HUMANS_FORECAST):
        shuffled[key] = td[key][:, perm]
    expected = forecaster(td.clone())[HUMANS_FORECAST][:, perm]
    torch.testing.assert_close(forecaster(shuffled.clone())[HUMANS_FORECAST], expected, **TIGHT)
    torch.testing.assert_close(planner(shuffled.clone())[ROBOT_PLAN], planner(td.clone())[ROBOT_PLAN], **TIGHT)


def test_local_frame_translation_equivariance(forecaster, planner):
    td = scene((4,), 4, seed=5)
    td[HUMANS_HISTORY_MASK][..., -1] = True
    shift = torch.tensor([37.0, -12.5])
    moved = td.clone()
    for key in (ROBOT_HISTORY, ROBOT_GOAL, HUMANS_HISTORY, HUMANS_FORECAST):
        moved[key] = td[key] + shift
    base = forecaster(td.clone())
    out = forecaster(moved.clone())
    torch.testing.assert_close(out[HUMANS_FORECAST], base[HUMANS_FORECAST] + shift, **LOOSE)
    torch.testing.assert_close(out[HUMANS_FORECAST_SCALE], base[HUMANS_FORECAST_SCALE])
    torch.testing.assert_close(planner(moved.clone())[ROBOT_PLAN], planner(td.clone())[ROBOT_PLAN] + shift, **LOOSE)


def test_plan_depends_on_present_humans_forecasts_only(planner):
    td = scene((2,), 3, seed=7)
    td[HUMANS_HISTORY_MASK][:, :2, -1] = True
    td[HUMANS_HISTORY_MASK][:, 2, -1] = False
    forecast = td[HUMANS_FORECAST].clone().requires_grad_()
    td[HUMANS_FORECAST] = forecast
    planner(td)[ROBOT_PLAN].sum().backward()
    assert (forecast.grad[:, :2].abs().sum(dim=(-1, -2)) > 0).all()
    assert (forecast.grad[:, 2] == 0).all()


def test_robot_context_is_read_only_when_asked():
    torch.manual_seed(2)
    td = scene((3,), 4, seed=9)
    moved = td.clone()
    moved[ROBOT_HISTORY] = td[ROBOT_HISTORY] + torch.tensor([0.5, -0.3])
    blind, seeing = Forecaster(), Forecaster(robot_context=True)
    assert seeing.in_keys[-1] == ROBOT_HISTORY and ROBOT_HISTORY not in blind.in_keys
    torch.testing.assert_close(blind(moved.clone())[HUMANS_FORECAST], blind(td.clone())[HUMANS_FORECAST])
    change = (seeing(moved.clone())[HUMANS_FORECAST] - seeing(td.clone())[HUMANS_FORECAST]).abs()
    assert (change.amax(dim=(-1, -2)) > 1e-4).all()
    del td[ROBOT_HISTORY]
    with pytest.raises(ValueError, match=r"robot_context=True.*\('robot', 'history'\).*got None"):
        seeing.forecast(td[HUMANS_HISTORY], td[HUMANS_HISTORY_MASK])
    with pytest.raises(ValueError, match=r"must be \(3, 8, 2\), got \(3, 6, 2\)"):
        seeing.forecast(td[HUMANS_HISTORY], td[HUMANS_HISTORY_MASK], torch.zeros(3, 6, 2))


def test_custom_keys():
    td = TensorDict({"peds": {"past": torch.randn(2, 3, 8, 2), "seen": torch.ones(2, 3, 8, dtype=torch.bool)}}, [2])
    forecaster = Forecaster(history_key=("peds", "past"), mask_key=("peds", "seen"), out_key="pred")
    assert forecaster.in_keys == [("peds", "past"), ("peds", "seen")] and forecaster.out_keys == ["pred"]
    assert forecaster(td)["pred"].shape == (2, 3, 8, 2)


def test_bad_inputs_and_configs_are_rejected(forecaster, planner):
    td = scene((2,), 3, th=6)
    with pytest.raises(ValueError, match=r"\('humans', 'history'\).*history=8"):
        forecaster(td.clone())
    td = scene((2,), 3)
    td[HUMANS_HISTORY_MASK] = td[HUMANS_HISTORY_MASK].float()
    with pytest.raises(ValueError, match="history_mask.*bool"):
        forecaster(td.clone())
    td = scene((2,), 3, tf=12)
    with pytest.raises(ValueError, match=r"\('humans', 'forecast'\).*horizon=8"):
        planner(td)
    with pytest.raises(ValueError, match="horizon"):
        ForecasterConfig(horizon=0)
    with pytest.raises(ValueError, match="history"):
        PlannerConfig(history=1)
    with pytest.raises(TypeError):
        Forecaster(hiden=32)
