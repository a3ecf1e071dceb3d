"""State-value regression as CrowdNav trains SARL: MSE against targets frozen when they are stored.

Targets are computed once, when an episode's transitions enter the replay memory, and never
recomputed: Monte-Carlo returns for imitation learning (:func:`monte_carlo_returns`), one-step TD
targets from the target network for RL (:meth:`ValueRegressionLoss.td_targets`). Both discount
by ``gamma^(dt * v_pref)`` per step, CrowdNav's speed-normalised discount.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

__all__ = ["ValueRegressionLoss", "monte_carlo_returns"]


def monte_carlo_returns(reward: Tensor, discount: Tensor, episode: Tensor, step: Tensor) -> Tensor:
    """Discounted return-to-go ``G_i = sum_{t >= i} prod_{i <= s < t} discount_s * r_t`` per episode.

    Transitions come flat and in any order: ``reward, discount [M]`` (float), ``episode [M]`` (any
    integer id) and ``step [M]`` (index of the transition inside its episode, 0-based, each
    episode complete). Returns ``[M]``. The reverse scan runs over time steps, batched over
    episodes.

    Example:
        >>> monte_carlo_returns(torch.tensor([0.0, 1.0, 2.0]), torch.full((3,), 0.5),
        ...                     torch.tensor([7, 7, 3]), torch.tensor([0, 1, 0])).tolist()
        [0.5, 1.0, 2.0]
    """
    if not reward.shape == discount.shape == episode.shape == step.shape or reward.ndim != 1:
        raise ValueError(f"monte_carlo_returns: expected equal 1-D shapes, got reward {list(reward.shape)}, "
                         f"discount {list(discount.shape)}, episode {list(episode.shape)}, step {list(step.shape)}")
    if reward.numel() == 0:
        return reward.clone()
    _, row = torch.unique(episode, return_inverse=True)
    rows, length = int(row.max()) + 1, int(step.max()) + 1
    padded_r = reward.new_zeros(rows, length + 1)
    padded_d = reward.new_zeros(rows, length + 1)
    padded_r[row, step] = reward
    padded_d[row, step] = discount
    returns = torch.zeros_like(padded_r)
    for t in range(length - 1, -1, -1):
        returns[:, t] = padded_r[:, t] + padded_d[:, t] * returns[:, t + 1]
    return returns[row, step]


class ValueRegressionLoss(LossModule):
    """MSE between a value network's ``V(s)`` and a stored target (CrowdNav's SARL trainer).

    The loss module also owns the target network (``target_value_network_params``, copied from
    the online one by :meth:`sync_target`, as CrowdNav's periodic ``deepcopy``) that
    :meth:`td_targets` uses to freeze one-step targets ``r + gamma^(dt v_pref) V_target(s')``
    (``r`` alone on an episode's last step).

    Args:
        value_network: a :class:`~tensordict.nn.TensorDictModule` writing the ``value`` key.

    Keyword Args:
        gamma: discount per second at ``v_pref = 1`` (CrowdNav: 0.9).
        time_step: the env's step (s).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Example:
        >>> from tensordict.nn import TensorDictModule
        >>> from gtfp.modules.sarl import SARLValueNet
        >>> net = TensorDictModule(SARLValueNet(), in_keys=[("humans", "joint_state")], out_keys=["state_value"])
        >>> loss = ValueRegressionLoss(net)
        >>> data = TensorDict({("humans", "joint_state"): torch.randn(8, 5, 13), "value_target": torch.randn(8, 1)}, [8])
        >>> out = loss(data)
        >>> sorted(out.keys()), out["loss_value"].shape
        (['loss_value', 'value_mean'], torch.Size([]))
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads and writes.

        Attributes:
            value (NestedKey): the value network's output ``[*B, 1]``. Defaults to ``"state_value"``.
            value_target (NestedKey): the stored regression target ``[*B, 1]``. Defaults to ``"value_target"``.
            reward (NestedKey): reward of a transition, under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): end-of-episode flag, under ``"next"``. Defaults to ``"done"``.
            v_pref (NestedKey): the robot's preferred speed ``[*B, 1]`` (discount exponent). Defaults to
                ``("robot", "v_pref")``.
        """

        value: NestedKey = "state_value"
        value_target: NestedKey = "value_target"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        v_pref: NestedKey = ("robot", "v_pref")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_value", "value_mean"]

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: TensorDictModule, *, gamma: float = 0.9, time_step: float = 0.25,
                 reduction: str | None = None):
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"ValueRegressionLoss: gamma must be in (0, 1], got {gamma!r}")
        if not time_step > 0:
            raise ValueError(f"ValueRegressionLoss: time_step must be > 0, got {time_step!r}")
        reduction = "mean" if reduction is None else reduction
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"ValueRegressionLoss: reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        super().__init__()
        self._in_keys = None
        self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.gamma, self.time_step, self.reduction = float(gamma), float(time_step), reduction
        self.loss_mask_key = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._in_keys = [*self.value_network.in_keys, self.tensor_keys.value_target]
        return self._in_keys

    def discount(self, v_pref: Tensor) -> Tensor:
        """``gamma^(dt v_pref)``, shaped like ``v_pref``."""
        return torch.pow(torch.as_tensor(self.gamma, dtype=v_pref.dtype, device=v_pref.device), self.time_step * v_pref)

    def sync_target(self) -> None:
        """Hard update: the target network becomes a copy of the online one."""
        self.target_value_network_params.data.copy_(self.value_network_params.data)

    def td_targets(self, tensordict: TensorDictBase) -> Tensor:
        """Frozen one-step targets ``[*B, 1]`` of transitions with a ``"next"`` state, by the target network."""
        keys = self.tensor_keys
        next_td = tensordict.get("next").select(*self.value_network.in_keys)
        with torch.no_grad(), self.target_value_network_params.to_module(self.value_network):
            bootstrap = self.value_network(next_td).get(keys.value)
        reward, done = tensordict.get(("next", keys.reward)), tensordict.get(("next", keys.done))
        return reward + self.discount(tensordict.get(keys.v_pref)) * bootstrap * (~done)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        data = tensordict.select(*self.value_network.in_keys)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            value = self.value_network(data).get(keys.value)
        loss = (value - tensordict.get(keys.value_target)) ** 2
        loss = self._reduce_loss(loss, tensordict)
        return TensorDict({"loss_value": loss, "value_mean": value.detach().mean()}, batch_size=[])
