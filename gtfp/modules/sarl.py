"""SARL (Chen et al., "Crowd-Robot Interaction", ICRA 2019): its value network and its batched policy.

CrowdNav's ``MultiHumanRL.predict`` scores its 81 actions one at a time (81 network calls, 81 env
look-aheads, 81 rotations per decision). Here one forward pass scores every action of every env:
the candidate next joint states are built as ``[N, 81, H, 13]`` and the value network maps them
to ``[N, 81]``, so a decision costs the same number of kernels for 1 env or 4096.
"""
from __future__ import annotations

import dataclasses
import math
import os
import pickle
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torch.nn import functional as F

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.outcome import RUNNING, step_outcome
from gtfp.envs.transforms import JOINT_STATE_DIM, robot_centric_features
from gtfp.threads import torch_threads

__all__ = ["BLOCK_ENVS", "CHECKPOINT_FORMAT", "CHUNK_ENVS", "EXPERT_WEIGHTS", "SARLPolicy", "SARLValueNet", "holonomic_action_space",
           "not_plain_data", "sarl_checkpoint"]

SELF_STATE_DIM = 6
CHECKPOINT_FORMAT = "gtfp.sarl/1"
"""The ``"format"`` entry of every checkpoint :meth:`SARLPolicy.from_checkpoint` reads."""
EXPERT_WEIGHTS = Path(__file__).resolve().parents[1] / "assets" / "sarl_expert.pt"
"""The committed SARL expert, trained by ``recipes/train_sarl.py``."""
CHUNK_ENVS = 4
"""Envs per value-network pass of :meth:`SARLPolicy.action_values` (``4 x 81 x 5`` rows of 150 floats: 0.97 MB,
within one core's L2)."""
BLOCK_ENVS = 16
"""Envs whose look-ahead states and rewards :meth:`SARLPolicy.action_values` forms at once (one thread's work)."""


