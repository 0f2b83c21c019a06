import functools

import jax
import jax.numpy as jnp
import numpy as np

from ppt.config import override, preset
from ppt.host import build_fleets
from ppt.learn import learner, observation, relabel, residual, sac, task
from ppt.learn.config import FITTED_IDENTITIES
from ppt.learn.residual import PRIOR_WEIGHT, Previous

COUNT = 6


@functools.cache
def _throws():
    """Tiny planes thrown in the target frame (``one``), and the same actions at the targets turned
    40 degrees about the vertical (``other``): launches of headings 40 degrees apart."""
    config = override(preset("tiny", "onestep"), ["action_frame=target", "critic=miss", "planner.refine_steps=2"])
    fleet = build_fleets(config)[0]
    design = jnp.arange(COUNT) % fleet.num_designs
    action = jax.random.uniform(jax.random.PRNGKey(0), (COUNT, 3), minval=-0.8, maxval=0.8)
    launch = task.sample_launches(jax.random.PRNGKey(1), COUNT, config.task)
    target = task.sample_targets(jax.random.PRNGKey(2), COUNT, config.task)
    turn = np.radians(40.0)
    rotate = np.array([[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]], np.float32)
    fly = jax.jit(functools.partial(relabel.fly, config=config))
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
    tried, actual = residual.at_heading(previous, action, launch, target, config)  # as the critics regress it
    np.testing.assert_allclose(actual[:, 0], own, rtol=1e-5, atol=1e-6)


def test_the_correction_is_the_previous_throws_residuals_weighted_by_pitch_and_speed():
    """Per episode: each available previous throw's true miss (turned to the action's heading) less
    the critics' prediction for its pitch and speed at that heading, weighted by a Gaussian in pitch
    and speed, over the weights plus ``PRIOR_WEIGHT``; nothing where no throw is held."""
    config, action, launch, target, turned_target, one, other = _throws()
    config = override(config, ["planner.residual_width=0.3"])
    obs_dim = observation.obs_dim(config)
    agent = sac.init(jax.random.PRNGKey(3), obs_dim, relabel.ACTION_DIM, config.sac, learner.MISS_DIM)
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


@functools.cache
def _fit_case():
    """A random outcome critic, states (N, O) and two previous throws per state (N, 2, A), some not
    held, whose outcomes (N, 2, K) are the critic's own for the same states of other planes."""
    config = override(preset("tiny", "onestep"), ["identity=estimate", "critic=miss", "planner.fit_steps=1"])
    obs_dim, part = observation.obs_dim(config), task.design_slice(config.ranges)
    agent = sac.init(jax.random.PRNGKey(3), obs_dim, relabel.ACTION_DIM, config.sac, learner.MISS_DIM)
    obs = jax.random.uniform(jax.random.PRNGKey(4), (COUNT, obs_dim), minval=-0.5, maxval=0.5)
    tried = jax.random.uniform(jax.random.PRNGKey(5), (COUNT, 2, 3), minval=-0.8, maxval=0.8)
    shift = jax.random.uniform(jax.random.PRNGKey(6), (COUNT, part.stop - part.start), minval=-0.3, maxval=0.3)
    available = jnp.asarray([[True, True], [True, False], [False, True], [False, False], [True, True], [True, True]])
    return config, part, agent, obs, tried, _predicted(agent, obs.at[:, part].add(shift), tried, config), available


def _predicted(agent, obs, tried, config):
    """(N, n, K) the critics' predictions at states (N, O) for actions (N, n, A)."""
    n = tried.shape[1]
    return jax.vmap(lambda o, a: sac.predicted_outcome(agent, jnp.broadcast_to(o, (n, o.shape[-1])), a, config.sac))(
        obs, tried
    )


def test_a_step_of_the_planes_fit_solves_the_ridge_regression_of_the_held_throws_residuals():
    """One Gauss-Newton step: the plane moves by -(J'J + prior I)^-1 J'r, J and r the held throws'
    Jacobian and residuals of the critics' predictions in the plane; nothing else in the state moves."""
    config, part, agent, obs, tried, actual, available = _fit_case()
    for identity in FITTED_IDENTITIES:  # the design parameters in the state, after the task features
        holds = override(config, [f"identity={identity}"])
        assert part.start == task.TASK_FEATURES and part.stop <= observation.obs_dim(holds)
        assert part.stop - part.start == task.design_parameters(jnp.zeros((10, 3)), holds.ranges).shape[-1]
    config = override(config, ["planner.fit_prior=0.3"])
    got = np.asarray(residual.fit_plane(agent, obs, tried, actual, available, config))
    others = np.setdiff1d(np.arange(obs.shape[-1]), np.arange(part.start, part.stop))
    np.testing.assert_array_equal(got[:, others], np.asarray(obs)[:, others])
    for e in range(COUNT):
        held = np.asarray(available[e])

        def predict(plane, e=e, held=held):  # (P,) -> (held throws x K,)
            o = obs[e : e + 1].at[:, part].set(plane)
            return _predicted(agent, o, tried[e : e + 1], config)[0][held].reshape(-1)

        plane = obs[e, part]
        J, r = np.asarray(jax.jacfwd(predict)(plane)), np.asarray(predict(plane) - actual[e][held].reshape(-1))
        step = -np.linalg.solve(J.T @ J + 0.3 * np.eye(len(plane)), J.T @ r)
        assert np.linalg.norm(step) < residual.FIT_STEP  # not shortened
        np.testing.assert_allclose(got[e, part], np.asarray(plane) + step, rtol=1e-4, atol=1e-6)
        assert (np.abs(step).max() > 1e-3) == held.any()  # no throw held: no step
    assert np.all(got[3] == np.asarray(obs[3]))


def test_the_fitted_plane_explains_the_previous_throws_as_far_as_its_prior_lets_it():
    """Outcomes the critics predict for other planes: several steps under a weak prior fit planes
    whose predictions come near them, a strong prior keeps each plane where it was."""
    config, part, agent, obs, tried, actual, available = _fit_case()
    held, keep = np.asarray(available)[..., None], [0, 1, 2, 4, 5]

    def fit(prior):
        fitting = override(config, ["planner.fit_steps=5", f"planner.fit_prior={prior}"])
        return residual.fit_plane(agent, obs, tried, actual, available, fitting)

    def off(states):  # (kept N,) the largest held residual
        return np.abs(np.where(held, _predicted(agent, states, tried, config) - actual, 0.0)).max(axis=(1, 2))[keep]

    def moved(states):
        return np.linalg.norm(np.asarray(states - obs)[:, part], axis=-1)[keep]

    weak, strong = fit(1e-4), fit(1e4)
    assert off(obs).min() > 1e-3 and np.all(off(weak) < off(obs)) and off(weak).mean() < 0.5 * off(obs).mean()
    assert np.all(moved(weak) > 0.01) and np.all(moved(strong) < 0.01 * moved(weak))
