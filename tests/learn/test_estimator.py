"""The design estimator: its digest of a throw, its pooling over a history, and its regression."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.learn import estimator
from ppt.learn.estimator import EstimatorConfig
from ppt.learn.vae import Normalizer

T, F, P = 12, 10, 4


def _throws(rng, shape):
    """Random trajectories (*shape, T, F) with valid prefixes of 2 to T points, garbage after them."""
    t_rng, v_rng = jax.random.split(rng)
    trajectory = jax.random.normal(t_rng, (*shape, T, F))
    valid = jax.random.randint(v_rng, shape, 2, T + 1)
    return trajectory, jnp.arange(T) < valid[..., None]


def _state(parameters=P):
    trajectory, mask = _throws(jax.random.PRNGKey(0), (32,))
    return estimator.init(jax.random.PRNGKey(1), trajectory, mask, parameters)


def test_a_digest_reads_points_at_equal_intervals_and_holds_the_last_valid_one():
    trajectory = jnp.arange(T, dtype=jnp.float32)[:, None] * jnp.ones(F)  # point i holds i everywhere
    unit = Normalizer(mean=jnp.zeros(F), std=jnp.ones(F))
    assert estimator.digest_indices(T, 4).tolist() == [0, 4, 7, 11]
    for valid, points in ((T, [0, 4, 7, 11]), (6, [0, 4, 5, 5]), (1, [0, 0, 0, 0])):
        d = np.asarray(estimator.digest(trajectory, jnp.arange(T) < valid, unit, 4))
        assert d.shape == (4 * F + 1,)
        np.testing.assert_array_equal(d[:-1].reshape(4, F), np.repeat(np.array(points, float)[:, None], F, 1))
        assert d[-1] == pytest.approx(valid / T)
    scaled = Normalizer(mean=jnp.ones(F), std=2 * jnp.ones(F))
    d = np.asarray(estimator.digest(trajectory, jnp.ones(T, bool), scaled, 4))
    np.testing.assert_allclose(d[:F], -0.5)  # (0 - 1) / 2: the points are normalized


def test_an_estimate_ignores_padding_the_order_of_throws_and_throws_not_held():
    state = _state()
    trajectory, mask = _throws(jax.random.PRNGKey(2), (6, 3))
    held = jnp.array([[True, True, False]] * 6)
    base = estimator.estimate(state, trajectory, mask, held)
    assert base.shape == (6, P)
    padded = jnp.where(mask[..., None], trajectory, 1e3)  # what lies past each valid prefix
    other = trajectory.at[:, 2].set(7.0)  # the throw that is not held
    swapped = trajectory[:, [1, 0, 2]], mask[:, [1, 0, 2]]
    for t, m in ((padded, mask), (other, mask), swapped):
        np.testing.assert_allclose(estimator.estimate(state, t, m, held), base, rtol=1e-5, atol=1e-6)
    changed = estimator.estimate(state, trajectory.at[:, 0, 0].add(3.0), mask, held)
    assert not np.allclose(changed, base)  # a held throw's points matter
    none = jnp.zeros_like(held)
    prior = estimator.estimate(state, trajectory, mask, none)
    np.testing.assert_allclose(prior, estimator.estimate(state, other * 2, mask, none), rtol=1e-6)
    np.testing.assert_allclose(prior, prior[:1].repeat(6, 0), rtol=1e-6)  # no throw: one estimate for all


def _regression_batch(rng, N=64, n=3):
    """Histories whose design is a plain function of their throws: the mean first point's first P features."""
    trajectory, mask = _throws(rng, (N, n))
    return trajectory, mask, jnp.ones((N, n), bool), jnp.tanh(trajectory[:, :, 0, :P].mean(1))


def test_the_estimator_learns_a_design_that_its_throws_tell():
    state = _state()
    step = jax.jit(lambda s, batch: estimator.update(s, *batch, jnp.ones(64)))
    test = _regression_batch(jax.random.PRNGKey(99))
    before = float(estimator.loss(state.params, state.normalizer, *test, jnp.ones(64)))
    for i in range(300):
        state, metrics = step(state, _regression_batch(jax.random.PRNGKey(i)))
    after = float(estimator.loss(state.params, state.normalizer, *test, jnp.ones(64)))
    assert np.isfinite(float(metrics["loss"])) and after < 0.3 * before


def test_a_history_of_weight_zero_does_not_move_the_estimator():
    state = _state()
    trajectory, mask, held, target = _regression_batch(jax.random.PRNGKey(5), N=8)
    weight = jnp.array([1.0] * 4 + [0.0] * 4)
    a, la = estimator.update(state, trajectory, mask, held, target, weight)
    b, lb = estimator.update(state, trajectory, mask, held, target.at[4:].add(5.0), weight)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(x, y)
    assert float(la["loss"]) == float(lb["loss"])
    c, _ = estimator.update(state, trajectory, mask, held, target.at[:4].add(5.0), weight)
    assert not np.array_equal(jax.tree.leaves(c.params)[0], jax.tree.leaves(a.params)[0])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("histories", 0, "histories"), ("pretrain", -1, "pretrain"), ("designs", -1, "designs"), ("throws", 0, "throws")],
)
def test_impossible_estimator_settings_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message):
        EstimatorConfig(**{field: value})
