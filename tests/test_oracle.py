import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt import oracle
from ppt.learn import task
from ppt.learn.task import TaskConfig
from ppt.oracle import (
    SearchConfig,
    action_grid,
    best_launch,
    best_miss,
    cem,
    gradient_descent,
    launch_miss,
)
from ppt.sim.model import PhysicsConfig, build_fleet
from ppt.sim.plane import DesignRanges, base_design, sample_designs
from ppt.sim.throw import ActionBounds, FlightConfig, launch_from_action, throw

FLIGHT = FlightConfig(max_time=1.5, record_points=16)
# Speeds up to 16 m/s: the planted launch at 14 m/s lies outside the default bounds (12 m/s).
BOUNDS = ActionBounds(speed=(3.0, 16.0))
SEARCH = SearchConfig(grid=(4, 5, 4), population=16, elites=4, iterations=12, gradient_steps=2)
TRUE = jnp.array([[10.0, 5.0, 14.0], [0.0, -20.0, 8.0]])  # on no grid point of SEARCH
LAUNCH = jnp.array([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]])
DESIGN = jnp.zeros(2, jnp.int32)
# The tests of the planted targets share a worker (make test: --dist loadgroup): it throws the
# planted launches once and compiles the search once, for both of the tests that run it.
PLANTED = pytest.mark.xdist_group("planted")


@pytest.fixture(scope="module")
def fleet():
    return build_fleet(base_design(), PhysicsConfig())


@pytest.fixture(scope="module")
def planted(fleet):
    """Targets on the flights of the TRUE launches, so the best launch misses them by 0."""
    flight = throw(fleet.take(DESIGN), launch_from_action(TRUE, LAUNCH, BOUNDS), jnp.zeros(3), FLIGHT)
    assert bool(jnp.all(flight.mask[:, 8]))
    return flight.trajectory[:, 8, :3]


def search(fleet, target, seed=0):
    run = jax.jit(best_launch, static_argnums=(4, 5, 6))
    return run(fleet, DESIGN, LAUNCH, target, BOUNDS, FLIGHT, SEARCH, jax.random.PRNGKey(seed))


def test_best_miss_throws_within_the_given_bounds(fleet):
    actions = action_grid(BOUNDS, (2, 2, 2))  # the last one: pitch 45, yaw 45, speed 16 > 12 of the default bounds
    launch = jnp.array([0.0, 0.0, 3.0])
    flight = throw(
        fleet.take(jnp.zeros(1, jnp.int32)), launch_from_action(actions[-1:], launch, BOUNDS), jnp.zeros(3), FLIGHT
    )
    assert bool(flight.mask[0, 8])
    on_path = flight.trajectory[0, 8, :3]
    off_path = on_path + jnp.array([0.0, 0.0, 5.0])
    miss = np.asarray(best_miss(fleet, jnp.stack([on_path, off_path]), launch, actions, BOUNDS, FLIGHT))
    assert miss.shape == (1, 2)
    assert miss[0, 0] < 1e-4 and 0.0 < miss[0, 1] <= 5.0


@PLANTED
def test_best_launch_finds_planted_targets_outside_the_default_bounds(fleet, planted):
    found = search(fleet, planted)
    miss, grid_miss, cem_miss = (np.asarray(x) for x in (found.miss, found.grid_miss, found.cem_miss))
    assert np.all(grid_miss > 0.1)  # the grid alone does not hit them
    assert np.all(miss < 0.02), miss
    assert np.all(miss <= cem_miss) and np.all(cem_miss <= grid_miss)
    assert float(found.action[0, 2]) > 12.0  # reachable only because the config's bounds were used
    np.testing.assert_allclose(
        launch_miss(fleet, DESIGN, LAUNCH, planted, found.action, BOUNDS, FLIGHT), miss, atol=1e-4
    )


@PLANTED
def test_best_launch_is_deterministic_in_its_rng(fleet, planted):
    first, again, other = search(fleet, planted), search(fleet, planted), search(fleet, planted, seed=1)
    np.testing.assert_array_equal(first.action, again.action)
    np.testing.assert_array_equal(first.miss, again.miss)
    assert not np.array_equal(first.cem_miss, other.cem_miss)


@PLANTED
def test_cem_never_returns_worse_than_its_start(fleet, planted):
    start = jnp.stack([TRUE[0], jnp.array([40.0, 40.0, 4.0])])  # the optimum, and a poor launch
    start_miss = launch_miss(fleet, DESIGN, LAUNCH, planted, start, BOUNDS, FLIGHT)
    run = jax.jit(cem, static_argnums=(6, 7, 8))
    action, miss = run(fleet, DESIGN, LAUNCH, planted, start, start_miss, BOUNDS, FLIGHT, SEARCH, jax.random.PRNGKey(0))
    assert np.all(np.asarray(miss) <= np.asarray(start_miss))
    np.testing.assert_allclose(action[0], TRUE[0], rtol=1e-6)  # no sample beats a miss of 0
    assert float(miss[1]) < float(start_miss[1])
    np.testing.assert_allclose(launch_miss(fleet, DESIGN, LAUNCH, planted, action, BOUNDS, FLIGHT), miss, atol=1e-4)


