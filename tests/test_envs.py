"""The Gymnasium and Brax environments (ppt.envs) against Gymnasium's checker, ppt's learner and Brax's SAC.

Tiny settings throughout, as the tiny preset's (three planes, n = 2, 1 s flights of 8 points, a
VAE of 4 latents) with the Euler integrator, whose throw compiles in half the time of RK4's; the
environments share compiled programs between tests wherever their sizes agree.
"""

from __future__ import annotations

import functools
import subprocess
import sys
import warnings

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import ppt.envs  # noqa: F401  (registers the environments)
from ppt import checkpoint
from ppt.envs import core
from ppt.learn import observation, task, updates
from ppt.learn import replay as rb
from ppt.learn.vae import VAEConfig
from ppt.sim.model import PhysicsConfig
from ppt.sim.throw import FlightConfig, launch_from_action
from tests.helpers import random_vae

TINY = {
    "designs": 3, "history": 2, "flight": FlightConfig(max_time=1.0, record_points=8),
    "physics": PhysicsConfig(integrator="euler"), "vae": VAEConfig(hidden=8, latent=4),
}  # fmt: skip
N = TINY["history"]
pytestmark = pytest.mark.filterwarnings("ignore:JAXopt is no longer maintained:DeprecationWarning")  # Brax imports it


@pytest.fixture(scope="module")
def vae_path(tmp_path_factory):
    """A tiny untrained VAE (``random_vae``), saved as experiments/pretrain_vae.py saves one."""
    state = random_vae(TINY["vae"], TINY["flight"].record_points)
    return str(checkpoint.save(tmp_path_factory.mktemp("vae") / "vae", state))


def checked(env) -> list[str]:
    """Run Gymnasium's checker; the warnings it gave other than for unbounded observations."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    return [str(w.message) for w in caught if "infinity" not in str(w.message)]


def test_check_env_onestep_with_vae(vae_path):
    env = gym.make("ppt/OneStep-v0", vae_checkpoint=vae_path, **TINY)
    assert env.observation_space.shape == (task.TASK_FEATURES + N * TINY["vae"].latent,)
    assert checked(env) == []


def test_check_env_multistep_raw_history():
    env = gym.make("ppt/Multistep-v0", render_mode="rgb_array", **TINY)
    assert isinstance(env.observation_space, gym.spaces.Dict)
    assert env.observation_space["trajectory"].shape == (N, 8, 10)
    assert checked(env) == []


def launch_point(throw: dict) -> np.ndarray:
    """(10,) the first recorded point of a throw: the launch state."""
    return throw["trajectory"][0]


@functools.partial(jax.jit, static_argnums=2)
def expected_launch(action: jax.Array, position: jax.Array, bounds) -> jax.Array:
    """(10,) the launch state from which ppt's learner would throw ``action`` (3,) in [-1, 1]."""
    launch = launch_from_action(task.scale_action(action[None], bounds), position)
    return jnp.concatenate([launch.position[0], launch.velocity[0], launch.quat[0]])


@jax.jit
def remember(replay: rb.Replay, store: jax.Array, design: jax.Array, throw: dict) -> tuple[rb.Replay, jax.Array]:
    """The learner's replay and plane store (D, n) after a throw of plane ``design`` ()."""
    zeros = jnp.zeros((1, task.TASK_FEATURES))
    replay, ids = rb.add(
        replay, zeros, zeros, jnp.zeros((1, 3)), jnp.zeros(1), jnp.ones(1, bool), store[design][None],
        throw["trajectory"][None], throw["mask"][None],
    )  # fmt: skip
    return replay, updates.push_store(store, design[None], ids)


def assert_reward_is_the_miss(reward: float, throw: dict) -> None:
    """Minus the minimal distance to the target over the physics steps: the recorded points, a subset
    of them, come no closer, and the launch point is one of them."""
    points = throw["trajectory"][throw["mask"], :3]
    closest = np.linalg.norm(points - throw["target"], axis=-1).min()
    assert not throw["diverged"]
    assert 0.0 <= -reward <= closest + 1e-4


