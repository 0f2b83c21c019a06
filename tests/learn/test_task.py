import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.learn import task
from ppt.sim.plane import DesignRanges, sample_designs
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
    trajectory = rng.normal(size=(3, 8, 10)).astype(np.float32)
    mask = np.zeros((3, 8), bool)
    mask[0, :5] = True  # a flight of 5 valid points, one of a single point, a missing throw
    mask[1, :1] = True
    got = np.asarray(task.throw_summary(jnp.asarray(trajectory), jnp.asarray(mask), 0.1))
    assert got.shape == (3, task.SUMMARY_FEATURES)
    np.testing.assert_allclose(got[0], [*trajectory[0, 0, 3:6], *trajectory[0, 4, :2], 0.5], rtol=1e-6)
    np.testing.assert_allclose(got[1], [*trajectory[1, 0, 3:6], *trajectory[1, 0, :2], 0.1], rtol=1e-6)
    np.testing.assert_array_equal(got[2], 0.0)
    # Any leading axes: a (2, 3) batch of throws summarizes each as the flat batch does.
    tiled = task.throw_summary(
        jnp.asarray(np.stack([trajectory, trajectory[::-1]])), jnp.asarray(np.stack([mask, mask[::-1]])), 0.1
    )
    np.testing.assert_allclose(np.asarray(tiled), np.stack([got, got[::-1]]), rtol=1e-6)


def test_task_features_and_states_keep_any_leading_axes():
    """Evaluation builds states of (throws, episodes, ...) arrays: every axis but the last is a batch."""
    rng = np.random.default_rng(1)
    launch = rng.uniform(0, 3, (4, 5, 3)).astype(np.float32)
    target = rng.uniform(-10, 10, (4, 5, 3)).astype(np.float32)
    latents = rng.normal(size=(4, 5, 2, 3)).astype(np.float32)
    features = np.asarray(task.task_features(jnp.asarray(launch), jnp.asarray(target)))
    flat = np.asarray(task.task_features(jnp.asarray(launch.reshape(-1, 3)), jnp.asarray(target.reshape(-1, 3))))
    np.testing.assert_allclose(features.reshape(-1, task.TASK_FEATURES), flat, rtol=1e-6)
    obs = np.asarray(task.observation(jnp.asarray(features), jnp.asarray(latents)))
    np.testing.assert_array_equal(obs, np.concatenate([features, latents.reshape(4, 5, 6)], axis=-1))


def test_a_short_direction_is_still_normalized():
    """A target 0.1 m from the launch: the L1 guard only keeps a zero vector finite."""
    f = np.asarray(task.task_features(jnp.zeros((1, 3)), jnp.array([[0.0, 0.1, 0.0]])))[0]
    np.testing.assert_allclose(f[3:], [0.0, 1.0, 0.0], rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(task.task_features(jnp.zeros((1, 3)), jnp.zeros((1, 3))))))


def test_positive_angles_turn_the_target_towards_minus_x():
    t = np.asarray(task.sample_targets(jax.random.PRNGKey(0), 50, task.TaskConfig(angle=(10.0, 20.0))))
    assert np.all(t[:, 0] < 0) and np.all(t[:, 1] > 0)


def test_the_default_task_is_the_papers():
    config = task.TaskConfig()
    assert (config.radius, config.angle, config.height, config.launch_height) == (
        (4.0, 10.0), (-30.0, 30.0), (0.5, 2.2), (3.0, 3.0)
    )  # fmt: skip


@pytest.mark.parametrize(
    ("name", "low", "high"),
    [("radius", 0.5, 50.0), ("angle", -90.0, 90.0), ("height", 0.0, 20.0), ("launch_height", 0.1, 20.0)],
)
def test_the_edges_of_the_valid_ranges_are_accepted_and_beyond_them_refused(name, low, high):
    task.TaskConfig(**{name: (low, high)})
    for bad in [(low - 0.05, high), (low, high + 0.05)]:
        with pytest.raises(ValueError):
            task.TaskConfig(**{name: bad})


