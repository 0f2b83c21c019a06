"""Gymnasium environments on ppt's task: ``ppt/OneStep-v0`` and ``ppt/Multistep-v0``, single and vectorized.

``OneStepEnv``: an episode is one throw of a plane drawn from a store of ``designs`` planes, each
keeping its last n throws across episodes (the paper's one-step setting). ``MultistepEnv``: an
episode is n + 1 throws of one plane, its history empty when the episode begins. Both take the
keyword arguments of ``ppt.envs.core.make_setup`` (``designs``, ``history``, ``ranges``,
``planes``, ``vae_checkpoint``/``vae_state``, ``vae``, ``task``, ``flight``: the defaults are
``TrainConfig()``'s; ``physics``: ``PhysicsConfig()``), or a whole ``config``, and ``render_mode``.

Observation: with a VAE, the paper's state exactly as ppt's learner builds it, a Box
(6 + n * latent,); without one (and n > 0) a Dict of the task features ``task`` (6,), the previous
trajectories ``trajectory`` (n, T, 10) and their validity ``mask`` (n, T), oldest throw first, a
missing throw all zeros. Action: Box(-1, 1, (3,)), scaled by ``ppt.learn.task.scale_action``. Reward:
``ppt.learn.task.reward`` (minus the miss in metres). Episodes end by termination, never truncation.

Seeding: ``reset(seed=s)`` seeds ``np_random`` and starts over, the plane store emptied, so a seed
reproduces everything after it; ``reset()`` begins the next episode and keeps the store. Each
episode's randomness is a JAX key drawn from ``np_random`` when it begins.

Bad actions: a finite action outside [-1, 1] is clipped, as Gymnasium's own continuous
environments (Pendulum, LunarLanderContinuous) clip theirs; an action of another shape or with a
non-finite entry raises ``ValueError``, since no throw corresponds to it. ``step`` before
``reset``, or after an episode ended, raises ``gymnasium.error.ResetNeeded``.

The vector environments (``gymnasium.make_vec(id, num_envs=N)``) throw all N planes in one batched
call of the simulator and behave as N single environments would (``SyncVectorEnv``, env i seeded
with seed + i), each with its own plane store. Their default autoreset mode is ``SAME_STEP``: with
``NEXT_STEP`` a one-step environment would spend every other call on resets.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ppt.envs import core
from ppt.learn.task import TASK_FEATURES
from ppt.sim.throw import TRAJECTORY_FEATURES

RENDER_SIZE = (360, 720)  # (H, W) pixels of a rendered frame
METADATA = {"render_modes": ["rgb_array"], "render_fps": 2}  # a frame per throw


def observation_space(setup: core.Setup) -> spaces.Space:
    """One environment's observation space (see the module doc)."""
    n, T = setup.spec.history, setup.spec.flight.record_points
    if setup.flat:
        size = TASK_FEATURES + (n * setup.spec.vae.latent if setup.vae is not None else 0)
        return spaces.Box(-np.inf, np.inf, (size,), np.float32)
    return spaces.Dict({
        "task": spaces.Box(-np.inf, np.inf, (TASK_FEATURES,), np.float32),
        "trajectory": spaces.Box(-np.inf, np.inf, (n, T, TRAJECTORY_FEATURES), np.float32),
        "mask": spaces.MultiBinary((n, T)),
    })  # fmt: skip


