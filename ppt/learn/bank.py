"""What the estimator learns from: throws of known planes simulated once, in a bank
(``simulated_histories``, ``estimator_practice``). The bank also gives the critics launches the
policy never tries (``bank_transitions``, with ``bank_share``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ppt.learn import estimator, observation, relabel, sac, task, vae
from ppt.learn.config import TrainConfig
from ppt.sim.model import Fleet
from ppt.sim.throw import headed_points


@struct.dataclass
class PracticeBank:
    """Throws of known planes simulated once with random launches (``ppt.host.bank_of_throws``): the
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


def estimator_practice(
    estimator_state: estimator.EstimatorState, practice: PracticeBank, rng: jax.Array, updates: int, config: TrainConfig
) -> tuple[estimator.EstimatorState, jax.Array]:
    """``updates`` Adam steps of the estimator, each on ``estimator.histories`` histories drawn
    from the bank ``practice`` (``bank_histories``), the first k of their n throws held, k uniform
    in 0..n (``held_prefix``). Returns the mean loss too."""
    H, n = config.estimator.histories, config.history

    def one(reader, key):
        # four keys, as when fleets practised too, so that the bank's draws stay those measured
        d_rng, _, h_rng, _ = jax.random.split(key, 4)
        picked = bank_histories(practice, d_rng, H, n)
        held = held_prefix(h_rng, H, n)
        reader, m = estimator.update(
            reader, picked.trajectory, picked.mask, held, picked.target, jnp.ones(H, jnp.float32)
        )
        return reader, m["loss"]

    reader, losses = jax.lax.scan(one, estimator_state, jax.random.split(rng, updates))
    return reader, jnp.mean(losses)


def simulated_histories(
    fleet: Fleet, design: jax.Array, action: jax.Array, rng: jax.Array, config: TrainConfig
) -> tuple[jax.Array, jax.Array]:
    """Trajectories (N, n, T, F) and masks (N, n, T) of n throws of each design ``design`` (N,) of
    ``fleet`` with actions (N, n, 3), from launch heights of the task's distribution: a bank's
    throws of known planes (the targets drawn do not change a flight)."""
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
