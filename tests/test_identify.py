"""Planted planes identified from their throws through the simulator (ppt.identify)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt import identify as idf
from ppt.learn.task import design_parameters, parameters_to_vertices
from ppt.sim.design_model import design_fleet, template_fleet
from ppt.sim.plane import DesignRanges, sample_designs
from ppt.sim.throw import FlightConfig, launch_from_action, throw

# Short flights (the test's cost is (P + 1) n flights per step): launched low, most land within them.
FLIGHT = FlightConfig(max_time=0.7, record_points=8)
RANGES = DesignRanges()
LOW, HIGH = jnp.array([-10.0, -20.0, 4.0]), jnp.array([15.0, 20.0, 8.0])


def _launches(key, planes: int, throws: int):
    actions = LOW + jax.random.uniform(key, (planes * throws, 3)) * (HIGH - LOW)
    launch = launch_from_action(actions, jnp.array([0.0, 0.0, 0.9]))
    return jax.tree.map(lambda x: x.reshape(planes, throws, *x.shape[1:]), launch)


# one worker for the file: the planted planes' fit is its module fixture, compiled once (make test)
pytestmark = pytest.mark.xdist_group("identify")


@pytest.fixture(scope="module")
def planted():
    """Two planted planes, 5 noiseless throws each; the second plane's throws are withheld."""
    template = template_fleet()
    true = sample_designs(jax.random.key(11), 2).vertices
    launch = _launches(jax.random.key(12), 2, 5)
    flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), launch)
    flight = throw(design_fleet(true, template).take(jnp.repeat(jnp.arange(2), 5)), flat, jnp.zeros(3), FLIGHT)
    flight = jax.tree.map(lambda x: x.reshape(2, 5, *x.shape[1:]), flight)
    available = jnp.array([[True] * 5, [False] * 5])
    throws = idf.throws_from_flights(launch, flight, available)
    prior = idf.design_prior(RANGES, samples=2048)
    config = idf.IdentifyConfig(starts=1, steps=3, horizons=(0.5, 1.0))
    fitted = idf.identifier(RANGES, FLIGHT, config)(template, throws, prior, jax.random.key(13))
    fresh = _launches(jax.random.key(14), 2, 8)
    mean_design = jnp.broadcast_to(parameters_to_vertices(prior.mean, RANGES), true.shape)
    land = jax.jit(lambda v: idf.predicted_landings(template, v, fresh, FLIGHT))
    return {
        "true": true, "fitted": fitted, "prior": prior, "flight": flight,
        "landing_true": land(true), "landing_fit": land(fitted.vertices), "landing_prior": land(mean_design),
    }  # fmt: skip


def test_five_noiseless_throws_predict_where_new_launches_land(planted):
    """The fitted plane's landings of 8 fresh launches lie within 2 cm of the true plane's, and
    within a fifth of the prior's mean design's error. A fit whose gradient path is cut (a
    ``stop_gradient`` on the design) never leaves the prior's mean and fails this."""
    error = np.linalg.norm(np.asarray(planted["landing_fit"] - planted["landing_true"]), axis=-1)[0]
    prior_error = np.linalg.norm(np.asarray(planted["landing_prior"] - planted["landing_true"]), axis=-1)[0]
    assert np.mean(prior_error) > 0.05  # the planted plane is not the prior's mean
    assert np.mean(error) < 0.02
    assert np.mean(error) < 0.2 * np.mean(prior_error)
    assert float(planted["fitted"].residual[0]) < 0.01  # RMS mismatch of the recorded points, metres


def test_the_fit_moves_the_parameters_towards_the_planted_plane(planted):
    truth = np.asarray(design_parameters(planted["true"], RANGES))[0]
    fitted = np.asarray(planted["fitted"].parameters)[0]
    start = np.asarray(planted["prior"].mean)
    assert np.linalg.norm(fitted - truth) < 0.8 * np.linalg.norm(start - truth)
    prior = planted["prior"]
    assert np.all(fitted >= np.asarray(prior.low) - 1e-5) and np.all(fitted <= np.asarray(prior.high) + 1e-5)


def test_a_plane_without_throws_is_the_priors_mean(planted):
    fitted = planted["fitted"]
    np.testing.assert_allclose(np.asarray(fitted.parameters[1]), np.asarray(planted["prior"].mean), atol=1e-6)
    assert float(fitted.residual[1]) == 0.0


def test_replay_throws_hold_the_launch_and_the_landing(planted):
    """``throws_from_replay`` reads the launch back from the first recorded point and the landing
    from the last valid one, as the replay stores a throw."""
    flight = planted["flight"]
    throws = idf.throws_from_replay(flight.trajectory, flight.mask, jnp.ones((2, 5), bool))
    assert throws.launch.position.shape == (2, 5, 3)
    first = flight.trajectory[..., 0, :]
    np.testing.assert_array_equal(np.asarray(throws.launch.velocity), np.asarray(first[..., 3:6]))
    valid = np.asarray(flight.mask).sum(-1) - 1
    last = np.take_along_axis(np.asarray(flight.trajectory[..., :3]), valid[..., None, None], axis=-2)[..., 0, :]
    np.testing.assert_array_equal(np.asarray(throws.landing), last)
    np.testing.assert_allclose(np.asarray(throws.launch.quat), np.asarray(first[..., 6:10]))


def test_the_continuation_fits_ever_longer_prefixes():
    """``stage_points``: the points each stage fits, one stage per horizon, the whole record last;
    landings alone: one stage."""
    config = idf.IdentifyConfig(horizons=(0.125, 0.5, 1.0))
    assert idf.stage_points(64, config) == (8, 32, 64)
    assert idf.stage_points(8, config) == (2, 4, 8)
    assert idf.stage_points(64, dataclasses.replace(config, observe="landing")) == (64,)


def test_bad_identify_configs_are_rejected():
    with pytest.raises(ValueError, match="observe"):
        idf.IdentifyConfig(observe="sideways")
    with pytest.raises(ValueError, match="starts"):
        idf.IdentifyConfig(starts=0)
    for horizons in ((), (0.5,), (0.5, 0.25, 1.0), (0.0, 1.0), (0.5, 1.5)):
        with pytest.raises(ValueError, match="horizons"):
            idf.IdentifyConfig(horizons=horizons)
