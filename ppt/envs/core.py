"""The one implementation behind the Gymnasium and Brax environments: pure, batched functions.

Every environment's state is an ``EnvState`` with a leading axis of B environments: Gymnasium's
single environment is a batch of one, its vector environment a batch of N thrown in one call of
the simulator, and Brax's environment a batch of one under Brax's own ``vmap``. The task is ppt's
own: each piece calls the learner's function for it (``ppt.learn.updates.new_envs`` for an episode's
plane and targets, ``fly`` for the throw, ``encode_available`` for the history latents), so an
environment sees exactly what the learner's agent sees.

Previous throws are kept per *slot*: in ``onestep`` a slot is a design of the plane store, whose
last n throws stay across episodes (the paper's store); in ``multistep`` there is one slot, this
episode's plane, emptied when an episode begins. Histories hold trajectories, not replay ids, so
an environment never loses a throw its agent refers to.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ppt import host
from ppt.learn import observation, relabel, updates
from ppt.learn import task as ppt_task
from ppt.learn import vae as vae_lib
from ppt.learn.config import TrainConfig
from ppt.learn.vae import VAEConfig
from ppt.sim.model import Fleet, PhysicsConfig, build_fleet
from ppt.sim.plane import DesignRanges, PlaneDesign
from ppt.sim.throw import TRAJECTORY_FEATURES, Flight, FlightConfig

ACTION_DIM = relabel.ACTION_DIM
PLANES = ("train", "unseen")


@dataclasses.dataclass(frozen=True)
class Spec:
    """What the jitted functions depend on, hashable (a ``TrainConfig`` is not: its design ranges hold
    a dict), so that every environment of the same sizes shares one compiled program."""

    setting: str
    history: int
    designs: int
    task: ppt_task.TaskConfig
    flight: FlightConfig
    vae: VAEConfig

    @property
    def slots(self) -> int:
        return self.designs if self.setting == "onestep" else 1

    @property
    def episode_throws(self) -> int:
        return 1 if self.setting == "onestep" else self.history + 1

    def learner_config(self) -> TrainConfig:
        """The learner's config of one environment, for ``ppt.learn.learner``'s functions."""
        return TrainConfig(
            setting=self.setting, history=self.history, designs=self.designs, envs=1, gradient_steps=0,
            vae_update_every=1, task=self.task, flight=self.flight, vae=self.vae,
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Setup:
    """An environment's resolved config, its planes as a fleet, and its VAE (None: raw histories)."""

    config: TrainConfig
    spec: Spec
    fleet: Fleet
    vae: vae_lib.VAEState | None

    @property
    def flat(self) -> bool:
        """Whether observations are the paper's flat state (a VAE, or no history to encode)."""
        return self.vae is not None or self.spec.history == 0


def make_setup(
    setting: str,
    config: TrainConfig | None = None,
    *,
    designs: int | PlaneDesign | None = None,
    history: int | None = None,
    ranges: DesignRanges | None = None,
    planes: str = "train",
    vae_checkpoint: str | Path | None = None,
    vae_state: vae_lib.VAEState | None = None,
    vae: VAEConfig | None = None,
    task: ppt_task.TaskConfig | None = None,
    flight: FlightConfig | None = None,
    physics: PhysicsConfig = PhysicsConfig(),
) -> Setup:
    """Resolve an environment's settings: ``config`` (default ``TrainConfig()``) with the given ones
    replacing its fields. ``designs``: a count drawn as ppt's runs draw them (``planes="train"``: the
    run's training planes; ``"unseen"``: its unseen planes of ``evaluation.seed``), or the designs
    themselves. A VAE comes from ``vae_state`` or, loaded as ``ppt.host.load_vae`` does,
    from ``vae_checkpoint``. ``physics`` builds the planes' models (a training run's are the default's)."""
    if planes not in PLANES:
        raise ValueError(f"planes must be one of {PLANES}, got {planes!r}")
    given = isinstance(designs, PlaneDesign)
    base, count = config or TrainConfig(), {}
    if isinstance(designs, int):  # the unseen planes' count must divide the (unused) evaluation's episodes
        unseen = dataclasses.replace(base.evaluation, designs=designs, episodes=designs)
        count = {"evaluation": unseen} if planes == "unseen" else {"designs": designs}
    fields = {
        "history": history, "ranges": ranges, "vae": vae, "task": task, "flight": flight, **count,
        "vae_checkpoint": None if vae_checkpoint is None else str(vae_checkpoint),
    }  # fmt: skip
    config = dataclasses.replace(base, setting=setting, **{k: v for k, v in fields.items() if v is not None})
    if not given:
        train, unseen, _ = host.sample_plane_sets(config)
        designs = train if planes == "train" else unseen
    fleet = build_fleet(designs, physics)
    if given:
        config = dataclasses.replace(config, designs=fleet.num_designs)
    if vae_state is None:
        vae_state = host.load_vae(config)
    spec = Spec(
        setting=setting, history=config.history, designs=fleet.num_designs, task=config.task,
        flight=config.flight, vae=config.vae,
    )  # fmt: skip
    return Setup(config=config, spec=spec, fleet=commit(fleet), vae=commit(vae_state))


