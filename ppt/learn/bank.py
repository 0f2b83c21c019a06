"""What the estimator learns from: the histories behind stored throws (``estimator_update``, one
Adam step per SAC step), or throws of known planes simulated for it each step or once, in a bank
(``estimator_practice``). The bank also gives the critics launches the policy never tries
(``bank_transitions``, with ``bank_share``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ppt.learn import estimator, observation, relabel, sac, task, vae
from ppt.learn import replay as rb
from ppt.learn.config import TrainConfig
from ppt.sim.model import Fleet
from ppt.sim.throw import headed_points


def fresh_weight(history: jax.Array, available: jax.Array) -> jax.Array:
    """(N,) 1 where every throw a state refers to is still held, 0 where the replay overwrote one.

    history: (N, n) ids (MISSING where the agent saw no throw); available: (N, n) from ``rb.lookup``.
    """
    return jnp.all(available | (history == rb.MISSING), axis=-1).astype(jnp.float32)


def estimator_update(
    estimator_state: estimator.EstimatorState, replay: rb.Replay, ids: jax.Array, config: TrainConfig
) -> tuple[estimator.EstimatorState, jax.Array]:
    """One Adam step of the estimator on the histories behind throws ``ids`` (N,), each against its
    design's stored parameters; a history the replay overwrote in part weighs 0. Returns the loss too."""
    slots = ids % replay.capacity
    history = replay.history[slots]
    trajectory, mask, available = rb.lookup(replay, history)
    target = replay.task[slots, task.TASK_FEATURES :]
    weight = fresh_weight(history, available)
    new, m = estimator.update(estimator_state, trajectory, mask, available, target, weight, config.estimator)
    return new, m["loss"]


def practices_estimator(config: TrainConfig) -> bool:
    """Whether the estimator learns from throws simulated for it (``estimator_practice``) rather
    than from the SAC batches' stored histories (``estimator_update``)."""
    return config.estimates and config.estimator.source != "replay"


@struct.dataclass
class PracticeBank:
    """Throws of known planes simulated once with random launches (``estimator.source=bank``): the
    estimator's practice and, with ``bank_share``, part of every SAC batch (``bank_transitions``)."""

    trajectory: jax.Array  # (P, K, T, F) K throws of each of P planes
    mask: jax.Array  # (P, K, T)
    action: jax.Array  # (P, K, 3) the actions in [-1, 1] that launched them (their yaw's frame aside)
    target: jax.Array  # (P, Q) the planes' ``task.design_parameters``

    @property
    def num_designs(self) -> int:
        return int(self.target.shape[0])


def bank_histories(bank: PracticeBank, rng: jax.Array, histories: int, n: int) -> PracticeBank:
    """H random planes of ``bank``, as a bank of H planes of n throws each (trajectories
    (H, n, T, F), masks, actions, targets (H, Q)): n of the plane's K throws without repeats, in a
    random order."""
    d_rng, o_rng = jax.random.split(rng)
    design = jax.random.randint(d_rng, (histories,), 0, bank.num_designs)
    order = jnp.argsort(jax.random.uniform(o_rng, (histories, bank.trajectory.shape[1])), axis=1)[:, :n]

    def pick(x):  # the n throws alone, not the plane's K
        return x[design[:, None], order]

    return PracticeBank(pick(bank.trajectory), pick(bank.mask), pick(bank.action), bank.target[design])


def bank_transitions(
    bank: PracticeBank,
    estimator_state: estimator.EstimatorState,
    rng: jax.Array,
    count: int,
    config: TrainConfig,
    vae_state: vae.VAEState | None = None,
) -> sac.Transitions:
    """``count`` one-step transitions of the bank's random launches, for the critics to learn the
    launches the policy never tries (``bank_share``). Each is a throw of a random plane of the bank
    aimed at a target of the task's distribution, its yaw action uniform in [-1, 1] and its path
    turned to that yaw's heading (a flight turned about the vertical through its launch flies the
    same path turned: ``ppt.learn.residual``), scored as ``relabel`` scores a stored throw. Its
    state reads k of n other throws of the plane, k uniform in 0..n, held in the history's last k
    slots as the replay's histories fill (``held_prefix`` reversed), as the estimator practises."""
    n = config.history
    d_rng, t_rng, y_rng, h_rng = jax.random.split(rng, 4)
    picked = bank_histories(bank, d_rng, count, n + 1)
    trajectory, mask = picked.trajectory[:, 0], picked.mask[:, 0]
    launch = trajectory[:, 0, :3]  # above the origin, where every throw starts
    target = task.sample_targets(t_rng, count, config.task)
    yaw = jax.random.uniform(y_rng, (count,), minval=-1.0, maxval=1.0)
    action = picked.action[:, 0].at[:, 1].set(yaw)
    heading = jnp.deg2rad(task.world_action(action, launch, target, config.task.bounds, config.action_frame)[:, 1])
    points = headed_points(trajectory, heading)
    features = task.task_features(launch, target, config.action_frame)
    held = held_prefix(h_rng, count, n)[:, ::-1]
    obs = observation.observe(
        vae_state, estimator_state, features, picked.trajectory[:, 1:], picked.mask[:, 1:], held, config
    )
    outcome = None
    if config.critic == "miss":
        outcome = task.miss_vectors(points, mask, launch, target, config.action_frame)
    reward = -task.path_distance(points, mask, target)
    return sac.Transitions(
        obs=obs, action=action, next_obs=obs,
        reward=reward,
        done=jnp.ones((count,), bool), weight=jnp.ones((count,), jnp.float32), outcome=outcome,
    )  # fmt: skip