def _mlp(sizes: list[int], last_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class SARLValueNet(nn.Module):
    """SARL's value network ``V(joint state)`` with CrowdNav's ``[sarl]`` sizes (96,502 parameters).

    ``mlp1`` embeds each human's 13 features (150-100, ReLU after both); ``mlp2`` maps embeddings to
    features (100-50); ``attention`` scores each human from ``[e_i, mean_j e_j]`` (100-100-1);
    the crowd feature is the attention-weighted sum of ``mlp2`` features, fed with the robot's 6
    own features to ``mlp3`` (150-100-100-1). CrowdNav's "masked softmax"
    ``exp(s) * (s != 0) / sum`` is kept (a score of exactly 0 drops that human); it is evaluated
    after subtracting the max score, which changes nothing but overflow.

    Example:
        >>> net = SARLValueNet()
        >>> sum(p.numel() for p in net.parameters())
        96502
        >>> net(torch.randn(4, 81, 5, 13)).shape
        torch.Size([4, 81, 1])
    """

    def __init__(self):
        super().__init__()
        self.mlp1 = _mlp([JOINT_STATE_DIM, 150, 100], last_relu=True)
        self.mlp2 = _mlp([100, 100, 50], last_relu=False)
        self.attention = _mlp([200, 100, 100, 1], last_relu=False)
        self.mlp3 = _mlp([SELF_STATE_DIM + 50, 150, 100, 100, 1], last_relu=False)

    def forward(self, state: Tensor) -> Tensor:
        """``[*B, H, 13] -> [*B, 1]``."""
        embedding = self.mlp1(state)  # [*B, H, 100]
        feature = self.mlp2(embedding)  # [*B, H, 50]
        # Layer 1 of the attention on [e_i, mean e] split into its two halves: the mean's half is
        # computed once per state instead of once per human (same weights, same result).
        first = self.attention[0]
        half = embedding.shape[-1]
        mean = embedding.mean(dim=-2, keepdim=True)
        hidden = F.linear(embedding, first.weight[:, :half], first.bias) + F.linear(mean, first.weight[:, half:])
        score = self.attention[1:](hidden).squeeze(-1)  # [*B, H]
        shifted = torch.exp(score - score.max(dim=-1, keepdim=True).values.detach()) * (score != 0)
        weight = shifted / shifted.sum(dim=-1, keepdim=True)
        crowd = (weight.unsqueeze(-1) * feature).sum(dim=-2)  # [*B, 50]
        return self.mlp3(torch.cat([state[..., 0, :SELF_STATE_DIM], crowd], dim=-1))


_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def _block_pool(threads: int) -> ThreadPoolExecutor:
    """This process's pool of ``threads`` Python threads for :meth:`SARLPolicy.action_values` (a forked child
    gets its own: the parent's threads do not survive a fork)."""
    key = (os.getpid(), threads)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(threads, thread_name_prefix="sarl")
    return _POOLS[key]


def holonomic_action_space(v_pref: Tensor, speeds: int = 5, headings: int = 16) -> Tensor:
    """CrowdNav's holonomic action set: ``[*B, 1] -> [*B, 1 + speeds * headings, 2]`` velocities.

    Index 0 is stop; index ``1 + speeds * k + j`` moves at speed ``(e^((j+1)/speeds) - 1) / (e - 1)
    * v_pref`` along the absolute heading ``2 pi k / headings``.

    Example:
        >>> a = holonomic_action_space(torch.ones(1))
        >>> a.shape, a[0].tolist(), [round(x, 6) for x in a[1:6, 0].tolist()]
        (torch.Size([81, 2]), [0.0, 0.0], [0.128851, 0.286231, 0.478454, 0.713236, 1.0])
    """
    j = torch.arange(1, speeds + 1, dtype=torch.float64)
    speed = (torch.exp(j / speeds) - 1) / (math.e - 1)  # [S]
    heading = torch.arange(headings, dtype=torch.float64) * (2 * math.pi / headings)  # [K]
    unit = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)  # [K, 2]
    moves = (unit.unsqueeze(1) * speed.view(1, -1, 1)).reshape(-1, 2)  # [K * S, 2], speed fastest
    table = torch.cat([torch.zeros(1, 2, dtype=torch.float64), moves]).to(v_pref.dtype).to(v_pref.device)
    return table * v_pref.unsqueeze(-1)