def test_design_parameters_put_each_free_coordinate_on_minus_one_to_one():
    ranges = DesignRanges()
    low, high = ranges.bounds()
    free, mid, half = task.free_coordinates(ranges)
    assert free.sum() == 16 and np.array_equal(free, high > low)
    np.testing.assert_allclose(mid, (low + high) / 2)
    np.testing.assert_allclose(half[free], ((high - low) / 2)[free])
    corners = jnp.asarray(np.stack([low, high, (low + high) / 2]), jnp.float32)
    got = np.asarray(task.design_parameters(corners, ranges))
    np.testing.assert_allclose(got, np.stack([-np.ones(16), np.ones(16), np.zeros(16)]), atol=1e-5)
    drawn = np.asarray(task.design_parameters(sample_designs(jax.random.key(0), 64, ranges).vertices, ranges))
    assert drawn.shape == (64, 16) and np.all(np.abs(drawn) < 1.2) and drawn.std(axis=0).min() > 0.2


def _dense_distance(points, mask, target, per_segment=2001):
    """Reference: the least distance to many points along each segment between valid points."""
    valid = points[mask]
    if len(valid) == 1:
        return np.linalg.norm(valid[0] - target)
    t = np.linspace(0, 1, per_segment)[:, None, None]
    dense = valid[:-1][None] + t * (valid[1:] - valid[:-1])[None]
    return np.linalg.norm(dense - target, axis=-1).min()


def test_path_distance_is_the_least_distance_to_the_path_through_the_valid_points():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2, 3, 7, 3)).cumsum(axis=-2).astype(np.float32)
    valid = np.array([[7, 4, 1], [2, 6, 3]])  # a prefix of each trajectory, one point for one of them
    mask = np.arange(7) < valid[..., None]
    target = rng.normal(size=(2, 3, 3)).astype(np.float32) * 2
    got = np.asarray(task.path_distance(jnp.asarray(points), jnp.asarray(mask), jnp.asarray(target)))
    assert got.shape == (2, 3)
    for i in np.ndindex(2, 3):
        np.testing.assert_allclose(got[i], _dense_distance(points[i], mask[i], target[i]), rtol=0, atol=1e-3)
    # between two points, not at either: a straight path from (0, 0, 0) to (4, 0, 0), a target 1 m off it
    line = jnp.array([[0.0, 0, 0], [4.0, 0, 0], [4.0, 9, 0]])
    np.testing.assert_allclose(task.path_distance(line, jnp.array([True, True, False]), jnp.array([1.5, 1.0, 0])), 1.0)
    # a masked point is no part of the path, however close it lies
    assert float(task.path_distance(line, jnp.array([True, True, False]), jnp.array([4.0, 9.0, 0]))) == 9.0


