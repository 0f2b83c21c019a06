"""Replay that stores every trajectory once and refers to it by throw id.

Every throw gets a global id (0, 1, 2, ...) and lives in slot ``id % capacity`` of two ring
buffers written in lockstep: its transition (task features, action, reward, next task features,
done, the ids of the previous throws the agent saw) and its trajectory (points and mask). The
previous-throw latents are not stored: the learner encodes the referenced trajectories with the
current VAE whenever it samples. The next state's history is this throw's history shifted by one
with this throw appended, so it needs no storage either.

Once the ring wraps, a history can refer to a throw whose slot was overwritten; each slot keeps
the id it holds, so such a transition is detected and sampled with weight 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ppt.learn.task import TASK_FEATURES

MISSING = -1  # id of an empty history slot


@struct.dataclass
class Replay:
    """Ring buffers, (C, ...) each; ``count`` is the number of throws ever added."""

    task: jax.Array  # (C, S) a state's task features, and what else it holds (6 or more)
    next_task: jax.Array  # (C, S)
    action: jax.Array  # (C, A) in [-1, 1]
    reward: jax.Array  # (C,)
    done: jax.Array  # (C,) bool
    history: jax.Array  # (C, n) int32 ids, oldest first, MISSING-padded at the front
    slot_id: jax.Array  # (C,) int32 id held by each slot, MISSING if empty
    trajectory: jax.Array  # (C, T, F)
    mask: jax.Array  # (C, T) bool
    count: jax.Array  # () int32

    @property
    def capacity(self) -> int:
        return int(self.reward.shape[0])


def init(capacity: int, history: int, action_dim: int, points: int, features: int, task: int = TASK_FEATURES) -> Replay:
    """An empty replay; ``task``: numbers per stored state besides its history."""
    f = jnp.float32
    return Replay(
        task=jnp.zeros((capacity, task), f),
        next_task=jnp.zeros((capacity, task), f),
        action=jnp.zeros((capacity, action_dim), f),
        reward=jnp.zeros((capacity,), f),
        done=jnp.zeros((capacity,), bool),
        history=jnp.full((capacity, history), MISSING, jnp.int32),
        slot_id=jnp.full((capacity,), MISSING, jnp.int32),
        trajectory=jnp.zeros((capacity, points, features), f),
        mask=jnp.zeros((capacity, points), bool),
        count=jnp.zeros((), jnp.int32),
    )


def add(replay: Replay, task, next_task, action, reward, done, history, trajectory, mask) -> tuple[Replay, jax.Array]:
    """Append B throws (leading axis B <= capacity); returns the replay and their ids (B,)."""
    batch = reward.shape[0]
    ids = replay.count + jnp.arange(batch, dtype=jnp.int32)
    slots = ids % replay.capacity
    put = lambda buf, x: buf.at[slots].set(x.astype(buf.dtype))  # noqa: E731
    new = replay.replace(
        task=put(replay.task, task),
        next_task=put(replay.next_task, next_task),
        action=put(replay.action, action),
        reward=put(replay.reward, reward),
        done=put(replay.done, done),
        history=put(replay.history, history),
        slot_id=put(replay.slot_id, ids),
        trajectory=put(replay.trajectory, trajectory),
        mask=put(replay.mask, mask),
        count=replay.count + batch,
    )
    return new, ids


def slots_of(replay: Replay, ids: jax.Array) -> jax.Array:
    """The ring slots (any shape) where throw ids would be held; a missing id reads slot 0."""
    return jnp.where(ids >= 0, ids, 0) % replay.capacity


def lookup(replay: Replay, ids: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Trajectories (..., T, F), masks (..., T) and availability (...) of throw ids (any shape).

    Missing or overwritten ids come back unavailable, with an all-False mask.
    """
    slots = slots_of(replay, ids)
    available = (ids >= 0) & (replay.slot_id[slots] == ids)
    return replay.trajectory[slots], replay.mask[slots] & available[..., None], available


def shift_in(history: jax.Array, ids: jax.Array) -> jax.Array:
    """History (..., n) after throws ``ids`` (...): the oldest drops out, the newest goes last."""
    if history.shape[-1] == 0:
        return history
    return jnp.concatenate([history[..., 1:], ids[..., None]], axis=-1)


def sample(replay: Replay, rng: jax.Array, batch: int) -> jax.Array:
    """Uniform ids (batch,) among the throws still held; needs at least one."""
    held = jnp.minimum(replay.count, replay.capacity)
    offset = jax.random.randint(rng, (batch,), 0, held)
    return replay.count - held + offset
