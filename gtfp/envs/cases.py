"""CrowdNav's cases: sampled training cases and its exact fixed val/test cases.

:func:`sample_cases` draws training cases by vectorised rejection sampling under CrowdNav's
rules, from a counter-based hash so env ``i``'s ``k``-th episode depends only on
``(seed, i, k)``, never on when other envs reset. :func:`crowdnav_cases` regenerates CrowdNav's
fixed cases with numpy's legacy RNG in its draw order, so its test cases are CrowdNav's own.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor

from gtfp.envs.config import SCENARIOS, CrowdNavConfig

__all__ = ["SPLITS", "crowdnav_cases", "sample_cases"]

SPLITS = {"val": (0, 100), "test": (1000, 500), "train": (2000, 2**32 - 1 - 2000)}
"""CrowdNav's seed offset and number of fixed cases per split (case k uses seed offset + k)."""


# ----------------------------------------------------------------------------- training cases

_M32 = 0xFFFFFFFF
_CANDIDATES = 8
"""Proposals per human per rejection round; with CrowdNav's defaults a round rarely rejects all."""
_MAX_ROUNDS = 64
_ATTR, _SIDE, _START, _GOAL = range(4)


def _mix32(x):
    """A 32-bit integer finaliser with full avalanche (multipliers < 2**31: no int64 overflow).

    Works on Python ints and int64 tensors holding values in ``[0, 2**32)``.
    """
    x = x ^ (x >> 16)
    x = (x * 0x21F0AAAD) & _M32
    x = x ^ (x >> 15)
    x = (x * 0x735A2D97) & _M32
    return x ^ (x >> 15)


def _episode_keys(seed: int, env_index: Tensor, episode: Tensor) -> tuple[Tensor, Tensor]:
    """Two independent 32-bit hash lanes per ``(seed, env index, episode index)``, each ``[M]``."""
    lanes = []
    for salt in (0x2545F491, 0x9E3779B9):
        key = _mix32(_mix32(_mix32(salt ^ (seed & _M32)) ^ ((seed >> 32) & _M32)))
        key = _mix32(key ^ (env_index & _M32))
        key = _mix32(key ^ (episode & _M32))
        lanes.append(_mix32(key ^ ((episode >> 32) & _M32)))
    return lanes[0], lanes[1]


def _uniform(keys: tuple[Tensor, Tensor], counter: Tensor) -> Tensor:
    """Float64 draws in ``[0, 1)``, ``[M, *counter.shape]``: draw ``counter`` of each episode ``keys``.

    Counter-based, so a draw depends on nothing but the episode and its counter. The second lane
    keeps two episodes whose first lanes collide (32 bits) from sharing a case.
    """
    c = _mix32((counter ^ 0x68E31DA4) & _M32)
    shape = (-1,) + (1,) * counter.dim()
    bits = _mix32(keys[0].view(shape) ^ c) ^ keys[1].view(shape)
    return bits.to(torch.float64) * 2.0**-32


def _counter(stage: int, human, rnd, candidate, component, device) -> Tensor:
    """The distinct draw index of ``(stage, human, round, candidate, component)`` (broadcasting)."""
    t = lambda x: torch.as_tensor(x, dtype=torch.int64, device=device)  # noqa: E731
    return (((t(stage) * 4096 + t(human)) * _MAX_ROUNDS + t(rnd)) * _CANDIDATES + t(candidate)) * 3 + t(component)