@PLANTED
def test_gradient_steps_approach_a_planted_target(fleet, planted):
    start = TRUE + jnp.array([[1.0, -1.0, 0.3], [-1.0, 1.0, -0.3]])
    start_miss = launch_miss(fleet, DESIGN, LAUNCH, planted, start, BOUNDS, FLIGHT)
    steps = SearchConfig(gradient_steps=8, learning_rate=0.01)
    run = jax.jit(gradient_descent, static_argnums=(6, 7, 8))
    action, miss = run(fleet, DESIGN, LAUNCH, planted, start, start_miss, BOUNDS, FLIGHT, steps)
    assert np.all(np.asarray(miss) <= np.asarray(start_miss))
    assert np.all(np.asarray(miss) < 0.5 * np.asarray(start_miss)), (start_miss, miss)


def _thrown_actions(monkeypatch):
    """Every action (B, 3) the search scores from here on, as thrown (before the launch's own clip)."""
    thrown, score = [], oracle.launch_miss

    def spy(fleet, design, launch, target, action, *args):  # traced: the search is jitted
        jax.debug.callback(lambda a: thrown.append(np.asarray(a)), action)
        return score(fleet, design, launch, target, action, *args)

    monkeypatch.setattr(oracle, "launch_miss", spy)
    return thrown


def _in_bounds(action, bounds):
    action = np.asarray(action).reshape(-1, 3)
    return bool(np.all((action >= bounds.low - 1e-4) & (action <= bounds.high + 1e-4)))


@PLANTED
def test_cems_samples_and_every_returned_action_stay_in_the_bounds(fleet, planted, monkeypatch):
    """The first planted target needs 14 m/s, beyond the default bounds' 12: CEM's distribution
    presses against that edge, and without its clip half of its samples (and with them its mean
    and the action it returns) would leave the box, while the misses, flown from launches
    clipped to the bounds, would stay the same."""
    bounds = ActionBounds()
    assert float(TRUE[0, 2]) > bounds.speed[1]
    thrown = _thrown_actions(monkeypatch)
    config = SearchConfig(grid=(4, 5, 4), population=16, elites=4, iterations=6)
    found = jax.jit(best_launch, static_argnums=(4, 5, 6))(
        fleet, DESIGN, LAUNCH, planted, bounds, FLIGHT, config, jax.random.PRNGKey(0)
    )
    samples = np.concatenate(thrown[1:])  # after the grid's launch, scored once
    assert len(thrown) == 1 + config.iterations and samples.shape == (config.iterations * 2 * 16, 3)
    assert _in_bounds(np.concatenate(thrown), bounds)
    first_pair = samples.reshape(config.iterations, 2, 16, 3)[:, 0]
    assert np.isclose(first_pair[..., 2], bounds.speed[1]).sum() >= 5  # its samples press against the edge
    assert _in_bounds(found.action, bounds)
    np.testing.assert_allclose(
        launch_miss(fleet, DESIGN, LAUNCH, planted, found.action, bounds, FLIGHT), found.miss, atol=1e-4
    )


@PLANTED
def test_gradient_steps_stay_in_the_bounds(fleet, planted, monkeypatch):
    """From just inside the speed bound, towards a target that needs more speed than it allows:
    the steps press against the bound and every launch they score, and the one they return, stays in it."""
    bounds = ActionBounds()
    start = jnp.stack([TRUE[0].at[2].set(11.9), TRUE[1]])
    start_miss = launch_miss(fleet, DESIGN, LAUNCH, planted, start, bounds, FLIGHT)
    thrown = _thrown_actions(monkeypatch)
    steps = SearchConfig(gradient_steps=8, learning_rate=0.01)
    action, miss = jax.jit(gradient_descent, static_argnums=(6, 7, 8))(
        fleet, DESIGN, LAUNCH, planted, start, start_miss, bounds, FLIGHT, steps
    )
    assert len(thrown) == steps.gradient_steps
    pressed = np.stack(thrown)[:, 0]  # the first pair's launch at each step
    assert _in_bounds(np.stack(thrown), bounds) and _in_bounds(action, bounds)
    assert float(pressed[-1, 2]) > 11.95  # it did move towards the edge
    assert np.all(np.asarray(miss) <= np.asarray(start_miss))


