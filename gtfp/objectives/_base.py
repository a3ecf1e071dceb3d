"""Plumbing shared by the forecaster and planner losses (not a loss itself).

Each loss holds its networks functionally (``convert_to_functional``, as in DDPG) so it can run
a network either with its trainable parameters or with detached ones; two losses built on the
same modules share the very same ``Parameter`` objects. ``in_keys`` are the networks' inputs
plus the targets the loss reads, minus whatever a network of the loss writes itself.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule


class ForecastPlanLoss(LossModule):
    """Base of the gtfp losses: cached ``in_keys``, functional runs and clear key errors."""

    def __init__(self) -> None:
        super().__init__()
        self._in_keys = None

    # -- keys -------------------------------------------------------------------------------
    def _read_keys(self) -> list[NestedKey]:
        """Keys this loss reads itself (targets, masks), beyond its networks' inputs."""
        raise NotImplementedError

    def _loss_networks(self) -> list[TensorDictModuleBase]:
        return [net for net in (getattr(self, "forecaster", None), getattr(self, "planner", None)) if net is not None]

    def _set_in_keys(self) -> None:
        produced, needed = set(), set()
        for net in self._loss_networks():
            needed.update(unravel_key(k) for k in net.in_keys)
            produced.update(unravel_key(k) for k in net.out_keys)
        needed.update(unravel_key(k) for k in self._read_keys())
        self._in_keys = sorted(needed - produced, key=str)

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None  # no value estimator; set_keys only has to refresh in_keys

    # -- running ----------------------------------------------------------------------------
    @staticmethod
    def _check_network(net, role: str, loss: str) -> None:
        if not isinstance(net, TensorDictModuleBase):
            raise TypeError(f"{loss}: the {role} must be a TensorDictModule(Base), got {type(net).__name__}")

    def _prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A copy of the input after checking every in_key is there (the caller's TensorDict is never written to)."""
        present = set(tensordict.keys(include_nested=True))
        missing = [key for key in self.in_keys if key not in present]
        if missing:
            raise KeyError(
                f"{type(self).__name__}: input is missing {missing}; rename the loss's keys with "
                f"set_keys(...) or the networks' in_keys to match the data"
            )
        return tensordict.copy()

    def _run(self, name: str, tensordict: TensorDictBase, *, trainable: bool) -> TensorDictBase:
        """Run network ``name`` with its parameters (``trainable``) or with detached ones."""
        params = getattr(self, f"{name}_params")
        if not trainable:
            params = params.detach()
        with params.to_module(getattr(self, name), preserve_module_state=False):
            return getattr(self, name)(tensordict)

    def _output(self, tensordict: TensorDictBase, field: str, name: str):
        """The entry network ``name`` wrote at ``tensor_keys.<field>``, or a clear error."""
        key = unravel_key(getattr(self.tensor_keys, field))
        net = getattr(self, name)
        if key not in {unravel_key(k) for k in net.out_keys}:
            raise KeyError(
                f"{type(self).__name__}: the {name} writes {list(net.out_keys)} but the loss reads "
                f"{field} at {key!r}; call set_keys({field}=...) to match"
            )
        return tensordict.get(key)

    def _frozen_forecasts(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict`` with gradient-free forecasts at ``tensor_keys.forecast`` (planner losses).

        Runs the forecaster with detached parameters under ``no_grad``, or detaches the forecasts
        already in the input when the loss has no forecaster.
        """
        if self.forecaster is None:
            key = self.tensor_keys.forecast
            tensordict.set(key, tensordict.get(key).detach())
            return tensordict
        with torch.no_grad():
            tensordict = self._run("forecaster", tensordict, trainable=False)
        self._output(tensordict, "forecast", "forecaster")
        return tensordict
