"""CrowdNav (Chen et al., ICRA 2019) as one batched TorchRL env: ``num_envs`` cases per tensor op.

Everything CrowdNav's ``CrowdSim`` does per step is reproduced, quirks included, so an ORCA robot
on CrowdNav's 500 test cases gets CrowdNav's numbers (0.43 success / 0.57 collision / 10.86 s):

* the robot-human check is continuous over the step but uses each human's *old* velocity and the
  robot's *new* action; the goal is tested on the end position only; precedence
  Timeout > Collision > Goal > Danger with the timeout tested before time advances (so an episode
  has at most 97 steps); agents move even on the terminal step (:mod:`gtfp.envs.outcome`);
* humans move by one shared ORCA step (RVO2 in float32, every radius ``+ 0.01``, preferred
  velocity ``g - p`` clipped to unit length, no stop at the goal); the robot is in it only when
  ``robot_visible``. Human actions depend only on the pre-step state, never on the robot's action,
  so they are computed once at the end of every step/reset and exposed as
  ``("humans", "next_velocity")`` (what SARL's privileged look-ahead reads)
  (:mod:`gtfp.envs.transition`);
* CrowdNav's exact val/test cases come from :func:`~gtfp.envs.cases.crowdnav_cases`; training
  cases are sampled under CrowdNav's rules so that env ``i``'s ``k``-th episode depends only on
  ``(seed, i, k)`` (:mod:`gtfp.envs.cases`).

Precision: ``dtype`` is the dtype of every float key; ORCA always runs in float32 like RVO2.
CrowdNav integrates positions in float64 and applies RVO2's velocities unclipped; with
``dtype=torch.float64`` and ``CrowdNavConfig(clip_action=False)`` all 500 ORCA-robot test episodes
come out bit-identical to the unmodified CrowdNav code. The defaults (float32, actions clipped to
``v_pref``) drift by rounding: one of the 500 episodes ends differently and the mean navigation
time is 10.8615 s instead of 10.8627 s, so every reported two-decimal number is unchanged
(``tests/test_crowd_nav.py``).
"""
from __future__ import annotations

import contextlib
import inspect
import operator
import time
from typing import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from gtfp._compile import compile_enabled, compiling
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.orca import at_least_two, input_limit
from gtfp.envs.outcome import RUNNING, TIMEOUT
from gtfp.envs.cases import sample_cases
from gtfp.envs.scripted import HumanScript
from gtfp.envs.transition import merge_rows, start_rows, transition

__all__ = ["AUTO_COMPILE_AFTER_S", "MAGNITUDE_LIMIT", "CrowdNavEnv"]

AUTO_COMPILE_AFTER_S = 10.0
"""``compile_step="auto"``: an env steps eagerly until it has spent this many seconds in eager steps and
resets, then compiles. A compiled step beats an eager one at every size measured (2.7x to 4.7x
from 1 to 4096 envs, ``benchmarks/compile_crossover.py``), so there is no crossover in the batch
size; what decides whether compiling pays is how long the env will run, which it cannot know, and
the compile's price, once per process and batch size: about 5 s with a warm cache, 35 s cold
(``benchmarks/compile_cache.py``). Renting until the rent reaches the price (ski rental) never
pays more than twice the best choice made in hindsight: a short evaluation or a few interactive
episodes never compile, a long collection or training run compiles within its first seconds."""

MAGNITUDE_LIMIT = input_limit(torch.float32)
"""The largest coordinate (m) and velocity component (m/s) the env takes in, in any dtype:
ORCA's float32 :func:`~gtfp.envs.orca.input_limit` (4.3e9). It bounds the cases of
``reset(cases=...)`` and, with ``clip_action=False``, the robot's action and the position it
leads to (a clipped action keeps the robot within reach)."""

_ACTION = ("robot", "action")
_ACTION_NAME = '("robot", "action")'


