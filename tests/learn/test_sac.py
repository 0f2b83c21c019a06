import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.learn import sac
from ppt.learn.networks import Actor, Critics, sample_tanh_gaussian

# Jitted once per shape and config: eager, each update's hundreds of small ops compile one by one.
update = jax.jit(sac.update, static_argnums=3)
init = jax.jit(sac.init, static_argnums=(1, 2, 3, 4))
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
    state = init(jax.random.PRNGKey(0), 3, 3, CONFIG)

    def one(state, key):
        b_rng, u_rng = jax.random.split(key)
        return update(state, _bandit_batch(b_rng), u_rng, CONFIG)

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
    state = init(jax.random.PRNGKey(0), 3, 3, CONFIG)
    batch = _bandit_batch(jax.random.PRNGKey(1))
    new, _ = update(state, batch, jax.random.PRNGKey(2), CONFIG)
    for c, t_old, t_new in zip(*(jax.tree.leaves(x) for x in (new.critic, state.target_critic, new.target_critic))):
        np.testing.assert_allclose(t_new, CONFIG.tau * c + (1 - CONFIG.tau) * t_old, rtol=1e-5, atol=1e-7)
    idle, _ = update(state, batch.replace(weight=jnp.zeros(128)), jax.random.PRNGKey(2), CONFIG)
    for a, b in zip(jax.tree.leaves(idle.critic), jax.tree.leaves(state.critic)):
        np.testing.assert_array_equal(a, b)


def test_terminal_transitions_regress_on_the_reward_alone():
    """With done, the critic's target is the reward: the loss is computable by hand. An inverted
    done mask would bootstrap the terminal transitions and move the loss away from it."""
    config = sac.SACConfig(hidden=(8,), learning_rate=1e-9)
    state = init(jax.random.PRNGKey(0), 3, 3, config)
    batch = _bandit_batch(jax.random.PRNGKey(1), 16)
    q = Critics(config.hidden).apply({"params": state.critic}, batch.obs, batch.action)  # (2, 16)
    by_hand = 0.5 * float(jnp.sum(jnp.mean((q - batch.reward) ** 2, axis=1)))
    _, done_metrics = update(state, batch, jax.random.PRNGKey(2), config)
    np.testing.assert_allclose(float(done_metrics["critic_loss"]), by_hand, rtol=1e-5)
    _, open_metrics = update(state, batch.replace(done=jnp.zeros(16, bool)), jax.random.PRNGKey(2), config)
    assert abs(float(open_metrics["critic_loss"]) - by_hand) > 1e-3 * by_hand


