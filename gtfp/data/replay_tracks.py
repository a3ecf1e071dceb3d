"""ETH-UCY pedestrian tracks as closed-loop replay episodes: a robot takes one pedestrian's place.

Each pedestrian whose track spans at least ``min_steps`` time steps becomes one episode: the robot
starts at the track's first position, its goal is the track's last one, and it has the track's
duration times ``1 + margin`` to get there, among every other pedestrian of the file replayed as
recorded (:class:`~gtfp.envs.replay.ReplayEnv` steps them). Files are read with
:mod:`gtfp.data.eth_ucy`'s parser and grid, so they are validated exactly as the forecasting windows.

Rules, and why:

* ``min_steps=20`` time steps present (7.6 s at 0.4 s): the 8 + 12 of the Trajectron++ windows, so
  every pedestrian with a full forecasting window in :func:`~gtfp.data.eth_ucy.load_eth_ucy` is an
  episode and no other is. Tracks are gap-free (the parser refuses gaps).
* budget ``ceil(recorded_steps * (1 + margin))`` steps, ``margin=0.5``: the recorded pedestrian
  itself finishes with a third of the budget to spare, so a robot that has to wait or detour for
  the crowd still can, while a robot that dawdles times out.
* excluded as too fast: ``path_length > v_pref * budget * dt``, with ``path_length`` the summed
  length of the recorded track's steps (float64). Following the pedestrian's own path at
  ``v_pref`` would not reach the goal within the budget, so the episode would measure the speed
  limit, not the crowd; a track that passes is always finished in time by a robot on the straight
  line at ``v_pref`` with no one around (never longer than the path).
* excluded as stationary: the goal closer than ``min_distance=1.0`` m to the start (checked after
  the speed rule). Standing pedestrians (25 of hotel's 122 test tracks are under 0.3 m) would
  otherwise be episodes won by standing still (success is the goal within the robot radius).
* excluded as in contact: another pedestrian present at the start with its centre closer than
  ``radius_sum`` (robot + human radius, :class:`~gtfp.envs.replay.ReplayConfig`'s 0.1 + 0.1 m) to
  the robot's (checked after the other rules). The env's first step would collide whatever the
  robot did; 2 of univ's 708 test episodes, none elsewhere (at 0.3 + 0.3 m, 10-25 % of hotel's,
  univ's, zara1's and zara2's: :mod:`gtfp.envs.replay`).

Human slots: every pedestrian of a file is given a slot by first-fit in order of appearance, a
slot being reused only after a free time step (its previous occupant's last step + 2 at the
earliest), so a slot's run of consecutive ``True`` in ``("humans", "path_mask")`` is always one
pedestrian and a velocity across two present steps never mixes two people. ``H`` is the largest
number of slots of a selected file (about the most pedestrians present at once: 75 in univ's
students001 against the 383 distinct pedestrians one episode may meet). The robot's own pedestrian
is masked out of its slot for its whole track.

Keys of the episodes, ``E`` episodes, ``T = max budget + 1`` time steps (the budget's steps and the
start), ``H`` human slots; positions float32, metres in the file's frame (as :mod:`gtfp.data.eth_ucy`):

===============================  ==================  ==============================================
``("robot", "start")``           ``[E, 2]``          the pedestrian's first position
``("robot", "goal")``            ``[E, 2]``          its last position
``("robot", "path")``            ``[E, T, 2]``       its recorded positions from the start, the goal
                                                     repeated after the track ends
``("robot", "path_mask")``       ``[E, T]``          True on the recorded track
``("humans", "path")``           ``[E, T, H, 2]``    the other pedestrians, per slot; 0 where absent
``("humans", "path_mask")``      ``[E, T, H]``       True where the slot's pedestrian is present
``"budget"``                     ``[E]`` int64       steps before the episode times out
``"recorded_steps"``             ``[E]`` int64       the track's steps (its duration / dt)
``"scene_id"``                   ``[E]`` int64       index of the file in :func:`eth_ucy_files`
``"ped_id"``                     ``[E]`` int64       the robot's pedestrian id in its file
``"frame"``                      ``[E]`` int64       frame id of the start
===============================  ==================  ==============================================

Frames past a file's end are absent. Splits are the files' own: ``split="test"`` of scene ``s``
is its held-out recording (leave-one-scene-out), ``"val"`` and ``"train"`` the other scenes' parts.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict

from gtfp.data.eth_ucy import FRAME, PED_ID, SCENE_ID, _grid, _Grid, eth_ucy_files
from gtfp.envs.replay import HUMAN_RADIUS, ROBOT_RADIUS
from gtfp.keys import HUMANS, ROBOT

__all__ = ["BUDGET", "RECORDED_STEPS", "ReplayEpisodes", "replay_episodes"]

BUDGET = "budget"
RECORDED_STEPS = "recorded_steps"


class ReplayEpisodes(NamedTuple):
    """What :func:`replay_episodes` returns: the selected episodes and how many tracks each rule kept out."""

    episodes: TensorDict
    """The selected episodes ``[E]`` (keys in the module docstring)."""
    eligible: int
    """Tracks that passed every rule (``E`` of them selected)."""
    too_fast: int
    """Long enough tracks excluded because their path is longer than ``v_pref * budget * dt``."""
    stationary: int
    """Long enough tracks, not too fast, whose goal is closer than ``min_distance`` to their start."""
    in_contact: int
    """Long enough tracks, neither too fast nor stationary, that start within ``radius_sum`` of someone."""


class _Tracks(NamedTuple):
    """The eligible tracks of one file grid and its human slots."""

    grid: _Grid
    cols: np.ndarray  # [K] pedestrian columns
    first: np.ndarray  # [K] time index of the start
    steps: np.ndarray  # [K] recorded steps
    budget: np.ndarray  # [K]
    slot: np.ndarray  # [P] slot of every pedestrian of the file
    slots: int


def _slots(first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """First-fit slots ``[P]`` for tracks ``[first, last]``, with a free step between two tracks of a slot."""
    free: list[int] = []  # per slot, the first time step a new track may start
    slot = np.empty(len(first), dtype=np.int64)
    for p in np.lexsort((np.arange(len(first)), first)):
        s = next((i for i, t in enumerate(free) if t <= first[p]), len(free))
        free[s:s + 1] = [int(last[p]) + 2]
        slot[p] = s
    return slot


def _tracks(grid: _Grid, min_steps: int, margin: float, v_pref: float, min_distance: float, radius_sum: float,
            dt: float) -> tuple[_Tracks, int, int, int]:
    """The eligible tracks of ``grid`` and the counts of too fast, stationary and in-contact ones."""
    occupied = grid.occupied
    length = occupied.sum(0)
    first = occupied.argmax(0)
    last = first + length - 1
    cols = np.flatnonzero(length >= min_steps)
    steps = length[cols] - 1
    budget = np.ceil(np.round(steps * (1.0 + margin), 9)).astype(np.int64)
    filled = grid.filled[:, cols].astype(np.float64)  # constant outside each track: its steps sum to 0 there
    path_length = np.linalg.norm(np.diff(filled, axis=0), axis=-1).sum(0)
    too_fast = path_length > v_pref * budget * dt
    track = np.arange(len(cols))
    distance = np.linalg.norm(filled[last[cols], track] - filled[first[cols], track], axis=-1)
    stationary = ~too_fast & (distance < min_distance)
    start = first[cols]  # [K]
    others = occupied[start].copy()  # [K, P] present at each track's start, itself excluded
    others[track, cols] = False
    gap = np.linalg.norm(grid.filled[start].astype(np.float64) - filled[start, track][:, None], axis=-1)  # [K, P]
    in_contact = ~too_fast & ~stationary & (others & (gap < radius_sum)).any(-1)
    keep = ~too_fast & ~stationary & ~in_contact
    slot = _slots(first, last)
    found = _Tracks(grid, cols[keep], start[keep], steps[keep], budget[keep], slot, int(slot.max(initial=-1)) + 1)
    return found, int(too_fast.sum()), int(stationary.sum()), int(in_contact.sum())


def _check(name: str, value, ok: bool, rule: str) -> None:
    """Raise naming the argument ``name`` and its ``rule`` unless ``ok``."""
    if not ok:
        raise ValueError(f"replay_episodes: {name} must be {rule}, got {value!r}")


def replay_episodes(
    root: str | Path,
    scene: str,
    split: str,
    *,
    count: int | None = None,
    seed: int = 0,
    min_steps: int = 20,
    margin: float = 0.5,
    v_pref: float = 1.0,
    min_distance: float = 1.0,
    radius_sum: float = ROBOT_RADIUS + HUMAN_RADIUS,
    at_most: bool = False,
    dt: float = 0.4,
    frame_step: int = 10,
) -> ReplayEpisodes:
    """The replay episodes of ``root/scene/split/*.txt``: all eligible tracks, or a seeded subset.

    Args:
        count: how many episodes to select (all eligible when None); a fixed subset for each
            ``seed``, in file and pedestrian order.
        min_steps, margin, v_pref, min_distance, radius_sum: the rules of the module docstring;
            ``v_pref`` is the robot's (:class:`~gtfp.envs.replay.ReplayConfig`'s ``robot_v_pref``,
            1 m/s), ``radius_sum`` its robot + human radius.
        at_most: ``count`` is an upper bound: all eligible tracks when fewer (eth has 7).
        dt: seconds per time step (0.4 s: ``frame_step`` frames at 25 fps).
        frame_step: frame-id spacing of consecutive observations of a track.

    Raises ValueError when no track, or fewer than ``count``, is eligible.

    >>> import shutil, tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> (root / "toy" / "test").mkdir(parents=True)
    >>> rows = [f"{10 * t}\\t{p}\\t{0.3 * t}\\t{float(p)}" for t in range(21) for p in (1, 2)]
    >>> _ = (root / "toy" / "test" / "walk.txt").write_text("\\n".join(rows))
    >>> found = replay_episodes(root, "toy", "test")
    >>> found.episodes["humans", "path"].shape, found.episodes["budget"].tolist(), found.too_fast
    (torch.Size([2, 31, 2, 2]), [30, 30], 0)
    >>> shutil.rmtree(root)
    """
    _check("min_steps", min_steps, isinstance(min_steps, int) and not isinstance(min_steps, bool) and min_steps >= 2,
           "an int >= 2 (a track needs a step)")
    for name, value in (("margin", margin), ("min_distance", min_distance), ("radius_sum", radius_sum)):
        _check(name, value, isinstance(value, (int, float)) and math.isfinite(value) and value >= 0, "a finite number >= 0")
    for name, value in (("v_pref", v_pref), ("dt", dt)):
        _check(name, value, isinstance(value, (int, float)) and math.isfinite(value) and value > 0, "a finite number > 0")
    _check("count", count, count is None or (isinstance(count, int) and not isinstance(count, bool) and count >= 1),
           "None or an int >= 1")
    _check("at_most", at_most, isinstance(at_most, bool), "a bool")
    files = eth_ucy_files(root, scene, split)
    grids = [(i, _grid(path, frame_step)) for i, path in enumerate(files)]
    found = [(i, *_tracks(g, min_steps, margin, v_pref, min_distance, radius_sum, dt))
             for i, g in grids if g is not None]
    too_fast, stationary, in_contact = (sum(f[k] for f in found) for k in (2, 3, 4))
    eligible = sum(len(tr.cols) for _, tr, *_ in found)
    if at_most and count is not None:
        count = min(count, eligible)
    if eligible == 0 or (count is not None and count > eligible):
        need = "at least one" if count is None else f"count={count}"
        raise ValueError(f"replay_episodes: {scene}/{split} has {eligible} eligible tracks, {need} needed "
                         f"({too_fast} too fast, {stationary} stationary and {in_contact} in contact excluded)")
    if count is None:
        chosen = np.arange(eligible)
    else:
        generator = torch.Generator().manual_seed(seed)
        chosen = np.sort(torch.randperm(eligible, generator=generator)[:count].numpy())
    offsets = np.cumsum([0] + [len(tr.cols) for _, tr, *_ in found])
    picks = [(i, tr, chosen[(chosen >= a) & (chosen < b)] - a) for (i, tr, *_), a, b in zip(found, offsets, offsets[1:])]
    picks = [(i, tr, rows) for i, tr, rows in picks if len(rows)]
    n_t = int(max(tr.budget[rows].max() for _, tr, rows in picks)) + 1
    n_h = max(tr.slots for _, tr, _ in picks)
    episodes = torch.cat([_episodes(i, tr, rows, n_t, n_h, frame_step) for i, tr, rows in picks])
    return ReplayEpisodes(episodes, eligible, too_fast, stationary, in_contact)


def _episodes(file_index: int, tracks: _Tracks, rows: np.ndarray, n_t: int, n_h: int,
              frame_step: int) -> TensorDict:
    """The episodes of tracks ``rows`` of one file, ``T = n_t`` steps and ``H = n_h`` slots."""
    e = len(rows)
    grid = tracks.grid
    n_file = grid.occupied.shape[0]
    cols, first = tracks.cols[rows], tracks.first[rows]
    steps, budget = tracks.steps[rows], tracks.budget[rows]
    frame0, ped_ids = grid.frame0, grid.ped_ids
    t, p = np.nonzero(grid.occupied)
    slot_pos = np.zeros((n_file, n_h, 2), np.float32)
    slot_mask = np.zeros((n_file, n_h), bool)
    slot_pos[t, tracks.slot[p]] = grid.filled[t, p]
    slot_mask[t, tracks.slot[p]] = True
    k = np.arange(n_t)
    times = first[:, None] + k  # [E, T]
    in_window = (k <= budget[:, None]) & (times < n_file)
    clipped = np.minimum(times, n_file - 1)
    humans_mask = slot_mask[clipped] & in_window[..., None]  # [E, T, H]
    own = k <= steps[:, None]  # the robot's pedestrian's own steps, in its slot
    humans_mask[np.arange(e)[:, None], k, tracks.slot[cols][:, None]] &= ~own
    humans = np.where(humans_mask[..., None], slot_pos[clipped], np.float32(0.0))
    path = grid.filled[clipped, cols[:, None]]  # clamped: the goal after the track
    path_mask = own
    path_t = torch.from_numpy(np.ascontiguousarray(path))
    return TensorDict(
        {
            ROBOT: {"start": path_t[:, 0].clone(), "goal": path_t[torch.arange(e), torch.from_numpy(steps)].clone(),
                    "path": path_t, "path_mask": torch.from_numpy(path_mask)},
            HUMANS: {"path": torch.from_numpy(humans), "path_mask": torch.from_numpy(humans_mask)},
            BUDGET: torch.from_numpy(budget.astype(np.int64)),
            RECORDED_STEPS: torch.from_numpy(steps.astype(np.int64)),
            SCENE_ID: torch.full((e,), file_index, dtype=torch.int64),
            PED_ID: torch.from_numpy(ped_ids[cols].astype(np.int64)),
            FRAME: torch.from_numpy((frame0 + first * frame_step).astype(np.int64)),
        },
        batch_size=[e],
    )