class CrowdNavEnv(EnvBase):
    """``num_envs`` CrowdNav cases stepped together; TorchRL ``EnvBase`` with ``batch_size=[num_envs]``.

    Observation keys (float keys in ``dtype``): ``("robot", "position" | "velocity" | "goal")``
    ``[N, 2]``, ``("robot", "radius" | "v_pref")`` ``[N, 1]``; ``("humans", "position" | "velocity"
    | "goal" | "next_velocity")`` ``[N, H, 2]``, ``("humans", "radius" | "v_pref")`` ``[N, H, 1]``;
    ``"episode_step"`` ``[N, 1]`` int64 (steps taken in the current episode; named apart from
    TorchRL's ``StepCounter`` key, so that transform can be added); ``"event"`` ``[N, 1]`` int64
    (0 running, 1 success, 2 collision, 3 timeout); ``"dmin"`` ``[N, 1]`` (closest robot-human
    clearance over the last step; the current clearance after a reset). ``"reward"`` ``[N, 1]``;
    ``"done" | "terminated" | "truncated"`` ``[N, 1]`` (timeout is truncation).

    Action ``("robot", "action")`` ``[N, 2]``, a holonomic velocity, required and finite. With
    ``config.clip_action`` (the default) an action whose *norm* exceeds ``v_pref`` is scaled down
    to norm ``v_pref``, direction kept (its spec is the ``[-v_pref, v_pref]`` box around that
    disc; the norm is clipped, not each component). With ``clip_action=False`` it is applied as
    given (spec ``Unbounded``) as long as it and the robot's new position stay within
    :data:`MAGNITUDE_LIMIT`. A bad action raises, naming the envs, and leaves the state as it was.

    An ended episode stays ended until its env is reset: stepping it again (as an evaluation that
    steps the whole batch until every episode has ended does) keeps its state, event, ``dmin`` and
    ``done``, and pays reward 0, so a collision never turns into a success. TorchRL's collectors
    reset ended envs (a partial ``"_reset"``) before their next step.

    The authoritative state is internal (the last observation); inputs other than the action and
    ``"_reset"`` are ignored. ``reset(cases=td)`` puts the rows being reset onto given scenes:
    ``td`` has batch ``[num_envs]`` (e.g. :func:`~gtfp.envs.cases.crowdnav_cases` output) and row
    ``i`` of it is used for env ``i`` when env ``i`` is reset (with a partial ``"_reset"``, only
    those rows read ``td``); it needs ``("humans", "position" | "goal")`` and may give
    ``("humans", "radius" | "v_pref")``. Without ``cases``, env ``i``'s ``k``-th reset draws case
    ``(seed, first_index + i, k)``. ``set_seed`` restarts every env's episode count.
    ``reset(states=td)`` instead restarts every env from a full state, e.g. one step of a recorded
    rollout (``td [num_envs]`` with the robot's and humans' observation keys and ``"episode_step"``,
    optionally ``"dmin"``; each checked by name: all finite, radii and ``v_pref`` > 0, the step a
    whole number >= 0), running whatever its event was: the humans then move exactly as they did
    from there, since they never see the robot, which is how an expert's continuation from a
    visited state is labelled.

    Args:
        config: a :class:`~gtfp.envs.config.CrowdNavConfig` (defaults when None).
        num_envs: cases per batch.
        device: where every tensor lives.
        seed: seeds case sampling (drawn from torch's global RNG when None).
        first_index: the index of row 0 among the envs of one run: row ``i`` draws the cases of
            env ``first_index + i``, so a batch split over workers (rows ``[a, b)`` in one, with
            ``first_index=a``) replays the unsplit batch's cases.
        dtype: float dtype of the state and keys; ``torch.float64`` reproduces CrowdNav's float64
            positions exactly.
        scripted: play the stress scenarios' scripted humans (:mod:`gtfp.envs.scripted`):
            ``reset(cases=...)`` reads each case's ``("script", ...)`` entries (a case without them
            keeps CrowdNav's humans), and the observation gains ``("script", "switched")`` ``[N, 1]``,
            whether the row's goal switch has fired, and ``("script", "switcher")`` ``[N, 1]``, the
            human that switched (-1 before). Off, the env is CrowdNav's, bit for bit.
        compile_step: run the step and reset as compiled graphs (``True``), eagerly (``False``), or
            eagerly until the env has run long enough for a compile to pay (``"auto"``, see
            :data:`AUTO_COMPILE_AFTER_S`); compiled and eager results are bit-equal.
            ``GTFP_COMPILE=0`` / ``1`` in the environment overrides it (:mod:`gtfp._compile`);
            :attr:`compiled` says what runs now. (``compile=`` is TorchRL's own ``EnvBase``
            keyword, a ``torch.compile`` of the whole ``step_and_maybe_reset``, and stays TorchRL's.)

    Example:
        >>> env = CrowdNavEnv(num_envs=3, seed=0)
        >>> td = env.reset()
        >>> td["humans", "position"].shape, td["humans", "next_velocity"].shape
        (torch.Size([3, 5, 2]), torch.Size([3, 5, 2]))
        >>> td["robot", "action"] = torch.tensor([[0.0, 3.0]]).expand(3, 2)  # norm clipped to v_pref 1
        >>> out = env.step(td)["next"]
        >>> out["episode_step"].squeeze(-1).tolist(), out["robot", "position"][0].tolist()
        ([1, 1, 1], [0.0, -3.75])
    """

    def __init__(self, config: CrowdNavConfig | None = None, *, num_envs: int = 1, device="cpu",
                 seed: int | None = None, dtype: torch.dtype = torch.float32, scripted: bool = False,
                 first_index: int = 0, compile_step: bool | str = "auto"):
        config = CrowdNavConfig() if config is None else config
        if not isinstance(config, CrowdNavConfig):
            raise ValueError(f"CrowdNavEnv: config must be a CrowdNavConfig, got {type(config).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"CrowdNavEnv: num_envs must be an int >= 1, got {num_envs!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"CrowdNavEnv: dtype must be torch.float32 or torch.float64, got {dtype}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config, self.num_envs, self.dtype = config, num_envs, dtype
        self._script = HumanScript.unscripted(num_envs, config.human_num, self.device) if scripted else None
        self._make_specs()
        self._episodes = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self._state: tuple | None = None  # (robot, humans, episode_step, event, dmin): never written in place
        self._set_seed(seed)
        if isinstance(first_index, bool) or not isinstance(first_index, int) or first_index < 0:
            raise ValueError(f"CrowdNavEnv: first_index must be an int >= 0, got {first_index!r}")
        self.first_index = first_index
        if not (isinstance(compile_step, bool) or (isinstance(compile_step, str) and compile_step == "auto")):
            raise ValueError(f"CrowdNavEnv: compile_step must be True, False or 'auto', got {compile_step!r}")
        self._compile, self._auto, self._eager_s = compile_step is True, compile_step == "auto", 0.0

    @property
    def compiled(self) -> bool:
        """Whether this env's next step and reset run compiled (its ``compile_step``, or ``GTFP_COMPILE``)."""
        with compiling(self._compile):
            return compile_enabled()

    @contextlib.contextmanager
    def _hot_path(self) -> Iterator[None]:
        """Run a step or reset as this env compiles; under ``"auto"``, count eager seconds toward the switch."""
        timed = self._auto and not self.compiled
        start = time.perf_counter()
        with compiling(self._compile):
            yield
        if timed:
            self._eager_s += time.perf_counter() - start
            self._compile = self._eager_s >= AUTO_COMPILE_AFTER_S

    def _make_specs(self) -> None:
        n, h, dt, dev = self.num_envs, self.config.human_num, self.dtype, self.device
        vec = lambda *s: Unbounded(shape=(n, *s), dtype=dt, device=dev)  # noqa: E731
        self.full_observation_spec = Composite(
            robot=Composite(position=vec(2), velocity=vec(2), goal=vec(2), radius=vec(1), v_pref=vec(1),
                            shape=(n,), device=dev),
            humans=Composite(position=vec(h, 2), velocity=vec(h, 2), goal=vec(h, 2), radius=vec(h, 1),
                             v_pref=vec(h, 1), next_velocity=vec(h, 2), shape=(n, h), device=dev),
            episode_step=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            event=Categorical(4, shape=(n, 1), dtype=torch.int64, device=dev),
            dmin=vec(1),
            shape=(n,), device=dev,
        )
        if self._script is not None:
            self.full_observation_spec["script"] = Composite(
                switched=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
                switcher=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev), shape=(n,), device=dev)
        _set_robot_specs(self, self.config.robot_v_pref, self.config.clip_action)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        try:
            value = operator.index(seed)
        except TypeError:
            value = -1
        if isinstance(seed, bool) or not 0 <= value < 2**64:
            raise ValueError(f"CrowdNavEnv: seed must be an int in [0, 2**64), got {seed!r}")
        self._seed = value
        self._episodes.zero_()

    # -- state <-> tensordict

    def _output(self, robot: dict, humans: dict, episode_step: Tensor, event: Tensor, dmin: Tensor,
                **entries: Tensor) -> TensorDict:
        """The observation TensorDict of a state, with further root ``entries`` (reward, done, ...)."""
        n, dev = self.num_envs, self.device
        if self._script is not None:
            entries["script"] = TensorDict({"switched": self._script.switched.unsqueeze(-1).clone(),
                                            "switcher": self._script.switcher.unsqueeze(-1).clone()},
                                           batch_size=[n], device=dev)
        return TensorDict(
            {"robot": TensorDict(robot, batch_size=[n], device=dev),
             "humans": TensorDict(humans, batch_size=[n, self.config.human_num], device=dev),
             "episode_step": episode_step, "event": event, "dmin": dmin, **entries},
            batch_size=[n], device=dev,
        )

    # -- reset

    def _reset(self, tensordict: TensorDictBase | None = None, *, cases: TensorDictBase | None = None,
               states: TensorDictBase | None = None, **kwargs) -> TensorDict:
        n, cfg = self.num_envs, self.config
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if states is not None:
            if cases is not None or (mask is not None and not bool(mask.all())):
                raise ValueError("CrowdNavEnv.reset: states= restarts every env from a given state; it takes no "
                                 "cases= and no partial '_reset'")
            self._state = self._state_rows(states)
            if self._script is not None:
                self._script.reset_rows(torch.arange(n, device=self.device), None)
            return self._output(*self._state, **_done(self._state[3]))
        if mask is None or self._state is None:
            mask = torch.ones(n, dtype=torch.bool, device=self.device)
        idx = mask.reshape(n).nonzero().squeeze(-1)
        episodes = self._episodes[idx]
        partial = idx.shape[0] < n
        if partial:
            idx, episodes = at_least_two(idx, episodes)
        if cases is not None:
            case = self._case_rows(cases, idx)
        else:
            case = sample_cases(cfg, self._seed, idx + self.first_index, episodes)
        case = {k: v.to(device=self.device, dtype=self.dtype) for k, v in case.items()}
        with self._hot_path():
            robot, humans, dmin = start_rows(case, cfg, varying_rows=partial)
            if not partial:
                zeros = torch.zeros(n, 1, dtype=torch.int64, device=self.device)
                state = (robot, humans, zeros, zeros.clone(), dmin)
            else:  # the fresh rows alone, merged into new tensors (earlier outputs share the old ones)
                state = merge_rows(*self._state, idx, robot, humans, dmin)
        self._episodes[mask.reshape(n)] += 1
        if self._script is not None:
            self._script.reset_rows(mask.reshape(n).nonzero().squeeze(-1), cases)
            state = (state[0], self._script.apply(state[0], state[1], state[2], cfg), *state[2:])
        self._state = state
        return self._output(*state, **_done(state[3]))  # an ended env left out of a partial reset stays done

    def _state_rows(self, states: TensorDictBase) -> tuple:
        """The state tuple of ``states`` (observations ``[num_envs]``, e.g. steps of a recorded rollout), checked."""
        n, h = self.num_envs, self.config.human_num
        if not isinstance(states, TensorDictBase) or tuple(states.batch_size) != (n,):
            got = list(states.batch_size) if isinstance(states, TensorDictBase) else type(states).__name__
            raise ValueError(f"CrowdNavEnv.reset: states must be a TensorDict with batch [{n}], got {got}")
        shapes = {"robot": {"position": (n, 2), "velocity": (n, 2), "goal": (n, 2), "radius": (n, 1), "v_pref": (n, 1)},
                  "humans": {"position": (n, h, 2), "velocity": (n, h, 2), "goal": (n, h, 2), "radius": (n, h, 1),
                             "v_pref": (n, h, 1), "next_velocity": (n, h, 2)}}
        parts = {}
        for group, fields in shapes.items():
            parts[group] = {}
            for name, shape in fields.items():
                value = states.get((group, name), None)
                if value is None or tuple(value.shape) != shape:
                    got = "absent" if value is None else list(value.shape)
                    raise ValueError(f"CrowdNavEnv.reset: states({group!r}, {name!r}) must have shape {list(shape)}, "
                                     f"got {got}")
                value = value.to(device=self.device, dtype=self.dtype)
                positive = name in ("radius", "v_pref")
                _check_rows(value, (value > 0 if positive else value >= -MAGNITUDE_LIMIT) & (value <= MAGNITUDE_LIMIT),
                            f"states({group!r}, {name!r})",
                            f"in (0, {MAGNITUDE_LIMIT:.3g}]" if positive else f"finite, |x| <= {MAGNITUDE_LIMIT:.3g}")
                parts[group][name] = value.clone()
        step = states.get("episode_step", None)
        if step is None or tuple(step.shape) != (n, 1):
            got = "absent" if step is None else list(step.shape)
            raise ValueError(f"CrowdNavEnv.reset: states('episode_step') must have shape [{n}, 1], got {got}")
        step = step.to(self.device)
        whole = (step >= 0) & (step <= 2**62) & (step == step.round() if step.is_floating_point() else True)
        _check_rows(step, whole, "states('episode_step')", "a whole number in [0, 2**62]")
        dmin = states.get("dmin", None)
        if dmin is None:
            dmin = torch.zeros(n, 1, dtype=self.dtype, device=self.device)
        else:
            if tuple(dmin.shape) != (n, 1):
                raise ValueError(f"CrowdNavEnv.reset: states('dmin') must have shape [{n}, 1], got {list(dmin.shape)}")
            dmin = dmin.to(device=self.device, dtype=self.dtype).clone()
            _check_rows(dmin, dmin.abs() <= MAGNITUDE_LIMIT, "states('dmin')", f"finite, |x| <= {MAGNITUDE_LIMIT:.3g}")
        zeros = torch.zeros(n, 1, dtype=torch.int64, device=self.device)
        return parts["robot"], parts["humans"], step.to(torch.int64).clone(), zeros, dmin

    def _case_rows(self, cases: TensorDictBase, idx: Tensor) -> dict[str, Tensor]:
        """Rows ``idx`` of the ``cases`` TensorDict ``[num_envs]``, validated, as case tensors."""
        n, h = self.num_envs, self.config.human_num
        if not isinstance(cases, TensorDictBase) or tuple(cases.batch_size) != (n,):
            got = list(cases.batch_size) if isinstance(cases, TensorDictBase) else type(cases).__name__
            raise ValueError(f"CrowdNavEnv.reset: cases must be a TensorDict with batch [{n}] (one row per env), got {got}")
        keys = set(cases.keys(include_nested=True))
        case = {}
        for name, last, required in (("position", 2, True), ("goal", 2, True), ("radius", 1, False), ("v_pref", 1, False)):
            key = ("humans", name)
            if key not in keys:
                if required:
                    raise ValueError(f"CrowdNavEnv.reset: cases lacks {key}")
                default = self.config.human_radius if name == "radius" else self.config.human_v_pref
                case[name] = torch.full((idx.shape[0], h, 1), default, dtype=torch.float64)
                continue
            value = cases.get(key)
            if tuple(value.shape) != (n, h, last):
                raise ValueError(f"CrowdNavEnv.reset: cases{key} must have shape [{n}, {h}, {last}], got {list(value.shape)}")
            case[name] = value.to(self.device)[idx]
        low = {"position": -MAGNITUDE_LIMIT, "goal": -MAGNITUDE_LIMIT, "radius": 0.0, "v_pref": 0.0}
        valid = {name: (v >= low[name]) & (v <= MAGNITUDE_LIMIT) for name, v in case.items()}  # NaN fails
        if not bool(torch.stack([ok.all() for ok in valid.values()]).all()):
            for name, ok in valid.items():
                bad = ~ok.flatten(1).all(-1)
                if bad.any():
                    need = f"in [{low[name]:.3g}, {MAGNITUDE_LIMIT:.3g}]"
                    raise ValueError(f"CrowdNavEnv.reset: cases('humans', {name!r}) must be {need}, "
                                     f"but is not in env(s) {_rows(idx[bad])}")
        return case

    # -- step

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        if self._state is None:
            raise RuntimeError("CrowdNavEnv: call reset() before step()")
        action = self._action(tensordict, self._state[0]["position"])
        with self._hot_path():
            robot, humans, episode_step, reward, event, dmin = transition(*self._state, action, config=self.config)
        if self._script is not None:  # idempotent on an ended env's kept state: it stays as it ended
            humans = self._script.apply(robot, humans, episode_step, self.config)
        self._state = (robot, humans, episode_step, event, dmin)
        return self._output(*self._state, reward=reward, **_done(event))

    def _action(self, tensordict: TensorDictBase, position: Tensor) -> Tensor:
        """The step's robot action ``[N, 2]`` in the state dtype, or an error naming the key and envs.

        One reduction and sync per step: the transition assumes a finite action (clipped, it moves
        the robot at most ``v_pref * time_step``), so a NaN can never reach the state.
        """
        action = _read_action(self, tensordict)
        if self.config.clip_action:
            ok = action.isfinite()
        else:  # NaN fails the comparisons too
            ok = (action.abs() <= MAGNITUDE_LIMIT) & ((position + action * self.config.time_step).abs() <= MAGNITUDE_LIMIT)
        if not bool(ok.all()):
            finite = action.isfinite().all(-1)
            if not bool(finite.all()):
                raise ValueError(f"CrowdNavEnv.step: {_ACTION_NAME} is not finite in env(s) {_rows(~finite)}")
            raise ValueError(f"CrowdNavEnv.step: {_ACTION_NAME} or the robot position it leads to exceeds "
                             f"{MAGNITUDE_LIMIT:.3g} in env(s) {_rows(~ok.all(-1))} (clip_action=False applies it as given)")
        return action


# TorchRL's env metaclass has ``__call__(*args, **kwargs)``, which is what ``help`` and ``inspect`` would show.
CrowdNavEnv.__signature__ = inspect.signature(CrowdNavEnv.__init__).replace(
    parameters=list(inspect.signature(CrowdNavEnv.__init__).parameters.values())[1:])


def _read_action(env: EnvBase, tensordict: TensorDictBase) -> Tensor:
    """The robot's action ``[N, 2]`` of a step's input in the env's dtype and device; a clear error, naming the
    env class, when it is missing or shaped otherwise."""
    n, name = env.num_envs, type(env).__name__
    action = tensordict.get(_ACTION, None)
    if action is None:
        raise KeyError(f"{name}.step: the input lacks {_ACTION_NAME}, the robot's velocities [{n}, 2]")
    if not isinstance(action, Tensor) or tuple(action.shape) != (n, 2):
        got = list(action.shape) if isinstance(action, Tensor) else type(action).__name__
        raise ValueError(f"{name}.step: {_ACTION_NAME} must have shape [num_envs, 2] = [{n}, 2], got {got}")
    return action.to(device=env.device, dtype=env.dtype)


def _set_robot_specs(env: EnvBase, v_pref: float, clip_action: bool) -> None:
    """The action, reward and done specs of a batched robot env (``env.num_envs`` rows): the robot's velocity
    ``[N, 2]``, the ``[-v_pref, v_pref]`` box around its norm-clipped disc (``Unbounded`` unclipped), the
    reward ``[N, 1]`` and the three done flags ``[N, 1]``; CrowdNav's and the replay env's alike."""
    n, dt, dev = env.num_envs, env.dtype, env.device
    action = (Bounded(-v_pref, v_pref, shape=(n, 2), dtype=dt, device=dev) if clip_action
              else Unbounded(shape=(n, 2), dtype=dt, device=dev))
    env.full_action_spec = Composite(robot=Composite(action=action, shape=(n,), device=dev), shape=(n,), device=dev)
    env.full_reward_spec = Composite(reward=Unbounded(shape=(n, 1), dtype=dt, device=dev), shape=(n,), device=dev)
    env.full_done_spec = Composite(
        {k: Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev) for k in ("done", "terminated", "truncated")},
        shape=(n,), device=dev,
    )


def _done(event: Tensor) -> dict[str, Tensor]:
    """The done entries ``[N, 1]`` of the events ``[N, 1]``: a timeout truncates, success and collision terminate."""
    return {"done": event != RUNNING, "terminated": (event != RUNNING) & (event != TIMEOUT), "truncated": event == TIMEOUT}


def _check_rows(value: Tensor, ok: Tensor, name: str, rule: str) -> None:
    """Raise naming ``name``, its ``rule`` and the envs (rows of ``value [N, ...]``) where ``ok`` fails (NaN fails)."""
    if not bool(ok.all()):
        bad = ~ok.flatten(1).all(-1)
        raise ValueError(f"CrowdNavEnv.reset: {name} must be {rule}, got {value[~ok][0].item()!r} in env(s) {_rows(bad)}")


def _rows(index: Tensor, shown: int = 10) -> str:
    """Env indices (a bool mask ``[N]`` or indices ``[M]``) as ``[3, 17]``, the first ``shown`` of many."""
    rows = (index.nonzero().squeeze(-1) if index.dtype == torch.bool else index).unique().tolist()
    return str(rows) if len(rows) <= shown else f"{str(rows[:shown])[:-1]}, ...] ({len(rows)} in all)"
