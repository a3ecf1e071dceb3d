"""ETH-UCY pedestrian windows in the shared key contract, each pedestrian in turn as the robot.

The paper evaluates on ETH-UCY by letting every fully observed pedestrian act as the "robot" and
the other pedestrians of its file as the "humans". A window is ``history`` observed plus
``horizon`` future steps at stride 1; the robot must be present at all of them (the
Trajectron++ evaluation protocol: full 8-step history, 12-step future), the humans are everyone
else present at any of them. Files are the Social-GAN text format (``frame ped x y`` per line,
whitespace separated, metres, frame ids 10 apart per 0.4 s step).

Each file is put on a dense ``[frames, peds]`` occupancy grid with numpy, and all of its windows
are gathered from that grid at once: the largest splits load in 1-3 s on a busy 2-core CPU
(mostly writing the ~450 MB of 92-slot padding; about 1 s with ``max_neighbors=16``). The grid
costs ~25 bytes a cell at its peak, so a file whose grid would exceed ``max(2**24, 1024 * rows)``
cells is refused before anything is allocated (a mistyped frame 1e13 would ask for terabytes);
the standard files need at most 107 cells a row and 0.7 M cells.

Frame and pedestrian ids are read as exact int64 (``780``, ``1.0`` and ``780.000000`` alike; ids
that differ only past 2**53 stay apart), coordinates as float64. Each file is moved in float64,
before the float32 cast, by the multiple of 1024 m nearest the middle of its coordinate range, per
axis: UTM-sized coordinates (5e5, 4.5e6 m) keep ~0.1 mm resolution instead of losing up to 0.5 m,
and files centred within 512 m of their origin, as every standard one, are not moved at all.

Keys (see :mod:`gtfp.keys`), ``B`` windows, ``H`` human slots, all positions world-frame metres
(each file's own origin, moved only as above, not centred):

==============================  ==================  =============================================
``("robot", "history")``        ``[B, Th, 2]``      robot positions t-Th+1..t
``("robot", "future")``         ``[B, Tf, 2]``      robot positions t+1..t+Tf
``("robot", "goal")``           ``[B, 2]``          its last future position (planner-private)
``("robot", "velocity")``       ``[B, 2]``          (p_t - p_{t-1}) / dt, from observed points only
``("humans", "history")``       ``[B, H, Th, 2]``   humans' positions, nearest-in-time fill outside
                                                    their track, the robot's position in empty slots
``("humans", "history_mask")``  ``[B, H, Th]``      True where the human is observed
``("humans", "future")``        ``[B, H, Tf, 2]``   same for the future
``("humans", "future_mask")``   ``[B, H, Tf]``      True where the human exists
``("humans", "velocity")``      ``[B, H, 2]``       backward difference at t, 0 unless seen at t-1, t
``("humans", "ped_id")``        ``[B, H]``          pedestrian id in its file, -1 for empty slots
``"scene_id"``                  ``[B]``             index of the file in :func:`eth_ucy_files`
``"frame"``                     ``[B]``             frame id of the current step t
``"ped_id"``                    ``[B]``             the robot's pedestrian id in its file
==============================  ==================  =============================================

Human slots are sorted by distance to the robot at the current step (using the nearest-in-time
position for humans not present then); ``max_neighbors`` keeps the nearest that many.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from gtfp.data.augment import random_rotation
from gtfp.keys import HUMANS, HUMANS_FUTURE_MASK, HUMANS_HISTORY_MASK, ROBOT

__all__ = ["FRAME", "HUMANS_PED_ID", "PED_ID", "SCENE_ID", "eth_ucy_files", "forecastable", "load_eth_ucy"]

HUMANS_PED_ID = (HUMANS, "ped_id")
SCENE_ID = "scene_id"
FRAME = "frame"
PED_ID = "ped_id"

_MIN_GRID_CELLS = 2**24
_GRID_CELLS_PER_ROW = 1024
_ORIGIN_STEP = 1024.0


def eth_ucy_files(root: str | Path, scene: str, split: str) -> list[Path]:
    """The ``.txt`` files of ``root/scene/split`` in the order that ``"scene_id"`` indexes.

    Raises FileNotFoundError listing the available scenes or splits when one is missing.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"ETH-UCY root {root} is not a directory")
    scenes = sorted(p.name for p in root.iterdir() if p.is_dir())
    if scene not in scenes:
        raise FileNotFoundError(f"no scene {scene!r} under {root}; available scenes: {', '.join(scenes) or 'none'}")
    splits = sorted(p.name for p in (root / scene).iterdir() if p.is_dir())
    if split not in splits:
        raise FileNotFoundError(
            f"no split {split!r} in {root / scene}; available splits: {', '.join(splits) or 'none'}"
        )
    files = sorted((root / scene / split).glob("*.txt"))
    if not files:
        raise FileNotFoundError(f"no .txt files in {root / scene / split}")
    return files


