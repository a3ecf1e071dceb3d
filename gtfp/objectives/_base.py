"""Plumbing shared by the forecaster and planner losses (not a loss itself).

Each loss holds its networks functionally (``convert_to_functional``, as in DDPG) so it can run
a network either with its trainable parameters or with detached ones; two losses built on the
same modules share the very same ``Parameter`` objects. ``in_keys`` are the networks' inputs
plus the targets the loss reads, minus whatever a network of the loss writes itself; masks are
optional (an absent mask means every step exists), so they are not ``in_keys``. The reductions
are described in :mod:`gtfp.objectives`.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule

from gtfp._compile import require
from gtfp.objectives.errors import masked_mse

__all__ = ["REDUCTIONS", "ForecastPlanLoss"]

REDUCTIONS = ("mean", "sum", "none")
"""The ``reduction=`` values of every gtfp loss."""


class ForecastPlanLoss(LossModule):
    """Base of the gtfp losses: cached ``in_keys``, functional runs, reductions and clear input errors."""

    # convert_to_functional warns unless these are annotated too; no target parameters are created.
    target_forecaster_params: TensorDictParams
    target_planner_params: TensorDictParams

    def __init__(self, reduction: str | None = None) -> None:
        super().__init__()
        reduction = "mean" if reduction is None else reduction
        if reduction not in REDUCTIONS:
            raise ValueError(f"{type(self).__name__}: reduction must be one of {REDUCTIONS}, got {reduction!r}")
        self.reduction = reduction
        self._in_keys = None

    # -- keys -------------------------------------------------------------------------------
    def _read_keys(self) -> list[NestedKey]:
        """Keys this loss needs itself (targets), beyond its networks' inputs."""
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
        """``tensordict`` with gradient-free forecasts at ``tensor_keys.forecast`` (and a K-mode forecaster's modes)
        (planner losses).

        Runs the forecaster with detached parameters under ``no_grad``, or detaches the forecasts
        already in the input when the loss has no forecaster.
        """
        if self.forecaster is None:
            for key in (self.tensor_keys.forecast, getattr(self.tensor_keys, "forecast_modes", None)):
                if key is not None and key in tensordict.keys(include_nested=True):
                    tensordict.set(key, tensordict.get(key).detach())
            return tensordict
        with torch.no_grad():
            tensordict = self._run("forecaster", tensordict, trainable=False)
        self._output(tensordict, "forecast", "forecaster")
        return tensordict

    # -- input checks -----------------------------------------------------------------------
    def _fail(self, field: str, problem: str) -> ValueError:
        return ValueError(f"{type(self).__name__}: {unravel_key(getattr(self.tensor_keys, field))!r} {problem}")

    def _check_shape(self, value: torch.Tensor, field: str, expected: Sequence[int | str], what: str) -> None:
        """``value`` must have shape ``expected``, whose ``str`` entries (e.g. ``"H"``) match any size."""
        shape = list(value.shape)
        if len(shape) != len(expected) or any(isinstance(e, int) and s != e for s, e in zip(shape, expected)):
            shown = ", ".join(str(e) for e in expected)
            raise self._fail(field, f"has shape {shape}, expected [{shown}] ({what})")

    def _check_trajectories(self, value: torch.Tensor, field: str, *, humans: bool) -> None:
        """The tensor the others are checked against: ``[*B, H, Tf, 2]`` (``humans``) or ``[*B, Tf, 2]``."""
        if value.ndim < (3 if humans else 2) or value.shape[-1] != 2:
            raise self._fail(field, f"has shape {list(value.shape)}, expected [*B, {'H, ' if humans else ''}Tf, 2]")

    def _check_horizon(self, value: torch.Tensor, field: str) -> None:
        """A future ``[..., Tf, 2]`` needs a step: with none there is no final step to score (static shape)."""
        if value.ndim >= 2 and value.shape[-2] == 0:
            raise self._fail(field, f"has shape {list(value.shape)}: the future horizon Tf must be >= 1")

    def _optional_mask(self, tensordict: TensorDictBase, field: str, expected: Sequence[int], what: str):
        """The bool mask at ``tensor_keys.<field>``, or None when the loss has no such key, it is
        unset (``None``), or it is the default key and the input lacks it (every step exists).

        A key given through ``set_keys`` is the caller's statement that the data holds it: absent, it
        is a ``KeyError`` naming it (a typo would otherwise silently score every padded step)."""
        key = getattr(self.tensor_keys, field, None)
        mask = None if key is None else tensordict.get(key, None)
        default = getattr(self._AcceptedKeys(), field, None)
        if mask is None and key is not None and (default is None or unravel_key(key) != unravel_key(default)):
            raise KeyError(f"{type(self).__name__}: {field} was set to {key!r} (set_keys), but the input has no "
                           f"such key; only the default mask key{'' if default is None else f' {default!r}'} may be "
                           "absent")
        if mask is not None:
            if mask.dtype != torch.bool:
                raise self._fail(field, f"has dtype {mask.dtype}, expected torch.bool")
            self._check_shape(mask, field, expected, what)
        return mask

    def _check_finite(self, value: torch.Tensor, field: str, mask: torch.Tensor | None = None) -> None:
        """Every value of ``value [..., 2]`` the ``mask [...]`` keeps (all without one) must be finite."""
        finite = torch.isfinite(value).all(-1)
        where = " at steps its mask keeps" if mask is not None else ""
        require(finite if mask is None else finite | ~mask, str(self._fail(field, f"has non-finite values{where}")))

    def _likelihood_inputs(self, td: TensorDictBase, kind: str, forecast: torch.Tensor):
        """``(scale, modes)`` the likelihood ``kind`` reads besides the forecast (None where it reads none):
        the forecast std for ``"nll"``, a K-mode forecaster's ``(modes, stds, log probabilities)`` for
        ``"mixture_nll"`` (:func:`~gtfp.objectives.errors.forecast_loss`), checked against ``forecast``."""
        scale = modes = None
        if kind == "nll":
            scale = self._output(td, "forecast_scale", "forecaster")
            self._check_shape(scale, "forecast_scale", forecast.shape, "the forecast's [*B, H, Tf, 2]")
        elif kind == "mixture_nll":
            modes = tuple(self._output(td, field, "forecaster")
                          for field in ("forecast_modes", "forecast_modes_scale", "forecast_log_prob"))
            k = modes[2].shape[-1]
            expected = [*forecast.shape[:-2], k, *forecast.shape[-2:]]
            for value, field in zip(modes[:2], ("forecast_modes", "forecast_modes_scale")):
                self._check_shape(value, field, expected, "the forecast's [*B, H, K, Tf, 2]")
        return scale, modes

    def _forecast_targets(self, td: TensorDictBase, forecast: torch.Tensor):
        """``(human_future, human_future_mask or None)``, checked against the ``forecast [*B, H, Tf, 2]``."""
        future = td.get(self.tensor_keys.human_future)
        self._check_horizon(future, "human_future")
        self._check_trajectories(forecast, "forecast", humans=True)
        self._check_horizon(forecast, "forecast")
        self._check_shape(future, "human_future", forecast.shape, "the forecast's [*B, H, Tf, 2]")
        mask = self._optional_mask(td, "human_future_mask", forecast.shape[:-1], "the forecast's [*B, H, Tf]")
        self._check_finite(forecast, "forecast", mask)
        self._check_finite(future, "human_future", mask)
        return future, mask

    def _plan_targets(self, td: TensorDictBase, plan: torch.Tensor):
        """``(robot_future, robot_future_mask or None)``, checked against the ``plan [*B, Tf, 2]``."""
        demo = td.get(self.tensor_keys.robot_future)
        self._check_horizon(demo, "robot_future")
        self._check_trajectories(plan, "plan", humans=False)
        self._check_horizon(plan, "plan")
        self._check_shape(demo, "robot_future", plan.shape, "the plan's [*B, Tf, 2]")
        robot_mask = self._optional_mask(td, "robot_future_mask", plan.shape[:-1], "the plan's [*B, Tf]")
        self._check_finite(plan, "plan")
        self._check_finite(demo, "robot_future", robot_mask)
        return demo, robot_mask

    def _imitation(self, plan: torch.Tensor, demo: torch.Tensor, robot_mask: torch.Tensor | None) -> torch.Tensor:
        """MSE of the plan to the demonstration over the existing robot steps, reduced."""
        if self.reduction == "mean" and robot_mask is None:
            return F.mse_loss(plan, demo) if plan.numel() else (plan - demo).pow(2).sum()
        return self._total(masked_mse(plan, demo, robot_mask, batch_dims=self._sample_dims(plan.ndim - 2)))

    # -- reductions -------------------------------------------------------------------------
    def _sample_dims(self, batch_ndim: int) -> int | None:
        """``batch_dims`` for :mod:`gtfp.objectives.errors`: None (pooled) under ``"mean"``."""
        return None if self.reduction == "mean" else batch_ndim

    def _total(self, value: torch.Tensor) -> torch.Tensor:
        """A term computed with :meth:`_sample_dims`, reduced: per-sample values summed under ``"sum"``."""
        return value.sum() if self.reduction == "sum" else value

    def _reduce(self, per_sample: torch.Tensor) -> torch.Tensor:
        """Per-sample values ``[*B]`` reduced; the mean of no sample is 0, not NaN."""
        if self.reduction == "none":
            return per_sample
        if self.reduction == "sum" or per_sample.numel() == 0:
            return per_sample.sum()
        return per_sample.mean()
