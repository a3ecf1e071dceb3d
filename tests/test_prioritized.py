"""Prioritized replay without TorchRL's C++ extension (it does not load against torch 2.13.0+cpu)."""
from __future__ import annotations

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer

from gtfp.data.prioritized import TensorPrioritizedSampler
from gtfp.objectives import MLEForecasterLoss
from test_losses import TF, TH, _foreign_data


def _buffer(n: int, alpha: float, beta: float, seed: int = 0, batch: int = 16) -> ReplayBuffer:
    sampler = TensorPrioritizedSampler(n, alpha=alpha, beta=beta, generator=torch.Generator().manual_seed(seed))
    return ReplayBuffer(storage=LazyTensorStorage(n), sampler=sampler, batch_size=batch)


def test_draws_follow_the_priorities_and_weights_correct_for_them():
    rb = _buffer(5, alpha=0.7, beta=0.4, batch=40_000)  # four entries, then a fifth
    rb.extend(TensorDict({"i": torch.arange(4)}, batch_size=[4]))
    priority = torch.tensor([1.0, 2.0, 4.0, 8.0])
    rb.update_priority(torch.arange(4), priority)
    batch, info = rb.sample(return_info=True)
    assert torch.equal(batch["i"], info["index"])
    p = (priority.double() + 1e-8) ** 0.7
    counts = torch.bincount(info["index"], minlength=4).double()
    assert stats.chisquare(counts.numpy(), (p / p.sum() * counts.sum()).numpy()).pvalue > 1e-3
    torch.testing.assert_close(info["priority_weight"], ((p / p.min()) ** -0.4)[info["index"]].float())
    rb.extend(TensorDict({"i": torch.tensor([9])}, batch_size=[1]))  # ... a new entry gets the largest priority
    assert rb.sampler.state_dict()["priority"][4] == pytest.approx((8.0 + 1e-8) ** 0.7)
    with pytest.raises(ValueError, match="priorities must be finite and >= 0"):
        rb.update_priority(torch.tensor([0]), torch.tensor([float("nan")]))


def test_a_loss_with_reduction_none_trains_on_weighted_windows_and_reprioritizes_them(tmp_path):
    torch.manual_seed(0)
    forecaster = TensorDictModule(nn.Sequential(nn.Flatten(-2), nn.Linear(TH * 2, TF * 2), nn.Unflatten(-1, (TF, 2))),
                                  in_keys=[("peds", "past")], out_keys=["pred"])
    loss = MLEForecasterLoss(forecaster, reduction="none")
    loss.set_keys(forecast="pred", human_future=("peds", "next"), human_future_mask=("peds", "next_valid"))
    data = _foreign_data(n=128)
    rb = _buffer(128, alpha=0.6, beta=0.5)
    rb.extend(data)
    optimizer = torch.optim.Adam(forecaster.parameters(), lr=1e-2)
    with torch.no_grad():
        before = loss(data)["loss_forecaster"].mean()
    for _ in range(150):
        batch, info = rb.sample(return_info=True)
        per_window = loss(batch)["loss_forecaster"]  # [16]
        optimizer.zero_grad()
        (info["priority_weight"] * per_window).mean().backward()
        optimizer.step()
        rb.update_priority(info["index"], per_window.detach())
    with torch.no_grad():
        after = loss(data)["loss_forecaster"]
    assert after.mean() < 0.2 * before
    state = rb.sampler.state_dict()
    assert torch.equal(state["priority"][info["index"]], (per_window.detach().double() + 1e-8) ** 0.6)

    rb.dumps(tmp_path / "rb")
    again = _buffer(128, alpha=0.6, beta=0.5)
    again.loads(tmp_path / "rb")
    assert torch.equal(again.sampler.state_dict()["priority"], state["priority"]) and len(again) == 128


def test_it_gives_torchrls_weights_where_torchrls_extension_loads():
    from torchrl.data import PrioritizedReplayBuffer

    try:
        reference = PrioritizedReplayBuffer(alpha=0.7, beta=0.4, storage=LazyTensorStorage(8), batch_size=64)
    except RuntimeError as err:  # torch 2.13.0+cpu: "SumSegmentTreeFp32 is not available"
        pytest.skip(f"TorchRL's C++ extension does not load here ({err})")
    ours = _buffer(8, alpha=0.7, beta=0.4, batch=64)
    data = TensorDict({"i": torch.arange(8)}, batch_size=[8])
    priority = torch.linspace(0.5, 4.0, 8)
    for rb in (reference, ours):
        rb.extend(data)
        rb.update_priority(torch.arange(8), priority)
    _, info = reference.sample(return_info=True)
    p = ours.sampler.state_dict()["priority"]
    torch.testing.assert_close(info["priority_weight"].float(), ((p / p.min()) ** -0.4)[info["index"]].float(),
                               rtol=1e-5, atol=1e-6)
