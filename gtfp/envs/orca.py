"""Batched ORCA: RVO2 2.0.3's ``Agent::computeNewVelocity`` (no obstacles) for every agent of every
crowd in one pass of tensor ops.

CrowdNav calls RVO2 once per agent per step from Python; that loop is what makes it slow. Here the
neighbour search, the ORCA half-planes and RVO2's three linear programs run vectorised over
``[*batch, agents]``. Only the short loops over the (at most ``max_neighbors``) line index remain,
because RVO2's incremental LP is sequential in that index.

Fidelity: every arithmetic step uses RVO2's operation order (``v / s`` is ``v * (1 / s)``,
``1 / time_horizon`` is rounded in the input dtype, sqrt correctly rounded, ...), so on CPU
float32, eager or compiled, the result is bit-equal to RVO2's on all cases tested. RVO2's
choices that matter beyond rounding are kept:

* neighbours are the other active agents with ``dist² < neighbor_dist²`` (strict), the nearest
  ``max_neighbors`` of them, ORCA lines in ascending ``dist²``; ties go to the lower agent index
  (RVO2's kd-tree visits agents in index order when there are at most 10 of them, its leaf size;
  with more agents its visiting order, hence only the order among exactly equidistant
  neighbours, can differ);
* a degenerate line (coincident agents with equal velocities, whose unit vector is 0/0 and NaN in
  RVO2) is ignored, which is what RVO2's NaN comparisons amount to, so outputs stay finite;
* ``linearProgram1`` treats lines with ``|det| <= 1e-5`` as parallel; ``linearProgram3`` runs only
  where ``linearProgram2`` failed.

Layout: agents ``[N, R]`` and lines ``[K, N, R]`` keep the big batch dim ``R`` innermost.
LP1 on a line never depends on the running LP solution (it optimises towards the fixed
preferred velocity, or a fixed direction in LP3), so the sequential passes only pick among
candidates computed for all rows at once.
"""
from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from gtfp._compile import maybe_compile, own_code

__all__ = [
    "at_least_two",
    "exact_sqrt",
    "input_limit",
    "orca_agent_major",
    "orca_lines",
    "orca_parameters",
    "orca_resolve",
    "orca_velocities",
    "rows_vary",
]

_EPSILON = 1e-5  # RVO_EPSILON
_FLOAT32_INF_BITS = 0x7F800000


def orca_velocities(
    position: Tensor,
    velocity: Tensor,
    preferred_velocity: Tensor,
    radius: Tensor,
    max_speed: Tensor,
    *,
    time_step: float = 0.25,
    neighbor_dist: float = 10.0,
    max_neighbors: int = 10,
    time_horizon: float = 5.0,
    active: Tensor | None = None,
    first: int | None = None,
    varying_batch: bool = False,
) -> Tensor:
    """New ORCA velocities of all agents, as one RVO2 ``doStep`` would compute them.

    Args:
        position, velocity, preferred_velocity: ``[*batch, agents, 2]``, float32 or float64
            (computed in that dtype; RVO2 itself is float32).
        radius, max_speed: ``[*batch, agents]`` (broadcastable to it).
        time_step: RVO2's ``timeStep``; only used when two agents already overlap.
        neighbor_dist, max_neighbors, time_horizon: RVO2's per-agent parameters.
        active: optional bool ``[*batch, agents]``; inactive agents are nobody's neighbour and
            their output velocity is exactly 0.
        first: compute only agents ``[:first]`` (all agents still act as their neighbours): an
            ORCA-driven robot needs agent 0 alone, at a fraction of the cost.
        varying_batch: a hint for compiled runs: the batch size changes from call to call (the
            fresh rows of partial resets), so use one shape-generic kernel instead of compiling
            one per size; the fixed-size hot path keeps its specialised kernel.

    Raises:
        ValueError: naming the argument and the ``(*batch, agent)`` indices where a value is NaN,
            infinite or beyond :func:`input_limit`, or a radius or max_speed is negative (RVO2 would
            silently return a finite but meaningless velocity, drop the agent from its
            neighbours' view or switch avoidance off). Inactive agents are not checked, so
            padding may hold anything.

    Returns:
        ``[*batch, agents, 2]`` new velocities (``[*batch, first, 2]`` with ``first``). Their
        speed is at most ``max_speed`` except where RVO2 itself overshoots: its float32 LP1 loses
        precision on far-away points of nearly parallel lines (seen in LP3 with coincident
        agents), reproduced here.

    Example:
        >>> p = torch.tensor([[-1.0, 0.0], [1.0, 0.0]])
        >>> v = orca_velocities(p, torch.zeros(2, 2), -p, torch.full((2,), 0.3), torch.ones(2))
        >>> v.shape, bool((v[:, 0].abs() < 1.0).all())
        (torch.Size([2, 2]), True)
    """
    shape, dtype = _check_inputs(position, velocity, preferred_velocity)
    batch, n = shape[:-2], shape[-2]
    radius = _broadcast("radius", radius, shape[:-1], dtype, position.device)
    max_speed = _broadcast("max_speed", max_speed, shape[:-1], dtype, position.device)
    if active is not None:
        active = _broadcast("active", active, shape[:-1], torch.bool, position.device)
    _check_values(position, velocity, preferred_velocity, radius, max_speed, active)
    k, *consts = orca_parameters(max_neighbors, n, time_step, time_horizon, neighbor_dist, dtype)
    if first is not None and (isinstance(first, bool) or not isinstance(first, int) or not 1 <= first <= n):
        raise ValueError(f"first must be an int in [1, agents={n}], got {first!r}")
    q = n if first is None else first
    out_shape = (*batch, q, 2)

    if batch.numel() * n == 0:
        return position.new_zeros(out_shape)
    agents = orca_agent_major(position, velocity, preferred_velocity, radius, max_speed, active)
    return orca_resolve(*orca_lines(*agents, k, q, *consts, varying_batch=varying_batch)).reshape(out_shape)