def replayed_actions(replay: rb.Replay, rng: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """(*shape, 3) actions drawn from those the replay holds, so simulated throws follow the
    agent's own launches; uniform random ones while it holds none."""
    a_rng, u_rng = jax.random.split(rng)
    held = jnp.minimum(replay.count, replay.capacity)
    stored = replay.action[jax.random.randint(a_rng, shape, 0, jnp.maximum(held, 1))]
    uniform = jax.random.uniform(u_rng, (*shape, relabel.ACTION_DIM), minval=-1.0, maxval=1.0)
    return jnp.where(held > 0, stored, uniform)


def estimator_practice(
    estimator_state: estimator.EstimatorState,
    practice: Fleet | PracticeBank,
    replay: rb.Replay | None,
    rng: jax.Array,
    updates: int,
    config: TrainConfig,
) -> tuple[estimator.EstimatorState, jax.Array]:
    """``updates`` Adam steps of the estimator, each on ``estimator.histories`` histories of known
    planes, the first k of their n throws held, k uniform in 0..n (``held_prefix``): of random
    designs of the fleet ``practice`` thrown afresh with actions the replay holds
    (``replayed_actions``), so that no history comes twice and each step's loss is its error on
    histories it never saw; or drawn from the bank ``practice`` (``bank_histories``; ``replay``
    unused). Returns the mean loss too."""
    H, n = config.estimator.histories, config.history

    def one(reader, key):
        d_rng, a_rng, h_rng, s_rng = jax.random.split(key, 4)
        if isinstance(practice, PracticeBank):
            picked = bank_histories(practice, d_rng, H, n)
            trajectory, mask, target = picked.trajectory, picked.mask, picked.target
        else:
            design = jax.random.randint(d_rng, (H,), 0, practice.num_designs)
            action = replayed_actions(replay, a_rng, (H, n))
            trajectory, mask = simulated_histories(practice, design, action, s_rng, config)
            target = task.design_parameters(practice.vertices[design], config.ranges)
        reader, m = estimator.update(
            reader, trajectory, mask, held_prefix(h_rng, H, n), target, jnp.ones(H, jnp.float32), config.estimator
        )
        return reader, m["loss"]

    reader, losses = jax.lax.scan(one, estimator_state, jax.random.split(rng, updates))
    return reader, jnp.mean(losses)


def simulated_histories(
    fleet: Fleet, design: jax.Array, action: jax.Array, rng: jax.Array, config: TrainConfig
) -> tuple[jax.Array, jax.Array]:
    """Trajectories (N, n, T, F) and masks (N, n, T) of n throws of each design ``design`` (N,) of
    ``fleet`` with actions (N, n, 3), from launch heights of the task's distribution: histories of
    known planes, as many as wanted, for the estimator (the targets drawn do not change a flight)."""
    N, n = action.shape[:2]
    l_rng, t_rng = jax.random.split(rng)
    launch = task.sample_launches(l_rng, N * n, config.task)
    target = task.sample_targets(t_rng, N * n, config.task)
    flight = relabel.fly(
        fleet, jnp.repeat(design, n), action.reshape(N * n, relabel.ACTION_DIM), launch, target, config
    )
    return flight.trajectory.reshape(N, n, *flight.trajectory.shape[1:]), flight.mask.reshape(N, n, -1)


def held_prefix(rng: jax.Array, histories: int, n: int) -> jax.Array:
    """(histories, n) masks of the first k throws held, k uniform in 0..n: the states of every
    throw of an episode, from no history to a full one."""
    k = jax.random.randint(rng, (histories, 1), 0, n + 1)
    return jnp.arange(n)[None] < k
