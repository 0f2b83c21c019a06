"""ppt.sim.arm_inverse: the JAX kinematics against MuJoCo C's, the release-state solve, the swing
through it, the launch errors, and the corrected swing."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim import arm
from ppt.sim import arm_inverse as inv
from ppt.sim.rotation import quat_to_mat
from ppt.sim.throw import launch_from_action


@pytest.fixture(scope="module")
def model():
    return arm.build_arm_spec().compile()


@pytest.fixture(scope="module")
def chain(model):
    return inv.chain_of(model)


def postures(count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(arm.LOWER, arm.UPPER, (count, 7))


def test_site_kinematics_are_mujocos(model, chain):
    """At random postures and joint speeds, the JAX chain puts the release site where MuJoCo C's
    kinematics do, turned as they turn it, and its velocity is MuJoCo's site Jacobian times the speeds."""
    data = mujoco.MjData(model)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    rng = np.random.default_rng(1)
    for q in postures(12):
        dq = rng.uniform(-arm.VELOCITY, arm.VELOCITY)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, arm.RELEASE_SITE)
        pos, frame = inv.site_pose(chain, jnp.asarray(q))
        np.testing.assert_allclose(pos, data.site_xpos[arm.RELEASE_SITE], atol=1e-5)
        np.testing.assert_allclose(frame, data.site_xmat[arm.RELEASE_SITE].reshape(3, 3), atol=1e-5)
        frame, velocity = inv.site_kinematics(chain, jnp.asarray(q), jnp.asarray(dq))
        np.testing.assert_allclose(velocity, jacp @ dq, atol=1e-4)


def test_attitude_reads_back_the_launch_frame():
    """The (pitch, yaw, roll) of launch_from_action's orientation is the action's, with no roll; a
    frame turned about the nose reads as that roll."""
    action = jnp.asarray([[10.0, -30.0, 5.0], [-15.0, 40.0, 5.0], [44.0, 0.0, 5.0]])
    launch = launch_from_action(action, jnp.zeros(3))
    for quat, (pitch, yaw, _) in zip(launch.quat, action):
        frame = quat_to_mat(quat)
        got = np.rad2deg(np.asarray(inv.attitude(frame)))
        np.testing.assert_allclose(got, [pitch, yaw, 0.0], atol=1e-4)
        np.testing.assert_allclose(frame[:, 1], inv.nose_of(np.deg2rad(pitch), np.deg2rad(yaw)), atol=1e-6)
        turn = np.deg2rad(7.0)  # about the nose (the body's y): the right wing drops
        about_nose = np.array([[np.cos(turn), 0, np.sin(turn)], [0, 1, 0], [-np.sin(turn), 0, np.cos(turn)]])
        _, _, roll = inv.attitude(frame @ about_nose)
        assert abs(abs(np.rad2deg(roll)) - 7.0) < 1e-3


@pytest.fixture(scope="module")
def solved(chain):
    launches = jnp.asarray([
        [10.0, 0.0, 2.5], [30.0, -20.0, 1.5], [-10.0, 35.0, 2.0], [20.0, 10.0, 2.9], [0.0, -30.0, 2.9], [40.0, 20.0, 2.8],
        [10.0, 0.0, 12.0],
    ])  # fmt: skip
    return launches, inv.solve_release(chain, launches, jnp.asarray(inv.starting_postures(16)), iterations=100)


def test_solve_release_meets_reachable_launches_inside_the_limits_by_mujocos_kinematics(model, solved):
    """Slow launches are met within half a degree and 0.05 m/s; MuJoCo C's own kinematics of the
    solved state agree (the nose along the asked direction, the wings level, the site's velocity along
    the nose at the asked speed), and the state is inside the ranges' and speed limits' shares."""
    launches, state = solved
    data = mujoco.MjData(model)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for launch, q, dq, miss in zip(launches[:-1], state.qpos[:-1], state.qvel[:-1], state.miss[:-1]):
        assert miss < 0.5
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, arm.RELEASE_SITE)
        pitch, yaw, roll = arm.plane_attitude(data.site_xmat[arm.RELEASE_SITE].reshape(3, 3))
        np.testing.assert_allclose([pitch, yaw, roll], [launch[0], launch[1], 0.0], atol=0.5)
        velocity = jacp @ np.asarray(dq, np.float64)
        nose = np.asarray(inv.nose_of(np.deg2rad(launch[0]), np.deg2rad(launch[1])))
        np.testing.assert_allclose(velocity, launch[2] * nose, atol=0.05)
        middle, half = (arm.LOWER + arm.UPPER) / 2, (arm.UPPER - arm.LOWER) / 2
        assert np.all(np.abs(q - middle) <= inv.RANGE_SHARE * half + 1e-5)
        assert np.all(np.abs(dq) <= inv.SPEED_SHARE * arm.VELOCITY + 1e-5)


def test_solve_release_refuses_a_launch_beyond_the_joints_speeds(solved):
    """12 m/s is far beyond what joint speeds of about 2.2 rad/s give at under a metre: the best
    state misses it by meters per second, and says so."""
    _, state = solved
    assert state.miss[-1] > 10.0  # units of 0.1 m/s: over 1 m/s short


