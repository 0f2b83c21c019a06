import functools

import jax
import jax.numpy as jnp
import numpy as np

from ppt.config import override, preset
from ppt.host import build_fleets
from ppt.learn import learner, residual, sac, task
from ppt.learn.residual import PRIOR_WEIGHT, Previous

COUNT = 6


@functools.cache
def _throws():
    """Tiny planes thrown in the target frame (``one``), and the same actions at the targets turned
    40 degrees about the vertical (``other``): launches of headings 40 degrees apart."""
    config = override(preset("tiny", "onestep"), ["action_frame=target", "critic=miss", "refine_steps=2"])
    fleet = build_fleets(config)[0]
    design = jnp.arange(COUNT) % fleet.num_designs
    action = jax.random.uniform(jax.random.PRNGKey(0), (COUNT, 3), minval=-0.8, maxval=0.8)
    launch = task.sample_launches(jax.random.PRNGKey(1), COUNT, config.task)
    target = task.sample_targets(jax.random.PRNGKey(2), COUNT, config.task)
    turn = np.radians(40.0)
    rotate = np.array([[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]], np.float32)
    fly = jax.jit(functools.partial(learner.fly, config=config))
    one, other = fly(fleet, design, action, launch, target), fly(fleet, design, action, launch, target @ rotate.T)
    return config, action, launch, target, target @ rotate.T, one, other


def _previous(flights, actions, available) -> Previous:
    """Throws (N, ...) each as the n previous throws of episodes (N, n): flights and actions stacked on axis 1."""
    stack = lambda xs: jnp.stack(xs, axis=1)  # noqa: E731
    return Previous(
        stack([f.trajectory for f in flights]), stack([f.mask for f in flights]), jnp.asarray(available), stack(actions)
    )


def _heading(action, launch, target, config):
    return jnp.deg2rad(task.world_action(action, launch, target, config.task.bounds, config.action_frame)[:, 1])


def test_a_previous_throw_turned_to_a_heading_misses_as_a_throw_launched_there():
    """Flights are the same turned: a throw's path turned to another launch's heading and scored at
    that launch's target is the miss vector of that launch, flown (40 degrees apart here)."""
    config, action, launch, target, turned_target, one, other = _throws()
    previous = _previous([one], [action], np.ones((COUNT, 1), bool))
    frame = config.action_frame
    there = residual.turned_misses(
        previous, _heading(action, launch, turned_target, config), launch, turned_target, frame
    )
    flown = task.miss_vectors(other.trajectory[..., :3], other.mask, launch, turned_target, frame)
    np.testing.assert_allclose(there[:, 0], flown, atol=5e-3)
    assert np.abs(np.asarray(flown)).max() > 0.1  # the misses are not all near zero
    here = residual.turned_misses(previous, _heading(action, launch, target, config), launch, target, frame)
    own = task.miss_vectors(one.trajectory[..., :3], one.mask, launch, target, frame)
    np.testing.assert_allclose(here[:, 0], own, rtol=1e-5, atol=1e-6)  # at its own heading, its own miss
    world = residual.turned_misses(previous, _heading(action, launch, target, config), launch, target, "world")
    assert np.abs(np.asarray(world[:, 0]) - np.asarray(own)).max() > 0.05  # another frame, other numbers


def test_the_correction_is_the_previous_throws_residuals_weighted_by_pitch_and_speed():
    """Per episode: each available previous throw's true miss (turned to the action's heading) less
    the critics' prediction for its pitch and speed at that heading, weighted by a Gaussian in pitch
    and speed, over the weights plus ``PRIOR_WEIGHT``; nothing where no throw is held."""
    config, action, launch, target, turned_target, one, other = _throws()
    config = override(config, ["residual_width=0.3"])
    obs_dim = learner.obs_dim(config)
    agent = sac.init(jax.random.PRNGKey(3), obs_dim, learner.ACTION_DIM, config.sac, learner.MISS_DIM)
    obs = jax.random.normal(jax.random.PRNGKey(4), (COUNT, obs_dim))
    second = action.at[:, 0].add(0.2)  # a second previous throw of another pitch (on the other path)
    available = np.array([[True, True], [True, False], [False, True], [False, False], [True, True], [True, True]])
    previous = _previous([one, other], [action, second], available)
    now = jax.random.uniform(jax.random.PRNGKey(5), (COUNT, 3), minval=-0.8, maxval=0.8)
    got = np.asarray(residual.correction(agent, obs, previous, launch, turned_target, config)(now))

    actual = residual.turned_misses(
        previous, _heading(now, launch, turned_target, config), launch, turned_target, "target"
    )
    for e in range(COUNT):
        total, weights = np.zeros(3), 0.0
        for j, tried in enumerate([action[e], second[e]]):
            if not available[e, j]:
                continue
            launched = tried.at[1].set(now[e, 1])
            predicted = sac.predicted_outcome(agent, obs[e : e + 1], launched[None], config.sac)[0]
            w = np.exp(-0.5 * ((tried[0] - now[e, 0]) ** 2 + (tried[2] - now[e, 2]) ** 2) / 0.3**2)
            total, weights = total + w * (np.asarray(actual[e, j]) - np.asarray(predicted)), weights + w
        np.testing.assert_allclose(got[e], total / (PRIOR_WEIGHT + weights), rtol=2e-4, atol=1e-6)
    np.testing.assert_array_equal(got[3], 0.0)
    assert np.abs(got[[0, 1, 2, 4, 5]]).min(axis=-1).max() > 1e-3  # the others are corrected
    # a throw of the action's own pitch and speed weighs 1: its residual over 1 + the prior
    alone = _previous([one], [now.at[:, 1].set(action[:, 1])], np.ones((COUNT, 1), bool))
    same = residual.correction(agent, obs, alone, launch, turned_target, config)(now)
    truth = residual.turned_misses(alone, _heading(now, launch, turned_target, config), launch, turned_target, "target")
    predicted = sac.predicted_outcome(agent, obs, now, config.sac)
    np.testing.assert_allclose(same, (truth[:, 0] - predicted) / (1 + PRIOR_WEIGHT), rtol=2e-4, atol=1e-6)
