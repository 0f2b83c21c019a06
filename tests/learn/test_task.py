import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.learn import task
from ppt.sim.throw import ActionBounds, Flight


def test_targets_follow_the_paper_distribution():
    config = task.TaskConfig()
    t = np.asarray(task.sample_targets(jax.random.PRNGKey(0), 20000, config))
    r = np.hypot(t[:, 0], t[:, 1])
    alpha = np.degrees(np.arctan2(-t[:, 0], t[:, 1]))  # from +y, positive towards -x
    assert r.min() >= 4 and r.max() <= 10 and abs(r.mean() - 7) < 0.05
    assert alpha.min() >= -30 and alpha.max() <= 30 and abs(alpha.mean()) < 0.5
    assert t[:, 2].min() >= 0.5 and t[:, 2].max() <= 2.2


def test_task_features_normalize_direction_by_l1():
    launch = jnp.array([[0.0, 0.0, 3.0]])
    target = jnp.array([[-3.0, 4.0, 1.0]])
    f = np.asarray(task.task_features(launch, target))[0]
    assert f[0] == 3.0 and f[1] == 1.0
    np.testing.assert_allclose(f[2], np.sqrt(9 + 16 + 4), rtol=1e-6)
    np.testing.assert_allclose(f[3:], np.array([-3.0, 4.0, -2.0]) / 9.0, rtol=1e-6)
    assert np.isclose(np.abs(f[3:]).sum(), 1.0)


def test_observation_appends_the_latents_oldest_first():
    """(Missing throws' latents are zeroed where they are encoded: tests/learn/test_learner.py.)"""
    features = jnp.arange(2 * task.TASK_FEATURES, dtype=jnp.float32).reshape(2, task.TASK_FEATURES)
    latents = jnp.arange(2 * 5 * 8, dtype=jnp.float32).reshape(2, 5, 8) + 100
    obs = np.asarray(task.observation(features, latents))
    assert obs.shape == (2, 6 + 40)
    np.testing.assert_array_equal(obs[:, :6], features)
    np.testing.assert_array_equal(obs[1, 6:14], latents[1, 0])  # the oldest throw first
    np.testing.assert_array_equal(obs[1, -8:], latents[1, 4])


def test_scale_action_maps_the_unit_box_onto_the_bounds():
    bounds = ActionBounds()
    corners = jnp.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [5.0, -5.0, 2.0]])
    out = np.asarray(task.scale_action(corners, bounds))
    np.testing.assert_allclose(out[0], bounds.low)
    np.testing.assert_allclose(out[1], bounds.high)
    np.testing.assert_allclose(out[2], (bounds.low + bounds.high) / 2)
    np.testing.assert_allclose(out[3], [bounds.high[0], bounds.low[1], bounds.high[2]])


def test_reward_is_minus_the_miss_and_diverged_throws_are_finite():
    n = jnp.full((2,), jnp.nan)
    flight = Flight(
        trajectory=None, mask=None, min_distance=jnp.array([0.3, jnp.nan]), landing_position=n,
        landing_time=n, landed=jnp.array([True, False]), diverged=jnp.array([False, True]),
    )  # fmt: skip
    features = jnp.array([[3.0, 1.0, 7.0, 0, 1, 0], [3.0, 1.0, 9.0, 0, 1, 0]])
    np.testing.assert_allclose(np.asarray(task.reward(flight, features)), [-0.3, -9.0])


@pytest.mark.parametrize(
    "kwargs",
    [{"radius": (5.0, 4.0)}, {"angle": (-100.0, 0.0)}, {"height": (0.0, float("nan"))}, {"launch_height": (0.0, 1.0)}],
)
def test_impossible_ranges_are_rejected(kwargs):
    with pytest.raises(ValueError):
        task.TaskConfig(**kwargs)


def test_launches_are_above_the_origin_at_the_reports_height_by_default():
    default = np.asarray(task.sample_launches(jax.random.PRNGKey(0), 5, task.TaskConfig()))
    np.testing.assert_array_equal(default, np.tile([0.0, 0.0, 3.0], (5, 1)))
    spread = np.asarray(task.sample_launches(jax.random.PRNGKey(0), 2000, task.TaskConfig(launch_height=(2.0, 4.0))))
    assert spread.shape == (2000, 3) and np.all(spread[:, :2] == 0)
    assert 2.0 <= spread[:, 2].min() < 2.05 and 3.95 < spread[:, 2].max() <= 4.0


def test_target_heights_span_the_papers_range_and_configs_are_frozen():
    t = np.asarray(task.sample_targets(jax.random.PRNGKey(1), 20000, task.TaskConfig()))
    assert t[:, 2].min() < 0.52 and t[:, 2].max() > 2.18 and abs(t[:, 2].mean() - 1.35) < 0.02
    with pytest.raises(dataclasses.FrozenInstanceError):
        task.TaskConfig().radius = (1.0, 2.0)  # configs are hashed as static arguments of jitted functions


def test_a_throws_summary_is_its_launch_velocity_touchdown_and_flight_time():
    rng = np.random.default_rng(0)
    trajectory = rng.normal(size=(2, 8, 10)).astype(np.float32)
    mask = np.zeros((2, 8), bool)
    mask[0, :5] = True  # a flight of 5 valid points; the second throw is missing
    got = np.asarray(task.throw_summary(jnp.asarray(trajectory), jnp.asarray(mask), 0.1))
    assert got.shape == (2, task.SUMMARY_FEATURES)
    np.testing.assert_allclose(got[0], [*trajectory[0, 0, 3:6], *trajectory[0, 4, :2], 0.5], rtol=1e-6)
    np.testing.assert_array_equal(got[1], 0.0)