def test_release_swing_passes_through_the_release_state_inside_the_ranges(solved):
    """The minimum-jerk swing is at (qpos, qvel) at its release time, starts and ends inside the
    ranges, lasts whole pairs of physics steps and no longer than MAX_DURATION."""
    _, state = solved
    start, end, duration, release_time = inv.release_swing(state.qpos[:-1], state.qvel[:-1])
    for i in range(len(start)):
        q, dq = arm.minimum_jerk(start[i], end[i], duration[i], release_time[i])
        np.testing.assert_allclose(q, state.qpos[i], atol=1e-5)
        np.testing.assert_allclose(dq, state.qvel[i], atol=1e-4)
    for posture in (start, end):
        assert np.all(posture >= arm.LOWER - 1e-6) and np.all(posture <= arm.UPPER + 1e-6)
    pairs = np.asarray(duration) / (2 * arm.TIMESTEP)
    np.testing.assert_allclose(pairs, np.round(pairs), atol=1e-4)
    assert np.all(np.asarray(duration) <= inv.MAX_DURATION + 1e-6)
    assert np.all(np.asarray(duration) >= inv.MAX_DURATION - 2 * arm.TIMESTEP)  # the solve left the room for it


def test_swing_room_is_wanted_only_near_a_range_edge_at_speed():
    """At rest anywhere, or at speed in the middle of the ranges, no room is wanted; at speed next to an
    edge it is, by the swing's half-turn (4/15) dq T less the margin."""
    middle = (arm.LOWER + arm.UPPER) / 2
    np.testing.assert_allclose(inv.swing_room(jnp.asarray(arm.LOWER + 1e-3), jnp.zeros(7)), 0.0)
    np.testing.assert_allclose(inv.swing_room(jnp.asarray(middle), jnp.asarray(arm.VELOCITY)), 0.0)
    near = jnp.asarray(arm.UPPER - 0.1)
    want = 4 / 15 * inv.MAX_DURATION * arm.VELOCITY - 0.1
    np.testing.assert_allclose(inv.swing_room(near, jnp.asarray(-arm.VELOCITY)), want / inv.ROOM_SCALE, rtol=1e-4)


def release_of(action: jnp.ndarray, speed_offset: float = 0.0) -> arm.Release:
    """A release that gives exactly launch_from_action's launch, its speed moved by ``speed_offset``."""
    launch = launch_from_action(action, jnp.zeros(3))
    speed = action[:, 2:] + speed_offset
    zeros = jnp.zeros((len(action), 7))
    velocity = launch.velocity / action[:, 2:] * speed
    return arm.Release(launch.position, launch.quat, velocity, jnp.zeros_like(velocity), zeros, zeros, zeros)


def test_launch_errors_are_zero_on_the_exact_launch_and_see_each_offset():
    action = jnp.asarray([[10.0, -30.0, 4.0], [-15.0, 40.0, 6.0]])
    exact = inv.launch_errors(release_of(action), action)
    for name in ("speed", "pitch", "yaw", "roll", "slip"):
        np.testing.assert_allclose(getattr(exact, name), 0.0, atol=2e-3)
    assert np.all(exact.within())
    faster = inv.launch_errors(release_of(action, 0.2), action)
    np.testing.assert_allclose(faster.speed, 0.2, atol=1e-4)
    assert not np.any(faster.within())
    turned = inv.launch_errors(release_of(action), action + jnp.asarray([0.0, 2.0, 0.0]))
    np.testing.assert_allclose(turned.yaw, 2.0, atol=2e-3)
    sliding = release_of(action).replace(
        velocity=jax.vmap(quat_to_mat)(launch_from_action(action, jnp.zeros(3)).quat)[:, :, 2]
    )
    np.testing.assert_allclose(inv.launch_errors(sliding, action).slip, 90.0, atol=1e-3)  # moving along its up axis


def test_the_corrected_swing_gives_the_asked_launch(model, solved):
    """Flown (MuJoCo C's swing, MJX's equal: tests/sim/test_arm.py), the swing through the solved state
    misses the launch (the servos lag the profile); three rounds of correction bring the speed within
    0.1 m/s and every angle within 1 degree, within the torque limits."""
    launches, state = solved
    aim = jax.tree.map(lambda x: x[:-1], state)
    swings = inv.c_swings(model)
    first = inv.launch_errors(inv.realise(swings, aim, rounds=0).release, launches[:-1])
    corrected = inv.realise(swings, aim, rounds=3)
    errors = inv.launch_errors(corrected.release, launches[:-1])
    assert not np.all(first.within())  # the near-3 m/s launches: about 0.1 m/s and up to 2 degrees off
    assert np.all(errors.within(speed=0.02, angle=0.1)), errors
    assert np.all(corrected.release.peak_torque <= arm.TORQUE + 1e-3)
    start, end, duration, release_time = inv.release_swing(aim.qpos, aim.qvel)
    np.testing.assert_allclose(corrected.duration, duration)  # the correction moves the postures, not the timing
    np.testing.assert_allclose(corrected.release_time, release_time)
