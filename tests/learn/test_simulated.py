import functools

import jax
import jax.numpy as jnp
import numpy as np

from ppt.config import override, preset
from ppt.host import build_fleets
from ppt.learn import relabel, simulated, task
from ppt.learn.residual import PRIOR_WEIGHT, Previous

COUNT = 8
OVERRIDES = [
    "identity=privileged", "action_frame=target", "critic=miss", "flight.max_time=4.0", "flight.record_points=32",
    "planner.refine_steps=1",
]  # fmt: skip


@functools.cache
def _setup():
    """Tiny planes with 4 s flights: the training fleet, another fleet, launches and targets."""
    config = override(preset("tiny", "multistep"), OVERRIDES)
    fleet, other = build_fleets(config)
    design = jnp.arange(COUNT) % fleet.num_designs
    launch = task.sample_launches(jax.random.PRNGKey(1), COUNT, config.task)
    target = task.sample_targets(jax.random.PRNGKey(2), COUNT, config.task)
    return config, fleet, other, design, launch, target


def _states(fleet, design, config, parameters=None):
    """States (COUNT, O) whose plane part holds ``parameters`` (default: the designs' own)."""
    part = task.design_slice(config.ranges)
    if parameters is None:
        parameters = task.design_parameters(fleet.vertices[design], config.ranges)
    return jnp.zeros((COUNT, part.stop)).at[:, part].set(parameters)


def _miss(flight, launch, target, config):
    return task.miss_vectors(flight.trajectory[..., :3], flight.mask, launch, target, config.action_frame)


def test_the_estimated_fleet_flies_the_design_the_state_holds_whatever_the_template():
    """A state holding a plane's true parameters flies as that plane, on either fleet as the
    template: none of the template's own designs reaches the simulated plane."""
    config, fleet, other, design, launch, target = _setup()
    action = jax.random.uniform(jax.random.PRNGKey(3), (COUNT, 3), minval=-0.6, maxval=0.6)
    true = relabel.fly(fleet, design, action, launch, target, config)
    obs = _states(fleet, design, config)
    for template in (fleet, other):
        estimated = simulated.estimated_fleet(obs, template, config)
        np.testing.assert_allclose(
            simulated.predicted_miss(estimated, action, launch, target, config),
            _miss(true, launch, target, config),
            atol=2e-3,
        )


def test_on_the_known_plane_the_simulated_refinement_nears_the_target():
    """With the true design in the state and no previous throw, the steps through the simulator
    bring random launches to within centimetres of reachable targets, flown on the true planes."""
    config, fleet, _, design, launch, target = _setup()
    config = override(config, ["planner.simulate_steps=40"])
    start = jax.random.uniform(jax.random.PRNGKey(4), (COUNT, 3), minval=-0.3, maxval=0.3)
    empty = Previous(
        jnp.zeros((COUNT, 1, config.flight.record_points, 10)),
        jnp.zeros((COUNT, 1, config.flight.record_points), bool),
        jnp.zeros((COUNT, 1), bool),
        jnp.zeros((COUNT, 1, 3)),
    )
    refine = jax.jit(functools.partial(simulated.refine_in_simulator, template=fleet, config=config))
    refined = refine(_states(fleet, design, config), start, empty, launch, target)
    before = relabel.fly(fleet, design, start, launch, target, config).min_distance
    after = relabel.fly(fleet, design, refined, launch, target, config).min_distance
    assert np.all(np.isfinite(np.asarray(refined))) and np.all(np.abs(np.asarray(refined)) < 1)
    assert np.median(np.asarray(after)) < 0.1 < np.median(np.asarray(before))
    assert np.mean(np.asarray(after) < np.asarray(before)) >= 0.75


def test_the_correction_makes_a_wrong_plane_predict_the_previous_throw_it_saw():
    """A state that holds the wrong plane (the prior's middle), one previous throw of the true
    plane at the launch now weighed: the corrected prediction there is the true miss, up to the
    prior weight of a zero residual, and that of the wrong plane alone is far from it."""
    config, fleet, other, design, launch, target = _setup()
    config = override(config, ["planner.residual_width=0.25", "planner.simulate_steps=1"])
    action = jax.random.uniform(jax.random.PRNGKey(5), (COUNT, 3), minval=-0.5, maxval=0.5)
    flown = relabel.fly(fleet, design, action, launch, target, config)
    previous = Previous(flown.trajectory[:, None], flown.mask[:, None], jnp.ones((COUNT, 1), bool), action[:, None])
    wrong = simulated.estimated_fleet(_states(fleet, design, config, parameters=0.0), other, config)
    predicted = simulated.predicted_miss(wrong, action, launch, target, config)
    corrected = predicted + simulated.simulated_correction(wrong, previous, launch, target, config)(action)
    true = _miss(flown, launch, target, config)
    expected = (true + PRIOR_WEIGHT * predicted) / (1 + PRIOR_WEIGHT)
    np.testing.assert_allclose(corrected, expected, atol=5e-3)
    assert np.max(np.abs(np.asarray(predicted - true))) > 0.05