@dataclass(frozen=True)
class _Grid:
    """One file on a dense grid of ``T`` time steps by ``P`` pedestrians."""

    frame0: int
    ped_ids: np.ndarray  # [P] int64
    occupied: np.ndarray  # [T, P] bool
    filled: np.ndarray  # [T, P, 2] float32, clamped in time to the track outside it


def _integer(text: str) -> int | None:
    """The int64 that ``text`` writes exactly (``780``, ``780.000000``, ``7.8e2``), else None.

    Read as a decimal, not a float: ids differing past 2**53 stay distinct, and
    ``1.0000000000000001`` is no integer.
    """
    try:
        value = Decimal(text)
    except InvalidOperation:
        return None
    if not value.is_finite() or value.adjusted() > 18 or value != value.to_integral_value():
        return None
    value = int(value)
    return value if -(2**63) <= value < 2**63 else None


def _reject_non_numeric(path: Path, lines: list[str], line_no: np.ndarray, body: list[list[str]]) -> None:
    """Raise naming the first line with a value that is no number at all."""
    for n, row in zip(line_no, body):
        for tok in row:
            try:
                float(tok)
            except ValueError:
                raise ValueError(f"{path}, line {n}: non-numeric value {tok!r} in {lines[n - 1]!r}") from None


def _parse(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frames ``[N]`` and pedestrian ids ``[N]`` (int64), positions ``[N, 2]`` (float64) and the
    rows' 1-based line numbers ``[N]``.

    Every coordinate must be a number that float32 holds (positions are stored in float32; 1e39
    is finite as text and infinite there), every frame and id an int64, and a file must be text.
    """
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text file of 'frame ped x y' lines ({err.reason} at byte {err.start})") from None
    rows = [line.split() for line in lines]
    ncols = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    bad = np.flatnonzero((ncols != 0) & (ncols != 4))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{path}, line {i + 1}: expected 4 columns (frame ped x y), got {ncols[i]}: {lines[i]!r}")
    line_no = np.flatnonzero(ncols) + 1
    body = [rows[n - 1] for n in line_no]
    integers = {tok: _integer(tok) for tok in {tok for row in body for tok in row[:2]}}
    try:
        xy = np.array([tok for row in body for tok in row[2:]], dtype=np.float64).reshape(-1, 2)
    except ValueError:
        _reject_non_numeric(path, lines, line_no, body)
        raise
    if None in integers.values():
        _reject_non_numeric(path, lines, line_no, body)
    bad = np.flatnonzero(~(np.abs(xy) <= np.finfo(np.float32).max).all(1))
    if bad.size:
        n = int(line_no[bad[0]])
        raise ValueError(f"{path}, line {n}: a value that is not finite in float32 in {lines[n - 1]!r}")
    for n, row in zip(line_no, body):
        if integers[row[0]] is None or integers[row[1]] is None:
            raise ValueError(
                f"{path}, line {n}: frame and pedestrian ids must be integers in int64 range, got {lines[n - 1]!r}"
            )
    frame = np.array([integers[row[0]] for row in body], dtype=np.int64)
    ped = np.array([integers[row[1]] for row in body], dtype=np.int64)
    return frame, ped, xy, line_no


def _check_span(path: Path, frame: np.ndarray, line_no: np.ndarray, frame_step: int, n_peds: int) -> None:
    """Refuse a file whose dense grid would dwarf the file itself, naming the widest frame gap."""
    first, last = int(frame.min()), int(frame.max())
    steps = (last - first) // frame_step + 1
    limit = max(_MIN_GRID_CELLS, _GRID_CELLS_PER_ROW * len(frame))
    if steps * n_peds <= limit:
        return
    times = np.unique(frame)
    gaps = np.diff(times).view(np.uint64)  # exact: sorted, so every true gap lies in [0, 2**64)
    i = int(np.argmax(gaps))
    before, after = int(times[i]), int(times[i + 1])
    raise ValueError(
        f"{path}, line {line_no[np.argmax(frame == after)]}: frame {after} follows frame {before} "
        f"(line {line_no[np.argmax(frame == before)]}) with no frame between; frames {first}..{last} "
        f"({steps} steps of {frame_step}) for {n_peds} pedestrians make a grid of {steps * n_peds} cells, "
        f"over the {limit} allowed for {len(frame)} rows"
    )


def _origin(xy: np.ndarray) -> np.ndarray:
    """Per axis, the multiple of 1024 m nearest the middle of the coordinates ``[N, 2]``.

    Subtracted in float64 before the float32 cast, it keeps far-off coordinates (UTM) to ~0.1 mm.
    A power-of-two step makes it +0.0 for any file centred within 512 m of its origin, and
    ``x - 0.0`` is ``x`` bit for bit, so such files load exactly as without it.
    """
    middle = (xy.min(0) + xy.max(0)) / 2
    return np.round(middle / _ORIGIN_STEP) * _ORIGIN_STEP + 0.0  # + 0.0 turns -0.0 into +0.0


def _grid(path: Path, frame_step: int) -> _Grid | None:
    """Validate one file's tracks (gap-free, ``frame_step`` apart) and lay them on a grid."""
    frame, ped, xy, line_no = _parse(path)
    if not len(frame):
        warnings.warn(f"{path} holds no observation; it is skipped", stacklevel=3)
        return None
    ped_ids, p = np.unique(ped, return_inverse=True)
    _check_span(path, frame, line_no, frame_step, len(ped_ids))
    order = np.lexsort((line_no, frame, ped))
    same = ped[order][1:] == ped[order][:-1]
    step = np.diff(frame[order])
    bad = np.flatnonzero(same & (step != frame_step))
    if bad.size:
        a, b = order[bad], order[bad + 1]
        i = int(np.argmin(np.maximum(line_no[a], line_no[b])))
        a, b = int(a[i]), int(b[i])
        if frame[a] == frame[b]:
            raise ValueError(
                f"{path}, line {line_no[b]}: duplicate row, pedestrian {ped[b]} at frame {frame[b]} "
                f"is already on line {line_no[a]}"
            )
        raise ValueError(
            f"{path}, line {line_no[b]}: pedestrian {ped[b]} steps from frame {frame[a]} (line {line_no[a]}) "
            f"to frame {frame[b]}: a step of {frame_step} frames expected, got {frame[b] - frame[a]}"
        )
    frame0 = int(frame.min())
    off_grid = np.flatnonzero((frame - frame0) % frame_step)
    if off_grid.size:
        n = int(line_no[off_grid[0]])
        raise ValueError(
            f"{path}, line {n}: frame {frame[off_grid[0]]} is off the file's {frame_step}-frame grid "
            f"starting at frame {frame0}"
        )
    t = (frame - frame0) // frame_step
    n_t, n_p = int(t.max()) + 1, len(ped_ids)
    occupied = np.zeros((n_t, n_p), dtype=bool)
    occupied[t, p] = True
    pos = np.zeros((n_t, n_p, 2), dtype=np.float32)
    pos[t, p] = xy - _origin(xy)
    first = np.full(n_p, n_t, dtype=np.int64)
    np.minimum.at(first, p, t)
    last = np.zeros(n_p, dtype=np.int64)
    np.maximum.at(last, p, t)
    nearest = np.clip(np.arange(n_t)[:, None], first, last)
    filled = pos[nearest, np.arange(n_p)]
    return _Grid(frame0, ped_ids, occupied, filled)


@dataclass(frozen=True)
class _Windows:
    """The robot windows of one grid, and who is present during each distinct window start."""

    start: np.ndarray  # [W] time index of the window's first step
    robot: np.ndarray  # [W] robot column
    start_index: np.ndarray  # [W] row of `starts`
    starts: np.ndarray  # [U] distinct window starts
    candidates: np.ndarray  # [U, C] columns present at some step of the window, padded
    is_candidate: np.ndarray  # [U, C] False in the padding

    @property
    def max_humans(self) -> int:
        """Most other pedestrians in any window (the robot is one of its window's candidates)."""
        return int(self.is_candidate.sum(1).max()) - 1 if len(self.start) else 0


def _windows(grid: _Grid, length: int) -> _Windows:
    """Every (start, pedestrian) whose track covers ``length`` steps from ``start``."""
    n_p = grid.occupied.shape[1]
    counts = np.concatenate([np.zeros((1, n_p), np.int32), grid.occupied.cumsum(0, dtype=np.int32)])
    present = counts[length:] - counts[:-length]  # [T - length + 1, P] steps present per window
    start, robot = np.nonzero(present == length)
    starts, start_index = np.unique(start, return_inverse=True)
    inside = present[starts] > 0
    candidates = np.argsort(~inside, axis=1, kind="stable")[:, : int(inside.sum(1).max(initial=0))]
    return _Windows(start, robot, start_index, starts, candidates, np.take_along_axis(inside, candidates, 1))


def load_eth_ucy(
    root: str | Path,
    scene: str,
    split: str,
    *,
    history: int = 8,
    horizon: int = 12,
    dt: float = 0.4,
    max_neighbors: int | None = None,
    augment_rotation: bool = False,
    frame_step: int = 10,
    generator: torch.Generator | None = None,
    keep: Callable[[Path], bool] | None = None,
) -> TensorDict:
    """All robot windows of ``root/scene/split/*.txt`` as one TensorDict of batch ``[B]``.

    ``H`` is the largest number of other pedestrians in any window (up to 92 in the standard
    splits) or exactly ``max_neighbors`` if given. ``dt`` only scales velocities (m/s);
    ``frame_step`` is the frame-id spacing of consecutive observations of a track.
    ``keep``: which of the split's files to load (all when None; ``"scene_id"`` then indexes the kept ones,
    so the same files give the same windows from any folder). ``augment_rotation`` applies :func:`random_rotation` once at load (with ``generator``); for a
    fresh angle per epoch, call it on each training batch instead.

    >>> import shutil, tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> (root / "toy" / "test").mkdir(parents=True)
    >>> rows = [f"{10 * t}\\t{p}\\t{0.5 * t}\\t{float(p)}" for t in range(21) for p in (1, 2)]
    >>> _ = (root / "toy" / "test" / "walk.txt").write_text("\\n".join(rows))
    >>> td = load_eth_ucy(root, "toy", "test")
    >>> td["robot", "history"].shape, td["humans", "future"].shape, td["frame"].tolist()
    (torch.Size([4, 8, 2]), torch.Size([4, 1, 12, 2]), [70, 70, 80, 80])
    >>> td["robot", "velocity"][0], td["robot", "goal"][0]
    (tensor([1.2500, 0.0000]), tensor([9.5000, 1.0000]))
    >>> shutil.rmtree(root)
    """
    if history < 2:
        raise ValueError(f"history must be >= 2 (velocities need two points), got {history}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    if frame_step < 1:
        raise ValueError(f"frame_step must be >= 1, got {frame_step}")
    if max_neighbors is not None and max_neighbors < 0:
        raise ValueError(f"max_neighbors must be >= 0 or None, got {max_neighbors}")
    length = history + horizon
    files = [f for f in eth_ucy_files(root, scene, split) if keep is None or keep(f)]
    if not files:
        raise FileNotFoundError(f"no file of {Path(root) / scene / split} is kept")
    grids = [_grid(path, frame_step) for path in files]
    found = [(i, g, _windows(g, length)) for i, g in enumerate(grids) if g is not None]
    found = [(i, g, win) for i, g, win in found if len(win.start)]
    n_win = sum(len(win.start) for *_, win in found)
    n_hum = max_neighbors if max_neighbors is not None else max((win.max_humans for *_, win in found), default=0)

    robot_pos = torch.empty(n_win, length, 2)
    humans_hist = torch.empty(n_win, n_hum, history, 2)
    humans_fut = torch.empty(n_win, n_hum, horizon, 2)
    humans_hist_mask = torch.empty(n_win, n_hum, history, dtype=torch.bool)
    humans_fut_mask = torch.empty(n_win, n_hum, horizon, dtype=torch.bool)
    humans_id = torch.empty(n_win, n_hum, dtype=torch.int64)
    scene_id = torch.empty(n_win, dtype=torch.int64)
    frame = torch.empty(n_win, dtype=torch.int64)
    ped_id = torch.empty(n_win, dtype=torch.int64)
    steps = np.arange(length)
    at = 0
    for file_index, grid, win in found:
        n_w = len(win.start)
        rows = slice(at, at + n_w)
        at += n_w
        now = win.start + history - 1
        cand = win.candidates[win.start_index]  # [W, C] columns
        robot_slot = np.argmax(cand == win.robot[:, None], axis=1)
        ok = win.is_candidate[win.start_index] & (cand != win.robot[:, None])
        offset = grid.filled[now[:, None], cand] - grid.filled[now, win.robot][:, None]
        dist = np.einsum("wcx,wcx->wc", offset, offset)
        dist[~ok] = np.inf
        slot = np.argsort(dist, axis=1, kind="stable")[:, :n_hum]  # [W, <=H] nearest candidates first
        valid = np.take_along_axis(ok, slot, axis=1)
        missing = n_hum - slot.shape[1]
        slot = np.concatenate([slot, np.broadcast_to(robot_slot[:, None], (n_w, missing))], axis=1)
        valid = np.concatenate([valid, np.zeros((n_w, missing), bool)], axis=1)
        slot = np.where(valid, slot, robot_slot[:, None])  # empty slots copy the robot's track
        # Each distinct start's candidate tracks [U * C, length], then one take per output.
        times = win.starts[:, None, None] + steps
        track = grid.filled[times, win.candidates[:, :, None]].reshape(-1, length, 2)
        seen = grid.occupied[times, win.candidates[:, :, None]].reshape(-1, length)
        flat = win.start_index[:, None] * cand.shape[1] + slot  # [W, H] rows of `track`
        np.take(track, win.start_index * cand.shape[1] + robot_slot, axis=0, out=robot_pos[rows].numpy())
        np.take(track[:, :history], flat, axis=0, out=humans_hist[rows].numpy())
        np.take(track[:, history:], flat, axis=0, out=humans_fut[rows].numpy())
        np.take(seen[:, :history], flat, axis=0, out=humans_hist_mask[rows].numpy())
        np.take(seen[:, history:], flat, axis=0, out=humans_fut_mask[rows].numpy())
        valid_t = torch.from_numpy(valid)[..., None]
        humans_hist_mask[rows] &= valid_t
        humans_fut_mask[rows] &= valid_t
        humans_id[rows] = torch.from_numpy(np.where(valid, grid.ped_ids[np.take_along_axis(cand, slot, 1)], -1))
        scene_id[rows] = file_index
        frame[rows] = torch.from_numpy(grid.frame0 + now * frame_step)
        ped_id[rows] = torch.from_numpy(grid.ped_ids[win.robot])

    humans_seen_now = humans_hist_mask[..., -1] & humans_hist_mask[..., -2]
    td = TensorDict(
        {
            ROBOT: {
                "history": robot_pos[:, :history].clone(),
                "future": robot_pos[:, history:].clone(),
                "goal": robot_pos[:, -1].clone(),
                "velocity": (robot_pos[:, history - 1] - robot_pos[:, history - 2]) / dt,
            },
            HUMANS: {
                "history": humans_hist,
                "history_mask": humans_hist_mask,
                "future": humans_fut,
                "future_mask": humans_fut_mask,
                "velocity": torch.where(
                    humans_seen_now[..., None], (humans_hist[..., -1, :] - humans_hist[..., -2, :]) / dt, 0.0
                ),
                "ped_id": humans_id,
            },
            SCENE_ID: scene_id,
            FRAME: frame,
            PED_ID: ped_id,
        },
        batch_size=[n_win],
    )
    return random_rotation(td, generator) if augment_rotation else td


def forecastable(windows: TensorDictBase) -> TensorDictBase:
    """``windows`` with each human's future masked unless the human is observed at the current step.

    A human absent at the current step has no state to forecast from (Trajectron++ forecasts only
    the nodes present at t), so its future leaves losses, costs and errors. Modifies ``windows``.
    """
    windows.set(HUMANS_FUTURE_MASK, windows.get(HUMANS_FUTURE_MASK) & windows.get(HUMANS_HISTORY_MASK)[..., -1:])
    return windows
