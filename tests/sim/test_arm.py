"""ppt.sim.arm: the arm's chain against Franka's DH parameters, the swing's profile and servos, and
MJX's swing against MuJoCo C's."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim import arm
from ppt.sim.model import build_fleet
from ppt.sim.plane import base_design
from ppt.sim.throw import FlightConfig, launch_from_action, throw


@pytest.fixture(scope="module")
def model():
    return arm.build_arm_spec().compile()


def dh_chain(q: np.ndarray) -> np.ndarray:
    """The flange's 4x4 pose by the textbook product of modified DH transforms,
    RotX(alpha) TransX(a) RotZ(q) TransZ(d) per joint, then the flange's TransZ(d)."""

    def link(a, d, alpha, theta):
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
        return np.array([
            [ct, -st, 0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0, 0, 0, 1],
        ])  # fmt: skip

    pose = np.eye(4)
    for (a, d, alpha), theta in zip(arm.DH, q):
        pose = pose @ link(a, d, alpha, theta)
    return pose @ link(*arm.FLANGE, 0.0)


def test_the_arm_is_frankas_dh_chain_and_holds_the_plane_along_the_hands_axis(model):
    """At postures across the joint ranges, MuJoCo's hand sits at the flange of the DH chain
    computed by hand, turned -45 degrees about it, and the release site lies along the hand's
    approach axis with the plane's nose (its y) along that axis."""
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hand")
    for q in [np.zeros(7), arm.HOME, *rng.uniform(arm.LOWER, arm.UPPER, (20, 7))]:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pose = dh_chain(q)
        np.testing.assert_allclose(data.xpos[hand], pose[:3, 3], atol=1e-9)
        turned = pose[:3, :3] @ np.array(
            [[np.cos(np.pi / 4), np.sin(np.pi / 4), 0], [-np.sin(np.pi / 4), np.cos(np.pi / 4), 0], [0, 0, 1]]
        )
        np.testing.assert_allclose(data.xmat[hand].reshape(3, 3), turned, atol=1e-9)
        site = data.site_xmat[arm.RELEASE_SITE].reshape(3, 3)
        np.testing.assert_allclose(site[:, 1], pose[:3, 2], atol=1e-9)  # the nose along the approach axis
        np.testing.assert_allclose(
            data.site_xpos[arm.RELEASE_SITE], pose[:3, 3] + arm.HAND_REACH * pose[:3, 2], atol=1e-9
        )
    assert np.isclose(dh_chain(np.zeros(7))[2, 3], 0.333 + 0.316 + 0.384 - 0.107)  # straight up, folded at the wrist
    np.testing.assert_allclose(model.jnt_range, np.stack([arm.LOWER, arm.UPPER], axis=1))  # radians, as given


def test_the_minimum_jerk_profile_starts_and_ends_at_rest_within_the_velocity_limits():
    start, end = arm.HOME, arm.HOME + np.array([0.9, 0.5, 0.0, 0.8, 0.0, -0.6, 0.3])
    duration = arm.shortest_duration(start, end)
    times = np.linspace(0.0, duration, 401)
    q, dq = jax.vmap(lambda t: arm.minimum_jerk(jnp.asarray(start), jnp.asarray(end), duration, t))(times)
    np.testing.assert_allclose(q[0], start, atol=1e-6)
    np.testing.assert_allclose(q[-1], end, atol=1e-6)
    np.testing.assert_allclose(dq[0], 0, atol=1e-6)
    np.testing.assert_allclose(dq[-1], 0, atol=1e-6)
    np.testing.assert_allclose(np.gradient(np.asarray(q), times, axis=0), dq, atol=2e-3)  # dq is q's derivative
    peak = np.abs(np.asarray(dq)).max(axis=0)
    np.testing.assert_allclose(peak, 15 / 8 * np.abs(end - start) / duration, rtol=1e-4)
    assert np.all(peak <= arm.VELOCITY * (1 + 1e-6)) and np.isclose(np.max(peak / arm.VELOCITY), 1.0, atol=1e-4)
    after, rest = arm.minimum_jerk(jnp.asarray(start), jnp.asarray(end), duration, 2 * duration)
    np.testing.assert_allclose(after, end, atol=1e-6)
    np.testing.assert_allclose(rest, 0, atol=1e-9)


def test_each_servo_pushes_towards_the_profiles_angle_and_velocity_within_its_torque(model):
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    for _ in range(10):
        data.qpos[:], data.qvel[:] = rng.uniform(arm.LOWER, arm.UPPER), rng.normal(0, 1, 7)
        want_q, want_dq = rng.uniform(arm.LOWER, arm.UPPER), rng.normal(0, 1, 7)
        data.ctrl[:] = np.asarray(arm.servo_control(jnp.asarray(want_q), jnp.asarray(want_dq)))
        mujoco.mj_forward(model, data)
        law = arm.KP * (want_q - data.qpos) + arm.KV * (want_dq - data.qvel)
        np.testing.assert_allclose(data.actuator_force, np.clip(law, -arm.TORQUE, arm.TORQUE), rtol=1e-4, atol=1e-6)