class SARLPolicy(TensorDictModuleBase):
    """SARL's one-step look-ahead policy over its 81 holonomic actions, for every env at once.

    For each action ``a``: the robot's next state is ``p + a dt`` with velocity ``a``; the humans'
    next states are ``p + v_next dt`` with velocity ``v_next``, where ``v_next`` is the env's
    ``("humans", "next_velocity")`` (CrowdNav's privileged ``query_env`` look-ahead) or, with
    ``privileged=False``, their current velocity (constant-velocity humans). The action's value is
    ``r(a) + gamma^(dt v_pref) V(next joint state)`` with ``r(a)`` from
    :func:`~gtfp.envs.outcome.step_outcome`, exactly the env's reward for ``a`` (continuous check with
    the humans' current velocity, goal, timeout, discomfort). The greedy action is the argmax, ties
    to the lowest index (stop), as CrowdNav's strict ``>``; a robot already within its radius of
    the goal stops. With probability ``epsilon`` (an attribute, set it during training) an env
    takes a uniformly random action instead, drawn from ``generator``; ``epsilon`` is a buffer, so
    it travels with the weights to collector workers.

    Reads the env's observation keys; writes ``("robot", "action")`` ``[N, 2]``,
    ``("robot", "action_index")`` ``[N, 1]`` and ``("robot", "action_value")`` ``[N, 1]`` (the
    look-ahead value of the chosen action).

    Args:
        value_net: a :class:`SARLValueNet`.

    Keyword Args:
        privileged: use the humans' true next velocities (CrowdNav's default) or constant velocity.
        epsilon: exploration probability in ``[0, 1]``.
        gamma: discount per second at ``v_pref = 1`` (CrowdNav: 0.9).
        config: the env's :class:`~gtfp.envs.CrowdNavConfig` (time step and reward constants).
        generator: the ``torch.Generator`` of the exploration draws (torch's global one when None).
        low_precision: run the value network's look-ahead in bfloat16 autocast (several times
            faster on CPUs with AMX; values lose digits, so near-ties may flip). Meant for
            exploratory collection; evaluation should keep float32.
        threads: Python threads, of one torch thread each, that share a large batch's look-ahead
            (:meth:`action_values`); None: ``torch.get_num_threads()`` at each call. Any count gives the
            same values.

    Example:
        >>> from gtfp.envs import CrowdNavEnv
        >>> env = CrowdNavEnv(num_envs=3, seed=0, compile_step=False)
        >>> td = SARLPolicy(SARLValueNet())(env.reset())
        >>> td["robot", "action"].shape, td["robot", "action_index"].shape
        (torch.Size([3, 2]), torch.Size([3, 1]))
    """

    in_keys = [("robot", k) for k in ("position", "velocity", "goal", "radius", "v_pref")] + [
        ("humans", k) for k in ("position", "velocity", "radius", "next_velocity")] + ["episode_step"]
    out_keys = [("robot", "action"), ("robot", "action_index"), ("robot", "action_value")]

    def __init__(self, value_net: SARLValueNet, *, privileged: bool = True, epsilon: float = 0.0, gamma: float = 0.9,
                 config: CrowdNavConfig | None = None, generator: torch.Generator | None = None,
                 low_precision: bool = False, threads: int | None = None):
        super().__init__()
        if not isinstance(value_net, nn.Module):
            raise ValueError(f"SARLPolicy: value_net must be an nn.Module, got {type(value_net).__name__}")
        if not isinstance(privileged, bool):
            raise ValueError(f"SARLPolicy: privileged must be a bool, got {privileged!r}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"SARLPolicy: gamma must be in (0, 1], got {gamma!r}")
        self.value_net = value_net
        self.privileged, self.gamma = privileged, float(gamma)
        self.config = CrowdNavConfig() if config is None else config
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"SARLPolicy: threads must be None or an int >= 1, got {threads!r}")
        self.generator, self.low_precision, self.threads = generator, bool(low_precision), threads
        self.register_buffer("_epsilon", torch.zeros(()))
        self.epsilon = epsilon

    @property
    def epsilon(self) -> float:
        return float(self._epsilon)

    @epsilon.setter
    def epsilon(self, value: float) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
            raise ValueError(f"SARLPolicy: epsilon must be a number in [0, 1], got {value!r}")
        self._epsilon.fill_(float(value))

    def discount(self, v_pref: Tensor) -> Tensor:
        """CrowdNav's per-step discount ``gamma^(dt v_pref)``, shaped like ``v_pref``."""
        return torch.pow(torch.as_tensor(self.gamma, dtype=v_pref.dtype, device=v_pref.device),
                         self.config.time_step * v_pref)

    def action_values(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """The look-ahead value of every action: ``(values [*B, 81], actions [*B, 81, 2])``.

        A batch ``[N]`` of at least ``2 * CHUNK_ENVS`` envs runs the value network :data:`CHUNK_ENVS` envs a pass
        (the last pass takes the remainder): the ``[N, 81, H, 150]`` activations of one pass spill far out of the
        cache, and passes this size, aligned on multiples of it, give the one pass's values bit for bit on the
        machines measured (passes of one or two envs may differ in the last float32 bit: the GEMM's tail rows
        take another kernel). The look-ahead states and rewards are formed :data:`BLOCK_ENVS` envs at a time
        (elementwise, so any size gives the same values). On a CPU the blocks are shared among ``threads`` (see the
        class) Python threads of one torch thread each: small GEMMs split poorly across threads, whole blocks do
        not (``benchmarks/sarl_decisions.py``). A pass whose envs have all ended
        (``event`` not running: their actions go nowhere) is not run; its values are 0.
        """
        n = tensordict.batch_size[0] if tensordict.batch_dims == 1 else 0
        if n < 2 * CHUNK_ENVS:
            return self._action_values(tensordict)
        edges = [*range(0, n - n % CHUNK_ENVS - CHUNK_ENVS + 1, CHUNK_ENVS), n]
        chunks = list(zip(edges[:-1], edges[1:]))
        event = tensordict.get("event", None)
        live = None if event is None else (event.reshape(n, -1) == RUNNING).any(-1).tolist()
        chunks = [(a, b) for a, b in chunks if live is None or any(live[a:b])]
        per_block = BLOCK_ENVS // CHUNK_ENVS
        blocks = [chunks[i:i + per_block] for i in range(0, len(chunks), per_block)]
        actions = holonomic_action_space(tensordict.get(("robot", "v_pref")))  # [N, A, 2]
        values = torch.zeros(actions.shape[:-1], dtype=actions.dtype, device=actions.device)
        inputs = tensordict.select(*self.in_keys, strict=False)
        grad = torch.is_grad_enabled()
        threads = torch.get_num_threads() if self.threads is None else self.threads

        def score(block: list[tuple[int, int]]) -> None:
            start, stop = block[0][0], block[-1][1]
            with torch.set_grad_enabled(grad):
                reward, state, discount = self._lookahead(inputs[start:stop])
                for a, b in block:
                    value = self._value(state[a - start:b - start])
                    values[a:b] = reward[a - start:b - start] + discount[a - start:b - start] * value
        if actions.device.type != "cpu":
            for block in blocks:
                score(block)
            return values, actions
        with torch_threads(1):  # 4-env passes split poorly across threads, even when there is one block
            if threads > 1:
                list(_block_pool(threads).map(score, blocks))
            else:
                for block in blocks:
                    score(block)
        return values, actions

    def _lookahead(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """The rewards ``[*B, A]``, next joint states ``[*B, A, H, 13]`` and discounts ``[*B, 1]`` of every action."""
        get = tensordict.get
        cfg, dt = self.config, self.config.time_step
        position, goal = get(("robot", "position")), get(("robot", "goal"))
        radius, v_pref = get(("robot", "radius")), get(("robot", "v_pref"))
        h_pos, h_vel, h_rad = get(("humans", "position")), get(("humans", "velocity")), get(("humans", "radius"))
        actions = holonomic_action_space(v_pref)  # [*B, A, 2]
        reward, _, _ = step_outcome(
            position.unsqueeze(-2), actions, radius, goal.unsqueeze(-2),
            h_pos.unsqueeze(-3), h_vel.unsqueeze(-3), h_rad.squeeze(-1).unsqueeze(-2), get("episode_step"),
            time_step=dt, time_limit=cfg.time_limit, success_reward=cfg.success_reward,
            collision_penalty=cfg.collision_penalty, discomfort_dist=cfg.discomfort_dist,
            discomfort_penalty_factor=cfg.discomfort_penalty_factor,
        )  # [*B, A]
        h_next_vel = get(("humans", "next_velocity")) if self.privileged else h_vel
        state = robot_centric_features(
            position.unsqueeze(-2) + actions * dt, actions, goal.unsqueeze(-2), radius.unsqueeze(-2),
            v_pref.unsqueeze(-2), (h_pos + h_next_vel * dt).unsqueeze(-3), h_next_vel.unsqueeze(-3),
            h_rad.unsqueeze(-3),
        )  # [*B, A, H, 13]
        return reward, state, self.discount(v_pref)

    def _value(self, state: Tensor) -> Tensor:
        """``V`` of the next joint states ``[*B, A, H, 13] -> [*B, A]``, in the reward's float32."""
        with torch.autocast(state.device.type, dtype=torch.bfloat16, enabled=self.low_precision):
            return self.value_net(state).squeeze(-1).to(state.dtype)

    def _action_values(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """:meth:`action_values` in one pass."""
        reward, state, discount = self._lookahead(tensordict)
        return reward + discount * self._value(state), holonomic_action_space(tensordict.get(("robot", "v_pref")))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            values, actions = self.action_values(tensordict)
        if bool(values.isnan().all(-1).any()):
            raise ValueError("SARLPolicy: every action value is NaN for some env; the value network is not well trained")
        # first maximum, so ties go to stop; a NaN value never wins (CrowdNav compares with ``>``)
        index = values.nan_to_num(nan=-torch.inf).argmax(dim=-1, keepdim=True)
        position, goal = tensordict.get(("robot", "position")), tensordict.get(("robot", "goal"))
        at_goal = (goal - position).norm(dim=-1, keepdim=True) < tensordict.get(("robot", "radius"))
        index = torch.where(at_goal, torch.zeros_like(index), index)
        shape, device = index.shape, index.device
        explore = torch.rand(shape, generator=self.generator, device=device) < self._epsilon
        random = torch.randint(actions.shape[-2], shape, generator=self.generator, device=device)
        index = torch.where(explore, random, index)
        tensordict.set(self.out_keys[0], actions.gather(-2, index.unsqueeze(-1).expand(*index.shape, 2)).squeeze(-2))
        tensordict.set(self.out_keys[1], index)
        tensordict.set(self.out_keys[2], values.gather(-1, index))
        return tensordict

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, privileged: bool | None = None, epsilon: float = 0.0,
                        config: CrowdNavConfig | None = None, generator: torch.Generator | None = None,
                        map_location: Any = "cpu", threads: int | None = None) -> "SARLPolicy":
        """A policy from any checkpoint written by :func:`sarl_checkpoint` (the training recipe's
        snapshots and final weights, and ``gtfp/assets/sarl_expert.pt``).

        ``privileged``, ``config`` default to the values the network was trained with; ``threads`` as in the class. Only tensors and
        plain data are unpickled (``weights_only=True``): a file that holds anything else is refused with
        a ValueError naming it, since unpickling it could run code.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"SARLPolicy.from_checkpoint: no such file {path}")
        try:
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
        except pickle.UnpicklingError as err:
            raise ValueError(f"{path}: not a SARL checkpoint: {not_plain_data(err)}") from None
        except Exception as err:
            raise ValueError(f"{path}: not a SARL checkpoint (torch.load failed: {err})") from None
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
            raise ValueError(f"{path}: not a SARL checkpoint (format {got!r}, expected {CHECKPOINT_FORMAT!r})")
        net = SARLValueNet()
        try:
            net.load_state_dict(ckpt["value_net"])
        except (KeyError, RuntimeError) as err:
            raise ValueError(f"{path}: bad value_net entry: {err}") from None
        saved = ckpt["policy"]
        return cls(net, privileged=saved["privileged"] if privileged is None else privileged, epsilon=epsilon,
                   gamma=saved["gamma"], config=config or CrowdNavConfig.from_dict(saved["env_config"]),
                   generator=generator, threads=threads)


def not_plain_data(err: pickle.UnpicklingError) -> str:
    """Why ``torch.load(weights_only=True)`` refused a file, without torch's advice to retry unsafely."""
    found = re.search(r"GLOBAL (\S+) was not an allowed global", str(err))
    return (f"it holds something other than tensors and plain data{f' ({found.group(1)})' if found else ''}, "
            "refused because unpickling it could run code")


def sarl_checkpoint(policy: SARLPolicy, **extra: Any) -> dict[str, Any]:
    """The dict :meth:`SARLPolicy.from_checkpoint` reads (``torch.save`` it); ``extra`` entries ride along."""
    reserved = {"format", "value_net", "policy"} & set(extra)
    if reserved:
        raise ValueError(f"sarl_checkpoint: extra entries may not be named {sorted(reserved)}")
    return {
        "format": CHECKPOINT_FORMAT,
        "value_net": {k: v.detach().clone() for k, v in policy.value_net.state_dict().items()},
        "policy": {"privileged": policy.privileged, "gamma": policy.gamma,
                   "env_config": dataclasses.asdict(policy.config)},
        **extra,
    }