def test_onestep_sees_what_the_learner_sees(vae_path):
    """Episodes of a plane store: each observation equals the learner's (its replay, plane store and
    latents), the throws leave from the launch the learner's action scaling gives, the store keeps
    a plane's throws across unseeded resets and a seeded reset empties it."""
    env = gym.make("ppt/OneStep-v0", vae_checkpoint=vae_path, **TINY).unwrapped
    config, vae_state = env.setup.config, env.setup.vae
    replay = rb.init(16, N, 3, 8, 10)
    store = jnp.full((config.designs, N), rb.MISSING, jnp.int32)
    latents = jax.jit(lambda replay, ids: observation.throw_features(vae_state, *rb.lookup(replay, ids), config))
    features = jax.jit(task.task_features)
    rng = np.random.default_rng(0)
    first, info = env.reset(seed=0)
    obs, seen = first, 0
    for _ in range(8):
        want = latents(replay, store[info["design"]][None])[0]
        np.testing.assert_allclose(obs[task.TASK_FEATURES :], np.asarray(want).reshape(-1), atol=1e-5)
        seen += int(np.any(store[info["design"]] >= 0))
        action = rng.uniform(-1, 1, 3).astype(np.float32)
        _, reward, terminated, truncated, step_info = env.step(action)
        throw = env.last_throw
        assert (terminated, truncated, step_info["design"]) == (True, False, info["design"])
        np.testing.assert_allclose(obs[: task.TASK_FEATURES], features(throw["launch"], throw["target"]), atol=1e-6)
        launch = expected_launch(action, throw["launch"], config.task.bounds)
        np.testing.assert_allclose(launch_point(throw), launch, atol=1e-5)
        assert_reward_is_the_miss(reward, throw)
        replay, store = remember(replay, store, jnp.asarray(info["design"]), throw)
        obs, info = env.reset()
    assert seen >= 3  # planes came back with throws in the store
    again, _ = env.reset(seed=0)
    np.testing.assert_array_equal(again, first)  # the store emptied: the seed replays from the start
    other, _ = env.reset(seed=1)
    assert not np.allclose(other, first)


