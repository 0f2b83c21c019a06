import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.model import PhysicsConfig, build_fleet
from ppt.oracle import action_grid, best_miss, segment_distance, usable_designs
from ppt.plane import DesignRanges, base_design
from ppt.task import TaskConfig
from ppt.throw import ActionBounds, FlightConfig, launch_from_action, throw

FLIGHT = FlightConfig(max_time=2.0, record_points=32)


def test_segment_distance_is_exact_for_a_straight_line():
    points = jnp.stack([jnp.linspace(0, 3, 4), jnp.zeros(4), jnp.zeros(4)], axis=-1)
    mask = jnp.array([True, True, True, False])
    assert float(segment_distance(points, mask, jnp.array([1.5, 0.4, 0.0]))) == np.float32(0.4)
    # The last segment is masked: beyond x = 2 the distance is to the point (2, 0, 0).
    np.testing.assert_allclose(float(segment_distance(points, mask, jnp.array([3.0, 0.0, 0.0]))), 1.0, rtol=1e-6)


def test_best_miss_finds_a_target_on_a_grid_trajectory():
    fleet = build_fleet(base_design(), PhysicsConfig())
    actions = action_grid(ActionBounds(), (3, 3, 3))
    launch = jnp.array([0.0, 0.0, 3.0])
    flight = throw(
        fleet.take(jnp.zeros(1, jnp.int32)), launch_from_action(actions[13:14], launch), jnp.zeros(3), FLIGHT
    )
    on_path = flight.trajectory[0, 10, :3]
    off_path = on_path + jnp.array([0.0, 0.0, 5.0])
    miss = np.asarray(best_miss(fleet, jnp.stack([on_path, off_path]), launch, actions, FLIGHT))
    assert miss.shape == (1, 2)
    assert miss[0, 0] < 1e-4 and 0.0 < miss[0, 1] <= 5.0


def test_usable_designs_filters_by_threshold_and_is_deterministic():
    args = (DesignRanges(), PhysicsConfig(), TaskConfig(), 100.0, (2, 2, 2))
    designs, info = usable_designs(jax.random.PRNGKey(0), 3, *args, targets=4, candidates=4)
    again, _ = usable_designs(jax.random.PRNGKey(0), 3, *args, targets=4, candidates=4)
    assert designs.vertices.shape == (3, 10, 3) and info["accepted"] == 4  # everything passes 100 m
    np.testing.assert_array_equal(designs.vertices, again.vertices)
    with pytest.raises(ValueError, match="reach the targets"):
        usable_designs(jax.random.PRNGKey(0), 1, *args[:3], 1e-6, (2, 2, 2), targets=4, candidates=4, max_candidates=8)
