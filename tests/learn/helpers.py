"""What the learner's tests share: the memoized tiny runs, and replays built by hand (no simulator), so
that a test says exactly which throws each state refers to."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.config import override, preset
from ppt.host import build_fleets
from ppt.learn import replay as rb
from ppt.learn import vae
from ppt.learn.learner import make_train

POINTS, LATENT = 8, 4


@functools.cache
def tiny(setting: str, *overrides: str):
    from ppt.host import practice_source

    config = override(preset("tiny", setting), list(overrides))
    fleets = build_fleets(config)
    return config, fleets, make_train(config, fleets[0], practice=practice_source(config, fleets[0]))


def run(trainer, config, key=0):
    state = jax.jit(trainer.init)(jax.random.PRNGKey(key), trainer.data)
    chunk = jax.jit(trainer.chunk)
    metrics = []
    for _ in range(config.chunks):
        state, m = chunk(state, trainer.data)
        metrics.append(jax.tree.map(np.asarray, m))
    return state, {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}


@functools.cache
def trained(setting: str, *overrides: str):
    config, _, trainer = tiny(setting, *overrides)
    return run(trainer, config)


def reads_run(setting: str, *overrides: str):
    """The xdist group of the tests that read one memoized tiny run: make test's --dist loadgroup
    gives them one worker, which trains it and compiles its programs once; spread over both
    workers, each would."""
    return pytest.mark.xdist_group("tiny_" + "_".join((setting, *overrides)))


def _config(setting, history=2, **extra):
    args = [f"history={history}", f"vae.latent={LATENT}", f"flight.record_points={POINTS}"]
    return override(preset("tiny", setting), args + [f"{k}={v}" for k, v in extra.items()])


def _trajectory(i):
    """A distinct, recognisable trajectory per throw id (T, 10), its mask valid up to a length."""
    t = np.linspace(0, 1, POINTS)
    traj = np.stack([np.sin(t * (i + 1) + k) for k in range(10)], axis=-1).astype(np.float32)
    mask = np.arange(POINTS) < 3 + i % (POINTS - 3)
    return traj, mask


def _replay(capacity, histories):
    """A replay holding throws 0, 1, ... whose stored histories are ``histories`` (N, n)."""
    histories = np.asarray(histories, np.int32)
    N, n = histories.shape
    r = rb.init(capacity, n, 3, POINTS, 10)
    trajs, masks = zip(*(_trajectory(i) for i in range(N)))
    return rb.add(
        r, jnp.arange(N * 6, dtype=jnp.float32).reshape(N, 6), -jnp.arange(N * 6, dtype=jnp.float32).reshape(N, 6),
        jnp.zeros((N, 3)), -jnp.arange(N, dtype=jnp.float32), jnp.zeros(N, bool), jnp.asarray(histories),
        jnp.asarray(np.stack(trajs)), jnp.asarray(np.stack(masks)),
    )[0]  # fmt: skip


def _vae(config):
    trajs, masks = zip(*(_trajectory(i) for i in range(16)))
    return vae.init(jax.random.PRNGKey(0), jnp.asarray(np.stack(trajs)), jnp.asarray(np.stack(masks)), config.vae)


def _encode_ids(v, r, ids, config):
    """Plain reference: encode each listed id on its own; zeros for MISSING or overwritten ids."""
    out = np.zeros((len(ids), LATENT), np.float32)
    for j, i in enumerate(ids):
        if i >= 0 and int(r.slot_id[i % r.capacity]) == i:
            traj, mask = _trajectory(i)
            out[j] = np.asarray(vae.encode(v, traj[None], mask[None], config.vae)[0][0])
    return out


EPISODE_HISTORIES = [[-1, -1], [-1, 0], [0, 1], [-1, -1], [-1, 3], [3, 4]]  # two multistep episodes of 3


K_ABOVE_ENVS = ("vae_update_every=8", "gradient_steps=0")  # one run for two paths


def _plain_parameters(vertices, config):
    low, high = (np.asarray(b) for b in config.ranges.bounds())
    free = high > low
    return ((np.asarray(vertices, np.float64) - (low + high) / 2) / np.where(free, (high - low) / 2, 1))[..., free]


# ppt.config.LEARNER at tiny sizes
LEARNER = (
    "identity=vae+estimate", "estimator.histories=8", "estimator.throws=6",
    "critic=miss", "action_frame=target", "bank_share=0.25", "relabel=0.9",
    "planner.refine_steps=2", "planner.residual_width=0.25", "planner.fit_steps=2", "planner.fit_prior=10",
)  # fmt: skip


@functools.cache
def trained_learner(setting: str):
    from ppt.host import practice_source

    config = override(preset("tiny", setting), list(LEARNER))
    fleets = build_fleets(config)
    bank = practice_source(config, fleets[0])
    trainer = make_train(config, fleets[0], practice=bank)
    state, metrics = run(trainer, config)
    return config, fleets, trainer, bank, state, metrics
