"""ppt's task as a Brax environment, so that Brax's own agents (``brax.training.agents.*``) train on it.

``BraxEnv(setting="onestep" | "multistep", config=None, **settings)`` takes what the Gymnasium
environments take (``ppt.envs.core.make_setup``) and runs the same functions (``ppt.envs.core``)
on a batch of one, which Brax's ``VmapWrapper`` batches further. Observations are those of the
Gymnasium environments: the paper's flat state with a VAE (or n = 0), else a dict of the task
features and the raw previous throws (Brax's SAC needs the flat one). Actions in [-1, 1] (3,) are
clipped and scaled as the learner scales them; a non-finite one flies as ppt flies it, diverged,
with the reward of a throw that never left, and stays out of the history, so every later
observation is finite (the Gymnasium environments refuse it instead).

An episode that ends begins the next one in the same ``step`` (``done`` = 1 on the state that
already holds it), keeping the plane store (one-step); a fresh ``reset`` empties it. Brax's
``AutoResetWrapper`` (``brax.envs.training.wrap``, what Brax's agents use) puts an episode's
first observation and pipeline state back when it ends, which would throw every environment at
its first target and plane forever: ``step`` keeps that wrapper's ``first_obs`` and
``first_pipeline_state`` at the new episode's start, so fresh planes and targets come through it.
The whole ``EnvState`` is the pipeline state, so an episode the wrapper truncates (an
``episode_length`` shorter than the n + 1 throws) restarts consistently, from its own start.

Brax 0.14.2's agents call ``jax.device_put_replicated``, which JAX 0.10 (ppt's pin) removed
(google/brax#671); importing this module puts JAX's documented replacement back where it is missing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import register_environment
from brax.envs.base import Env, State

from ppt.envs import core
from ppt.learn.task import TASK_FEATURES
from ppt.sim.throw import TRAJECTORY_FEATURES


def _device_put_replicated(x, devices):
    """``x`` stacked once per device along a new leading axis, a slice on each: the drop-in replacement
    that JAX's pmap migration guide gives for ``jax.device_put_replicated``."""
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("x",)), jax.sharding.PartitionSpec("x"))
    return jax.tree.map(lambda y: jax.device_put(jnp.stack([jnp.asarray(y)] * len(devices)), sharding), x)


try:
    jax.device_put_replicated  # noqa: B018
except AttributeError:  # JAX >= 0.10; Brax's agents still call it
    jax.device_put_replicated = _device_put_replicated


def _key_data(rng: jax.Array) -> jax.Array:
    """(2,) uint32 of a legacy or a typed JAX key."""
    return jax.random.key_data(rng) if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng


def _one(tree):
    """The only environment of a batch of one."""
    return jax.tree.map(lambda x: x[0], tree)


class BraxEnv(Env):
    """ppt's one-step or multistep task as a ``brax.envs.base.Env`` (see the module doc)."""

    def __init__(self, setting: str = "onestep", config=None, **settings):
        self.setup = core.make_setup(setting, config, **settings)

    def reset(self, rng: jax.Array) -> State:
        spec, one = self.setup.spec, jnp.ones((1,), bool)
        state = core.start(spec, core.empty(spec, 1), _key_data(rng)[None], one, one)
        zero = jnp.zeros(())
        obs = _one(core.observe(spec, state, self.setup.vae))
        return State(pipeline_state=state, obs=obs, reward=zero, done=zero, metrics={"miss": zero})

    def step(self, state: State, action: jax.Array) -> State:
        s, one = self.setup, jnp.ones((1,), bool)
        env, _, reward, done = core.step(s.spec, s.fleet, state.pipeline_state, action[None], one, restart=True)
        obs = _one(core.observe(s.spec, env, s.vae))
        info = dict(state.info)
        for key, new in (("first_obs", obs), ("first_pipeline_state", env)):
            if key in info:  # under Brax's AutoResetWrapper: its reset is this new episode's start
                info[key] = jax.tree.map(lambda a, b: jnp.where(done[0], a, b), new, info[key])
        return state.replace(
            pipeline_state=env, obs=obs, reward=reward[0], done=done[0].astype(jnp.float32),
            metrics={**state.metrics, "miss": -reward[0]}, info=info,
        )  # fmt: skip

    @property
    def observation_size(self) -> int | dict[str, tuple[int, ...]]:
        spec = self.setup.spec
        if self.setup.flat:
            return TASK_FEATURES + (spec.history * spec.vae.latent if self.setup.vae is not None else 0)
        n, T = spec.history, spec.flight.record_points
        return {"task": (TASK_FEATURES,), "trajectory": (n, T, TRAJECTORY_FEATURES), "mask": (n, T)}

    @property
    def action_size(self) -> int:
        return core.ACTION_DIM

    @property
    def backend(self) -> str:
        """ppt's flight engine (``ppt.sim.dynamics``), the one training flies."""
        return "freebody"


register_environment("ppt_onestep", lambda **kwargs: BraxEnv("onestep", **kwargs))
register_environment("ppt_multistep", lambda **kwargs: BraxEnv("multistep", **kwargs))