def orca_parameters(max_neighbors: int, agents: int, time_step: float, time_horizon: float,
                    neighbor_dist: float, dtype: torch.dtype) -> tuple[int, float, float, float]:
    """``(k, 1/timeStep, 1/timeHorizon, neighborDist²)`` as :func:`orca_lines` takes them, or a
    ValueError naming the invalid parameter."""
    if not time_step > 0 or not time_horizon > 0:
        raise ValueError(f"time_step and time_horizon must be > 0, got {time_step}, {time_horizon}")
    if not neighbor_dist >= 0:
        raise ValueError(f"neighbor_dist must be >= 0, got {neighbor_dist}")
    if int(max_neighbors) != max_neighbors or max_neighbors < 0:
        raise ValueError(f"max_neighbors must be a non-negative int, got {max_neighbors}")
    return (min(agents - 1, int(max_neighbors)),
            *_constants(float(time_step), float(time_horizon), float(neighbor_dist), dtype))


def orca_agent_major(position: Tensor, velocity: Tensor, preferred_velocity: Tensor, radius: Tensor,
                     max_speed: Tensor, active: Tensor | None = None) -> tuple[Tensor, ...]:
    """:func:`orca_velocities`' inputs (unchecked; ``radius, max_speed, active`` already
    ``[*batch, agents]``, ``active`` None when all agents are) in the agent-major layout
    :func:`orca_lines` takes.

    ``[agents, rows]`` tensors keep the big batch dim innermost, so broadcasting over lines and
    agents never runs along tiny inner dims. They are copied: strided reads inside the compiled
    kernel would not vectorise, which is also why a caller fusing this into its own compiled
    step should return these tensors from that graph rather than pass them on inside it.
    """
    shape = position.shape
    rows, n = shape[:-2].numel(), shape[-2]

    def agent_major(t: Tensor, last: int) -> tuple[Tensor, ...]:
        return tuple(t.reshape(rows, n, last).permute(2, 1, 0).contiguous())

    return (*agent_major(position, 2), *agent_major(velocity, 2), *agent_major(preferred_velocity, 2),
            *agent_major(radius, 1), *agent_major(max_speed, 1),
            *(agent_major(active, 1) if active is not None else (None,)))