@pytest.mark.parametrize("weights", ["all", "one"])
def test_one_update_computes_the_soft_actor_critic_losses_of_the_formulas(weights):
    """Every loss of one update, written out by hand on a non-terminal batch (Haarnoja et al. 2018,
    as stable-baselines3 computes them), with the update's own keys: the critics regress on
    r + gamma (1 - done) (min_i Q'_i(s', a') - alpha log pi(a' | s')), the actor minimizes
    alpha log pi(a | s) - min_i Q_i(s, a) under the updated critics, and the temperature minimizes
    -log alpha (log pi(a | s) + target entropy), the target -|A|. Means are over the transitions
    of weight 1: all of them, or a single one."""
    config = sac.SACConfig(hidden=(8,), initial_temperature=0.7)
    state = init(jax.random.PRNGKey(0), 3, 3, config)
    # Targets that differ from the critics (a Polyak step would leave them equal at init).
    state = state.replace(target_critic=jax.tree.map(lambda x: 1.3 * x + 0.05, state.target_critic))
    batch = _bandit_batch(jax.random.PRNGKey(1), 16)
    w = jnp.ones(16) if weights == "all" else (jnp.arange(16) == 5).astype(jnp.float32)
    batch = batch.replace(done=jnp.arange(16) % 4 == 0, next_obs=batch.obs[::-1], weight=w)
    rng = jax.random.PRNGKey(2)
    new, metrics = update(state, batch, rng, config)

    actor, critics = Actor(config.hidden, 3), Critics(config.hidden)
    pi_rng, next_rng = jax.random.split(rng)
    alpha = config.initial_temperature
    entropy_target = -3.0

    def mean(x):
        return jnp.sum(x * w) / jnp.sum(w)

    def policy(obs, key):
        return sample_tanh_gaussian(key, *actor.apply({"params": state.actor}, obs))

    next_action, next_log_prob = policy(batch.next_obs, next_rng)
    next_q = critics.apply({"params": state.target_critic}, batch.next_obs, next_action).min(axis=0)
    target = batch.reward + config.gamma * (1.0 - batch.done) * (next_q - alpha * next_log_prob)
    q = critics.apply({"params": state.critic}, batch.obs, batch.action)
    critic_loss = 0.5 * (mean((q[0] - target) ** 2) + mean((q[1] - target) ** 2))
    np.testing.assert_allclose(metrics["critic_loss"], critic_loss, rtol=1e-5)

    action, log_prob = policy(batch.obs, pi_rng)
    q_pi = critics.apply({"params": new.critic}, batch.obs, action).min(axis=0)
    np.testing.assert_allclose(metrics["actor_loss"], mean(alpha * log_prob - q_pi), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(metrics["entropy"], -mean(log_prob), rtol=1e-5)
    t_loss = -mean(jnp.log(alpha) * (log_prob + entropy_target))
    np.testing.assert_allclose(metrics["temperature_loss"], t_loss, rtol=1e-5)
    np.testing.assert_allclose(metrics["temperature"], alpha, rtol=1e-6)  # the step uses the temperature before it


@pytest.mark.parametrize(("log_std", "direction"), [(0.0, -1.0), (-5.0, 1.0)])
def test_the_temperature_falls_while_the_entropy_is_above_its_target_and_rises_below_it(log_std, direction):
    """The temperature's gradient step goes the way of the entropy's gap to the target -|A|:
    Adam's first step moves log alpha by the learning rate against the sign of the gradient of
    -log alpha (log pi + target), down where the policy's entropy exceeds the target (too random:
    less bonus), up where it falls short (a policy of log std -5). The reported loss does not tell
    the direction; the new state does."""
    config = sac.SACConfig(hidden=(8,), initial_temperature=0.7, learning_rate=1e-3)
    state = init(jax.random.PRNGKey(0), 3, 3, config)
    last = state.actor["MLP_0"]["Dense_1"]  # the mean's 3 outputs, then the log std's
    narrowed = {**last, "kernel": last["kernel"].at[:, 3:].set(0.0), "bias": last["bias"].at[3:].set(log_std)}
    state = state.replace(actor={"MLP_0": {**state.actor["MLP_0"], "Dense_1": narrowed}})
    batch = _bandit_batch(jax.random.PRNGKey(1), 16)
    rng = jax.random.PRNGKey(2)
    new, metrics = update(state, batch, rng, config)
    pi_rng, _ = jax.random.split(rng)
    _, log_prob = sample_tanh_gaussian(pi_rng, *Actor(config.hidden, 3).apply({"params": state.actor}, batch.obs))
    entropy = -float(jnp.mean(log_prob))
    assert np.sign(-3.0 - entropy) == direction  # the case is as its name says
    moved = float(new.log_temperature) - float(state.log_temperature)
    np.testing.assert_allclose(moved, direction * config.learning_rate, rtol=1e-3)
    # The next update acts with the moved temperature.
    _, after = update(new, batch, jax.random.PRNGKey(3), config)
    np.testing.assert_allclose(after["temperature"], 0.7 * np.exp(direction * config.learning_rate), rtol=1e-5)
    assert (float(after["temperature"]) - float(metrics["temperature"])) * direction > 0


def _miss_value(miss):
    return -jnp.linalg.norm(miss, axis=-1)


def test_an_outcome_critic_regresses_the_outcome_and_the_actor_climbs_its_value():
    """With ``value``, each critic predicts the outcome (here the bandit's miss vector, action less
    context) and is regressed on it alone: no bootstrap, even where a transition does not end; the
    actor minimizes alpha log pi - min_i value(prediction_i). Written out by hand."""
    config = sac.SACConfig(hidden=(8,), initial_temperature=0.7)
    state = init(jax.random.PRNGKey(0), 3, 3, config, 3)
    batch = _bandit_batch(jax.random.PRNGKey(1), 16)
    batch = batch.replace(outcome=batch.action - batch.obs, done=jnp.arange(16) % 2 == 0, next_obs=batch.obs[::-1])
    rng = jax.random.PRNGKey(2)
    new, metrics = jax.jit(functools.partial(sac.update, value=_miss_value), static_argnums=3)(
        state, batch, rng, config
    )

    actor, critics = Actor(config.hidden, 3), Critics(config.hidden, outputs=3)
    pi_rng, _ = jax.random.split(rng)
    prediction = critics.apply({"params": state.critic}, batch.obs, batch.action)  # (2, 16, 3)
    assert prediction.shape == (2, 16, 3)
    by_hand = 0.5 * float(jnp.sum(jnp.mean(jnp.sum((prediction - batch.outcome) ** 2, axis=-1), axis=1)))
    np.testing.assert_allclose(metrics["critic_loss"], by_hand, rtol=1e-5)
    np.testing.assert_allclose(metrics["q"], jnp.mean(_miss_value(prediction)), rtol=1e-5)
    action, log_prob = sample_tanh_gaussian(pi_rng, *actor.apply({"params": state.actor}, batch.obs))
    q_pi = _miss_value(critics.apply({"params": new.critic}, batch.obs, action)).min(axis=0)
    np.testing.assert_allclose(metrics["actor_loss"], jnp.mean(0.7 * log_prob - q_pi), rtol=1e-5, atol=1e-6)
    # the reward plays no part: another reward, the same update
    _, other = jax.jit(functools.partial(sac.update, value=_miss_value), static_argnums=3)(
        state, batch.replace(reward=batch.reward + 5.0), rng, config
    )
    np.testing.assert_allclose(other["critic_loss"], metrics["critic_loss"], rtol=1e-6)


def test_an_outcome_critic_learns_the_contextual_bandit():
    state = init(jax.random.PRNGKey(0), 3, 3, CONFIG, 3)
    step = functools.partial(sac.update, config=CONFIG, value=_miss_value)

    def one(state, key):
        b_rng, u_rng = jax.random.split(key)
        batch = _bandit_batch(b_rng)
        return step(state, batch.replace(outcome=batch.action - batch.obs), u_rng)

    state, metrics = jax.jit(lambda s, k: jax.lax.scan(one, s, k))(state, jax.random.split(jax.random.PRNGKey(1), 1500))
    obs = jax.random.uniform(jax.random.PRNGKey(2), (256, 3), minval=-0.8, maxval=0.8)
    error = jnp.linalg.norm(sac.act(state, obs, None, CONFIG) - obs, axis=-1)
    assert float(error.mean()) < 0.15  # the value critic's test asks < 0.25 x random's (about 1.1)
    assert np.all(np.isfinite(metrics["critic_loss"])) and metrics["critic_loss"][-1] < 0.1 * metrics["critic_loss"][0]
    # the critic knows the best action better than the actor: a few steps on it come nearer
    mode = sac.act(state, obs, None, CONFIG)
    refined = jax.jit(sac.refine_to_zero_outcome, static_argnums=(3, 4))(state, obs, mode, CONFIG, 5)
    assert float(jnp.linalg.norm(refined - obs, axis=-1).mean()) < 0.5 * float(error.mean())
    assert float(jnp.abs(refined - mode).max()) <= 5 * 0.05 + 1e-6  # each step at most max_step long
    # a correction of the predicted outcome moves its zero: outcome a - obs + 0.1 is zero at obs - 0.1
    shifted = jax.jit(functools.partial(sac.refine_to_zero_outcome, correction=lambda a: jnp.full_like(a, 0.1)),
                      static_argnums=(3, 4))(state, obs, mode, CONFIG, 5)  # fmt: skip
    near = lambda a: float(jnp.linalg.norm(a - (obs - 0.1), axis=-1).mean())  # noqa: E731
    assert near(shifted) < 0.5 * near(mode) and near(shifted) < 0.5 * near(refined)


def test_sampled_actions_are_the_squashed_gaussians_and_the_mode_without_a_key():
    state = init(jax.random.PRNGKey(0), 3, 3, CONFIG)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (64, 3))
    mean, log_std = Actor(CONFIG.hidden, 3).apply({"params": state.actor}, obs)
    sampled = sac.act(state, obs, jax.random.PRNGKey(2), CONFIG)
    np.testing.assert_allclose(sampled, sample_tanh_gaussian(jax.random.PRNGKey(2), mean, log_std)[0], rtol=1e-6)
    np.testing.assert_allclose(sac.act(state, obs, None, CONFIG), jnp.tanh(mean), rtol=1e-6)