def sample_cases(config: CrowdNavConfig, seed: int, env_index: Tensor, episode: Tensor) -> dict[str, Tensor]:
    """Training cases by vectorised rejection sampling under CrowdNav's rules, float64.

    ``env_index, episode [M]`` int64 pick the counter-based draws. Humans are placed in order
    (human ``h`` is tested against the robot and humans ``< h``, as in CrowdNav), each taking
    the first of ``_CANDIDATES`` proposals that passes; proposals for every human are drawn in
    one op, and a case whose proposals all fail draws a further round for that human only.
    Returns ``position, goal [M, H, 2]`` and ``radius, v_pref [M, H, 1]``.
    """
    device, m, h_num = env_index.device, env_index.shape[0], config.human_num
    if h_num > 4096:
        raise ValueError(f"sample_cases: human_num must be <= 4096, got {h_num}")
    keys = _episode_keys(seed, env_index, episode)
    f64 = dict(dtype=torch.float64, device=device)
    humans = torch.arange(h_num, device=device)
    cand = torch.arange(_CANDIDATES, device=device)
    radius = torch.full((m, h_num), config.human_radius, **f64)
    v_pref = torch.full((m, h_num), config.human_v_pref, **f64)
    if config.randomize_attributes:  # CrowdNav's sample_random_attributes: U(0.5, 1.5), U(0.3, 0.5)
        u = _uniform(keys, _counter(_ATTR, humans[:, None], 0, 0, torch.arange(2, device=device), device))
        v_pref, radius = 0.5 + u[..., 0], 0.3 + 0.2 * u[..., 1]
    circle = config.scenario == "circle_crossing"
    w = config.square_width

    def proposals(stage: int, human, rnd) -> Tensor:  # [M, *human.shape, K, 2]
        human = torch.as_tensor(human, device=device)
        u = _uniform(keys, _counter(stage, human[..., None, None], rnd, cand[:, None], torch.arange(3, device=device), device))
        if circle:
            vp = v_pref[:, human, None]
            angle = u[..., 0] * np.pi * 2
            return torch.stack([config.circle_radius * torch.cos(angle) + (u[..., 1] - 0.5) * vp,
                                config.circle_radius * torch.sin(angle) + (u[..., 2] - 0.5) * vp], -1)
        s = side[:, human, None] * (1.0 if stage == _START else -1.0)
        return torch.stack([u[..., 0] * w * 0.5 * s, (u[..., 1] - 0.5) * w], -1)

    if not circle:
        side = torch.where(_uniform(keys, _counter(_SIDE, humans, 0, 0, 0, device)) > 0.5, -1.0, 1.0)
    first = {_START: proposals(_START, humans, 0)}  # [M, H, K, 2]
    if not circle:
        first[_GOAL] = proposals(_GOAL, humans, 0)

    pos = torch.empty(m, h_num, 2, **f64)
    goal = torch.empty(m, h_num, 2, **f64)
    placed_pos = torch.tensor(config.robot_start, **f64).expand(m, 1, 2)
    placed_goal = torch.tensor(config.robot_goal, **f64).expand(m, 1, 2)
    placed_r = torch.full((m, 1), config.robot_radius, **f64)
    rows = torch.arange(m, device=device)
    for h in range(h_num):  # sequential by construction: human h is tested against humans < h
        min_dist = (radius[:, h, None] + placed_r + config.discomfort_dist).unsqueeze(1)  # [M, 1, h + 1]

        def clear(p: Tensor, fixed: Tensor) -> Tensor:  # [M, K, 2] against [M, h + 1, 2] -> [M, K]
            return ((p.unsqueeze(2) - fixed.unsqueeze(1)).norm(dim=-1) >= min_dist).all(-1)

        def first_clear(stage: int, check) -> Tensor:
            p = first[stage][:, h]
            ok = check(p)
            found = ok.any(-1)
            out = p[rows, ok.to(torch.int8).argmax(-1)]
            rnd = 1
            while not bool(found.all()):
                if rnd == _MAX_ROUNDS:
                    raise RuntimeError(
                        f"sample_cases: could not place human {h} clear of the others in "
                        f"{_MAX_ROUNDS * _CANDIDATES} proposals; human_num={h_num} is too dense for "
                        f"this {config.scenario} case")
                p = proposals(stage, h, rnd)
                ok = check(p)
                new = ~found & ok.any(-1)
                out = torch.where(new.unsqueeze(-1), p[rows, ok.to(torch.int8).argmax(-1)], out)
                found, rnd = found | new, rnd + 1
            return out

        if circle:
            pos[:, h] = first_clear(_START, lambda p: clear(p, placed_pos) & clear(p, placed_goal))
            goal[:, h] = -pos[:, h]
        else:
            pos[:, h] = first_clear(_START, lambda p: clear(p, placed_pos))
            goal[:, h] = first_clear(_GOAL, lambda p: clear(p, placed_goal))
        placed_pos = torch.cat([placed_pos, pos[:, h, None]], 1)
        placed_goal = torch.cat([placed_goal, goal[:, h, None]], 1)
        placed_r = torch.cat([placed_r, radius[:, h, None]], 1)
    return dict(position=pos, goal=goal, radius=radius.unsqueeze(-1), v_pref=v_pref.unsqueeze(-1))


# ----------------------------------------------------------------------------- CrowdNav's fixed cases