def check_actions(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """Actions as float32 ``shape``, clipped to [-1, 1]; ValueError for another shape or a non-finite entry."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"actions must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"actions must be finite, got {a.tolist()}")
    return np.clip(a, -1.0, 1.0).astype(np.float32)


def episode_key(rng: np.random.Generator) -> np.ndarray:
    """(2,) uint32: an episode's JAX key, drawn from a Gymnasium generator."""
    return rng.integers(0, 2**32, size=2, dtype=np.uint32)


def draw_flight(launch, target, trajectory=None, mask=None, size: tuple[int, int] = RENDER_SIZE) -> np.ndarray:
    """(H, W, 3) uint8: a throw from above and from the side, the target marked; without a trajectory
    (no throw yet) the launch point and the target. Points (T, 10), mask (T,)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    launch, target = np.asarray(launch, float), np.asarray(target, float)
    points = np.asarray(trajectory)[np.asarray(mask, bool), :3] if trajectory is not None else launch[None]
    fig = Figure(figsize=(size[1] / 100, size[0] / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    top, side = fig.subplots(1, 2)
    along = lambda p: np.hypot(p[..., 0] - launch[0], p[..., 1] - launch[1])  # noqa: E731
    for ax, (x, y), (xl, yl), title in (
        (top, (points[:, 0], points[:, 1]), ("x (m)", "y (m)"), "from above"),
        (side, (along(points), points[:, 2]), ("horizontal distance (m)", "z (m)"), "from the side"),
    ):
        ax.plot(x, y, "-", color="tab:blue", lw=2)
        ax.set_title(title)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    top.plot(launch[0], launch[1], "ko")
    top.plot(target[0], target[1], "rx", ms=12, mew=3)
    top.set_aspect("equal", adjustable="datalim")
    side.plot(0.0, launch[2], "ko")
    side.plot(along(target), target[2], "rx", ms=12, mew=3)
    side.axhline(0.0, color="0.4", lw=1)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


class Planes:
    """N environments' state on the device and what the host keeps of their last throws: what the
    single and the vector environments share. Every call is one compiled program for all N."""

    def __init__(self, setup: core.Setup, count: int):
        self.setup, self.count = setup, count
        self.state = core.commit(core.empty(setup.spec, count))
        self.last: dict[str, np.ndarray] | None = None  # the last throw's shown fields, (N, ...) each
        self.thrown = np.zeros(count, bool)

    def numpy_obs(self, obs) -> Any:
        """Device observations (N, ...) as new NumPy arrays of the observation space's dtypes."""
        if isinstance(obs, dict):
            return {"task": np.array(obs["task"], np.float32), "trajectory": np.array(obs["trajectory"], np.float32),
                    "mask": np.array(obs["mask"], np.int8)}  # fmt: skip
        return np.array(obs, np.float32)

    def restart(self, which: np.ndarray, keys: np.ndarray, clear: np.ndarray) -> tuple[Any, list[dict]]:
        """Begin episodes where ``which`` (N,) from ``keys`` (N, 2); ``clear`` (N,) empties stores.
        Returns every environment's observation and the reset infos of those restarted."""
        args = core.commit((keys.astype(np.uint32), which, clear))
        self.state, obs = core.reset_program(self.setup.spec, self.state, *args, self.setup.vae)
        design = np.asarray(self.state.design)
        return self.numpy_obs(obs), [{"design": int(design[i])} for i in range(self.count)]

    def throw(self, actions: np.ndarray, active: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, list[dict]]:
        """Throw the active environments' planes (actions (N, 3) in [-1, 1]). Returns observations,
        rewards (N,) float64, terminations (N,) and the step infos."""
        s = self.setup
        self.state, obs, reward, done, shown = core.step_program(
            s.spec, s.fleet, self.state, *core.commit((actions, active)), s.vae
        )
        shown = jax.tree.map(np.asarray, shown)
        if self.last is not None:  # the inactive environments' last throws stay
            keep = lambda new, old: np.where(active.reshape(-1, *([1] * (new.ndim - 1))), new, old)  # noqa: E731
            shown = {k: keep(v, self.last[k]) for k, v in shown.items()}
        self.last = shown
        self.thrown |= active
        reward = np.asarray(reward, np.float64)
        infos = [
            {"miss": float(-reward[i]), "design": int(shown["design"][i]), "throw": int(shown["throw"][i]),
             "landed": bool(shown["landed"][i]), "diverged": bool(shown["diverged"][i])}
            for i in range(self.count)
        ]  # fmt: skip
        return self.numpy_obs(obs), reward, np.asarray(done, bool), infos

    def frame(self, i: int) -> np.ndarray:
        """Environment i's last throw with its target, or, before its first, the coming one's target."""
        if not self.thrown[i]:
            return draw_flight(np.asarray(self.state.launch[i]), np.asarray(self.state.target[i]))
        last = {k: v[i] for k, v in self.last.items()}
        return draw_flight(last["launch"], last["target"], last["trajectory"], last["mask"])


def _index(obs: Any, i: int) -> Any:
    """Environment i's observation out of a batch, as a copy."""
    return {k: v[i].copy() for k, v in obs.items()} if isinstance(obs, dict) else obs[i].copy()


class PaperPlaneEnv(gym.Env):
    """One environment of ppt's task; ``setting`` is fixed by the subclasses (see the module doc)."""

    metadata = METADATA
    setting = "onestep"

    def __init__(self, config=None, *, render_mode: str | None = None, **settings):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.setup = core.make_setup(self.setting, config, **settings)
        self.render_mode = render_mode
        self.observation_space = observation_space(self.setup)
        self.action_space = spaces.Box(-1.0, 1.0, (core.ACTION_DIM,), np.float32)
        self._planes = Planes(self.setup, 1)
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        keys = episode_key(self.np_random)[None]
        obs, infos = self._planes.restart(np.ones(1, bool), keys, np.array([seed is not None]))
        self._needs_reset = False
        return _index(obs, 0), infos[0]

    def step(self, action):
        if self._needs_reset:
            raise gym.error.ResetNeeded("call reset() before step(), and again once an episode has ended")
        actions = check_actions(action, self.action_space.shape)[None]
        obs, reward, done, infos = self._planes.throw(actions, np.ones(1, bool))
        self._needs_reset = bool(done[0])
        return _index(obs, 0), float(reward[0]), bool(done[0]), False, infos[0]

    def render(self) -> np.ndarray | None:
        """(H, W, 3) uint8: the last throw and its target (``render_mode="rgb_array"``), else None."""
        return self._planes.frame(0) if self.render_mode == "rgb_array" else None

    @property
    def last_throw(self) -> dict[str, np.ndarray] | None:
        """The last throw as the simulator flew it: ``design``, ``launch`` and ``target`` (3,),
        ``trajectory`` (T, 10), ``mask`` (T,), ``landed``, ``diverged``, ``landing_position``; None before one."""
        last = self._planes.last
        return None if last is None else {k: v[0].copy() for k, v in last.items()}


class OneStepEnv(PaperPlaneEnv):
    """``ppt/OneStep-v0``: one throw per episode, planes drawn from a store that keeps their throws."""

    setting = "onestep"


class MultistepEnv(PaperPlaneEnv):
    """``ppt/Multistep-v0``: n + 1 throws of one plane per episode, its history empty at the start."""

    setting = "multistep"


class PaperPlaneVectorEnv(VectorEnv):
    """N environments of ppt's task thrown in one batched simulator call (see the module doc)."""

    setting = "onestep"

    def __init__(
        self,
        num_envs: int = 1,
        config=None,
        *,
        autoreset_mode: str | AutoresetMode = AutoresetMode.SAME_STEP,
        render_mode: str | None = None,
        **settings,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if render_mode is not None and render_mode not in METADATA["render_modes"]:
            raise ValueError(f"render_mode must be one of {METADATA['render_modes']} or None, got {render_mode!r}")
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {**METADATA, "autoreset_mode": self.autoreset_mode}
        self.setup = core.make_setup(self.setting, config, **settings)
        self.num_envs, self.render_mode = num_envs, render_mode
        self.single_observation_space = observation_space(self.setup)
        self.single_action_space = spaces.Box(-1.0, 1.0, (core.ACTION_DIM,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._planes = Planes(self.setup, num_envs)
        self._rngs: list[np.random.Generator | None] = [None] * num_envs  # each environment's np_random
        self._begun = np.zeros(num_envs, bool)
        self._ended = np.zeros(num_envs, bool)  # episodes that ended on the last step (NEXT_STEP, DISABLED)

    def _keys(self, which: np.ndarray, seeds: list[int | None]) -> np.ndarray:
        """(N, 2) episode keys of the environments ``which``, each from its own generator (seeded anew
        where a seed is given, as ``Env.reset`` seeds ``np_random``); zeros elsewhere."""
        keys = np.zeros((self.num_envs, 2), np.uint32)
        for i in np.flatnonzero(which):
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(seeds[i])
            keys[i] = episode_key(self._rngs[i])
        return keys

    def _restart(self, which: np.ndarray, seeds: list[int | None]) -> tuple[Any, list[dict]]:
        clear = which & np.array([s is not None for s in seeds])
        return self._planes.restart(which, self._keys(which, seeds), clear)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset every environment, or those of ``options["reset_mask"]`` (N,) bool; ``seed`` as
        ``SyncVectorEnv`` takes it (an int s seeds environment i with s + i)."""
        seeds = [None] * self.num_envs if seed is None else seed
        if isinstance(seeds, int):
            seeds = [seeds + i for i in range(self.num_envs)]
        if len(seeds) != self.num_envs:
            raise ValueError(f"seeds must be one per environment ({self.num_envs}), got {len(seeds)}")
        which = np.ones(self.num_envs, bool)
        if options and "reset_mask" in options:
            which = np.asarray(options["reset_mask"])
            if which.shape != (self.num_envs,) or which.dtype != np.bool_ or not which.any():
                raise ValueError(f"options['reset_mask'] must be a ({self.num_envs},) bool array with a True entry")
        obs, reset_infos = self._restart(which, seeds)
        self._begun |= which
        self._ended &= ~which
        infos: dict[str, Any] = {}
        for i in np.flatnonzero(which):
            infos = self._add_info(infos, reset_infos[i], i)
        return obs, infos

    def step(self, actions):
        if not self._begun.all():
            raise gym.error.ResetNeeded("call reset() before step()")
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._ended.any():
            raise gym.error.ResetNeeded(f"environments {np.flatnonzero(self._ended).tolist()} ended: reset them first")
        restarting = self._ended.copy() if mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, bool)
        active = ~restarting
        obs, reward, done, step_infos = self._planes.throw(check_actions(actions, self.action_space.shape), active)
        reward = np.where(active, reward, 0.0)
        infos: dict[str, Any] = {}
        if restarting.any():  # NEXT_STEP: the environments that ended last step begin a new episode instead
            obs, reset_infos = self._restart(restarting, [None] * self.num_envs)
        elif mode == AutoresetMode.SAME_STEP and done.any():
            final = obs
            obs, reset_infos = self._restart(done, [None] * self.num_envs)
        for i in range(self.num_envs):
            if restarting[i]:
                infos = self._add_info(infos, reset_infos[i], i)
            elif mode == AutoresetMode.SAME_STEP and done[i]:
                infos = self._add_info(infos, {"final_obs": _index(final, i), "final_info": step_infos[i]}, i)
                infos = self._add_info(infos, reset_infos[i], i)
            else:
                infos = self._add_info(infos, step_infos[i], i)
        self._ended = done & (mode != AutoresetMode.SAME_STEP)
        return obs, reward, done, np.zeros(self.num_envs, bool), infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One (H, W, 3) uint8 frame per environment (see ``PaperPlaneEnv.render``), or None."""
        if self.render_mode != "rgb_array":
            return None
        return tuple(self._planes.frame(i) for i in range(self.num_envs))


class OneStepVectorEnv(PaperPlaneVectorEnv):
    """``gymnasium.make_vec("ppt/OneStep-v0", num_envs=N)``."""

    setting = "onestep"


class MultistepVectorEnv(PaperPlaneVectorEnv):
    """``gymnasium.make_vec("ppt/Multistep-v0", num_envs=N)``."""

    setting = "multistep"
