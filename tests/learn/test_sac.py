import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.learn import sac
from ppt.learn.networks import Critics, sample_tanh_gaussian

CONFIG = sac.SACConfig(hidden=(64, 64), batch_size=128, learning_rate=1e-3)


def test_tanh_gaussian_log_prob_is_the_change_of_variables():
    mean, log_std = jnp.array([[0.3, -1.0, 2.0]]), jnp.array([[-0.5, 0.0, -1.0]])
    action, log_prob = sample_tanh_gaussian(jax.random.PRNGKey(0), mean, log_std)
    u = jnp.arctanh(action)
    gauss = jax.scipy.stats.norm.logpdf(u, mean, jnp.exp(log_std))
    expected = jnp.sum(gauss - jnp.log(1 - action**2), axis=-1)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-3)
    assert np.all(np.abs(action) < 1)


def _bandit_batch(rng, n=128):
    """Contextual bandit: the best action equals the context; every transition is terminal."""
    o_rng, a_rng = jax.random.split(rng)
    obs = jax.random.uniform(o_rng, (n, 3), minval=-0.8, maxval=0.8)
    action = jax.random.uniform(a_rng, (n, 3), minval=-1, maxval=1)
    reward = -jnp.linalg.norm(action - obs, axis=-1)
    return sac.Transitions(
        obs=obs, action=action, reward=reward, next_obs=obs, done=jnp.ones(n, bool), weight=jnp.ones(n)
    )


def test_sac_learns_a_contextual_bandit():
    state = sac.init(jax.random.PRNGKey(0), 3, 3, CONFIG)

    def one(state, key):
        b_rng, u_rng = jax.random.split(key)
        return sac.update(state, _bandit_batch(b_rng), u_rng, CONFIG)

    state, metrics = jax.jit(lambda s, k: jax.lax.scan(one, s, k))(state, jax.random.split(jax.random.PRNGKey(1), 1500))
    obs = jax.random.uniform(jax.random.PRNGKey(2), (256, 3), minval=-0.8, maxval=0.8)
    error = jnp.linalg.norm(sac.act(state, obs, None, CONFIG) - obs, axis=-1)
    random_error = jnp.linalg.norm(
        jax.random.uniform(jax.random.PRNGKey(3), (256, 3), minval=-1, maxval=1) - obs, axis=-1
    )
    assert float(error.mean()) < 0.25 * float(random_error.mean())
    assert metrics["temperature"][-1] < metrics["temperature"][0]  # entropy above target: temperature falls
    assert np.all(np.isfinite(metrics["critic_loss"]))


def test_targets_track_critics_by_tau_and_zero_weight_changes_nothing_in_the_critic():
    state = sac.init(jax.random.PRNGKey(0), 3, 3, CONFIG)
    batch = _bandit_batch(jax.random.PRNGKey(1))
    new, _ = sac.update(state, batch, jax.random.PRNGKey(2), CONFIG)
    for c, t_old, t_new in zip(*(jax.tree.leaves(x) for x in (new.critic, state.target_critic, new.target_critic))):
        np.testing.assert_allclose(t_new, CONFIG.tau * c + (1 - CONFIG.tau) * t_old, rtol=1e-5, atol=1e-7)
    idle, _ = sac.update(state, batch.replace(weight=jnp.zeros(128)), jax.random.PRNGKey(2), CONFIG)
    for a, b in zip(jax.tree.leaves(idle.critic), jax.tree.leaves(state.critic)):
        np.testing.assert_array_equal(a, b)


def test_terminal_transitions_regress_on_the_reward_alone():
    """With done, the critic's target is the reward: the loss is computable by hand. An inverted
    done mask would bootstrap the terminal transitions and move the loss away from it."""
    config = sac.SACConfig(hidden=(8,), learning_rate=1e-9)
    state = sac.init(jax.random.PRNGKey(0), 3, 3, config)
    batch = _bandit_batch(jax.random.PRNGKey(1), 16)
    q = Critics(config.hidden).apply({"params": state.critic}, batch.obs, batch.action)  # (2, 16)
    by_hand = 0.5 * float(jnp.sum(jnp.mean((q - batch.reward) ** 2, axis=1)))
    _, done_metrics = sac.update(state, batch, jax.random.PRNGKey(2), config)
    np.testing.assert_allclose(float(done_metrics["critic_loss"]), by_hand, rtol=1e-5)
    _, open_metrics = sac.update(state, batch.replace(done=jnp.zeros(16, bool)), jax.random.PRNGKey(2), config)
    assert abs(float(open_metrics["critic_loss"]) - by_hand) > 1e-3 * by_hand


@pytest.mark.parametrize(
    "kwargs", [{"tau": 0.0}, {"gamma": 1.0}, {"batch_size": 0}, {"learning_rate": -1.0}, {"hidden": ()}]
)
def test_bad_sac_configs_are_rejected(kwargs):
    with pytest.raises(ValueError):
        sac.SACConfig(**kwargs)