def test_defaults_are_stable_baselines3s():
    # The paper trained with stable-baselines3's SAC; its defaults are the documented ones.
    c = sac.SACConfig()
    assert (c.learning_rate, c.batch_size, c.tau, c.gamma, c.hidden) == (3e-4, 256, 0.005, 0.99, (256, 256))
    assert c.initial_temperature == 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):  # configs are jit's static arguments: immutable
        c.tau = 0.01  # type: ignore[misc]


@pytest.mark.parametrize(
    "kwargs",
    [{"tau": 0.0}, {"tau": 1.5}, {"gamma": 1.0}, {"gamma": -0.5}, {"batch_size": 0}, {"learning_rate": 0.0},
     {"learning_rate": float("nan")}, {"hidden": ()}, {"hidden": (8, 0)}, {"initial_temperature": 0.0},
     {"initial_temperature": float("inf")}],
)  # fmt: skip
def test_bad_sac_configs_are_rejected(kwargs):
    with pytest.raises(ValueError):
        sac.SACConfig(**kwargs)


def test_the_ensemble_is_two_critics_and_its_prediction_their_mean():
    """Two critics, each relu(x W0 + b0) W1 + b1 written out by hand on the concatenated state and
    action; the outcome prediction the mean of both (either alone would differ), the actor
    climbing the minimum of their values."""
    config = sac.SACConfig(hidden=(8,), initial_temperature=0.7)
    state = init(jax.random.PRNGKey(0), 3, 3, config, 3)
    batch = _bandit_batch(jax.random.PRNGKey(1), 16)
    p = state.critic["VmapMLP_0"]
    x = jnp.concatenate([batch.obs, batch.action], axis=-1)
    by_hand = jnp.stack(
        [jax.nn.relu(x @ p["Dense_0"]["kernel"][i] + p["Dense_0"]["bias"][i]) @ p["Dense_1"]["kernel"][i]
         + p["Dense_1"]["bias"][i] for i in range(sac.CRITICS)]
    )  # fmt: skip
    assert sac.CRITICS == 2 and p["Dense_1"]["kernel"].shape[0] == 2
    assert not np.allclose(by_hand[0], by_hand[1], atol=1e-3)  # so a mean is not either one
    np.testing.assert_allclose(
        sac.predicted_outcome(state, batch.obs, batch.action, config), by_hand.mean(axis=0), rtol=1e-5, atol=1e-6
    )
    rng = jax.random.PRNGKey(2)
    batch = batch.replace(outcome=batch.action - batch.obs)
    new, metrics = jax.jit(functools.partial(sac.update, value=_miss_value), static_argnums=3)(
        state, batch, rng, config
    )
    action, log_prob = sample_tanh_gaussian(jax.random.split(rng)[0], *Actor(config.hidden, 3).apply(
        {"params": state.actor}, batch.obs))  # fmt: skip
    critics = Critics(config.hidden, 2, 3)
    q_pi = _miss_value(critics.apply({"params": new.critic}, batch.obs, action)).min(axis=0)
    np.testing.assert_allclose(metrics["actor_loss"], jnp.mean(0.7 * log_prob - q_pi), rtol=1e-5, atol=1e-6)


def test_the_edges_of_the_valid_ranges_are_accepted():
    # tau = 1 copies the critics into the targets (a hard update); one unit is a (poor) network.
    sac.SACConfig(tau=1.0, gamma=0.0, hidden=(1,), batch_size=1)
