"""The four losses: values against hand-built references, where gradients go, keys, reductions,
input checks, and a game played with foreign TorchRL modules whose keys are renamed through
``set_keys`` (as the README's example does, which runs here as written)."""
from __future__ import annotations

import importlib
import inspect
import math
import pkgutil
import re

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from conftest import ROOT
from torch import nn
from torchrl.objectives import LossModule

import gtfp.keys
import gtfp.objectives
import gtfp.trainers
from gtfp.keys import (
    HUMANS_FORECAST,
    HUMANS_FORECAST_SCALE,
    HUMANS_FUTURE,
    HUMANS_FUTURE_MASK,
    HUMANS_HISTORY,
    HUMANS_HISTORY_MASK,
    ROBOT_FUTURE,
    ROBOT_FUTURE_MASK,
    ROBOT_GOAL,
    ROBOT_HISTORY,
    ROBOT_PLAN,
)
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.planner import Planner
from gtfp.objectives import (
    AdvForecasterLoss,
    MLEForecasterLoss,
    NominalPlannerLoss,
    SafePlannerLoss,
    chomp_cost,
    forecast_loss,
)


def crossing(batch=(8,), humans=4, th=8, tf=8, seed=0) -> TensorDict:
    """A robot walking along +x with humans crossing within ~1 m of it, so the costs are non-zero."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(-th + 1, tf + 1, dtype=torch.float32)
    robot = torch.stack([0.25 * t, torch.zeros_like(t)], -1).expand(*batch, -1, -1)
    robot = robot + 0.02 * torch.randn(*batch, th + tf, 2, generator=g)
    meet = robot[..., th - 1 :, :].unsqueeze(-3)[..., :1, :] + torch.randn(*batch, humans, 1, 2, generator=g) * 0.6
    vel = torch.randn(*batch, humans, 1, 2, generator=g) * 0.2
    humans_xy = meet + vel * t.view(-1, 1)
    history_mask = torch.rand(*batch, humans, th, generator=g) > 0.1
    history_mask[..., -1] = True
    future_mask = torch.rand(*batch, humans, tf, generator=g) > 0.2
    future = humans_xy[..., th:, :].clone()
    future[~future_mask] = float("nan")  # padding must never leak into a loss
    return TensorDict(
        {
            ROBOT_HISTORY: robot[..., :th, :],
            ROBOT_FUTURE: robot[..., th:, :],
            ROBOT_GOAL: robot[..., -1, :] + 2.0,
            HUMANS_HISTORY: humans_xy[..., :th, :],
            HUMANS_HISTORY_MASK: history_mask,
            HUMANS_FUTURE: future,
            HUMANS_FUTURE_MASK: future_mask,
        },
        batch_size=batch,
    )


@pytest.fixture
def nets():
    torch.manual_seed(0)
    return Forecaster(gaussian=True), Planner()


def grads(module):
    return [p.grad for p in module.parameters()]


def flat_grad(module):
    return torch.cat([(torch.zeros_like(p) if p.grad is None else p.grad).flatten() for p in module.parameters()])


def test_mle_mse_and_metrics_match_reference(nets):
    forecaster, _ = nets
    td = crossing()
    out = MLEForecasterLoss(forecaster)(td)
    with torch.no_grad():
        forecast = forecaster(td.clone())[HUMANS_FORECAST]
    m, y = td[HUMANS_FUTURE_MASK], td[HUMANS_FUTURE].nan_to_num()
    err = (forecast - y).pow(2)[m]
    torch.testing.assert_close(out["loss_forecaster"], err.mean())
    dist = (forecast - y).norm(dim=-1)
    torch.testing.assert_close(out["ade"], dist[m].mean())
    finals = [
        dist[b, h, m[b, h].nonzero().max()] for b in range(m.shape[0]) for h in range(m.shape[1]) if m[b, h].any()
    ]
    torch.testing.assert_close(out["fde"], torch.stack(finals).mean())
    assert not out["ade"].requires_grad and out["loss_forecaster"].requires_grad


def test_mle_nll_matches_torch_normal(nets):
    forecaster, _ = nets
    td = crossing()
    out = MLEForecasterLoss(forecaster, loss="nll")(td)
    with torch.no_grad():
        pred = forecaster(td.clone())
    m = td[HUMANS_FUTURE_MASK]
    normal = torch.distributions.Normal(pred[HUMANS_FORECAST], pred[HUMANS_FORECAST_SCALE])
    torch.testing.assert_close(out["loss_forecaster"], -normal.log_prob(td[HUMANS_FUTURE].nan_to_num())[m].mean())
    out["loss_forecaster"].backward()
    assert all(torch.isfinite(g).all() for g in grads(forecaster))
    with pytest.raises(KeyError, match="forecast_scale"):
        MLEForecasterLoss(Forecaster(), loss="nll")(td)


def test_mle_ade_loss_is_the_ade_and_trains_toward_the_spatial_median(nets):
    forecaster, _ = nets
    td = crossing()
    out = MLEForecasterLoss(forecaster, loss="ade")(td)
    torch.testing.assert_close(out["loss_forecaster"], out["ade"])
    out["loss_forecaster"].backward()
    assert all(torch.isfinite(g).all() for g in grads(forecaster) if g is not None)
    # One free point forecast against three futures at the origin and an outlier 10 m away:
    # MSE pulls it to the mean (2.5, 0), the ADE loss to the spatial median (the origin).
    future = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [10.0, 0.0]]).view(4, 1, 1, 2)
    for kind, expected in (("mse", [2.5, 0.0]), ("ade", [0.0, 0.0])):
        point = torch.tensor([4.0, 1.0], requires_grad=True)
        opt = torch.optim.Adam([point], lr=0.05)
        for _ in range(800):
            opt.zero_grad()
            forecast_loss(kind, point.expand(4, 1, 1, 2), future).backward()
            opt.step()
        torch.testing.assert_close(point.detach(), torch.tensor(expected), atol=0.05, rtol=0)


def test_nominal_planner_gets_detached_forecasts(nets):
    forecaster, planner = nets
    td = crossing()
    out = NominalPlannerLoss(planner, forecaster)(td)
    with torch.no_grad():
        plan = planner(forecaster(td.clone()))[ROBOT_PLAN]
    torch.testing.assert_close(out["loss_planner"], F.mse_loss(plan, td[ROBOT_FUTURE]))
    torch.testing.assert_close(out["fde"], (plan - td[ROBOT_FUTURE])[:, -1].norm(dim=-1).mean())
    out["loss_planner"].backward()
    assert all(g is None for g in grads(forecaster)) and all(g is not None for g in grads(planner))
    # forecasts already in the data: detached as well
    forecast = (td[HUMANS_HISTORY][..., -1:, :] + torch.zeros(8, 4, 8, 2)).requires_grad_()
    td[HUMANS_FORECAST] = forecast
    loss = NominalPlannerLoss(planner)
    assert HUMANS_FORECAST in loss.in_keys
    loss(td)["loss_planner"].backward()
    assert forecast.grad is None


def _manual_game_terms(forecaster, planner, td, detach_plan=False):
    td = forecaster(td.clone())
    forecast = td[HUMANS_FORECAST]
    if detach_plan:
        td[HUMANS_FORECAST] = forecast.detach()
    plan = planner(td)[ROBOT_PLAN]
    m = td[HUMANS_FUTURE_MASK]
    cost_demo = chomp_cost(td[ROBOT_FUTURE], forecast, mask=m).mean()
    cost_plan = chomp_cost(plan, forecast, mask=m).mean()
    mse = (forecast - td[HUMANS_FUTURE].nan_to_num()).pow(2)[m].mean()
    return forecast, plan, cost_demo, cost_plan, mse


def test_adv_forecaster_value_and_objective_sign(nets):
    forecaster, planner = nets
    td = crossing()
    paper = AdvForecasterLoss(forecaster, planner, cost_coeff=0.3, mle_coeff=2.0)(td)
    released = AdvForecasterLoss(forecaster, planner, cost_coeff=0.3, mle_coeff=2.0, objective="released")(td)
    with torch.no_grad():
        _, _, cost_demo, cost_plan, mse = _manual_game_terms(forecaster, planner, td)
    assert cost_demo > 0 and cost_plan > 0  # the scene really exercises the cost
    torch.testing.assert_close(paper["loss_forecaster"], 2.0 * mse + 0.3 * (cost_demo - cost_plan))
    torch.testing.assert_close(released["loss_forecaster"], 2.0 * mse - 0.3 * (cost_demo - cost_plan))
    nll = AdvForecasterLoss(forecaster, planner, cost_coeff=0.3, mle_coeff=2.0, mle_loss="nll")(td)
    reference = MLEForecasterLoss(forecaster, loss="nll")(td)["loss_forecaster"]
    torch.testing.assert_close(nll["loss_forecaster"], 2.0 * reference + 0.3 * (cost_demo - cost_plan))
    expected = {"cost_demo": cost_demo, "cost_plan": cost_plan, "regret": cost_plan - cost_demo, "mse": mse}
    for key, value in expected.items():
        torch.testing.assert_close(paper[key], value)
        assert not paper[key].requires_grad


def test_adv_forecaster_gradient_flows_through_planner_but_not_into_it(nets):
    forecaster, planner = nets
    td = crossing()
    AdvForecasterLoss(forecaster, planner, cost_coeff=1.0)(td)["loss_forecaster"].backward()
    assert all(g is None for g in grads(planner))
    through = flat_grad(forecaster)
    assert through.abs().sum() > 0
    forecaster.zero_grad(set_to_none=True)
    AdvForecasterLoss(forecaster, planner, cost_coeff=1.0, through_planner=False)(td)["loss_forecaster"].backward()
    as_data = flat_grad(forecaster)
    assert all(g is None for g in grads(planner))
    # the planner's response to the forecast contributes a sizeable part of the gradient ...
    assert (through - as_data).norm() > 1e-2 * through.norm()
    # ... and without it the gradient is exactly the one of the plan treated as data
    forecaster.zero_grad(set_to_none=True)
    _, _, cost_demo, cost_plan, mse = _manual_game_terms(forecaster, planner, td, detach_plan=True)
    (mse + (cost_demo - cost_plan)).backward()
    torch.testing.assert_close(as_data, flat_grad(forecaster))


def test_safe_planner_value_and_gradients(nets):
    forecaster, planner = nets
    td = crossing()
    out = SafePlannerLoss(planner, forecaster, cost_coeff=0.5, mle_coeff=1.5)(td)
    with torch.no_grad():
        _, plan, cost_demo, cost_plan, _ = _manual_game_terms(forecaster, planner, td)
    mse = F.mse_loss(plan, td[ROBOT_FUTURE])
    torch.testing.assert_close(out["loss_planner"], 1.5 * mse + 0.5 * (cost_plan - cost_demo))
    torch.testing.assert_close(out["cost_plan"], cost_plan)
    out["loss_planner"].backward()
    assert all(g is None for g in grads(forecaster)) and all(g is not None for g in grads(planner))
    # the same loss fed the forecasts already in the input (forecaster=None)
    with torch.no_grad():
        td_f = forecaster(td.clone())
    td_f[HUMANS_FORECAST].requires_grad_()
    no_fc = SafePlannerLoss(planner, cost_coeff=0.5, mle_coeff=1.5)
    out2 = no_fc(td_f)
    torch.testing.assert_close(out2["loss_planner"], out["loss_planner"])
    out2["loss_planner"].backward()
    assert td_f[HUMANS_FORECAST].grad is None


def test_in_keys_set_keys_and_select_out_keys(nets):
    forecaster, planner = nets
    adv = AdvForecasterLoss(forecaster, planner)
    expected = {ROBOT_HISTORY, ROBOT_GOAL, ROBOT_FUTURE, HUMANS_HISTORY, HUMANS_HISTORY_MASK, HUMANS_FUTURE}
    assert set(adv.in_keys) == expected  # the forecast / plan are produced inside, the masks are optional
    assert set(SafePlannerLoss(planner, forecaster).in_keys) == expected - {HUMANS_FUTURE}
    assert set(SafePlannerLoss(planner).in_keys) == expected - {HUMANS_FUTURE} | {HUMANS_FORECAST}
    adv.set_keys(robot_future=("robot", "demo"))
    assert ("robot", "demo") in adv.in_keys and ROBOT_FUTURE not in adv.in_keys
    td = crossing()
    td["robot", "demo"] = td.pop(ROBOT_FUTURE)
    adv.select_out_keys("loss_forecaster", "regret")
    out = adv(td)
    assert set(out.keys()) == {"loss_forecaster", "regret"}
    with pytest.raises(ValueError, match="not an accepted"):
        adv.set_keys(demo="x")
    with pytest.raises(KeyError, match=r"missing \[\('robot', 'demo'\)\]"):
        adv(crossing())
    safe = SafePlannerLoss(planner, forecaster)
    safe.set_keys(plan="elsewhere")
    with pytest.raises(KeyError, match="set_keys\\(plan=...\\)"):
        safe(crossing())


def test_any_batch_shape_gives_the_pooled_loss(nets):
    forecaster, planner = nets
    td = crossing(batch=(6,))
    td23 = td.reshape(2, 3)
    for loss in (
        MLEForecasterLoss(forecaster),
        NominalPlannerLoss(planner, forecaster),
        AdvForecasterLoss(forecaster, planner),
        SafePlannerLoss(planner, forecaster),
    ):
        flat, nested = loss(td), loss(td23)
        for key in flat.keys():
            torch.testing.assert_close(nested[key], flat[key])
    single = AdvForecasterLoss(forecaster, planner)(td[0])
    assert single["loss_forecaster"].shape == ()


def test_coefficients_are_schedulable_buffers(nets):
    forecaster, planner = nets
    loss = SafePlannerLoss(planner, forecaster, cost_coeff=0.1)
    td = crossing()
    before = loss(td)
    loss.cost_coeff = 0.7
    loss.mle_coeff = 0.0
    assert isinstance(loss.cost_coeff, torch.Tensor) and loss.cost_coeff.item() == pytest.approx(0.7)
    assert loss.state_dict()["cost_coeff"].item() == pytest.approx(0.7)
    after = loss(td)
    torch.testing.assert_close(after["loss_planner"], 0.7 * (before["cost_plan"] - before["cost_demo"]))


def test_invalid_configurations_are_rejected(nets):
    forecaster, planner = nets
    with pytest.raises(ValueError, match="objective"):
        AdvForecasterLoss(forecaster, planner, objective="minimax")
    with pytest.raises(ValueError, match="mle_loss"):
        AdvForecasterLoss(forecaster, planner, mle_loss="l1")
    with pytest.raises(ValueError, match="cost_coeff"):
        SafePlannerLoss(planner, forecaster, cost_coeff=-0.1)
    with pytest.raises(ValueError, match="epsilon"):
        SafePlannerLoss(planner, forecaster, epsilon=0.0)
    with pytest.raises(ValueError, match="loss must be"):
        MLEForecasterLoss(forecaster, loss="l2")
    with pytest.raises(TypeError, match="planner must be a TensorDictModule"):
        SafePlannerLoss(nn.Linear(2, 2))
    for bad in ({"radius_sum": math.nan}, {"epsilon": math.nan}, {"epsilon": math.inf}, {"cost_coeff": math.inf}):
        with pytest.raises(ValueError, match=f"{next(iter(bad))} must be finite"):
            AdvForecasterLoss(forecaster, planner, **bad)
    with pytest.raises(ValueError, match="reduction must be one of"):
        NominalPlannerLoss(planner, reduction="max")


def _every_loss(forecaster, planner, **kwargs):
    return [MLEForecasterLoss(forecaster, **kwargs), MLEForecasterLoss(forecaster, loss="nll", **kwargs),
            NominalPlannerLoss(planner, forecaster, **kwargs), AdvForecasterLoss(forecaster, planner, **kwargs),
            AdvForecasterLoss(forecaster, planner, mle_loss="ade", **kwargs), SafePlannerLoss(planner, forecaster, **kwargs)]


def _loss_key(loss):
    return next(k for k in loss.out_keys if k.startswith("loss_"))


def test_reduction_none_gives_each_window_alone_and_sum_their_sum(nets):
    forecaster, planner = nets
    td = crossing(batch=(6,))
    for mean, none, total in zip(_every_loss(forecaster, planner), _every_loss(forecaster, planner, reduction="none"),
                                 _every_loss(forecaster, planner, reduction="sum")):
        per_window, summed = none(td.reshape(2, 3)), total(td)
        for key in mean.out_keys:
            alone = torch.stack([mean(td[i : i + 1])[key] for i in range(6)])
            assert per_window[key].shape == (2, 3)
            torch.testing.assert_close(per_window[key].reshape(6), alone)
            torch.testing.assert_close(summed[key], alone.sum())
        assert per_window[_loss_key(none)].requires_grad
    # "mean" pools the likelihood over valid entries, so windows with more valid steps weigh more;
    # without masks it is the mean of the per-window values.
    td[HUMANS_FUTURE] = td[HUMANS_FUTURE].nan_to_num()
    bare = td.exclude(HUMANS_FUTURE_MASK)
    adv, adv_none = AdvForecasterLoss(forecaster, planner), AdvForecasterLoss(forecaster, planner, reduction="none")
    torch.testing.assert_close(adv(bare)["mse"], adv_none(bare)["mse"].mean())
    assert not torch.allclose(adv(td)["mse"], adv_none(td)["mse"].mean())


def test_absent_masks_mean_every_step_exists(nets):
    forecaster, planner = nets
    td = crossing()
    td[HUMANS_FUTURE] = td[HUMANS_FUTURE].nan_to_num()
    full = td.clone()
    full[HUMANS_FUTURE_MASK] = torch.ones_like(td[HUMANS_FUTURE_MASK])
    bare = td.exclude(HUMANS_FUTURE_MASK)
    for loss in _every_loss(forecaster, planner):
        assert HUMANS_FUTURE_MASK not in loss.in_keys
        torch.testing.assert_close(loss(bare), loss(full))
    adv = AdvForecasterLoss(forecaster, planner)
    assert not torch.allclose(adv(td)["cost_plan"], adv(full)["cost_plan"])  # ... and a present mask counts


def test_robot_future_mask_is_read_only_once_its_key_is_set(nets):
    forecaster, planner = nets
    td = crossing()
    robot_mask = torch.ones(8, 8, dtype=torch.bool)
    robot_mask[:3, 5:] = False  # three windows whose episode ends after 5 steps
    td[ROBOT_FUTURE_MASK] = robot_mask
    padded = td.clone()
    padded[ROBOT_FUTURE] = torch.where(robot_mask.unsqueeze(-1), td[ROBOT_FUTURE], torch.nan)
    with torch.no_grad():
        out = planner(forecaster(td.clone()))
    plan, forecast, demo = out[ROBOT_PLAN], out[HUMANS_FORECAST], td[ROBOT_FUTURE]
    steps = td[HUMANS_FUTURE_MASK] & robot_mask.unsqueeze(-2)
    for loss in (NominalPlannerLoss(planner, forecaster), SafePlannerLoss(planner, forecaster)):
        default = loss(td)
        torch.testing.assert_close(default, loss(td.exclude(ROBOT_FUTURE_MASK)))  # not read by default
        with pytest.raises(ValueError, match=r"\('robot', 'future'\) has non-finite values"):
            loss(padded)
        loss.set_keys(robot_future_mask=ROBOT_FUTURE_MASK)
        masked = loss(padded)
        mse = masked["loss_planner"] if isinstance(loss, NominalPlannerLoss) else masked["mse"]
        torch.testing.assert_close(mse, (plan - demo).pow(2)[robot_mask].mean())
        torch.testing.assert_close(masked["ade"], (plan - demo).norm(dim=-1)[robot_mask].mean())
        if isinstance(loss, SafePlannerLoss):  # a step is scored where both the human and the robot step exist
            torch.testing.assert_close(masked["cost_demo"], chomp_cost(demo, forecast, mask=steps).mean())
            torch.testing.assert_close(masked["cost_plan"], chomp_cost(plan, forecast, mask=steps).mean())
        masked["loss_planner"].backward()
        assert all(torch.isfinite(g).all() for g in grads(planner))
        with pytest.raises(KeyError, match=r"robot_future_mask was set to \('robot', 'future_mask'\) \(set_keys\), "
                                           r"but the input has no such key"):
            loss(td.exclude(ROBOT_FUTURE_MASK))  # set, so the caller said the data holds it
        planner.zero_grad(set_to_none=True)
    adv = AdvForecasterLoss(forecaster, planner)  # the adversary's costs: the same steps as the planner's
    with pytest.raises(ValueError, match=r"\('robot', 'future'\) has non-finite values"):
        adv(padded)
    adv.set_keys(robot_future_mask=ROBOT_FUTURE_MASK)
    torch.testing.assert_close(adv(padded)["cost_demo"], chomp_cost(demo, forecast, mask=steps).mean())
    torch.testing.assert_close(adv(padded)["cost_plan"], chomp_cost(plan, forecast, mask=steps).mean())


def test_a_mask_key_set_but_absent_is_an_error_naming_it(nets):
    """A mistyped mask key would score every padded step (an MSE of 5e5 instead of 1e-4): it is refused."""
    forecaster, planner = nets
    td = crossing()
    for loss in _every_loss(forecaster, planner):
        if not hasattr(loss.tensor_keys, "human_future_mask"):  # the Nom-Planner scores no forecast
            continue
        loss.set_keys(human_future_mask="typo")
        with pytest.raises(KeyError, match=r"human_future_mask was set to 'typo' \(set_keys\).*only the default mask "
                                           r"key \('humans', 'future_mask'\) may be absent"):
            loss(td)
        loss.set_keys(human_future_mask=HUMANS_FUTURE_MASK)
        loss(td.exclude(HUMANS_FUTURE_MASK).apply(torch.nan_to_num))  # the default key may be absent


def _fixed_planner(horizon):
    """A parameter-free planner reading the forecasts but standing still for ``horizon`` steps whatever they are."""
    return TensorDictModule(lambda h, f: h[..., -1:, :].expand(*h.shape[:-2], horizon, 2).clone(),
                            in_keys=[ROBOT_HISTORY, HUMANS_FORECAST], out_keys=[ROBOT_PLAN])


def test_shape_errors_name_the_key_and_what_it_should_match(nets):
    forecaster, planner = nets
    td = crossing()  # batch 8, 4 humans, Tf = 8

    def broken(key, value):
        bad = td.clone()
        bad.set(key, value)
        return bad

    plan_shape = r"expected \[8, 8, 2\] \(the plan's \[\*B, Tf, 2\]\)"
    cases = [
        (AdvForecasterLoss(forecaster, planner), broken(ROBOT_FUTURE, torch.zeros(8, 7, 2)),
         r"AdvForecasterLoss: \('robot', 'future'\) has shape \[8, 7, 2\], " + plan_shape),
        (SafePlannerLoss(planner, forecaster), broken(ROBOT_FUTURE, torch.zeros(8, 7, 2)),
         r"\('robot', 'future'\) has shape \[8, 7, 2\], " + plan_shape),
        (NominalPlannerLoss(planner, forecaster), broken(ROBOT_FUTURE, torch.zeros(8, 8, 3)),
         r"\('robot', 'future'\) has shape \[8, 8, 3\], " + plan_shape),
        (MLEForecasterLoss(forecaster), broken(HUMANS_FUTURE, torch.zeros(8, 4, 7, 2)),
         r"\('humans', 'future'\) has shape \[8, 4, 7, 2\], expected \[8, 4, 8, 2\]"),
        (AdvForecasterLoss(forecaster, planner), broken(HUMANS_FUTURE_MASK, torch.ones(8, 4, 7, dtype=torch.bool)),
         r"\('humans', 'future_mask'\) has shape \[8, 4, 7\], expected \[8, 4, 8\]"),
        (SafePlannerLoss(planner, forecaster), broken(HUMANS_FUTURE_MASK, torch.ones(8, 4, 8)),
         r"\('humans', 'future_mask'\) has dtype torch.float32, expected torch.bool"),
        (AdvForecasterLoss(forecaster, _fixed_planner(7)), td,
         r"\('robot', 'plan'\) has shape \[8, 7, 2\], expected \[8, 8, 2\] \(the forecast's"),
        (SafePlannerLoss(_fixed_planner(8)), broken(HUMANS_FORECAST, torch.zeros(8, 8, 2)),  # the human axis forgotten
         r"\('humans', 'forecast'\) has shape \[8, 8, 2\], expected \[8, H, 8, 2\]"),
    ]
    for loss, data, message in cases:
        with pytest.raises(ValueError, match=message):
            loss(data)


def test_a_future_of_no_step_raises_naming_the_key(nets):
    forecaster, planner = nets
    empty = crossing(tf=0)  # ('robot', 'future') [8, 0, 2], ('humans', 'future') [8, 4, 0, 2]
    with_forecast = empty.clone()
    with_forecast[HUMANS_FORECAST] = torch.zeros(8, 4, 0, 2)
    horizon = r"has shape \[8, (4, )?0, 2\]: the future horizon Tf must be >= 1"
    cases = [(loss, empty, type(loss).__name__ + (r": \('humans', 'future'\) " if isinstance(
        loss, (MLEForecasterLoss, AdvForecasterLoss)) else r": \('robot', 'future'\) ") + horizon)
             for loss in _every_loss(forecaster, planner)]
    cases += [(NominalPlannerLoss(_fixed_planner(0)), with_forecast, r"\('robot', 'future'\) " + horizon),
              (SafePlannerLoss(_fixed_planner(0)), with_forecast, r"\('robot', 'future'\) " + horizon)]
    planned = crossing()
    planned[HUMANS_FORECAST] = torch.zeros(8, 4, 8, 2)
    cases.append((NominalPlannerLoss(_fixed_planner(0)), planned, r"\('robot', 'plan'\) " + horizon))
    for loss, data, message in cases:
        with pytest.raises(ValueError, match=message):
            loss(data)
    with pytest.raises(ValueError, match=r"fde: trajectories of shape \(8, 0, 2\) have no final step"):
        gtfp.objectives.fde(torch.zeros(8, 0, 2), empty[ROBOT_FUTURE])


def test_non_finite_inputs_raise_naming_the_key(nets):
    forecaster, planner = nets
    td = crossing()  # NaN in the masked human futures is fine
    assert all(torch.isfinite(v) for v in SafePlannerLoss(planner, forecaster)(td).values())
    bad_goal = td.clone()
    bad_goal[ROBOT_GOAL][0, 0] = torch.nan
    with pytest.raises(ValueError, match=r"SafePlannerLoss: \('robot', 'plan'\) has non-finite values"):
        SafePlannerLoss(planner, forecaster)(bad_goal)
    bad_demo = td.clone()
    bad_demo[ROBOT_FUTURE][1, 2, 0] = torch.inf
    with pytest.raises(ValueError, match=r"AdvForecasterLoss: \('robot', 'future'\) has non-finite values"):
        AdvForecasterLoss(forecaster, planner)(bad_demo)
    bad_future = td.clone()
    bad_future[HUMANS_FUTURE] = td[HUMANS_FUTURE].nan_to_num()
    bad_future[HUMANS_FUTURE][td[HUMANS_FUTURE_MASK]] = torch.nan  # NaN where the mask keeps it
    with pytest.raises(ValueError, match=r"\('humans', 'future'\) has non-finite values at steps its mask keeps"):
        MLEForecasterLoss(forecaster)(bad_future)
    with_forecast = td.clone()
    with_forecast[HUMANS_FORECAST] = torch.full((8, 4, 8, 2), torch.nan)
    with pytest.raises(ValueError, match=r"\('humans', 'forecast'\) has non-finite values at steps its mask keeps"):
        SafePlannerLoss(_fixed_planner(8))(with_forecast)


def test_empty_batch_gives_zero_not_nan(nets):
    forecaster, planner = nets
    empty = crossing()[:0]
    for loss, none in zip(_every_loss(forecaster, planner), _every_loss(forecaster, planner, reduction="none")):
        out = loss(empty)
        assert {k: v.item() for k, v in out.items()} == dict.fromkeys(loss.out_keys, 0.0)
        out[_loss_key(loss)].backward()
        assert all(v.shape == (0,) for v in none(empty).values())


def test_every_loss_module_is_exported_and_every_module_declares_all():
    packages = (gtfp.objectives, gtfp.trainers)
    modules = [importlib.import_module(f"{pkg.__name__}.{m.name}") for pkg in packages for m in pkgutil.iter_modules(pkg.__path__)]
    for module in [*modules, gtfp.keys]:
        assert all(hasattr(module, name) for name in module.__all__), module.__name__
    losses = {name for module in modules for name, obj in vars(module).items()
              if inspect.isclass(obj) and issubclass(obj, LossModule) and obj.__module__ == module.__name__
              and not module.__name__.rsplit(".", 1)[1].startswith("_") and not name.startswith("_")}
    assert losses == {"MLEForecasterLoss", "NominalPlannerLoss", "AdvForecasterLoss", "SafePlannerLoss",
                      "ValueRegressionLoss"}
    assert losses <= set(gtfp.objectives.__all__)


# -- a game played with foreign modules -----------------------------------------------------------
H, TH, TF = 3, 4, 6


class _EgoPlanner(nn.Module):
    """Plain MLP: ego past + flattened pedestrian forecasts -> ego future displacements."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(TH * 2 + H * TF * 2, 64), nn.Tanh(), nn.Linear(64, TF * 2))

    def forward(self, ego_past, forecast):
        rel = forecast - ego_past[..., None, -1:, :]
        steps = self.net(torch.cat([(ego_past - ego_past[..., -1:, :]).flatten(-2), rel.flatten(-3)], -1))
        return ego_past[..., -1:, :] + steps.unflatten(-1, (TF, 2)).cumsum(-2)