def orca_lines(px, py, vx, vy, pvx, pvy, radius, max_speed, active, k: int, q: int, inv_time_step: float,
               inv_time_horizon: float, range_sq: float, *, varying_batch: bool = False):
    """Neighbours, ORCA lines and LP2 of agents ``[:q]`` from :func:`orca_agent_major`'s ``[N, R]``
    tensors, compiled; :func:`orca_resolve` then finishes the rows where LP2 failed.

    ``k, inv_time_step, ...`` come from :func:`orca_parameters`; ``varying_batch`` picks the
    shape-generic kernel (see :func:`orca_velocities`).
    """
    kernel = _lines_and_lp2
    if varying_batch:
        kernel = _lines_and_lp2_any_rows
        rows_vary(px, py, vx, vy, pvx, pvy, radius, max_speed, *(() if active is None else (active,)), dim=1)
    out, fail_line, lines = kernel(px, py, vx, vy, pvx, pvy, radius, max_speed, active, k, q,
                                   inv_time_step, inv_time_horizon, range_sq)
    return out, fail_line, lines, max_speed.T, k


def orca_resolve(out: Tensor, fail_line: Tensor, lines: tuple, max_speed: Tensor, k: int) -> Tensor:
    """:func:`orca_lines`' velocities ``[R, q, 2]`` with RVO2's LP3 run where LP2 failed."""
    if k > 0 and bool(fail_line.amin() < k):
        agent, row = at_least_two(*(fail_line < k).nonzero(as_tuple=True))
        x, y = _lp3_for(k)(
            *(line[:, agent, row] for line in lines), max_speed[row, agent],
            out[row, agent, 0], out[row, agent, 1], fail_line[agent, row],
        )
        out.index_put_((row, agent), torch.stack((x, y), dim=-1))
    return out


def at_least_two(*index: Tensor) -> tuple[Tensor, ...]:
    """Index tensors ``[M]`` with a lone entry repeated: the row-generic compiled kernels never see
    one row. Dynamo specialises size 1, and a kernel first compiled for it makes the generic one
    that follows about twice as slow."""
    if index[0].shape[0] != 1:
        return index
    return tuple(i.repeat(2) for i in index)


def _check_inputs(position: Tensor, velocity: Tensor, preferred_velocity: Tensor):
    """Shape/dtype of the three ``[*batch, agents, 2]`` inputs, or a ValueError naming the field."""
    for name, t in (("position", position), ("velocity", velocity),
                    ("preferred_velocity", preferred_velocity)):
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() < 2 or t.shape[-1] != 2:
            raise ValueError(f"{name} must have shape [*batch, agents, 2], got {tuple(t.shape)}")
        if t.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name} must be float32 or float64, got {t.dtype}")
        if t.shape != position.shape or t.dtype != position.dtype or t.device != position.device:
            raise ValueError(
                f"{name} {tuple(t.shape)} {t.dtype} {t.device} does not match position "
                f"{tuple(position.shape)} {position.dtype} {position.device}"
            )
    return position.shape, position.dtype


