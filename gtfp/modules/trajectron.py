"""A Trajectron++-style unimodal forecaster and a planner of the same family (the paper's ETH-UCY base).

The paper restricts Trajectron++ (Salzmann et al., 2020) to one Gaussian per future step and plans
against its mean. This module keeps the pieces of its pedestrian model that matter for one mode:

* **state**: position, velocity and acceleration of each agent from its *observed* steps only, by
  backward differences with the first value repeated (Trajectron++ master, ``np.ediff1d``; the
  ``eccv2020`` central differences leaked the future into the current state), standardised as
  Trajectron++ does at batch time: positions relative to the agent's current one over the
  attention radius (3 m), velocity / 2, acceleration / 1.
* **history encoder**: an LSTM of hidden 32 over the agent's own standardised states.
* **edge encoder**: each neighbour's standardised history relative to the agent's current state,
  through an MLP per (agent, neighbour) pair, aggregated by masked attention queried by the history
  encoding (any number of neighbours; only those present now and within the attention radius).
  Trajectron++ sums the neighbours' states into an edge LSTM; per-pair encodings let attention
  weigh who is where (the paper's "self-attention across neighbouring nodes") and cost one matmul
  per pair instead of a recurrence, which a CPU can afford for every agent of every window.
* **decoder**: a GRU cell of hidden 128, autoregressive on its own mean velocity, emitting one
  diagonal Gaussian over velocity per step, pushed through single-integrator dynamics
  (``p_t = p_0 + dt * sum v``) to positions and to a position std (independent steps).

One deliberate change: the decoder predicts velocity as a *residual* on a reference (the
forecaster: the agent's current velocity; the planner: the straight line to its goal) with a
zero-initialised head, so an untrained model is exactly constant velocity / the straight line and
training, which a leave-one-scene-out run can only afford for a few epochs on a CPU, starts from
the strongest simple baseline instead of from zero motion.

Shapes: ``*B`` batch dims, ``A`` agents, ``H`` humans, ``Th`` history, ``Tf`` horizon.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from gtfp.keys import (
    HUMANS_FORECAST,
    HUMANS_FORECAST_LOG_PROB,
    HUMANS_FORECAST_MODES,
    HUMANS_FORECAST_MODES_SCALE,
    HUMANS_FORECAST_SCALE,
    HUMANS_HISTORY,
    HUMANS_HISTORY_MASK,
    ROBOT_GOAL,
    ROBOT_HISTORY,
    ROBOT_PLAN,
)
from gtfp.modules._tracks import masked_attention, mlp
from gtfp.modules.modes import check_modes, modes_as_agents, most_likely

__all__ = ["TrajectronConfig", "TrajectronForecaster", "TrajectronPlanner", "agent_states"]


@dataclass(frozen=True)
class TrajectronConfig:
    """Sizes and standardisation of the Trajectron++-style modules (pedestrian defaults).

    Attributes:
        history: Th, observed steps ending at the current one.
        horizon: Tf, forecast / plan steps.
        dt: seconds per step (0.4 on ETH-UCY), for velocities and the integrator.
        history_hidden: history LSTM width (Trajectron++: 32).
        edge_hidden: edge encoding / attention width (Trajectron++: 32).
        decoder_hidden: GRU decoder width (Trajectron++: 128).
        attention_radius: neighbours farther than this now (m) are ignored; None keeps all.
        position_std, velocity_std, acceleration_std: standardisation (Trajectron++: 3, 2, 1).
        min_std: floor on each step's velocity std (m/s), keeps the NLL bounded.
        modes: K futures per agent (Trajectron++'s discrete latent, enumerated: the decoder runs once
            per mode with the mode's one-hot beside its input, and a head on the same encoding gives
            the mode probabilities, so the mixture's likelihood is exact); 1 is the unimodal
            forecaster, bit for bit. The planner then reads the K modes, each one more edge of its
            attention (:func:`~gtfp.modules.modes.modes_as_agents`); its parameters do not depend on K.
    """

    history: int = 8
    horizon: int = 12
    dt: float = 0.4
    history_hidden: int = 32
    edge_hidden: int = 32
    decoder_hidden: int = 128
    attention_radius: float | None = 3.0
    position_std: float = 3.0
    velocity_std: float = 2.0
    acceleration_std: float = 1.0
    min_std: float = 0.01
    modes: int = 1

    def __post_init__(self) -> None:
        check_modes("TrajectronConfig", self.modes)
        for name, low in (("history", 2), ("horizon", 1), ("history_hidden", 1), ("edge_hidden", 1),
                          ("decoder_hidden", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"TrajectronConfig.{name} must be an int >= {low}, got {value!r}")
        for name in ("dt", "position_std", "velocity_std", "acceleration_std", "min_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"TrajectronConfig.{name} must be > 0, got {value!r}")
        if self.attention_radius is not None and not self.attention_radius > 0:
            raise ValueError(f"TrajectronConfig.attention_radius must be > 0 or None, got {self.attention_radius!r}")

    @property
    def stds(self) -> tuple[float, float, float]:
        return self.position_std, self.velocity_std, self.acceleration_std


def _backward_difference(x: torch.Tensor, valid: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x_t - x_{t-1}) / dt`` where both ends are valid, the next step's value repeated at a track's
    first valid step (``np.ediff1d`` with ``to_begin``); ``[*, T, D]``, ``[*, T]`` -> same, and validity."""
    prev_valid = torch.cat([torch.zeros_like(valid[..., :1]), valid[..., :-1]], dim=-1)
    both = valid & prev_valid
    prev = torch.cat([x[..., :1, :], x[..., :-1, :]], dim=-2)
    diff = torch.where(both.unsqueeze(-1), (x - prev) / dt, 0.0)
    next_diff = torch.cat([diff[..., 1:, :], torch.zeros_like(diff[..., :1, :])], dim=-2)
    next_both = torch.cat([both[..., 1:], torch.zeros_like(both[..., :1])], dim=-1)
    first = valid & ~prev_valid & next_both
    return torch.where(first.unsqueeze(-1), next_diff, diff), both | first


def agent_states(positions: torch.Tensor, mask: torch.Tensor, dt: float) -> torch.Tensor:
    """The 6-d state (position, velocity, acceleration) of each observed step; zeros elsewhere.

    ``positions`` ``[*, T, 2]`` and ``mask`` ``[*, T]`` (True where observed) -> ``[*, T, 6]``. Only
    observed entries are read, so whatever the unobserved ones hold (a loader's fill, NaN) never
    reaches the output. A single observation has zero velocity.

    >>> p = torch.tensor([[0.0, 0.0], [0.4, 0.0], [1.2, 0.0]])
    >>> agent_states(p, torch.ones(3, dtype=torch.bool), dt=0.4)[:, [2, 4]]  # vx, ax
    tensor([[1.0000, 0.0000],
            [1.0000, 0.0000],
            [2.0000, 2.5000]])
    >>> agent_states(p, torch.tensor([False, True, True]), dt=0.4)[:, [0, 2, 4]]  # first point unobserved
    tensor([[0.0000, 0.0000, 0.0000],
            [0.4000, 2.0000, 0.0000],
            [1.2000, 2.0000, 0.0000]])
    """
    position = torch.where(mask.unsqueeze(-1), positions, 0.0)
    velocity, has_velocity = _backward_difference(position, mask, dt)
    acceleration, _ = _backward_difference(velocity, has_velocity, dt)
    return torch.cat([position, velocity, acceleration], dim=-1)


def _standardise(state: torch.Tensor, origin: torch.Tensor, mask: torch.Tensor, stds) -> torch.Tensor:
    """``(state - origin) / std`` per block, with an observed flag: ``[*, T, 6]``, ``[*, 6]``, ``[*, T]`` -> ``[*, T, 7]``."""
    std = state.new_tensor([stds[0]] * 2 + [stds[1]] * 2 + [stds[2]] * 2)
    rel = torch.where(mask.unsqueeze(-1), (state - origin.unsqueeze(-2)) / std, 0.0)
    return torch.cat([rel, mask.unsqueeze(-1).to(state.dtype)], dim=-1)


class _HistoryEncoder(nn.Module):
    """LSTM over standardised states ``[N, T, F] -> [N, hidden]`` (last hidden state).

    A cell loop: on small CPU batches its backward is faster than ``nn.LSTM``'s oneDNN kernel.
    """

    def __init__(self, in_features: int, hidden: int) -> None:
        super().__init__()
        self.cell = nn.LSTMCell(in_features, hidden)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        h = features.new_zeros(features.shape[0], self.cell.hidden_size)
        c = h
        for t in range(features.shape[-2]):
            h, c = self.cell(features[:, t], (h, c))
        return h


class _VelocityDecoder(nn.Module):
    """GRU decoder emitting a diagonal Gaussian over velocity per step, residual on a reference.

    ``x`` ``[N, F]``, ``reference`` and ``start`` ``[N, 2]`` (m/s) -> mean, std ``[N, Tf, 2]`` (m/s).
    Each step's input is the encoding and the previous mean velocity (``start`` first). The GRU
    cell is written out so the encoding's input projection, the same at every step, is done once.
    """

    def __init__(self, in_features: int, config: TrajectronConfig) -> None:
        super().__init__()
        self.config = config
        hidden = config.decoder_hidden
        self.init_hidden = nn.Linear(in_features, hidden)
        self.input_x = nn.Linear(in_features, 3 * hidden)
        self.input_v = nn.Linear(2, 3 * hidden, bias=False)
        self.recurrent = nn.Linear(hidden, 3 * hidden)
        self.head = nn.Linear(hidden, 4)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor, reference: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        std_v = self.config.velocity_std
        hidden = self.init_hidden(x)
        from_x = self.input_x(x)
        previous = start / std_v
        means, stds = [], []
        for _ in range(self.config.horizon):
            gi_r, gi_z, gi_n = (from_x + self.input_v(previous)).chunk(3, dim=-1)
            gh_r, gh_z, gh_n = self.recurrent(hidden).chunk(3, dim=-1)
            reset, update = torch.sigmoid(gi_r + gh_r), torch.sigmoid(gi_z + gh_z)
            candidate = torch.tanh(gi_n + reset * gh_n)
            hidden = candidate + update * (hidden - candidate)
            out = self.head(hidden)
            mean = reference + std_v * out[..., :2]
            means.append(mean)
            stds.append(F.softplus(out[..., 2:]) + self.config.min_std)
            previous = mean / std_v
        return torch.stack(means, dim=-2), torch.stack(stds, dim=-2)


def _scatter(values: torch.Tensor, where: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
    """The dense tensor ``out`` with ``out[where] = values`` and ``fill`` elsewhere (differentiable)."""
    out = values.new_full((*where.shape, *values.shape[1:]), fill)
    return out.index_put((where,), values)


def _integrate(origin: torch.Tensor, velocity: torch.Tensor, std: torch.Tensor, dt: float):
    """Single integrator: positions ``origin + dt * cumsum(v)`` and their std for independent steps."""
    return origin.unsqueeze(-2) + dt * velocity.cumsum(dim=-2), dt * std.pow(2).cumsum(dim=-2).sqrt()


def _check_tracks(owner: str, key, tracks: torch.Tensor, mask: torch.Tensor | None, mask_key, steps: int,
                  what: str) -> None:
    if tracks.ndim < 3 or tracks.shape[-2:] != (steps, 2):
        raise ValueError(f"{owner}: {key!r} must be [*B, N, {steps}, 2] ({what}={steps}), got {tuple(tracks.shape)}")
    if mask is not None and (mask.dtype != torch.bool or mask.shape != tracks.shape[:-1]):
        raise ValueError(f"{owner}: {mask_key!r} must be a bool tensor of shape {tuple(tracks.shape[:-1])}, "
                         f"got {mask.dtype} {tuple(mask.shape)}")


class TrajectronForecaster(TensorDictModuleBase):
    """Forecasts every human of a window; each one's neighbours are the other agents, the robot included.

    Reads ``history_key`` ``[*B, H, Th, 2]``, ``mask_key`` ``[*B, H, Th]`` and, unless
    ``robot_history_key`` is None, the robot's fully observed ``[*B, Th, 2]``, which joins the
    agents as a neighbour (on ETH-UCY the "robot" is a pedestrian too). Writes the mean forecast at
    ``out_key`` ``[*B, H, Tf, 2]`` and, unless ``scale_key`` is None, its position std
    ``[*B, H, Tf, 2]``; with ``modes=K > 1`` also the K modes and their stds at ``modes_key`` /
    ``modes_scale_key`` ``[*B, H, K, Tf, 2]`` and their log probabilities at ``log_prob_key``
    ``[*B, H, K]``, the mean and std being the most likely mode's (:mod:`gtfp.modules.modes`).
    A human whose current step is unobserved is nobody's neighbour and gets a
    meaningless forecast (zeros, with the velocity-std prior); unobserved entries are never read,
    so padding humans or changing what they hold changes no one else's forecast. :meth:`forecast_agents` forecasts any agents,
    e.g. the robot itself, for the standard ETH-UCY ADE / FDE.

    Args:
        config: sizes; keyword ``overrides`` replace its fields (``TrajectronForecaster(horizon=8)``).

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"robot": {"history": torch.randn(4, 8, 2)},
    ...                  "humans": {"history": torch.randn(4, 3, 8, 2),
    ...                             "history_mask": torch.ones(4, 3, 8, dtype=torch.bool)}}, [4])
    >>> out = TrajectronForecaster()(td)
    >>> out["humans", "forecast"].shape, out["humans", "forecast_scale"].shape
    (torch.Size([4, 3, 12, 2]), torch.Size([4, 3, 12, 2]))
    >>> sum(p.numel() for p in TrajectronForecaster().parameters())
    98244
    >>> TrajectronForecaster(modes=5)(td)["humans", "forecast_log_prob"].shape
    torch.Size([4, 3, 5])
    """

    def __init__(
        self,
        config: TrajectronConfig | None = None,
        *,
        history_key: NestedKey = HUMANS_HISTORY,
        mask_key: NestedKey = HUMANS_HISTORY_MASK,
        robot_history_key: NestedKey | None = ROBOT_HISTORY,
        out_key: NestedKey = HUMANS_FORECAST,
        scale_key: NestedKey | None = HUMANS_FORECAST_SCALE,
        modes_key: NestedKey = HUMANS_FORECAST_MODES,
        modes_scale_key: NestedKey = HUMANS_FORECAST_MODES_SCALE,
        log_prob_key: NestedKey = HUMANS_FORECAST_LOG_PROB,
        **overrides,
    ) -> None:
        super().__init__()
        config = dataclasses.replace(config or TrajectronConfig(), **overrides)
        self.config = config
        self.in_keys = [history_key, mask_key] + ([robot_history_key] if robot_history_key is not None else [])
        self.out_keys = [out_key] + ([scale_key] if scale_key is not None else [])
        self.modes_keys = [modes_key, modes_scale_key, log_prob_key] if config.modes > 1 else []
        self.out_keys += self.modes_keys
        self.history_encoder = _HistoryEncoder(7, config.history_hidden)
        self.edge_encoder = mlp([7 * config.history, 2 * config.edge_hidden, config.edge_hidden])
        self.query = nn.Linear(config.history_hidden, config.edge_hidden)
        self.key = nn.Linear(config.edge_hidden, config.edge_hidden)
        self.value = nn.Linear(config.edge_hidden, config.edge_hidden)
        k = config.modes
        encoding = config.history_hidden + config.edge_hidden
        self.decoder = _VelocityDecoder(encoding + (k if k > 1 else 0), config)
        self.mode_head = nn.Linear(encoding, k) if k > 1 else None

    def forecast_agents(self, history: torch.Tensor, history_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Tensor API: ``[*B, A, Th, 2]``, ``[*B, A, Th]`` -> mean and std ``[*B, A, Tf, 2]`` of every agent
        (K > 1: the most likely mode's).

        Only agents present now (and their pairs with present neighbours in the radius) are
        encoded and decoded, gathered with boolean indexing; absent agents get mean 0 and the
        velocity std prior (and, K > 1, equal mode probabilities).
        """
        out = self._agents(history, history_mask)
        return out if self.mode_head is None else most_likely(out[2], out[0], out[1])

    def forecast_agents_modes(self, history: torch.Tensor,
                              history_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tensor API of a K-mode forecaster: every agent's modes and stds ``[*B, A, K, Tf, 2]`` and log
        probabilities ``[*B, A, K]``."""
        if self.mode_head is None:
            raise ValueError(f"{type(self).__name__}.forecast_agents_modes: this forecaster has one mode")
        return self._agents(history, history_mask)

    def _agents(self, history: torch.Tensor, history_mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        _check_tracks(type(self).__name__, self.in_keys[0], history, history_mask, self.in_keys[1],
                      self.config.history, "history")
        cfg = self.config
        lead, n_agents = history.shape[:-2], history.shape[-3]
        n = math.prod(lead[:-1])
        history = history.reshape(n, n_agents, cfg.history, 2)  # [N, A, Th, 2]
        history_mask = history_mask.reshape(n, n_agents, cfg.history)
        present = history_mask[..., -1]  # [N, A]
        own_mask = history_mask & present.unsqueeze(-1)
        state = agent_states(history, own_mask, cfg.dt)  # [N, A, Th, 6]
        now = state[..., -1, :]  # [N, A, 6], zeros for absent agents
        own = self.history_encoder(_standardise(state[present], now[present], own_mask[present], cfg.stds))
        own = _scatter(own, present)  # [N, A, Dh]

        # Pair (a, b): neighbour b's history relative to agent a's current state.
        valid = present.unsqueeze(-2) & present.unsqueeze(-1)
        valid = valid & ~torch.eye(n_agents, dtype=torch.bool, device=history.device)
        if cfg.attention_radius is not None:
            dist = torch.linalg.vector_norm(now[..., None, :, :2] - now[..., :, None, :2], dim=-1)
            valid = valid & (dist <= cfg.attention_radius)  # [N, A(a), A(b)]
        w, a, b = valid.nonzero(as_tuple=True)
        relative = _standardise(state[w, b], now[w, a], own_mask[w, b], cfg.stds)  # [P, Th, 7]
        edges = _scatter(self.edge_encoder(relative.flatten(-2)), valid)  # [N, A, A, De]
        social = masked_attention(self.query(own).unsqueeze(-2), self.key(edges), self.value(edges), valid)

        x = torch.cat([own, social.squeeze(-2)], dim=-1)[present]
        velocity = now[..., 2:4][present]
        if self.mode_head is None:
            mean_v, std_v = self.decoder(x, velocity, velocity)
            mean_v = _scatter(mean_v, present)
            std_v = _scatter(std_v, present, fill=cfg.velocity_std)
            mean, std = _integrate(now[..., :2], mean_v, std_v, cfg.dt)
            return mean.reshape(*lead, cfg.horizon, 2), std.reshape(*lead, cfg.horizon, 2)
        k, p = cfg.modes, x.shape[0]
        one_hot = torch.eye(k, dtype=x.dtype, device=x.device).expand(p, k, k)
        per_mode = torch.cat([x.unsqueeze(-2).expand(p, k, x.shape[-1]), one_hot], dim=-1).flatten(0, 1)
        start = velocity.repeat_interleave(k, dim=0)
        mean_v, std_v = (v.unflatten(0, (p, k)) for v in self.decoder(per_mode, start, start))  # [P, K, Tf, 2]
        log_probs = _scatter(F.log_softmax(self.mode_head(x), dim=-1), present, fill=-math.log(k))
        mean_v = _scatter(mean_v, present)
        std_v = _scatter(std_v, present, fill=cfg.velocity_std)
        mean, std = _integrate(now[..., None, :2], mean_v, std_v, cfg.dt)
        shape = (*lead, k, cfg.horizon, 2)
        return mean.reshape(shape), std.reshape(shape), log_probs.reshape(*lead, k)

    def forecast(
        self, history: torch.Tensor, history_mask: torch.Tensor, robot_history: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Tensor API of :meth:`forward`: the humans' mean and std ``[*B, H, Tf, 2]``, the robot a neighbour
        (K > 1: the most likely mode's)."""
        out = self._humans(history, history_mask, robot_history)
        return out if self.mode_head is None else most_likely(out[2], out[0], out[1])

    def forecast_modes(self, history: torch.Tensor, history_mask: torch.Tensor,
                       robot_history: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tensor API of a K-mode forecaster: the humans' modes and stds ``[*B, H, K, Tf, 2]`` and log
        probabilities ``[*B, H, K]``."""
        if self.mode_head is None:
            raise ValueError(f"{type(self).__name__}.forecast_modes: this forecaster has one mode")
        return self._humans(history, history_mask, robot_history)

    def _humans(self, history, history_mask, robot_history) -> tuple[torch.Tensor, ...]:
        if robot_history is None:
            return self._agents(history, history_mask)
        if robot_history.shape != history.shape[:-3] + history.shape[-2:]:
            raise ValueError(f"{type(self).__name__}: {self.in_keys[2]!r} must have shape "
                             f"{tuple(history.shape[:-3] + history.shape[-2:])}, got {tuple(robot_history.shape)}")
        agents = torch.cat([robot_history.unsqueeze(-3), history], dim=-3)
        robot_mask = history_mask.new_ones(*history_mask.shape[:-2], 1, history_mask.shape[-1])
        masks = torch.cat([robot_mask, history_mask], dim=-2)
        out = self._agents(agents, masks)
        agent_dim = history.ndim - 3  # the A dim of every output
        return tuple(v.narrow(agent_dim, 1, v.shape[agent_dim] - 1) for v in out)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self._humans(*(tensordict.get(key) for key in self.in_keys))
        if self.mode_head is not None:
            for key, value in zip(self.modes_keys, out):
                tensordict.set(key, value)
            out = most_likely(out[2], out[0], out[1])
        tensordict.set(self.out_keys[0], out[0])
        if len(self.out_keys) > len(self.modes_keys) + 1:
            tensordict.set(self.out_keys[1], out[1])
        return tensordict


class TrajectronPlanner(TensorDictModuleBase):
    """Plans the robot's next Tf positions from its history, its private goal and the humans' forecasts.

    The forecaster's family turned to planning: the robot's history LSTM, an edge per human present
    now (its history relative to the robot's current state and its forecast relative to the robot
    and to the straight line to the goal) aggregated by attention queried by the robot and its goal,
    and the GRU velocity decoder, residual on the straight line to the goal at constant speed.
    Reads (world frame) ``robot_history_key`` ``[*B, Th, 2]``, ``goal_key`` ``[*B, 2]``,
    ``history_key`` ``[*B, H, Th, 2]``, ``mask_key`` ``[*B, H, Th]``, ``forecast_key``
    ``[*B, H, Tf, 2]`` (with ``modes=K > 1``, ``modes_key`` ``[*B, H, K, Tf, 2]`` instead, every mode an
    edge); writes the mean plan at ``out_key`` ``[*B, Tf, 2]``. The plan is
    differentiable in the forecasts (the adversarial forecaster needs that); absent humans'
    histories and forecasts are never read.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({
    ...     "robot": {"history": torch.randn(4, 8, 2), "goal": torch.randn(4, 2)},
    ...     "humans": {"history": torch.randn(4, 3, 8, 2),
    ...                "history_mask": torch.ones(4, 3, 8, dtype=torch.bool),
    ...                "forecast": torch.randn(4, 3, 12, 2)}}, [4])
    >>> TrajectronPlanner()(td)["robot", "plan"].shape
    torch.Size([4, 12, 2])
    """

    def __init__(
        self,
        config: TrajectronConfig | None = None,
        *,
        robot_history_key: NestedKey = ROBOT_HISTORY,
        goal_key: NestedKey = ROBOT_GOAL,
        history_key: NestedKey = HUMANS_HISTORY,
        mask_key: NestedKey = HUMANS_HISTORY_MASK,
        forecast_key: NestedKey = HUMANS_FORECAST,
        modes_key: NestedKey = HUMANS_FORECAST_MODES,
        out_key: NestedKey = ROBOT_PLAN,
        **overrides,
    ) -> None:
        super().__init__()
        config = dataclasses.replace(config or TrajectronConfig(), **overrides)
        self.config = config
        self.in_keys = [robot_history_key, goal_key, history_key, mask_key,
                        forecast_key if config.modes == 1 else modes_key]
        self.out_keys = [out_key]
        hidden, edge = config.history_hidden, config.edge_hidden
        self.history_encoder = _HistoryEncoder(7, hidden)
        self.goal_encoder = mlp([3, edge])
        self.edge_encoder = mlp([7 * config.history + 4 * config.horizon, 2 * edge, edge])
        self.query = nn.Linear(hidden + edge, edge)
        self.key = nn.Linear(edge, edge)
        self.value = nn.Linear(edge, edge)
        self.decoder = _VelocityDecoder(hidden + 2 * edge, config)

    def plan(
        self,
        robot_history: torch.Tensor,
        goal: torch.Tensor,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        forecast: torch.Tensor,
    ) -> torch.Tensor:
        """Tensor API with the shapes of the class docstring; returns the plan ``[*B, Tf, 2]``."""
        self._check(robot_history, goal, history, history_mask, forecast)
        cfg = self.config
        lead, n_humans = robot_history.shape[:-2], history.shape[-3]
        n = math.prod(lead)
        robot_history = robot_history.reshape(n, cfg.history, 2)  # [N, Th, 2]
        goal = goal.reshape(n, 2)
        history = history.reshape(n, n_humans, cfg.history, 2)
        history_mask = history_mask.reshape(n, n_humans, cfg.history)
        forecast = forecast.reshape(n, n_humans, cfg.horizon, 2)

        robot_mask = torch.ones(robot_history.shape[:-1], dtype=torch.bool, device=robot_history.device)
        robot = agent_states(robot_history, robot_mask, cfg.dt)  # [N, Th, 6]
        now = robot[:, -1]
        own = self.history_encoder(_standardise(robot, now, robot_mask, cfg.stds))  # [N, Dh]
        to_goal = goal - now[:, :2]
        scaled = to_goal / cfg.position_std
        goal_code = self.goal_encoder(torch.cat([scaled, scaled.norm(dim=-1, keepdim=True)], dim=-1))

        present = history_mask[..., -1]  # [N, H]
        own_mask = history_mask & present.unsqueeze(-1)
        humans = agent_states(history, own_mask, cfg.dt)  # [N, H, Th, 6]
        past = _standardise(humans, now.unsqueeze(-2), own_mask, cfg.stds)  # [N, H, Th, 7]
        fraction = torch.arange(1, cfg.horizon + 1, dtype=goal.dtype, device=goal.device) / cfg.horizon
        line = now[:, None, :2] + fraction[:, None] * to_goal.unsqueeze(-2)  # [N, Tf, 2]
        ahead = torch.cat([forecast - now[:, None, None, :2], forecast - line.unsqueeze(-3)], dim=-1)
        ahead = torch.where(present[..., None, None], ahead / cfg.position_std, 0.0)  # [N, H, Tf, 4]
        edges = self.edge_encoder(torch.cat([past.flatten(-2), ahead.flatten(-2)], dim=-1))  # [N, H, De]
        query = self.query(torch.cat([own, goal_code], dim=-1)).unsqueeze(-2)
        social = masked_attention(query, self.key(edges), self.value(edges), present).squeeze(-2)

        x = torch.cat([own, goal_code, social], dim=-1)
        mean_v, std_v = self.decoder(x, to_goal / (cfg.horizon * cfg.dt), now[:, 2:4])
        plan, _ = _integrate(now[:, :2], mean_v, std_v, cfg.dt)
        return plan.reshape(*lead, cfg.horizon, 2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        robot_history, goal, history, mask, forecast = (tensordict.get(key) for key in self.in_keys)
        if self.config.modes > 1:
            history, mask, forecast = modes_as_agents(history, mask, forecast)
        tensordict.set(self.out_keys[0], self.plan(robot_history, goal, history, mask, forecast))
        return tensordict

    def _check(self, robot_history, goal, history, history_mask, forecast) -> None:
        robot_key, goal_key, history_key, mask_key, forecast_key = self.in_keys
        name, th, tf = type(self).__name__, self.config.history, self.config.horizon
        if robot_history.ndim < 2 or robot_history.shape[-2:] != (th, 2):
            raise ValueError(f"{name}: {robot_key!r} must be [*B, {th}, 2] (history={th}), "
                             f"got {tuple(robot_history.shape)}")
        batch = robot_history.shape[:-2]
        if goal.shape != batch + (2,):
            raise ValueError(f"{name}: {goal_key!r} must have shape {tuple(batch) + (2,)}, got {tuple(goal.shape)}")
        _check_tracks(name, history_key, history, history_mask, mask_key, th, "history")
        if history.shape[:-3] != batch:
            raise ValueError(f"{name}: {history_key!r} must be [*B, H, {th}, 2] with *B = {tuple(batch)}, "
                             f"got {tuple(history.shape)}")
        if forecast.shape != history.shape[:-2] + (tf, 2):
            raise ValueError(f"{name}: {forecast_key!r} must have shape {tuple(history.shape[:-2]) + (tf, 2)} "
                             f"(horizon={tf}), got {tuple(forecast.shape)}")