@pytest.mark.smoke  # MJX's step compiles for about a minute on two cores (make smoke)
def test_mjx_swings_the_arm_as_mujoco_c_does(model):
    """Three arms, each its own swing and release time, in one vmapped MJX program: at the release
    the joints are within 1e-4 rad of MuJoCo C's (float32 against float64), the site's position,
    orientation and velocities agree, and no servo went past its torque limit."""
    m = arm.mjx.put_model(model)
    rng = np.random.default_rng(2)
    starts = np.stack([arm.HOME] * 3) + rng.uniform(-0.2, 0.2, (3, 7))
    ends = starts + rng.uniform(-0.8, 0.8, (3, 7))
    durations = np.array([arm.shortest_duration(s, e) for s, e in zip(starts, ends)]) * np.array([1.0, 1.2, 1.5])
    releases = durations * np.array([0.5, 0.4, 0.6])
    steps = int(np.ceil(releases.max() / arm.TIMESTEP)) + 5
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    got = jax.vmap(arm.swing, in_axes=(None, 0, 0, 0, 0, None))(
        m, f32(starts), f32(ends), f32(durations), f32(releases), steps
    )
    data = mujoco.MjData(model)
    for k in range(3):
        want = arm.swing_c(model, data, starts[k], ends[k], durations[k], releases[k])
        for name, atol in [("qpos", 1e-4), ("qvel", 1e-3), ("position", 1e-5), ("quat", 1e-5), ("velocity", 1e-3),
                           ("angular_velocity", 1e-3), ("peak_torque", 1e-3)]:  # fmt: skip
            np.testing.assert_allclose(
                getattr(got, name)[k], getattr(want, name), rtol=1e-3 if name == "peak_torque" else 1e-7, atol=atol
            )
        assert np.all(want.peak_torque <= arm.TORQUE + 1e-9) and np.linalg.norm(want.velocity) > 0.3


@pytest.mark.smoke  # MJX's step and a flight compile (make smoke)
def test_arm_throws_fly_each_plane_from_its_hand_with_its_spin():
    """Two arms swing and let go in one program: each plane's flight starts at its hand's
    position, velocity and orientation, and flies as a throw of that launch with the hand's spin."""
    _, m = arm.build_arm()
    start = np.stack([arm.HOME, arm.HOME + 0.1])
    end = start + np.array([[0.6, -0.5, 0.3, 0.8, 0.2, -0.6, 0.4], [-0.5, 0.4, -0.2, 0.6, -0.3, 0.5, -0.4]])
    duration = 1.2 * np.array([arm.shortest_duration(s, e) for s, e in zip(start, end)])
    steps = int(np.ceil(0.6 * duration.max() / arm.TIMESTEP)) + 1
    fleet = build_fleet(base_design()).take(jnp.zeros(2, int))
    target = jnp.array([[0.0, 5.0, 0.5]] * 2)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    release, flight = arm.arm_throws(
        m, fleet, f32(start), f32(end), f32(duration), f32(0.6 * duration), target, FlightConfig(), steps
    )
    first = np.asarray(flight.trajectory[:, 0])
    np.testing.assert_allclose(first[:, :3], release.position, atol=1e-6)
    np.testing.assert_allclose(first[:, 3:6], release.velocity, atol=1e-6)
    np.testing.assert_allclose(first[:, 6:10], release.quat, atol=1e-6)
    assert np.all(np.linalg.norm(np.asarray(release.angular_velocity), axis=-1) > 0.1)
    alone = throw(fleet, arm.release_launch(release), target, FlightConfig())
    np.testing.assert_allclose(flight.landing_position, alone.landing_position, atol=1e-4)
    still = throw(fleet, arm.release_launch(release).replace(spin=None), target, FlightConfig())
    assert np.abs(np.asarray(still.landing_position) - np.asarray(flight.landing_position)).max() > 1e-3


def test_the_release_bound_moves_along_the_nose_at_the_velocity_limits(model):
    """At random postures the bound's joint speeds keep to their limits, move the release site
    along the plane's nose at the bound's speed, and press at least one joint at its limit (the
    programme is homogeneous: a faster release would need a faster joint); doubling every limit
    doubles the speed. The attitude is read as ``launch_from_action`` builds it: a launch's frame
    at pitch 20 and yaw -30 degrees reads back as them, level."""
    data = mujoco.MjData(model)
    for q in np.random.default_rng(3).uniform(arm.LOWER, arm.UPPER, (6, 7)):
        bound = arm.release_bound(model, data, q)
        assert np.all(np.abs(bound.qvel) <= arm.VELOCITY + 1e-9)
        assert np.isclose(np.max(np.abs(bound.qvel) / arm.VELOCITY), 1.0, atol=1e-6)
        jacp = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jacp, None, arm.RELEASE_SITE)
        nose = data.site_xmat[arm.RELEASE_SITE].reshape(3, 3)[:, 1]
        np.testing.assert_allclose(jacp @ bound.qvel, bound.speed * nose, atol=1e-6)
        faster = arm.release_bound(model, data, q, velocity_limit=2 * arm.VELOCITY)
        assert np.isclose(faster.speed, 2 * bound.speed, rtol=1e-6)
    quat = np.asarray(launch_from_action(jnp.array([[20.0, -30.0, 5.0]]), jnp.zeros(3)).quat[0], np.float64)
    frame = np.zeros(9)
    mujoco.mju_quat2Mat(frame, quat)
    np.testing.assert_allclose(arm.plane_attitude(frame.reshape(3, 3)), (20.0, -30.0, 0.0), atol=1e-4)


def test_the_release_launches_the_plane_with_the_hands_state_and_spin():
    rng = np.random.default_rng(0)
    parts = {n: jnp.asarray(rng.normal(size=(2, k))) for n, k in
             (("position", 3), ("quat", 4), ("velocity", 3), ("angular_velocity", 3), ("qpos", 7), ("qvel", 7), ("peak_torque", 7))}  # fmt: skip
    launch = arm.release_launch(arm.Release(**parts))
    for field, part in (
        ("position", "position"),
        ("quat", "quat"),
        ("velocity", "velocity"),
        ("spin", "angular_velocity"),
    ):
        np.testing.assert_array_equal(getattr(launch, field), parts[part])