def crowdnav_cases(scenario: str = "circle_crossing", split: str = "test", count: int | None = None,
                   *, config: CrowdNavConfig | None = None) -> TensorDict:
    """CrowdNav's fixed cases, regenerated exactly with numpy's legacy RNG.

    Case ``k`` of ``split`` reseeds ``np.random.RandomState(offset + k)`` (test 1000, val 0,
    train 2000) and draws humans in CrowdNav's order: per human, the random attributes first when
    ``randomize_attributes``, then rejection sampling against ``[robot] + humans placed so far``
    (circle crossing: 3 draws per attempt, start and goal both tested; square crossing: a side
    draw, then start attempts tested on positions, then goal attempts tested on goals).
    ``scenario`` overrides ``config.scenario`` (CrowdNav's ``test_sim`` / ``train_val_sim``).

    Returns a float64 TensorDict ``[count]`` with ``("humans", "position" | "goal")`` ``[count, H, 2]``,
    ``("humans", "radius" | "v_pref")`` ``[count, H, 1]`` and ``"seed"`` ``[count]``.

    Example:
        >>> cases = crowdnav_cases("circle_crossing", "test", 2)
        >>> cases["seed"].tolist(), [round(x, 6) for x in cases["humans", "position"][0, 0].tolist()]
        ([1000, 1001], [-2.662556, -2.837985])
    """
    config = config or CrowdNavConfig()
    if scenario not in SCENARIOS:
        raise ValueError(f"crowdnav_cases: scenario must be one of {SCENARIOS}, got {scenario!r}")
    if split not in SPLITS:
        raise ValueError(f"crowdnav_cases: split must be one of {sorted(SPLITS)}, got {split!r}")
    offset, size = SPLITS[split]
    if count is None:
        if split == "train":
            raise ValueError("crowdnav_cases: count is required for split 'train'")
        count = size
    if isinstance(count, bool) or not isinstance(count, int) or not 0 < count <= size:
        raise ValueError(f"crowdnav_cases: count must be an int in [1, {size}] for split {split!r}, got {count!r}")
    h_num = config.human_num
    pos, goal = np.zeros((count, h_num, 2)), np.zeros((count, h_num, 2))
    radius, v_pref = np.full((count, h_num), config.human_radius), np.full((count, h_num), config.human_v_pref)
    for k in range(count):  # one-off generation, sequential by definition of the legacy stream
        rng = np.random.RandomState(offset + k)
        agents = [(config.robot_start, config.robot_goal, config.robot_radius)]
        for h in range(h_num):
            if config.randomize_attributes:
                v_pref[k, h] = rng.uniform(0.5, 1.5)
                radius[k, h] = rng.uniform(0.3, 0.5)
            if scenario == "circle_crossing":
                while True:
                    angle = rng.random_sample() * np.pi * 2
                    nx = (rng.random_sample() - 0.5) * v_pref[k, h]
                    ny = (rng.random_sample() - 0.5) * v_pref[k, h]
                    p = (config.circle_radius * np.cos(angle) + nx, config.circle_radius * np.sin(angle) + ny)
                    if not any(_near(p, a_pos, radius[k, h] + a_r + config.discomfort_dist)
                               or _near(p, a_goal, radius[k, h] + a_r + config.discomfort_dist)
                               for a_pos, a_goal, a_r in agents):
                        break
                g = (-p[0], -p[1])
            else:
                sign = -1 if rng.random_sample() > 0.5 else 1
                w = config.square_width
                while True:
                    p = (rng.random_sample() * w * 0.5 * sign, (rng.random_sample() - 0.5) * w)
                    if not any(_near(p, a_pos, radius[k, h] + a_r + config.discomfort_dist) for a_pos, _, a_r in agents):
                        break
                while True:
                    g = (rng.random_sample() * w * 0.5 * -sign, (rng.random_sample() - 0.5) * w)
                    if not any(_near(g, a_goal, radius[k, h] + a_r + config.discomfort_dist) for _, a_goal, a_r in agents):
                        break
            pos[k, h], goal[k, h] = p, g
            agents.append((p, g, radius[k, h]))
    return TensorDict(
        {
            ("humans", "position"): torch.from_numpy(pos),
            ("humans", "goal"): torch.from_numpy(goal),
            ("humans", "radius"): torch.from_numpy(radius).unsqueeze(-1),
            ("humans", "v_pref"): torch.from_numpy(v_pref).unsqueeze(-1),
            "seed": torch.arange(offset, offset + count, dtype=torch.int64),
        },
        batch_size=[count],
    )


def _near(p, q, min_dist: float) -> bool:
    """CrowdNav's strict rejection test ``||p - q|| < min_dist``."""
    return bool(np.linalg.norm((p[0] - q[0], p[1] - q[1])) < min_dist)