@struct.dataclass
class EnvState:
    """Every environment's state, (B, ...) each.

    design: (B,) int32 the episode's plane, an index into the fleet.
    launch, target: (B, 3) the next throw's.
    throw: (B,) int32 throws done in this episode.
    key: (B, 2) uint32 each environment's JAX key.
    trajectory, mask, available: (B, S, n, T, 10), (B, S, n, T), (B, S, n) each slot's previous
      throws, oldest first, zero (mask and availability False) where there is none; a throw's
      masked points are zero too.
    """

    design: jax.Array
    launch: jax.Array
    target: jax.Array
    throw: jax.Array
    key: jax.Array
    trajectory: jax.Array
    mask: jax.Array
    available: jax.Array


def commit(tree: Any) -> Any:
    """``tree`` on the default device, committed: a jitted program's inputs must be alike on every
    call (a committed and an uncommitted array compile two programs)."""
    return jax.device_put(tree, jax.devices()[0])


def empty(spec: Spec, count: int) -> EnvState:
    """``count`` environments before their first reset: no episode, no previous throws."""
    S, n, T = spec.slots, spec.history, spec.flight.record_points
    zeros_i = jnp.zeros((count,), jnp.int32)
    return EnvState(
        design=zeros_i, launch=jnp.zeros((count, 3)), target=jnp.zeros((count, 3)), throw=zeros_i,
        key=jnp.zeros((count, 2), jnp.uint32), trajectory=jnp.zeros((count, S, n, T, TRAJECTORY_FEATURES)),
        mask=jnp.zeros((count, S, n, T), bool), available=jnp.zeros((count, S, n), bool),
    )  # fmt: skip


def _select(where: jax.Array, new, old):
    """Per environment (where: (B,)), ``new`` where True, else ``old``."""
    pick = lambda a, b: jnp.where(where.reshape(-1, *([1] * (a.ndim - 1))), a, b)  # noqa: E731
    return jax.tree.map(pick, new, old)


def _draw(spec: Spec, keys: jax.Array) -> updates.Envs:
    """The learner's new environment for each key (B, 2): fields (B, ...)."""
    config = spec.learner_config()
    fresh = jax.vmap(lambda k: updates.new_envs(k, config))(keys)
    return jax.tree.map(lambda x: x[:, 0], fresh)


def _emptied(state: EnvState) -> EnvState:
    """``state`` without previous throws."""
    return state.replace(
        trajectory=jnp.zeros_like(state.trajectory), mask=jnp.zeros_like(state.mask),
        available=jnp.zeros_like(state.available),
    )  # fmt: skip


def start(spec: Spec, state: EnvState, keys: jax.Array, restart: jax.Array, clear: jax.Array) -> EnvState:
    """Begin an episode in the environments where ``restart`` (B,): a plane and targets drawn from
    ``keys`` (B, 2) as the learner draws them. ``clear`` (B,) also empties the plane store (a seeded
    reset starts over); a multistep episode always begins with an empty history."""
    split = jax.vmap(jax.random.split)(keys)  # (B, 2, 2)
    fresh = _draw(spec, split[:, 0])
    begun = state.replace(
        design=fresh.design, launch=fresh.launch, target=fresh.target, throw=jnp.zeros_like(state.throw),
        key=split[:, 1],
    )  # fmt: skip
    wipe = clear | (spec.setting == "multistep")
    return _select(restart, _select(wipe, _emptied(begun), begun), state)


def _slot(spec: Spec, state: EnvState) -> jax.Array:
    """(B,) the slot whose throws the agent sees: the plane's (onestep) or the episode's (multistep)."""
    return state.design if spec.setting == "onestep" else jnp.zeros_like(state.design)