def _foreign_data(n=64, seed=0):
    """Ego walks along +x; pedestrians walk parallel to it at lateral offsets 0.5-1.1 m."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(-TH + 1, TF + 1, dtype=torch.float32)
    ego = torch.stack([0.3 * t, torch.zeros_like(t)], -1).expand(n, -1, -1)
    side = torch.where(torch.rand(n, H, 1, generator=g) > 0.5, 1.0, -1.0)
    offset = torch.cat([torch.zeros(n, H, 1), side * (0.5 + 0.6 * torch.rand(n, H, 1, generator=g))], -1)
    peds = ego.unsqueeze(1) + offset.unsqueeze(-2) + 0.3 * torch.rand(n, H, 1, 2, generator=g)
    return TensorDict(
        {
            ("ego", "past"): ego[:, :TH],
            ("ego", "expert"): ego[:, TH:],
            ("peds", "past"): peds[..., :TH, :],
            ("peds", "next"): peds[..., TH:, :],
            ("peds", "next_valid"): torch.ones(n, H, TF, dtype=torch.bool),
        },
        batch_size=[n],
    )


def _steps(loss, optimizer, td, n):
    for _ in range(n):
        optimizer.zero_grad()
        loss(td)[next(k for k in loss.out_keys if k.startswith("loss_"))].backward()
        optimizer.step()


def _foreign_game(objective):
    torch.manual_seed(0)
    forecaster = TensorDictModule(
        nn.Sequential(
            nn.Flatten(-2), nn.Linear(TH * 2, 64), nn.Tanh(), nn.Linear(64, TF * 2), nn.Unflatten(-1, (TF, 2))
        ),
        in_keys=[("peds", "past")],
        out_keys=["pred"],
    )
    planner = TensorDictModule(_EgoPlanner(), in_keys=[("ego", "past"), "pred"], out_keys=[("ego", "route")])
    keys = dict(forecast="pred", human_future=("peds", "next"), human_future_mask=("peds", "next_valid"))
    plan_keys = dict(plan=("ego", "route"), robot_future=("ego", "expert"))
    mle = MLEForecasterLoss(forecaster)
    mle.set_keys(**keys)
    nominal = NominalPlannerLoss(planner, forecaster)
    nominal.set_keys(forecast="pred", **plan_keys)
    adv = AdvForecasterLoss(forecaster, planner, cost_coeff=1.0, mle_coeff=0.1, objective=objective)
    adv.set_keys(**keys, **plan_keys)
    safe = SafePlannerLoss(planner, forecaster, cost_coeff=1.0, mle_coeff=0.1)
    safe.set_keys(forecast="pred", human_future_mask=("peds", "next_valid"), **plan_keys)
    f_opt = torch.optim.Adam(list(adv.forecaster_params.flatten_keys().values()), lr=3e-3)
    p_opt = torch.optim.Adam(list(safe.planner_params.flatten_keys().values()), lr=3e-3)
    td = _foreign_data()
    _steps(mle, f_opt, td, 100)  # Algorithm 1: start from the MLE forecaster and the nominal planner
    _steps(nominal, p_opt, td, 100)
    return td, adv, safe, f_opt, p_opt


@pytest.mark.parametrize("objective", ["paper", "released"])
def test_game_with_foreign_modules_moves_each_player_the_intended_way(objective):
    td, adv, safe, f_opt, p_opt = _foreign_game(objective)
    with torch.no_grad():
        start = adv(td)
    assert start["cost_demo"] > 0 and start["cost_plan"] > 0 and start["mse"] < 0.05
    _steps(adv, f_opt, td, 15)
    with torch.no_grad():
        moved = adv(td)
    if objective == "paper":  # the adversary makes the planner look worse than the demonstrator
        assert moved["regret"] > start["regret"] + 0.05
    else:
        assert moved["regret"] < start["regret"] - 0.05
    with torch.no_grad():
        before = safe(td)
    _steps(safe, p_opt, td, 15)
    with torch.no_grad():
        after = safe(td)
    assert after["cost_plan"] < 0.8 * before["cost_plan"]
    torch.testing.assert_close(after["cost_demo"], before["cost_demo"])  # forecasts untouched by the planner


def _readme_loss_example() -> str:
    text = (ROOT / "README.md").read_text()
    match = re.search(r"### Using the losses in another TorchRL project\s*```python\n(.*?)```", text, re.S)
    assert match, "README.md has no python block under 'Using the losses in another TorchRL project'"
    return match.group(1)


def test_readme_loss_example_runs_as_written():
    """The README's snippet, exec'd on a user's own modules and data with the user's key names."""
    torch.manual_seed(0)
    my_forecaster = TensorDictModule(
        nn.Sequential(nn.Flatten(-2), nn.Linear(TH * 2, TF * 2), nn.Unflatten(-1, (TF, 2))),
        in_keys=[("agents", "past")], out_keys=[("agents", "pred")])
    my_planner = TensorDictModule(_EgoPlanner(), in_keys=[("ego", "past"), ("agents", "pred")], out_keys=["my_plan"])
    data = _foreign_data()
    valid = torch.rand(data.shape[0], H, TF, generator=torch.Generator().manual_seed(1)) > 0.3
    batch = TensorDict({
        ("ego", "past"): data["ego", "past"], ("ego", "expert"): data["ego", "expert"],
        ("agents", "past"): data["peds", "past"],
        ("agents", "future"): torch.where(valid.unsqueeze(-1), data["peds", "next"], torch.nan),  # padding
        ("agents", "valid"): valid,
    }, batch_size=data.shape)
    namespace = {"my_forecaster": my_forecaster, "my_planner": my_planner, "batch": batch}
    exec(compile(_readme_loss_example(), "README.md", "exec"), namespace)

    with torch.no_grad():
        pred = my_forecaster(batch.clone())["agents", "pred"]
        plan = my_planner(my_forecaster(batch.clone()))["my_plan"]
    expert = batch["ego", "expert"]

    def cost(x):
        return chomp_cost(x, pred, mask=valid).mean()

    adv_out, safe_out = namespace["adv_out"], namespace["safe_out"]
    assert cost(expert) > 0  # the scene exercises the cost
    torch.testing.assert_close(adv_out["cost_demo"], cost(expert))
    torch.testing.assert_close(adv_out["mse"], (pred - data["peds", "next"]).pow(2)[valid].mean())
    torch.testing.assert_close(safe_out["loss_planner"], F.mse_loss(plan, expert) + 0.1 * (cost(plan) - cost(expert)))


def test_the_losses_compile_into_one_graph_and_still_check_their_inputs():
    """``torch.compile(loss, fullgraph=True)`` on foreign modules: the input checks compile (no graph break),
    values and gradients are the eager ones, and a non-finite target still stops the compiled loss. The
    Adv-Forecaster's loss runs every check the others do (forecasts, both futures, masks, the cost). The
    ``aot_eager`` backend traces the same single graph as inductor, without the minute of C++ codegen."""
    torch.manual_seed(0)
    forecaster = TensorDictModule(nn.Sequential(nn.Flatten(-2), nn.Linear(TH * 2, TF * 2), nn.Unflatten(-1, (TF, 2))),
                                  in_keys=[("peds", "past")], out_keys=["pred"])
    planner = TensorDictModule(_EgoPlanner(), in_keys=[("ego", "past"), "pred"], out_keys=[("ego", "route")])
    loss = AdvForecasterLoss(forecaster, planner, cost_coeff=1.0)
    loss.set_keys(forecast="pred", plan=("ego", "route"), robot_future=("ego", "expert"), human_future=("peds", "next"),
                  human_future_mask=("peds", "next_valid"))
    td = _foreign_data()
    compiled = torch.compile(loss, fullgraph=True, backend="aot_eager")  # dynamo's whole trace, without codegen
    got, want = compiled(td), loss(td)
    for name in loss.out_keys:
        torch.testing.assert_close(got[name], want[name])
    params = list(loss.forecaster_params.flatten_keys().values())
    torch.testing.assert_close(torch.autograd.grad(got["loss_forecaster"], params),
                               torch.autograd.grad(want["loss_forecaster"], params))
    bad = td.clone()
    bad["ego", "expert"][0, 0, 0] = float("nan")
    with pytest.raises(RuntimeError, match=r"\('ego', 'expert'\) has non-finite values"):
        compiled(bad)