def input_limit(dtype: torch.dtype) -> float:
    """The largest magnitude :func:`orca_velocities` accepts in ``dtype``: 2**32 (4.3e9) in float32.

    The fourth root of the dtype's range: ORCA squares products of input magnitudes (relative
    speed times distance, LP3's near-parallel intersections), so inputs beyond it can overflow to
    inf and NaN although they are finite.
    """
    return 2.0 ** (math.frexp(torch.finfo(dtype).max)[1] // 4)


def _check_values(position: Tensor, velocity: Tensor, preferred_velocity: Tensor, radius: Tensor,
                  max_speed: Tensor, active: Tensor | None) -> None:
    """A ValueError naming the argument and the ``(*batch, agent)`` indices of bad values of
    active agents (one reduction and sync when all are good). NaN fails every comparison."""
    limit = input_limit(position.dtype)
    valid = {
        "position": (position.abs() <= limit).all(-1),
        "velocity": (velocity.abs() <= limit).all(-1),
        "preferred_velocity": (preferred_velocity.abs() <= limit).all(-1),
        "radius": (radius >= 0) & (radius <= limit),
        "max_speed": (max_speed >= 0) & (max_speed <= limit),
    }
    if active is not None:
        valid = {name: ok | ~active for name, ok in valid.items()}
    if bool(torch.stack([ok.all() for ok in valid.values()]).all()):
        return
    for name, ok in valid.items():
        bad = (~ok).nonzero()
        if bad.shape[0]:
            need = "in [0, {:.3g}]" if name in ("radius", "max_speed") else "finite, within ±{:.3g}"
            where = (f"agent(s) {bad[:10, 0].tolist()}" if ok.dim() == 1
                     else f"(*batch, agent) {[tuple(i) for i in bad[:10].tolist()]}")
            more = f" ({bad.shape[0]} in all)" if bad.shape[0] > 10 else ""
            raise ValueError(f"orca_velocities: {name} must be {need.format(limit)} ({position.dtype}), "
                             f"but is not at {where}{more}")


def _broadcast(name: str, t: Tensor, shape: torch.Size, dtype: torch.dtype, device) -> Tensor:
    """``t`` broadcast to ``[*batch, agents]``, or a ValueError naming the field."""
    if not isinstance(t, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype != dtype or t.device != device:
        raise ValueError(f"{name} must be {dtype} on {device}, got {t.dtype} on {t.device}")
    try:
        return t.expand(shape)
    except RuntimeError:
        raise ValueError(f"{name} of shape {tuple(t.shape)} does not broadcast to {tuple(shape)}")


@functools.lru_cache(maxsize=64)
def _constants(time_step: float, time_horizon: float, neighbor_dist: float, dtype: torch.dtype):
    """RVO2's ``1/timeStep``, ``1/timeHorizon`` and ``neighborDist²``, rounded in ``dtype``."""
    one = torch.ones((), dtype=dtype)
    nd = torch.tensor(neighbor_dist, dtype=dtype)
    return (
        float(one / torch.tensor(time_step, dtype=dtype)),
        float(one / torch.tensor(time_horizon, dtype=dtype)),
        float(nd * nd),
    )


def _mask(cond: Tensor, dtype: torch.dtype) -> Tensor:
    """``cond`` as :func:`_select` blends ``dtype`` floats with it; build once, select many."""
    if cond.device.type != "cpu" or torch.compiler.is_compiling():
        return cond
    return cond.to(torch.int32 if dtype == torch.float32 else torch.int64).neg_()


def _select(cond: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """``torch.where(cond, a, b)`` for float tensors of one dtype; ``cond`` bool or a :func:`_mask`.

    Eager CPU ``where`` is a scalar loop whose branch mispredicts on irregular masks (~8 ns an
    element, 50x a multiply); there the bits are blended with integer ops instead.
    """
    if cond.dtype == torch.bool:
        cond = _mask(cond, a.dtype)
    if cond.dtype == torch.bool:
        return torch.where(cond, a, b)
    ai, bi = a.view(cond.dtype), b.view(cond.dtype)
    return (((ai ^ bi) & cond) ^ bi).view(a.dtype)


def exact_sqrt(x: Tensor) -> Tensor:
    """Correctly rounded float32 sqrt, as RVO2's ``std::sqrt``, eager or compiled alike: eager
    float32 CPU sqrt is off by one ulp for ~1% of inputs (inductor's is exact), the float64 root
    rounded to float32 is exact. Other dtypes take ``torch.sqrt``."""
    if x.dtype == torch.float32 and x.device.type == "cpu" and not torch.compiler.is_compiling():
        return x.double().sqrt().float()
    return x.sqrt()


def _sorting_network(n: int) -> tuple[tuple[int, int], ...]:
    """Batcher's odd-even merge sort comparators for ``n`` keys (arbitrary ``n``)."""
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return tuple(pairs)


def _neighbours(px: Tensor, py: Tensor, active: Tensor | None, k: int, q: int, range_sq: float):
    """RVO2's neighbour lists of agents ``[:q]``: index ``[k, q, R]`` of the ``k`` nearest other
    active agents with ``dist² < range_sq``, ascending ``dist²``, ties to the lower index, and which
    slots are used.

    A sorting network on ``(dist², index)`` pairs keeps this a fixed sequence of elementwise
    ops (a ``torch.sort`` over 5 keys per agent costs more than the whole ORCA solve).
    """
    n = px.shape[0]
    m = torch.arange(n - 1, device=px.device).unsqueeze(1)
    agent = torch.arange(q, device=px.device)
    other = m + (m >= agent).long()  # [n-1, q]: the others of agent i, in index order
    ox = px[other] - px[:q]
    oy = py[other] - py[:q]
    dist_sq = ox * ox + oy * oy
    cand = dist_sq < range_sq
    if active is not None:
        cand = cand & active[other] & active[:q]
    inf = torch.full((), float("inf"), dtype=px.dtype, device=px.device)
    key = _select(cand, dist_sq, inf)
    other = other.unsqueeze(-1).expand_as(key)
    network = _sorting_network(n - 1)
    if key.dtype == torch.float32:
        # (dist², index) packed into one int64 whose order is lexicographic: the bits of a
        # non-negative float32 order like the float, and the index fills the low bits.
        shift = max(1, (n - 1).bit_length())
        keys = list(((key.view(torch.int32).long() << shift) | other).unbind(0))
        for a, b in network:
            keys[a], keys[b] = torch.minimum(keys[a], keys[b]), torch.maximum(keys[a], keys[b])
        packed = torch.stack(keys[:k])
        return packed & ((1 << shift) - 1), packed < (_FLOAT32_INF_BITS << shift)
    keys, idx = list(key.unbind(0)), list(other.unbind(0))
    for a, b in network:
        swap = (keys[b] < keys[a]) | ((keys[b] == keys[a]) & (idx[b] < idx[a]))
        keys[a], keys[b] = torch.where(swap, keys[b], keys[a]), torch.where(swap, keys[a], keys[b])
        idx[a], idx[b] = torch.where(swap, idx[b], idx[a]), torch.where(swap, idx[a], idx[b])
    return torch.stack(idx[:k]), torch.stack(keys[:k]) < inf


def _lp2(px, py, dx, dy, valid, radius, ox, oy, rx, ry, direction: bool):
    """RVO2 ``linearProgram2`` from ``(rx, ry)`` over lines ``[L, *S]`` (line index first).

    ``linearProgram1`` on line ``i`` (clipped to the speed circle and to the valid lines before
    it) optimises towards ``(ox, oy)``: the closest point, or with ``direction`` the extreme
    along it. Its interval only shrinks, so RVO2's fail-as-soon-as-empty loop is the test on the
    final bounds. Returns ``(x, y, fail_line)``, ``fail_line = L`` where every line was met.
    """
    n_lines = px.shape[0]
    inf = torch.full((), float("inf"), dtype=px.dtype, device=px.device)
    dot = px * dx + py * dy  # the speed-circle chord of every line
    disc = (dot * dot + radius * radius) - (px * px + py * py)
    root = exact_sqrt(disc)
    chord_left, chord_right, off_circle = -dot - root, -dot + root, disc < 0
    fail_line = torch.zeros(rx.shape, dtype=torch.long, device=rx.device)
    stopped = torch.zeros(rx.shape, dtype=torch.bool, device=rx.device)
    for i in range(n_lines):
        pxi, pyi, dxi, dyi = px[i], py[i], dx[i], dy[i]
        t_left, t_right, fail = chord_left[i], chord_right[i], off_circle[i]
        if i > 0:
            den = dxi * dy[:i] - dyi * dx[:i]
            num = dx[:i] * (pyi - py[:i]) - dy[:i] * (pxi - px[:i])
            parallel = den.abs() <= _EPSILON
            earlier = valid[:i]
            t = num / den
            bounds = earlier & ~parallel
            # A parallel earlier line facing away fails LP1 outright: an empty interval.
            blocked = _select(earlier & parallel & (num < 0), -inf, inf)
            t_right = torch.minimum(t_right, _select(bounds & (den >= 0), t, blocked).amin(0))
            t_left = torch.maximum(t_left, _select(bounds & (den < 0), t, -inf).amax(0))
            fail = fail | (t_left > t_right)
        if direction:
            t = _select(ox * dxi + oy * dyi > 0, t_right, t_left)
        else:
            t = (dxi * (ox - pxi) + dyi * (oy - pyi)).clamp(t_left, t_right)
        viol = valid[i] & ~stopped & (dxi * (pyi - ry) - dyi * (pxi - rx) > 0)
        take = _mask(viol & ~fail, rx.dtype)
        rx = _select(take, pxi + t * dxi, rx)
        ry = _select(take, pyi + t * dyi, ry)
        stopped = stopped | (viol & fail)
        fail_line = fail_line + (~stopped).long()  # lines passed before the failing one
    return rx, ry, fail_line


def _lines_and_lp2(px, py, vx, vy, pvx, pvy, radius, max_speed, active, k: int, q: int,
                   inv_time_step: float, inv_time_horizon: float, range_sq: float):
    """ORCA lines of the first ``q`` of ``[N, R]`` agents and RVO2 ``linearProgram2``'s result.

    Returns ``(velocity [R, q, 2], fail_line [q, R], lines)``: ``fail_line`` is the first line LP2
    could not satisfy (``k`` where it succeeded), ``lines = (point_x, point_y, dir_x, dir_y,
    valid)`` ``[k, q, R]``. Inactive agents have no lines and velocity 0.
    """
    all_px, all_py, all_vx, all_vy, all_radius, all_active = px, py, vx, vy, radius, active
    px, py, vx, vy, radius = (t[:q] for t in (px, py, vx, vy, radius))
    pvx, pvy, max_speed = pvx[:q], pvy[:q], max_speed[:q]

    pref_sq = pvx * pvx + pvy * pvy
    inv_pref = 1.0 / exact_sqrt(pref_sq)
    outside = _mask(pref_sq > max_speed * max_speed, px.dtype)
    rx = _select(outside, (pvx * inv_pref) * max_speed, pvx)
    ry = _select(outside, (pvy * inv_pref) * max_speed, pvy)
    zero = torch.zeros((), dtype=px.dtype, device=px.device)
    act = None if active is None else _mask(active[:q], px.dtype)

    def output(rx: Tensor, ry: Tensor) -> Tensor:  # [R, q, 2], inactive agents at rest
        if act is not None:
            rx, ry = _select(act, rx, zero), _select(act, ry, zero)
        return torch.stack((rx.T, ry.T), dim=-1)

    if k == 0:
        return output(rx, ry), torch.zeros_like(px, dtype=torch.long), ()

    order, valid = _neighbours(all_px, all_py, all_active, k, q, range_sq)

    def neighbour(t: Tensor) -> Tensor:
        return t.unsqueeze(1).expand(-1, q, -1).gather(0, order)

    rpx = neighbour(all_px) - px
    rpy = neighbour(all_py) - py
    dist_sq = rpx * rpx + rpy * rpy
    rvx = vx - neighbour(all_vx)
    rvy = vy - neighbour(all_vy)
    comb = radius + neighbour(all_radius)
    comb_sq = comb * comb

    # Cut-off circle (time horizon) or, when already overlapping, the circle of one time step.
    apart = dist_sq > comb_sq
    inv_t = _select(apart, rvx.new_full((), inv_time_horizon), rvx.new_full((), inv_time_step))
    wx = rvx - inv_t * rpx
    wy = rvy - inv_t * rpy
    w_sq = wx * wx + wy * wy
    dot1 = wx * rpx + wy * rpy
    circle = _mask(~apart | ((dot1 < 0) & (dot1 * dot1 > comb_sq * w_sq)), px.dtype)
    # One root serves both kinds of line: |w| on circle lines, the leg length on the others.
    root = exact_sqrt(_select(circle, w_sq, dist_sq - comb_sq))
    inv_w = 1.0 / root
    ux, uy = wx * inv_w, wy * inv_w
    circ_u = comb * inv_t - root
    valid = valid & (apart | (root > 0))  # |w| = 0: RVO2's 0/0 line, which its comparisons ignore

    # Legs of the velocity-obstacle cone.
    left = _mask((rpx * wy - rpy * wx) > 0, px.dtype)
    side_r = _select(left, comb, -comb)
    inv_d = 1.0 / dist_sq
    lx = (rpx * root - rpy * side_r) * inv_d
    ly = (rpx * side_r + rpy * root) * inv_d
    lx, ly = _select(left, lx, -lx), _select(left, ly, -ly)
    dot2 = rvx * lx + rvy * ly

    dx = _select(circle, uy, lx)
    dy = _select(circle, -ux, ly)
    lpx = vx + 0.5 * _select(circle, circ_u * ux, dot2 * lx - rvx)
    lpy = vy + 0.5 * _select(circle, circ_u * uy, dot2 * ly - rvy)
    rx, ry, fail_line = _lp2(lpx, lpy, dx, dy, valid, max_speed, pvx, pvy, rx, ry, direction=False)
    return output(rx, ry), fail_line, (lpx, lpy, dx, dy, valid)


def _lp3(px, py, dx, dy, valid, max_speed, rx, ry, fail_line):
    """RVO2 ``linearProgram3`` for ``[M]`` agents whose LP2 failed, lines ``[K, M]``.

    For every line ``i`` the projected LP (lines ``j < i`` projected onto line ``i``, laid out
    ``[j, i, M]``, optimising the direction perpendicular to line ``i``) is solved up front: it
    does not depend on the running result. The pass over ``i`` then only takes those solutions
    where line ``i`` is violated by more than the running distance.
    """
    k = px.shape[0]
    dxi, dyi, dxj, dyj = dx.unsqueeze(0), dy.unsqueeze(0), dx.unsqueeze(1), dy.unsqueeze(1)
    pxi, pyi, pxj, pyj = px.unsqueeze(0), py.unsqueeze(0), px.unsqueeze(1), py.unsqueeze(1)
    den = dxi * dyj - dyi * dxj
    parallel = den.abs() <= _EPSILON
    t = (dxj * (pyi - pyj) - dyj * (pxi - pxj)) / den
    qx = _select(parallel, 0.5 * (pxi + pxj), pxi + t * dxi)
    qy = _select(parallel, 0.5 * (pyi + pyj), pyi + t * dyi)
    ex, ey = dxj - dxi, dyj - dyi
    inv_e = 1.0 / exact_sqrt(ex * ex + ey * ey)
    ex, ey = ex * inv_e, ey * inv_e
    lower = torch.ones(k, k, dtype=torch.bool, device=px.device).triu(1).unsqueeze(-1)  # j < i
    qvalid = valid.unsqueeze(1) & lower & ~(parallel & ((dxi * dxj + dyi * dyj) > 0))

    ox, oy = -dy, dx  # [i, M]
    ms = max_speed.unsqueeze(0)
    sx, sy, proj_fail = _lp2(
        qx[:-1], qy[:-1], ex[:-1], ey[:-1], qvalid[:-1], ms, ox, oy, ox * ms, oy * ms,
        direction=True,
    )
    broke = proj_fail < k - 1

    distance = torch.zeros_like(rx)
    for i in range(k):
        pxi, pyi, dxi, dyi = px[i], py[i], dx[i], dy[i]
        cond = valid[i] & (fail_line <= i) & ((dxi * (pyi - ry) - dyi * (pxi - rx)) > distance)
        take = _mask(cond & ~broke[i], rx.dtype)
        rx = _select(take, sx[i], rx)
        ry = _select(take, sy[i], ry)
        distance = _select(cond, dxi * (pyi - ry) - dyi * (pxi - rx), distance)
    return rx, ry


def rows_vary(*tensors: Tensor, dim: int) -> None:
    """Mark dim ``dim`` (the rows) of ``tensors`` as varying from call to call, so the compiled
    kernel is generic in it alone: line and agent counts stay static, and their short loops
    stay unrolled (a fully dynamic LP2 kernel took 1.7x as long for 84 rows)."""
    for t in tensors:
        torch._dynamo.maybe_mark_dynamic(t, dim)


# The row-generic kernel: the raw function's code under its own name, one graph generic in the rows.
_lines_and_lp2_any_rows = maybe_compile(own_code(_lines_and_lp2, "_lines_and_lp2_any_rows"))
_lines_and_lp2 = maybe_compile(_lines_and_lp2, dynamic=False)


def _lp3_entry(*args):
    """:func:`_lp3`, looked up when called: the code :func:`_lp3_for` compiles under each line count's name."""
    return _lp3(*args)


@functools.lru_cache(maxsize=None)
def _lp3_for(k: int):
    """LP3 compiled generic in the row count, under a code object of its own for each line count
    ``k``: the graph dynamo recompiles for a second ``k`` runs about twice as slow as a first
    compile would."""
    return maybe_compile(own_code(_lp3_entry, f"_lp3_{k}_lines"), dynamic=True)
