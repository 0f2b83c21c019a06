"""Whole throws: against MuJoCo C, across time steps, over the action bounds, and as a glider."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim.model import PhysicsConfig, build_fleet, build_mj_model
from ppt.sim.plane import base_design
from ppt.sim.rotation import axis_angle, quat_mul, quat_to_mat
from ppt.sim.throw import ActionBounds, FlightConfig, launch_from_action, throw, upright
from tests.helpers import mujoco_throw

LAUNCH = jnp.array([0.0, 0.0, 3.0])
GLIDES = [[5.0, 0.0, 6.0], [5.0, 0.0, 8.0], [5.0, 0.0, 10.0], [10.0, 15.0, 8.0], [0.0, -20.0, 9.0]]
TARGET = jnp.array([0.0, 8.0, 1.0])


def _throw_base(actions, physics=PhysicsConfig(), config=FlightConfig(), position=LAUNCH, **options):
    actions = jnp.asarray(actions)
    fleet = build_fleet(base_design(), physics).take(jnp.zeros(len(actions), int))
    fly = jax.jit(functools.partial(throw, **options), static_argnums=3)
    return fly(fleet, launch_from_action(actions, position), TARGET, config)


def test_throw_lands_where_mujoco_c_lands_in_float64():
    with jax.enable_x64(True):
        physics = PhysicsConfig()
        flight = _throw_base(GLIDES, physics)
        launch = launch_from_action(jnp.asarray(GLIDES), LAUNCH)
        for i in range(len(GLIDES)):
            qpos = np.concatenate([launch.position[i], launch.quat[i]])
            qvel = np.concatenate([launch.velocity[i], np.zeros(3)])
            point, time = mujoco_throw(base_design(), physics, qpos, qvel)
            assert np.linalg.norm(np.asarray(flight.landing_position[i]) - point) < 1e-3
            assert abs(float(flight.landing_time[i]) - time) < 1e-3


def test_float32_throw_drifts_less_than_a_centimetre_from_float64():
    flight32 = _throw_base(GLIDES)
    with jax.enable_x64(True):
        flight64 = _throw_base(GLIDES)
    drift = np.linalg.norm(
        np.asarray(flight32.landing_position, np.float64) - np.asarray(flight64.landing_position), axis=1
    )
    assert drift.max() < 0.01


def test_halving_the_timestep_moves_the_landing_by_less_than_a_centimetre():
    with jax.enable_x64(True):
        coarse = _throw_base(GLIDES, PhysicsConfig(timestep=0.004))
        fine = _throw_base(GLIDES, PhysicsConfig(timestep=0.002))
    gap = np.linalg.norm(np.asarray(coarse.landing_position) - np.asarray(fine.landing_position), axis=1)
    assert gap.max() < 0.01


def test_no_launch_within_bounds_goes_unstable():
    b = ActionBounds()
    grid = np.stack(np.meshgrid(*[np.linspace(lo, hi, 4) for lo, hi in zip(b.low, b.high)]), -1).reshape(-1, 3)
    flight = _throw_base(grid)
    assert not np.any(flight.diverged)
    assert np.all(flight.landed)
    assert np.all(np.isfinite(flight.trajectory)) and np.all(np.isfinite(flight.min_distance))


def test_base_dart_glides_without_tumbling():
    speeds = [6.0, 8.0, 10.0]
    flight = _throw_base([[0.0, 0.0, s] for s in speeds])
    reach = np.linalg.norm(np.asarray(flight.landing_position[:, :2]), axis=1)
    assert np.all((reach / 3.0 > 4.0) & (reach / 3.0 < 8.0)), reach / 3.0  # range over launch height
    assert np.all(upright(flight))  # no roll-over
    for traj, mask in zip(np.asarray(flight.trajectory), np.asarray(flight.mask)):
        points = traj[mask]
        mats = np.asarray(jax.vmap(quat_to_mat)(jnp.asarray(points[:, 6:10])))
        pitch = np.degrees(np.arcsin(np.clip(mats[:, 2, 1], -1, 1)))
        assert np.all(np.abs(pitch) < 75)  # no loop, no nose dive past vertical
        # Still gliding over the second half of the flight, once the launch speed has bled off.
        half = points[len(points) // 2 :]
        run = np.linalg.norm(half[-1, :2] - half[0, :2])
        drop = half[0, 2] - half[-1, 2]
        assert 3.0 < run / drop < 7.0, run / drop


def test_upright_flags_a_flight_that_banks_past_the_limit():
    flight = _throw_base(GLIDES)  # the compiled program of the tests above
    assert np.all(upright(flight))
    rolled = quat_mul(flight.trajectory[1, 10, 6:10], axis_angle(jnp.array([0.0, 1.0, 0.0]), jnp.deg2rad(70.0)))
    flight = flight.replace(trajectory=flight.trajectory.at[1, 10, 6:10].set(rolled))
    assert list(np.asarray(upright(flight))) == [True, False, True, True, True]
    assert np.all(upright(flight, max_bank_deg=89.0))
    late = flight.replace(mask=flight.mask.at[1, 10:].set(False))  # a masked point does not count
    assert bool(upright(late)[1])


def test_mjx_engine_throws_like_the_freebody_engine():
    physics = PhysicsConfig(integrator="euler", timestep=0.002)
    actions = GLIDES[:2]
    ours = _throw_base(actions, physics)
    theirs = _throw_base(actions, physics, engine="mjx")
    assert np.all(ours.landed) and np.all(theirs.landed)
    np.testing.assert_array_equal(theirs.mask, ours.mask)
    np.testing.assert_allclose(theirs.landing_position, ours.landing_position, atol=5e-3)
    np.testing.assert_allclose(theirs.landing_time, ours.landing_time, atol=5e-3)


def test_a_flight_that_outlasts_max_time_ends_there_unlanded():
    config = FlightConfig(max_time=1.0, record_points=16)
    flight = _throw_base(GLIDES[:2], config=config, position=jnp.array([0.0, 0.0, 100.0]))
    assert not np.any(flight.landed) and not np.any(flight.diverged)
    np.testing.assert_allclose(flight.landing_time, config.max_time, atol=1e-4)
    assert np.all(flight.mask)  # every point was flown
    np.testing.assert_array_equal(flight.landing_position, flight.trajectory[:, -1, :3])
    assert np.all(flight.landing_position[:, 2] > 90.0)
    assert np.all(np.isfinite(flight.min_distance))


def test_a_stopped_flight_records_the_first_points_of_the_whole_one():
    """``throw(..., stop=m)``: the first m points at the same times as the whole flight's, the rest
    repeating the last and masked; one program for every m (it is traced)."""
    config = FlightConfig(max_time=1.0, record_points=16)
    high = jnp.array([0.0, 0.0, 100.0])
    whole = _throw_base(GLIDES[:2], config=config, position=high)
    fleet = build_fleet(base_design()).take(jnp.zeros(2, int))
    fly = jax.jit(lambda m: throw(fleet, launch_from_action(jnp.asarray(GLIDES[:2]), high), TARGET, config, stop=m))
    for points in (2, 5, 16):
        part = fly(points)
        np.testing.assert_allclose(part.trajectory[:, :points], whole.trajectory[:, :points], rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(part.mask, np.broadcast_to(np.arange(16) < points, (2, 16)))
        np.testing.assert_array_equal(
            part.trajectory[:, points:], np.repeat(part.trajectory[:, points - 1 : points], 16 - points, 1)
        )
    assert fly._cache_size() == 1


def test_unrolled_physics_steps_fly_the_same_throw():
    once = _throw_base(GLIDES)
    unrolled = _throw_base(GLIDES, unroll=4)
    # Unrolling changes only how XLA fuses the steps: float32 rounding over the flight's thousands of
    # steps (up to 1.1e-5 m seen with the tests' XLA flags), where a changed step would move metres.
    for a, b in zip(jax.tree.leaves(once), jax.tree.leaves(unrolled)):
        np.testing.assert_allclose(np.asarray(b, np.float64), np.asarray(a, np.float64), rtol=1e-5, atol=5e-5)


def test_outputs_are_consistent():
    flight = _throw_base(GLIDES)
    mask = np.asarray(flight.mask)
    assert mask.shape == (len(GLIDES), FlightConfig().record_points)
    assert np.all(mask[:, 0])  # the launch is a point of the flight
    assert np.all(np.diff(mask.astype(int), axis=1) <= 0)  # valid points form a prefix
    traj = np.asarray(flight.trajectory)
    for i in range(len(GLIDES)):
        last = traj[i, mask[i].sum() - 1]
        assert last[2] < 0.2  # the last valid point is at touchdown
        dist = np.linalg.norm(traj[i, mask[i], :3] - np.asarray(TARGET), axis=1).min()
        assert float(flight.min_distance[i]) <= dist + 1e-6  # every step counts, not only the recorded ones
    np.testing.assert_allclose(flight.landing_position[:, 2], flight.landing_position[:, 2].mean(), atol=0.06)


def test_out_of_bound_actions_are_clipped():
    b = ActionBounds()
    wild = jnp.array([[200.0, -300.0, 99.0]])
    clipped = jnp.array([[b.pitch[1], b.yaw[0], b.speed[1]]])
    a, c = launch_from_action(wild, LAUNCH), launch_from_action(clipped, LAUNCH)
    np.testing.assert_allclose(a.quat, c.quat)
    np.testing.assert_allclose(a.velocity, c.velocity)


def test_non_finite_states_are_flagged_and_never_look_valid():
    fleet = build_fleet(base_design()).take(jnp.zeros(3, int))
    fleet = fleet.replace(geom_fluid=fleet.geom_fluid.at[1].set(jnp.inf))  # world 1's air is broken
    launch = launch_from_action(jnp.asarray(GLIDES[:3]), LAUNCH)
    launch = launch.replace(velocity=launch.velocity.at[2, 0].set(jnp.nan))  # world 2 starts broken
    flight = jax.jit(throw)(fleet, launch, TARGET)
    assert list(np.asarray(flight.diverged)) == [False, True, True]
    assert np.isfinite(flight.min_distance[0]) and np.all(np.isnan(flight.min_distance[1:]))
    assert np.all(np.isnan(flight.landing_position[1:])) and np.all(np.isnan(flight.landing_time[1:]))
    assert int(flight.mask[1].sum()) == 1  # only the (finite) launch point
    assert int(flight.mask[2].sum()) == 0
    assert np.all(np.isfinite(np.asarray(flight.trajectory)[flight.mask]))


def test_bad_flight_configs_are_rejected():
    fleet, launch = build_fleet(base_design()), launch_from_action(jnp.zeros((1, 3)), LAUNCH)
    with pytest.raises(ValueError, match="engine"):
        throw(fleet, launch, TARGET, engine="bullet")
    with pytest.raises(ValueError, match="unroll"):
        throw(fleet, launch, TARGET, unroll=0)
    with pytest.raises(ValueError, match="record_points"):
        FlightConfig(record_points=1)
    with pytest.raises(ValueError, match="pitch"):
        ActionBounds(pitch=(10.0, -10.0))
    with pytest.raises(ValueError, match="designs for"):
        throw(build_fleet(base_design()), launch_from_action(jnp.zeros((2, 3)), LAUNCH), TARGET)


def test_a_launch_turned_about_the_vertical_flies_the_turned_trajectory():
    from ppt.sim.throw import launch_heading, turned

    actions = jnp.array([[8.0, -20.0, 7.0], [15.0, 10.0, 9.0]])
    turn = jnp.array([0.7, -0.6])  # both turned launches within the yaw bounds
    one = _throw_base(actions, config=FlightConfig(max_time=1.0))
    other = _throw_base(actions.at[:, 1].add(jnp.rad2deg(turn)), config=FlightConfig(max_time=1.0))
    np.testing.assert_allclose(launch_heading(one.trajectory), jnp.deg2rad(actions[:, 1]), atol=1e-6)
    mine = turned(one.trajectory, turn)
    np.testing.assert_allclose(mine[..., :6], other.trajectory[..., :6], atol=2e-4)
    same_attitude = np.abs(np.sum(np.asarray(mine[..., 6:]) * np.asarray(other.trajectory[..., 6:]), -1))
    np.testing.assert_allclose(same_attitude, 1.0, atol=1e-5)  # q and -q are one attitude
    np.testing.assert_allclose(turned(mine, -turn), one.trajectory, atol=1e-5)
    np.testing.assert_allclose(launch_heading(mine), launch_heading(other.trajectory), atol=1e-6)


SPIN = np.array([[0.0, 0.0, 6.0], [3.0, -2.0, 1.0], [0.0, 0.0, 0.0]])  # rad/s, world frame


def _spinning(spin, physics=PhysicsConfig()):
    actions = jnp.asarray(GLIDES[: len(SPIN)])
    fleet = build_fleet(base_design(), physics).take(jnp.zeros(len(actions), int))
    launch = launch_from_action(actions, LAUNCH)
    spun = launch if spin is None else launch.replace(spin=jnp.asarray(spin, launch.velocity.dtype))
    return launch, jax.jit(throw, static_argnums=3)(fleet, spun, TARGET, FlightConfig())


def test_a_launch_without_spin_flies_as_one_of_zero_spin():
    _, still = _spinning(None)
    _, zero = _spinning(np.zeros((3, 3)))
    # Two programs (a constant zero spin against a computed one) may round apart: 0.1 mm over 6 s.
    np.testing.assert_allclose(np.asarray(still.trajectory), np.asarray(zero.trajectory), atol=1e-4)


def test_spin_is_the_angular_velocity_in_the_world_frame_by_mujoco_cs_reading():
    """MuJoCo C, given the launch's state, reads the body's angular velocity in the world frame
    as the spin asked for (a free joint holds it in the body's frame: the launch turns it there)."""
    with jax.enable_x64(True):
        launch = launch_from_action(jnp.asarray(GLIDES[:3]), LAUNCH)
        m = build_mj_model(base_design(), PhysicsConfig())
        for i, spin in enumerate(SPIN):
            d = mujoco.MjData(m)
            d.qpos[:] = np.concatenate([launch.position[i], launch.quat[i]])
            d.qvel[:] = np.concatenate([launch.velocity[i], np.asarray(quat_to_mat(launch.quat[i])).T @ spin])
            mujoco.mj_forward(m, d)
            velocity = np.zeros(6)
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, 1, velocity, 0)  # (angular, linear), world
            np.testing.assert_allclose(velocity[:3], spin, atol=1e-12)


def test_a_spinning_throw_lands_where_mujoco_c_lands_in_float64():
    with jax.enable_x64(True):
        launch, flight = _spinning(SPIN)
        for i, spin in enumerate(SPIN):
            qpos = np.concatenate([launch.position[i], launch.quat[i]])
            qvel = np.concatenate([launch.velocity[i], np.asarray(quat_to_mat(launch.quat[i])).T @ spin])
            point, time = mujoco_throw(base_design(), PhysicsConfig(), qpos, qvel)
            assert np.linalg.norm(np.asarray(flight.landing_position[i]) - point) < 1e-3
            assert abs(float(flight.landing_time[i]) - time) < 1e-3