def test_usable_designs_scores_each_design_on_its_own_targets(monkeypatch, capsys):
    seen = []

    def spy(fleet, design, launch, target, *args):  # traced: the filter jits it
        jax.debug.callback(lambda d, t: seen.append((np.asarray(d), np.asarray(t))), design, target)
        return grid_launch(fleet, design, launch, target, *args)

    grid_launch = oracle.grid_launch
    monkeypatch.setattr(oracle, "grid_launch", spy)
    args = (DesignRanges(), TaskConfig(), 100.0, (2, 2, 2))
    kwargs = {"targets": 4, "candidates": 4, "flight": FLIGHT}
    designs, info = oracle.usable_designs(jax.random.PRNGKey(0), 3, *args, **kwargs)
    design, target = seen[0]
    per_design = target.reshape(4, 4, 3)
    np.testing.assert_array_equal(design, np.repeat(np.arange(4), 4))
    assert len({tuple(t.ravel().round(6)) for t in per_design}) == 4  # no two designs share targets
    assert designs.vertices.shape == (3, 10, 3) and info["accepted"] == 4  # everything passes 100 m
    assert capsys.readouterr().err == ""  # quiet unless asked
    again, _ = oracle.usable_designs(jax.random.PRNGKey(0), 3, *args, **kwargs, progress=True)
    np.testing.assert_array_equal(designs.vertices, again.vertices)
    assert capsys.readouterr().err.startswith("design filter: 4/3 accepted of 4 candidates")
    with pytest.raises(ValueError, match="reach the targets"):
        oracle.usable_designs(jax.random.PRNGKey(0), 1, *args[:2], 1e-6, (2, 2, 2), max_candidates=8, **kwargs)


def test_episodes_search_every_throw_of_every_episode_on_its_own_plane():
    """``best_launch_episodes``: design (E,), launches and targets (T, E, 3) -> (T, E, ...); each
    throw's miss is that of its action flown by its episode's plane from its launch at its target."""
    planes = build_fleet(sample_designs(jax.random.PRNGKey(3), 2, DesignRanges()), PhysicsConfig())
    throws, design = 2, jnp.array([0, 1, 1])
    l_rng, t_rng = jax.random.split(jax.random.PRNGKey(4))
    launch = task.sample_launches(l_rng, throws * 3, TaskConfig()).reshape(throws, 3, 3)
    target = task.sample_targets(t_rng, throws * 3, TaskConfig()).reshape(throws, 3, 3)
    config = SearchConfig(grid=(2, 3, 2), population=4, elites=2, iterations=1)
    found = jax.jit(oracle.best_launch_episodes, static_argnums=(4, 5, 6))(
        planes, design, launch, target, BOUNDS, FLIGHT, config, jax.random.PRNGKey(5)
    )
    assert found.miss.shape == found.grid_miss.shape == (throws, 3) and found.action.shape == (throws, 3, 3)
    for t in range(throws):
        flown = launch_miss(planes, design, launch[t], target[t], found.action[t], BOUNDS, FLIGHT)
        np.testing.assert_allclose(flown, found.miss[t], atol=1e-4)
    assert np.all(np.asarray(found.miss) <= np.asarray(found.grid_miss))
    assert _in_bounds(found.action, BOUNDS)


def test_the_design_filter_draws_as_the_recorded_runs_did():
    """Which designs a filtered run gets depends on how many candidates and targets each batch
    draws: other defaults would give recorded runs other planes."""
    defaults = {k: v.default for k, v in inspect.signature(oracle.usable_designs).parameters.items()}
    assert (defaults["targets"], defaults["candidates"], defaults["max_candidates"]) == (32, 16, 4096)
    assert defaults["grid"] == oracle.FILTER_GRID == (14, 19, 13)  # the paper preset's filter searched this grid
    assert defaults["progress"] is False


def test_the_search_presets_are_the_ones_the_recorded_results_used():
    """The best-launch numbers docs/ and runs/ quote were searched with these (a search's cache
    key holds its config, so another preset would silently search anew)."""
    assert SearchConfig(grid=(5, 7, 5), population=4, elites=1, iterations=1) == oracle.CHEAP
    assert SearchConfig(grid=(12, 15, 11), population=16, elites=4, iterations=3) == oracle.MEDIUM
    assert (
        SearchConfig(grid=(14, 19, 13), population=64, elites=8, iterations=6, gradient_steps=8, learning_rate=0.01)
        == oracle.THOROUGH
    )
    assert SearchConfig() == SearchConfig(grid=(5, 7, 5), population=8, elites=2, iterations=2, spread=0.5,
                                          gradient_steps=0, learning_rate=0.005)  # fmt: skip


@pytest.mark.parametrize(
    "kwargs",
    [{"grid": (0, 5, 5)}, {"grid": (5, 5, -1)}, {"elites": 0}, {"elites": 9, "population": 8}, {"iterations": -1},
     {"gradient_steps": -1}, {"spread": 0.0}, {"learning_rate": 0.0}],
)  # fmt: skip
def test_bad_search_configs_are_rejected(kwargs):
    with pytest.raises(ValueError):
        SearchConfig(**kwargs)


def test_the_edges_of_the_valid_search_configs_are_accepted():
    SearchConfig(grid=(1, 1, 1), population=3, elites=3, iterations=0, gradient_steps=0)
    SearchConfig(population=1, elites=1, spread=1e-9, learning_rate=1e-9)