def test_path_offset_points_from_the_target_to_the_nearest_point_of_the_path():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(4, 7, 3)).cumsum(axis=-2).astype(np.float32)
    mask = np.arange(7) < np.array([7, 4, 1, 2])[:, None]
    target = rng.normal(size=(4, 3)).astype(np.float32) * 2
    offset = np.asarray(task.path_offset(jnp.asarray(points), jnp.asarray(mask), jnp.asarray(target)))
    distance = np.asarray(task.path_distance(jnp.asarray(points), jnp.asarray(mask), jnp.asarray(target)))
    np.testing.assert_allclose(np.linalg.norm(offset, axis=-1), distance, rtol=1e-5)
    for i in range(4):  # where it points is on the path
        assert _dense_distance(points[i], mask[i], target[i] + offset[i]) < 2e-3
    np.testing.assert_allclose(offset[2], points[2, 0] - target[2], rtol=1e-6)  # one point: that point
    line, held = jnp.array([[0.0, 0, 0], [4.0, 0, 0], [4.0, 9, 0]]), jnp.array([True, True, False])
    np.testing.assert_allclose(task.path_offset(line, held, jnp.array([1.5, 1.0, 0])), [0.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(task.path_offset(line, held, jnp.array([-1.0, 0.5, 0])), [1.0, -0.5, 0.0], atol=1e-6)


def test_the_bearing_is_the_targets_draw_angle_and_the_target_frame_ignores_it():
    config = task.TaskConfig()
    targets = np.asarray(task.sample_targets(jax.random.PRNGKey(6), 256, config))
    launch = np.zeros_like(targets)
    launch[:, 2] = 3.0
    angle = np.degrees(np.arctan2(-targets[:, 0], targets[:, 1]))
    np.testing.assert_allclose(task.bearing(launch, targets), angle, atol=1e-4)
    world = np.asarray(task.task_features(launch, targets))
    framed = np.asarray(task.task_features(launch, targets, "target"))
    np.testing.assert_allclose(framed[:, :3], world[:, :3], rtol=1e-6)  # heights and distance are the same
    turn = np.radians(np.random.default_rng(0).uniform(-180, 180, len(targets)))
    turned = targets.copy()
    turned[:, 0] = np.cos(turn) * targets[:, 0] - np.sin(turn) * targets[:, 1]
    turned[:, 1] = np.sin(turn) * targets[:, 0] + np.cos(turn) * targets[:, 1]
    np.testing.assert_allclose(task.task_features(launch, turned, "target"), framed, atol=1e-5)
    ahead = np.stack([np.zeros(256), np.hypot(targets[:, 0], targets[:, 1]), targets[:, 2]], axis=-1)
    np.testing.assert_allclose(task.task_features(launch, ahead), framed, atol=1e-5)  # as if dead ahead
    assert np.abs(np.asarray(task.task_features(launch, turned))[:, 3:] - framed[:, 3:]).max() > 0.5


def test_path_distance_finds_the_foot_on_segments_of_any_length():
    """The best-launch search scores its grid with this distance too (``ppt.oracle``)."""
    points = jnp.stack([jnp.linspace(0, 3, 4), jnp.zeros(4), jnp.zeros(4)], axis=-1)
    mask = jnp.array([True, True, True, False])
    assert float(task.path_distance(points, mask, jnp.array([1.5, 0.4, 0.0]))) == np.float32(0.4)
    # The last segment is masked: beyond x = 2 the distance is to the point (2, 0, 0).
    np.testing.assert_allclose(float(task.path_distance(points, mask, jnp.array([3.0, 0.0, 0.0]))), 1.0, rtol=1e-6)
    # Segments of length 2 and 0.5: the foot of the perpendicular is found on each, not only on unit ones.
    points = jnp.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 0.5, 0.0]])
    mask = jnp.ones(3, bool)
    np.testing.assert_allclose(float(task.path_distance(points, mask, jnp.array([0.5, -0.3, 0.0]))), 0.3, rtol=1e-6)
    np.testing.assert_allclose(float(task.path_distance(points, mask, jnp.array([2.4, 0.25, 0.0]))), 0.4, rtol=1e-6)


def test_action_of_undoes_scale_action_and_reads_launches_beyond_the_bounds():
    bounds = ActionBounds()
    action = jnp.array([[-1.0, 0.0, 1.0], [0.3, -0.7, 0.1]])
    np.testing.assert_allclose(task.action_of(task.scale_action(action, bounds), bounds), action, atol=1e-6)
    beyond = task.action_of(jnp.array([[0.0, 2 * bounds.yaw[1], 0.0]]), bounds)  # twice the widest yaw
    np.testing.assert_allclose(beyond[0, 1], 2.0, rtol=1e-6)  # 90 deg of -45..45 reads as 2


def test_parameters_to_vertices_inverts_design_parameters_inside_the_box():
    ranges = DesignRanges()
    vertices = sample_designs(jax.random.key(2), 16, ranges).vertices
    theta = task.design_parameters(vertices, ranges)
    np.testing.assert_allclose(np.asarray(task.parameters_to_vertices(theta, ranges)), np.asarray(vertices), atol=1e-6)
    low, high = task.parameter_box(ranges)
    assert np.all(np.asarray(theta) >= low - 1e-6) and np.all(np.asarray(theta) <= high + 1e-6)
    assert np.all(low < -1) and np.all(high > 1)  # folded: the sides may differ by the asymmetry