def history(spec: Spec, state: EnvState) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The throws each agent sees now: trajectories (B, n, T, 10), masks (B, n, T), availability (B, n)."""
    rows, slot = jnp.arange(state.design.shape[0]), _slot(spec, state)
    return state.trajectory[rows, slot], state.mask[rows, slot], state.available[rows, slot]


def observe(spec: Spec, state: EnvState, vae: vae_lib.VAEState | None) -> jax.Array | dict[str, jax.Array]:
    """The agent's state: with a VAE (or no history) the paper's ``(z_initial, z_target, d, v, z_1..z_n)``
    (B, 6 + n * latent), built by the learner's functions; else the task features (B, 6) with the raw
    previous trajectories (B, n, T, 10) and their masks (B, n, T)."""
    features = ppt_task.task_features(state.launch, state.target)
    trajectory, mask, available = history(spec, state)
    if spec.history == 0:
        return features
    if vae is None:
        return {"task": features, "trajectory": trajectory, "mask": mask}
    latents = observation.encode_available(vae, trajectory, mask, available, spec.learner_config())
    return ppt_task.observation(features, latents)


def stored_trajectory(flight: Flight) -> jax.Array:
    """(B, T, 10) the flight's trajectory as a history keeps it: zero where masked, so no value of a
    point that is not one (a diverged or never-launched throw's NaN) reaches a later observation."""
    return jnp.where(flight.mask[..., None], flight.trajectory, 0.0)


def step(
    spec: Spec, fleet: Fleet, state: EnvState, action: jax.Array, active: jax.Array, restart: bool = False
) -> tuple[EnvState, Flight, jax.Array, jax.Array]:
    """Throw the environments' planes with policy actions in [-1, 1] (B, 3), in one batched call of
    the simulator; environments not ``active`` (B,) keep their state. The throw joins its slot's
    history (its masked points zero; a non-finite action's throw, which never left, stays out of it)
    and the next throw's targets are drawn, as the learner draws them. With ``restart`` an
    episode that ends begins the next one at once, its plane from that draw (the learner's
    ``advance_envs``). Returns the state, the flight, the reward (B,) (``ppt.learn.task.reward``) and
    whether the episode ended (B,)."""
    config = spec.learner_config()
    flight = relabel.fly(fleet, state.design, action, state.launch, state.target, config)
    reward = ppt_task.reward(flight, ppt_task.task_features(state.launch, state.target))
    split = jax.vmap(jax.random.split)(state.key)
    fresh = _draw(spec, split[:, 0])
    stepped = state.replace(launch=fresh.launch, target=fresh.target, throw=state.throw + 1, key=split[:, 1])
    if spec.history:
        rows, slot = jnp.arange(state.design.shape[0]), _slot(spec, state)

        def shift(buf, new):  # the oldest throw drops out, the newest goes last (as ppt.learn.replay.shift_in)
            return buf.at[rows, slot].set(jnp.concatenate([buf[rows, slot, 1:], new[:, None]], axis=1))

        kept = stepped.replace(
            trajectory=shift(state.trajectory, stored_trajectory(flight)), mask=shift(state.mask, flight.mask),
            available=shift(state.available, jnp.ones_like(active)),
        )  # fmt: skip
        stepped = _select(
            jnp.all(jnp.isfinite(action), axis=-1), kept, stepped
        )  # a non-finite action threw nothing: no history
    done = stepped.throw >= spec.episode_throws
    if restart:
        begun = stepped.replace(design=fresh.design, throw=jnp.zeros_like(state.throw))
        stepped = _select(done, _emptied(begun) if spec.setting == "multistep" else begun, stepped)
    return _select(active, stepped, state), flight, reward, done & active


@functools.partial(jax.jit, static_argnames="spec")
def reset_program(spec: Spec, state: EnvState, keys, restart, clear, vae) -> tuple[EnvState, Any]:
    """``start`` then ``observe``: one compiled call."""
    state = start(spec, state, keys, restart, clear)
    return state, observe(spec, state, vae)


@functools.partial(jax.jit, static_argnames="spec")
def step_program(spec: Spec, fleet: Fleet, state: EnvState, action, active, vae):
    """``step`` then ``observe``: one compiled call; what a host shows of each throw comes back too."""
    before = state
    state, flight, reward, done = step(spec, fleet, state, action, active)
    shown = {
        "design": before.design, "launch": before.launch, "target": before.target, "throw": state.throw,
        "trajectory": stored_trajectory(flight), "mask": flight.mask, "landed": flight.landed,
        "diverged": flight.diverged, "landing_position": flight.landing_position,
    }  # fmt: skip
    return state, observe(spec, state, vae), reward, done, shown