def test_multistep_history_render_and_bad_actions():
    env = gym.make("ppt/Multistep-v0", render_mode="rgb_array", **TINY).unwrapped
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(3, np.float32))
    obs, _ = env.reset(seed=3)
    frames = []
    for t in range(N + 1):
        filled = obs["mask"].any(axis=-1)
        assert filled.tolist() == [False] * (N - t) + [True] * t  # oldest first, the newest last
        obs, _, terminated, _, info = env.step(np.full(3, 0.5 - 0.4 * t, np.float32))
        np.testing.assert_array_equal(obs["trajectory"][-1], env.last_throw["trajectory"])
        assert terminated == (t == N) and info["throw"] == t + 1
        frames.append(env.render())
    assert frames[0].shape[2] == 3 and frames[0].dtype == np.uint8 and frames[0].std() > 10
    assert np.abs(frames[0].astype(int) - frames[1]).sum() > 0  # each frame draws its own throw
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(3, np.float32))
    obs, _ = env.reset()
    assert not obs["mask"].any() and not obs["trajectory"].any()  # a new episode, an empty history

    outcomes = []
    for action in ([5.0, -7.0, 1.5], [1.0, -1.0, 1.0]):  # out of range, and what it clips to
        env.reset(seed=4)
        outcomes.append(env.step(np.asarray(action, np.float32))[:2])
    np.testing.assert_array_equal(outcomes[0][0]["trajectory"], outcomes[1][0]["trajectory"])
    assert outcomes[0][1] == outcomes[1][1]
    for bad in ([np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [0.0, 0.0]):
        with pytest.raises(ValueError):
            env.step(np.asarray(bad, np.float32))


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def close(a, b) -> None:
    """Equal, floats to float32 rounding (a batch of one and one of N compile to different programs)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind == "f":
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    else:
        np.testing.assert_array_equal(a, b)


def same(ours, theirs) -> None:
    """Observations, infos and the rest, nested alike and ``close`` leaf by leaf (``final_obs``: objects)."""
    if isinstance(ours, dict):
        assert ours.keys() == theirs.keys()
        for key in ours:
            same(ours[key], theirs[key])
    elif isinstance(ours, tuple | list) or (isinstance(ours, np.ndarray) and ours.dtype == object):
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs):
            same(a, b)
    elif ours is not None or theirs is not None:
        close(ours, theirs)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_vector_env_is_n_single_envs_in_one_throw(mode, monkeypatch):
    count, steps = 3, 2 * (N + 1) + 1
    vector = gym.make_vec("ppt/Multistep-v0", num_envs=count, vectorization_mode="vector_entry_point",
                          autoreset_mode=mode, **TINY)  # fmt: skip
    singles = gym.vector.SyncVectorEnv([lambda: gym.make("ppt/Multistep-v0", **TINY)] * count, autoreset_mode=mode)
    assert vector.metadata["autoreset_mode"] == mode
    assert vector.single_observation_space == singles.single_observation_space
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, (steps, count, 3)).astype(np.float32)
    calls, program = [], core.step_program
    monkeypatch.setattr(core, "step_program", lambda *a: calls.append(a[3].shape) or program(*a))
    ours = [vector.reset(seed=7), *(vector.step(a) for a in actions)]
    monkeypatch.undo()
    assert calls == [(count, 3)] * steps  # one batched throw per step
    theirs = [singles.reset(seed=7), *(singles.step(a) for a in actions)]
    same(ours, theirs)
    assert sum(out[2].sum() for out in ours[1:]) == 2 * count  # every environment ended two episodes


def brax_env(setting: str, **settings):
    from ppt.envs.brax_env import BraxEnv

    return BraxEnv(setting, **{**TINY, **settings})


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_brax_env_under_jit_vmap_and_brax_autoreset(setting):
    """Under Brax's training wrapper (a vmap, and the autoreset Brax's agents use, which puts an episode's
    first state back when it ends) every throw has a fresh target, the one plane's store keeps its
    last n throws across one-step episodes, and a multistep episode's history empties when it ends."""
    from brax.envs.wrappers.training import wrap

    env, count, throws = brax_env(setting, designs=1), 4, 1 if setting == "onestep" else N + 1
    assert env.observation_size["trajectory"] == (N, 8, 10)
    wrapped = wrap(env, episode_length=throws)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), count))
    step = jax.jit(wrapped.step)
    for k in range(1, 2 * (N + 1) + 1):
        before = state.obs["task"]
        state = step(state, jnp.zeros((count, env.action_size)))
        np.testing.assert_array_equal(state.done, float(k % throws == 0))
        assert np.all(state.reward < 0) and np.allclose(state.metrics["miss"], -state.reward)
        assert np.all(np.any(state.obs["task"] != before, axis=-1))  # a new target, also after an episode ends
        held = min(k, N) if setting == "onestep" else k % throws  # oldest first, the newest last
        want = np.array([False] * (N - held) + [True] * held)
        np.testing.assert_array_equal(state.obs["mask"].any(axis=-1), np.broadcast_to(want, (count, N)))


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_brax_env_keeps_a_nan_throw_out_of_every_later_observation(setting):
    """A NaN action (environment 0's first) gets a finite reward and never reaches the history: every
    later observation and stored throw is finite, in later one-step episodes of the same plane too, and
    a throw's masked points are stored as zeros."""
    from brax.envs.wrappers.training import wrap

    low = task.TaskConfig(launch_height=(1.0, 1.0))  # from 1 m a slow, nose-down throw lands within the 1 s
    env, count, throws = brax_env(setting, designs=1, task=low), 4, 1 if setting == "onestep" else N + 1
    wrapped = wrap(env, episode_length=throws)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), count))
    step = jax.jit(wrapped.step)
    zeros = jnp.zeros((count, env.action_size))
    state = step(state, zeros.at[0, 1].set(jnp.nan))
    assert np.all(np.isfinite(state.reward))
    held = state.obs["mask"].any(axis=-1).sum(axis=-1)
    assert held[0] == 0 and np.all(held[1:] == 1)
    masked_points, down = 0, zeros - 1.0
    for _ in range(2 * (N + 1)):
        state = step(state, down)
        for leaf in [*jax.tree.leaves(state.obs), *jax.tree.leaves(state.pipeline_state)]:
            assert np.all(np.isfinite(leaf)) if leaf.dtype.kind == "f" else True
        trajectory, mask = np.asarray(state.obs["trajectory"]), np.asarray(state.obs["mask"])
        assert np.all(trajectory[~mask] == 0)
        masked_points += int(np.sum(~mask & mask.any(axis=-1, keepdims=True)))  # past a held throw's landing
    assert masked_points > 0  # the zeros above were of real throws' masked points, not only of empty slots


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_brax_sac_trains_on_the_brax_env():
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    env = brax_env("onestep", history=0)  # the task features alone: the VAE's path costs compile time, tested above
    progress = []
    make_policy, params, _ = sac.train(
        env, num_timesteps=48, episode_length=1, num_envs=4, num_eval_envs=4, batch_size=8, min_replay_size=0,
        grad_updates_per_step=2, num_evals=1, seed=0, progress_fn=lambda step, m: progress.append(m),
        network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(8, 8)),
    )  # fmt: skip
    metrics = progress[-1]
    assert metrics["training/buffer_current_size"] > 4  # the environment's throws filled Brax's replay
    assert all(np.isfinite(metrics[f"training/{k}"]) for k in ("critic_loss", "actor_loss", "alpha_loss"))
    reward = metrics["eval/episode_reward"]
    assert reward < 0 and np.isclose(metrics["eval/episode_miss"], -reward)
    obs = env.reset(jax.random.PRNGKey(1)).obs
    action, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(2))
    assert action.shape == (3,) and np.all(np.abs(action) <= 1)


def test_a_program_that_imports_only_gymnasium_makes_ppts_environments():
    """Gymnasium 1.x loads no plugins: a bare id needs ``import ppt.envs`` first, and the id that names
    the module (``ppt.envs:ppt/...``) makes the environment in a fresh process that imported only Gymnasium."""
    program = """
import sys
import gymnasium as gym
try:
    gym.make("ppt/Multistep-v0")
    raise SystemExit("a bare ppt id was found without importing ppt.envs: the docs say it needs the import")
except gym.error.NamespaceNotFound:
    pass
assert "ppt" not in sys.modules
env = gym.make("ppt.envs:ppt/Multistep-v0", designs=1, history=0)
print(env.spec.id, type(env.unwrapped).__module__, type(env.unwrapped).__name__, env.observation_space.shape)
"""
    out = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["ppt/Multistep-v0", "ppt.envs.gymnasium_env", "MultistepEnv", "(6,)"]
